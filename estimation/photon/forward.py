"""Forward model with every interreflection: photon mapping on the grid mesh (seed paper 5.1, eqs. 11-13).

Photons leave each captured lamp, hit the estimated grid mesh and are reflected at most `max_reflections`
times by the RIG.md BRDF; every photon that reaches a surface after at least one reflection is stored, and the
indirect radiance towards the camera at a pixel is the kernel density estimate of eq. 13 over the stored
photons around it (neighbours found with scipy's cKDTree). The direct term stays exact (eq. 1 per pixel).

Everything that does not depend on the reflectance is traced once (`trace_photons`, `gather_photons`):
first-hit shadow rays and bounce rays, hits, the BRDF geometry at each path vertex, the sampling pdf of each bounce
direction and the photon <-> pixel neighbourhoods with their kernel weights. Bounce directions are drawn from a
fixed proposal (a cosine lobe mixed with the Gaussian facet lobe of the initial estimate), so a new reflectance
only re-weights the same paths by f*cos/pdf (`photon_powers`) and re-evaluates the gather
(`indirect_irradiance`, `specular_gather`): numpy arithmetic and sparse products, no ray.

Absorption is the expectation of the paper's reflect-or-absorb choice: each photon keeps travelling with its
power multiplied by the reflectance (no Russian roulette), which keeps the paths reflectance-independent.

Per-column lamps (RIG.md): the lamps turn with the rig, so column j is lit from the lamp at phi_j. Photons are
emitted from `bins` lamp positions per lamp, at the angles 2*pi*b/bins, and the estimate at column j
interpolates linearly between the photon maps of the two bin angles around phi_j (second-order error in the
bin width, measured against the simulator in docs/photon.md); bins = n_cols is exact (one map per column).
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, replace

import numpy as np
import scipy.sparse as sp
from scipy.spatial import cKDTree

from estimation.core.brdf import COS_EPS, tangent_frame
from estimation.core.raycast import RayCaster, surface_offset
from estimation.core.rig import RigConfig, lamp_grid_offsets
from estimation.core.surface import GridMesh, face_cross
from estimation.radiosity.formfactors import GapTest, through_gap

Params = tuple[np.ndarray, np.ndarray, np.ndarray]   # rho_d [N, 3], rho_s [N, 3], sigma [N] per surface point

# Smallest cosine the specular term's 1/cos(theta) is evaluated at (bounds a grazing photon's weight).
GRAZING_COS = 0.05


@dataclass(frozen=True)
class PhotonMapConfig:
    """The forward model's knobs (eqs. 11-13): what build_photon_model traces and gathers for one scan."""

    photons: int            # photons per lamp
    bins: int               # lamp-angle bins photons are emitted from per lamp (n_cols: one per column, exact)
    max_reflections: int    # reflections per photon
    radius: float           # kernel radius of the density estimate (m)
    cos_compat: float       # photons count at a point when their surface normal is within acos(this)
    open_rays: int          # rays per point that find where interreflection can happen
    area_samples: int       # surface samples per kernel disc that measure the kernel's area
    seed: int
    stride: int = 1         # > 1: gather at every stride-th row and column only, the other points take the nearest
    gap_cap: float = 1.0    # > 1: incoming light through gaps in the scan boosted by at most this (1: none)


# ---------------------------------------------------------------- geometry helpers


def unit(v: np.ndarray) -> np.ndarray:
    """Unit vectors along the last axis (zero vectors stay zero)."""
    n = np.linalg.norm(v, axis=-1, keepdims=True)
    return v / np.where(n > 0, n, 1.0)


def angle_between(n: np.ndarray, h: np.ndarray) -> np.ndarray:
    """Angle between unit n and (unnormalised) h, atan2(|n x h|, n.h): accurate near 0 in float32."""
    return np.arctan2(np.linalg.norm(np.cross(n, h), axis=-1), np.einsum("...k,...k->...", n, h))


def lamp_position_at(rig: RigConfig, lamp: int, phi: float) -> np.ndarray:
    """Position [3] of lamp `lamp` when the rig stands at angle phi (RIG.md 2.3.2, any angle, not only columns)."""
    t, z = lamp_grid_offsets(rig)
    e_r = np.array([math.cos(phi), math.sin(phi), 0.0])
    e_t = np.array([-math.sin(phi), math.cos(phi), 0.0])
    return rig.r_lamp * e_r + t[lamp] * e_t + np.array([0.0, 0.0, z[lamp]])


def column_bins(n_cols: int, bins: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each column: the bins b0, b1 whose angles 2*pi*b/bins enclose phi_j and the weight t of b1, each [n_cols]."""
    u = np.arange(n_cols) * bins / n_cols
    b0 = np.floor(u + 1e-9).astype(np.int64)
    t = np.clip(u - b0, 0.0, 1.0)
    t = np.where(t < 1e-9, 0.0, t)
    return b0 % bins, (b0 + 1) % bins, t


def vertex_areas(faces: np.ndarray, face_areas: np.ndarray, n_vertices: int) -> np.ndarray:
    """Area per mesh vertex [V]: a third of the area face_areas [F] of every face around it."""
    return np.bincount(faces.reshape(-1), weights=np.repeat(face_areas / 3.0, 3), minlength=n_vertices)


# ---------------------------------------------------------------- the BRDF on stored geometry (eq. 1)


def lobe(theta_r: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """exp(-theta_r^2 / (2 sigma^2)), the facet distribution of eq. 1."""
    return np.exp(-0.5 * (theta_r / sigma) ** 2)


def brdf_value(cos_in: np.ndarray, cos_out: np.ndarray, theta_r: np.ndarray, rho_d: np.ndarray, rho_s: np.ndarray,
               sigma: np.ndarray) -> np.ndarray:
    """f = rho_d/pi + rho_s exp(-theta_r^2/2sigma^2)/(cos_in cos_out) on precomputed geometry [M] -> [M, 3].

    The cosines of the specular term are taken >= GRAZING_COS: its 1/cos blows up at grazing angles, where a
    single photon would carry an unbounded weight (the direct fits leave such observations out, local.cos_min).
    """
    ok = (cos_in > COS_EPS) & (cos_out > COS_EPS)
    spec = np.where(ok, lobe(theta_r, sigma) / (np.maximum(cos_in, GRAZING_COS) * np.maximum(cos_out, GRAZING_COS)),
                    0.0)
    return np.where(ok[:, None], rho_d / np.pi + rho_s * spec[:, None], 0.0)


def lobe_pdf(cos_h: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Solid-angle density of the half vector H when theta_h is Rayleigh(sigma) (a 2D Gaussian in the tangent plane)."""
    th = np.arccos(np.clip(cos_h, -1.0, 1.0))
    sin_t = np.sin(th)
    ratio = np.where(th > 1e-6, th / np.where(sin_t > 0, sin_t, 1.0), 1.0)
    return ratio * np.exp(-0.5 * (th / sigma) ** 2) / (2 * np.pi * sigma**2)


def sample_bounce(normals: np.ndarray, w_in: np.ndarray, spec_share: np.ndarray, sigma: np.ndarray,
                  rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Directions [M, 3] from the proposal (1-s)*cosine + s*facet lobe(sigma) around the mirror of w_in; and their pdf.

    The proposal is fixed for the whole estimation (the initial estimate's lobe), so the pdf is stored and a
    new reflectance only changes the weight f*cos/pdf. The cosine part keeps the pdf positive wherever f is.
    """
    m = len(normals)
    t1, t2 = tangent_frame(normals)
    r1, r2, r3 = rng.random(m), rng.random(m), rng.random(m)
    phi = 2 * np.pi * r2
    rad = np.sqrt(r1)
    w_cos = (rad * np.cos(phi))[:, None] * t1 + (rad * np.sin(phi))[:, None] * t2 \
        + np.sqrt(np.maximum(0.0, 1.0 - r1))[:, None] * normals
    th = sigma * np.sqrt(-2.0 * np.log(np.maximum(1.0 - r1, 1e-300)))
    th = np.minimum(th, np.pi / 2)
    h = (np.sin(th) * np.cos(phi))[:, None] * t1 + (np.sin(th) * np.sin(phi))[:, None] * t2 \
        + np.cos(th)[:, None] * normals
    w_spec = 2 * np.einsum("ij,ij->i", w_in, h)[:, None] * h - w_in
    w_out = unit(np.where((r3 < spec_share)[:, None], w_spec, w_cos))
    cos_o = np.einsum("ij,ij->i", normals, w_out)
    hh = unit(w_out + w_in)
    vh = np.einsum("ij,ij->i", w_in, hh)
    pdf_s = np.where(vh > 0, lobe_pdf(np.einsum("ij,ij->i", normals, hh), sigma) / (4 * np.maximum(vh, 1e-12)), 0.0)
    pdf = (1 - spec_share) * np.maximum(cos_o, 0.0) / np.pi + spec_share * pdf_s
    return w_out, np.where(cos_o > COS_EPS, pdf, 0.0)


# ---------------------------------------------------------------- tracing (once per session geometry)


@dataclass(frozen=True)
class PhotonPaths:
    """Every stored photon, one per reflection event whose ray hit the mesh, parents before children.

    Photon e was reflected at vertex x_e (corners/bary into the surface points) from w_in to w_out and stored where
    that ray landed; its power is base[e] * prod over its path of f*cos_out/pdf.
    """

    parent: np.ndarray     # [M] int64 photon whose landing point reflected this one, -1 for a first reflection
    level: np.ndarray      # [M] int8 reflections so far (1..max_reflections)
    corners: np.ndarray    # [M, 3] int32 surface-point indices of the triangle of the reflecting vertex
    bary: np.ndarray       # [M, 3] float32 barycentric weights there
    cos_in: np.ndarray     # [M] float32 geometry of the reflection (for f)
    cos_out: np.ndarray    # [M] float32
    theta_r: np.ndarray    # [M] float32
    pdf: np.ndarray        # [M] float64 proposal density of w_out
    base: np.ndarray       # [M] float64 power of the lamp photon (Y * cone solid angle / photons emitted)
    lamp_row: np.ndarray   # [M] int16 row of the lamp in the observations
    bin: np.ndarray        # [M] int16 lamp-angle bin
    position: np.ndarray   # [M, 3] float32 where the photon is stored
    normal: np.ndarray     # [M, 3] float32 shading normal there
    direction: np.ndarray  # [M, 3] float32 unit direction towards where it came from (-w_out)
    rays: int              # rays traced
    emitted: int           # photons emitted over all lamps and bins

    def __len__(self) -> int:
        return len(self.parent)


@dataclass(frozen=True)
class SurfaceHit:
    """Where a batch of rays met the front side of the grid mesh."""

    ray: np.ndarray        # [K] index of the ray
    back: np.ndarray       # [B] index of the rays that reached the back of a face (through a gap in the scan)
    position: np.ndarray   # [K, 3]
    normal: np.ndarray     # [K, 3] interpolated (shading) normal, facing the incoming ray
    geo: np.ndarray        # [K, 3] geometric normal
    corners: np.ndarray    # [K, 3] surface-point indices
    bary: np.ndarray       # [K, 3]


def front_hits(caster: RayCaster, origins: np.ndarray, dirs: np.ndarray, vertex_point: np.ndarray,
               vertex_normals: np.ndarray) -> SurfaceHit:
    """First hits of the rays on the mesh's outer (camera) side; back sides and grazing hits absorb the photon."""
    h = caster.first_hit(origins, dirs)
    hit = h.hit
    idx = np.nonzero(hit)[0]
    prim = h.prim[idx]
    d = dirs[idx]
    ng = h.ng[idx]
    faces = caster.faces[prim]
    u, v = h.u[idx], h.v[idx]
    bary = np.stack([1 - u - v, u, v], axis=1)
    ns = unit(np.einsum("kc,kcj->kj", bary, vertex_normals[faces]))
    front = (np.einsum("ij,ij->i", d, ng) < 0) & (np.einsum("ij,ij->i", d, ns) < -COS_EPS)
    pos = origins[idx] + h.t[idx, None] * d
    corners = vertex_point[faces]
    back = idx[np.einsum("ij,ij->i", d, ng) >= 0]
    front &= (corners >= 0).all(axis=1)
    k = np.nonzero(front)[0]
    return SurfaceHit(idx[k], back, pos[k], ns[k], ng[k], corners[k].astype(np.int32), bary[k])


def interpolate(values: np.ndarray, corners: np.ndarray, bary: np.ndarray) -> np.ndarray:
    """Barycentric interpolation of per-point values [N, ...] at triangle points (corners [M,3], bary [M,3])."""
    w = bary.astype(np.float64)
    v = values[corners]
    if v.ndim == 2:
        return np.einsum("mc,mc->m", w, v)
    return np.einsum("mc,mck->mk", w, v)


@dataclass(frozen=True)
class Surface:
    """The grid mesh as the photons see it: per-point geometry and the mesh for ray queries."""

    caster: RayCaster
    vertex_point: np.ndarray    # [V] surface-point index of each mesh vertex, -1 where none
    vertex_normals: np.ndarray  # [V, 3]
    points: np.ndarray          # [N, 3]
    normals: np.ndarray         # [N, 3]
    areas: np.ndarray           # [N] surface area of each point (a third of its triangles)
    columns: np.ndarray         # [N] image column of each point
    n_cols: int
    face_areas: np.ndarray      # [F] area of each face that no other face covers
    face_normals: np.ndarray    # [F, 3] unit geometric normal of each face

    @property
    def eps(self) -> float:
        """Distance a ray origin is moved off the surface."""
        return surface_offset(float(np.ptp(self.caster.vertices, axis=0).max())) * 10


def photon_surface(mesh: GridMesh, point_vertex: np.ndarray, caster: RayCaster, face_share: np.ndarray
                   ) -> Surface:
    """The Surface of a grid mesh whose surface points are the mesh vertices point_vertex [N] (obs order);
    face_share [F]: each face's share that no other face covers (AreaSamples), for the faces' and points' areas."""
    vertex_point = np.full(len(mesh.vertices), -1, np.int64)
    vertex_point[point_vertex] = np.arange(len(point_vertex))
    n_cols = mesh.shape[1]
    cross = face_cross(mesh.vertices, mesh.faces)
    face_areas = 0.5 * np.linalg.norm(cross, axis=1) * face_share
    return Surface(caster, vertex_point, mesh.normals, mesh.vertices[point_vertex], mesh.normals[point_vertex],
                   vertex_areas(mesh.faces, face_areas, len(mesh.vertices))[point_vertex],
                   mesh.vertex_pixel[point_vertex] % n_cols, n_cols, face_areas, unit(cross))


@dataclass(frozen=True)
class Hemisphere:
    """What cosine rays from every surface point meet (traced once; reflectance-independent)."""

    open_share: np.ndarray   # [bins, N] share landing on the mesh in the columns lamp bin b serves
    front: np.ndarray        # [N] share landing on the front of the mesh
    gap: np.ndarray          # [N] share reaching the back of a face: they went through a gap in the scan

    def gap_boost(self, cap: float) -> np.ndarray:
        """[N] (front + gap) / front, at most cap: the factor that gives a point's incoming indirect light the
        directions that pass through unscanned surface, assuming it sends what the scanned surface around does
        (the surface is taken to continue across the gap)."""
        f = self.front
        return np.where(f > 0, np.minimum((f + self.gap) / np.where(f > 0, f, 1.0), cap), 1.0)


def hemisphere(surf: Surface, bins: int, rays: int, seed: int, gap_test: GapTest | None = None) -> Hemisphere:
    """Cast `rays` cosine rays from every point: where they land (by lamp bin) and how many pass through gaps.

    A ray went through a gap in the scan when it reached the back of a face or, with gap_test, left the object
    after passing a point behind the scanned surface (method II's test, estimation/radiosity/formfactors.py).
    Reciprocity makes open_share the share of a point's reflected light that can reach a pixel gathered from
    bin b's photon map: where it is 0 everywhere the surface sees no other surface and has no interreflection.
    """
    rng = np.random.default_rng(np.random.SeedSequence([seed, 1]))
    n = len(surf.points)
    src = np.repeat(np.arange(n), rays)
    nrm = surf.normals[src]
    w, _ = sample_bounce(nrm, nrm, np.zeros(len(src)), np.ones(len(src)), rng)
    hit = front_hits(surf.caster, surf.points[src] + surf.eps * nrm, w, surf.vertex_point, surf.vertex_normals)
    land = hit.corners[np.arange(len(hit.ray)), np.argmax(hit.bary, axis=1)]
    b0, b1, t = column_bins(surf.n_cols, bins)
    c = surf.columns[land]
    out = np.zeros((bins, n))
    np.add.at(out, (b0[c], src[hit.ray]), 1.0 - t[c])
    np.add.at(out, (b1[c], src[hit.ray]), t[c])
    front = np.bincount(src[hit.ray], minlength=n) / rays
    gap_rays = hit.back
    if gap_test is not None:
        missed = np.ones(len(src), bool)
        missed[hit.ray] = False
        missed[hit.back] = False
        m = np.nonzero(missed)[0]
        o = surf.points[src[m]] + surf.eps * nrm[m]
        gap_rays = np.concatenate([gap_rays, m[through_gap(o, w[m], gap_test, rng)]])
    gap = np.bincount(src[gap_rays], minlength=n) / rays
    return Hemisphere(out / rays, front, gap)


def smooth_over(values: np.ndarray, points: np.ndarray, areas: np.ndarray, radius: float) -> np.ndarray:
    """Area-weighted mean of values [K, N] over the points within radius of each point (a noise filter)."""
    tree = cKDTree(points)
    pairs = tree.sparse_distance_matrix(tree, radius, output_type="ndarray")
    m = sp.csr_matrix((areas[pairs["j"]], (pairs["i"], pairs["j"])), shape=(len(points), len(points)))
    norm = np.asarray(m.sum(axis=1)).reshape(-1)
    return (m @ values.T).T / np.where(norm > 0, norm, 1.0)


def uniform_barycentric(n: int, rng: np.random.Generator) -> np.ndarray:
    """[n, 3] barycentric coordinates of points uniform on a triangle (the square folded onto it)."""
    u, v = rng.random(n), rng.random(n)
    flip = u + v > 1
    u, v = np.where(flip, 1 - u, u), np.where(flip, 1 - v, v)
    return np.stack([1 - u - v, u, v], axis=1)


def systematic_sample(prob: np.ndarray, n: int, rng: np.random.Generator) -> np.ndarray:
    """n indices drawn from the distribution prob [N] (sums to 1) by systematic (stratified) sampling."""
    cdf = np.cumsum(prob)
    u = (np.arange(n) + rng.random()) / n
    return np.minimum(np.searchsorted(cdf, u * cdf[-1], side="right"), len(prob) - 1)


_PATH_FIELDS = ("parent", "level", "corners", "bary", "cos_in", "cos_out", "theta_r", "pdf", "base", "lamp_row",
                "bin", "position", "normal", "direction")


def trace_photons(
    surf: Surface, rig: RigConfig, lamps: np.ndarray, gains: np.ndarray, proposal: Params, open_share: np.ndarray,
    *, config: PhotonMapConfig, floor: float = 0.25,
) -> PhotonPaths:
    """Photons of every lamp (split over its config.bins angles), from their first hit on, with up to
    config.max_reflections; config.photons per lamp.

    The first hit is sampled on the surface rather than by an emission ray: the photon that lamp p at bin angle b
    delivers to a uniform point y of face f (probability q_f) carries Y cos(theta_d)/D^2 * A_f / (n q_f) if y sees
    the lamp (one shadow ray), which is the light-tracing estimate of the same flux; y's normal is interpolated
    from the corners, as the simulator shades. q_f is A_f times the mean over its corners of the unshadowed
    irradiance times (open_share[b, v] + floor * mean), so photons start where their reflection can reach a
    pixel that gathers them; the floor keeps every lit face reachable (no bias). lamps [P] rig indices,
    gains [P] their Y*gain; proposal: per-point parameters that shape the bounce directions (the initial
    estimate). Deterministic in seed: each (lamp, bin) draws from its own stream.
    """
    photons_per_lamp, bins, max_reflections, seed = config.photons, config.bins, config.max_reflections, config.seed
    rho_d0, rho_s0, sigma0 = proposal
    md, ms = rho_d0.mean(axis=1), rho_s0.mean(axis=1)
    share0 = np.where(md + ms > 0, ms / np.where(md + ms > 0, md + ms, 1.0), 0.0)
    # a cosine part of at least a half keeps every reflection direction reachable and the weights bounded
    share0 = np.minimum(share0, 0.5)
    sigma0 = np.clip(sigma0, 0.02, 1.0)
    eps = surf.eps
    per_bin = max(1, photons_per_lamp // bins)
    face_pts = surf.vertex_point[surf.caster.faces]
    open_area = np.where((face_pts >= 0).all(axis=1), surf.face_areas, 0.0)   # faces whose corners are points
    face_pts = np.where(face_pts >= 0, face_pts, 0).astype(np.int32)
    corner_xyz = [surf.caster.vertices[surf.caster.faces[:, c]] for c in range(3)]
    cols: dict[str, list[np.ndarray]] = {k: [] for k in _PATH_FIELDS}
    n_stored, rays = 0, 0
    n_pts = len(surf.points)
    for p, lamp in enumerate(lamps):
        for b in range(bins):
            rng = np.random.default_rng(np.random.SeedSequence([seed, int(lamp), b]))
            src = lamp_position_at(rig, int(lamp), 2 * np.pi * b / bins)
            to_l = src - surf.points
            d2 = np.einsum("ij,ij->i", to_l, to_l)
            e0 = float(gains[p]) * np.maximum(np.einsum("ij,ij->i", surf.normals, to_l / np.sqrt(d2)[:, None]),
                                              0.0) / d2
            share = open_share[b]
            lit0 = e0 > 0
            typical = float(share[lit0].mean()) if lit0.any() else 0.0
            # q_f: a face's area times its corners' mean unshadowed irradiance and reach (with the floor)
            g = e0 * (share + floor * max(typical, 1e-3))
            q = open_area * (g[face_pts[:, 0]] + g[face_pts[:, 1]] + g[face_pts[:, 2]]) / 3.0
            if not (q.sum() > 0):
                continue
            q = q / q.sum()
            f = systematic_sample(q, per_bin, rng)
            bary = uniform_barycentric(len(f), rng)
            corners = face_pts[f]
            pos = sum(bary[:, c, None] * corner_xyz[c][f] for c in range(3))
            nrm = unit(sum(bary[:, c, None] * surf.normals[corners[:, c]] for c in range(3)))
            geo = surf.face_normals[f]
            geo = geo * np.where(np.einsum("ij,ij->i", geo, nrm) < 0, -1.0, 1.0)[:, None]
            to_l = src - pos
            dist = np.sqrt(np.einsum("ij,ij->i", to_l, to_l))
            w_in = to_l / dist[:, None]
            e_first = float(gains[p]) * np.maximum(np.einsum("ij,ij->i", nrm, w_in), 0.0) / dist**2
            k = np.nonzero((e_first > 0) & (np.einsum("ij,ij->i", geo, w_in) > 0))[0]
            k = k[~surf.caster.occluded(pos[k] + eps * geo[k], w_in[k], dist[k] - 2 * eps)]
            rays += len(f)
            base = surf.face_areas[f[k]] * e_first[k] / (per_bin * q[f[k]])
            pos, nrm, geo, w_in, corners, bary = (x[k] for x in (pos, nrm, geo, w_in, corners, bary))
            parent = np.full(len(pos), -1, np.int64)
            for level in range(1, max_reflections + 1):
                if len(pos) == 0:
                    break
                w_out, pdf = sample_bounce(nrm, w_in, interpolate(share0, corners, bary),
                                           interpolate(sigma0, corners, bary), rng)
                k = np.nonzero(pdf > 0)[0]
                side = np.where(np.einsum("ij,ij->i", geo[k], w_out[k]) >= 0, 1.0, -1.0)
                nxt = front_hits(surf.caster, pos[k] + eps * side[:, None] * geo[k], w_out[k], surf.vertex_point,
                                 surf.vertex_normals)
                rays += len(k)
                e = k[nxt.ray]
                m = len(e)
                cols["parent"].append(parent[e])
                cols["level"].append(np.full(m, level, np.int8))
                cols["corners"].append(corners[e].astype(np.int32))
                cols["bary"].append(bary[e].astype(np.float32))
                cols["cos_in"].append(np.einsum("ij,ij->i", nrm[e], w_in[e]).astype(np.float32))
                cols["cos_out"].append(np.einsum("ij,ij->i", nrm[e], w_out[e]).astype(np.float32))
                cols["theta_r"].append(angle_between(nrm[e], w_in[e] + w_out[e]).astype(np.float32))
                cols["pdf"].append(pdf[e])
                cols["base"].append(base[e])
                cols["lamp_row"].append(np.full(m, p, np.int16))
                cols["bin"].append(np.full(m, b, np.int16))
                cols["position"].append(nxt.position.astype(np.float32))
                cols["normal"].append(nxt.normal.astype(np.float32))
                cols["direction"].append((-w_out[e]).astype(np.float32))
                ids = n_stored + np.arange(m)
                n_stored += m
                pos, nrm, geo, w_in = nxt.position, nxt.normal, nxt.geo, -w_out[e]
                corners, bary, parent, base = nxt.corners, nxt.bary, ids, base[e]
    return _assemble(cols, rays, per_bin * bins * len(lamps), n_pts)


def _assemble(cols: dict[str, list[np.ndarray]], rays: int, emitted: int, n_pts: int) -> PhotonPaths:
    """Concatenate the per-batch photon arrays, ordered by level (parents first), parents re-indexed."""
    vec = ("corners", "bary", "position", "normal", "direction")
    kinds = {"parent": np.int64, "level": np.int8, "corners": np.int32, "pdf": np.float64, "base": np.float64,
             "lamp_row": np.int16, "bin": np.int16}
    out = {k: (np.concatenate(v) if v else np.zeros((0, 3) if k in vec else (0,), kinds.get(k, np.float32)))
           for k, v in cols.items()}
    order = np.argsort(out["level"], kind="stable")
    inverse = np.empty_like(order)
    inverse[order] = np.arange(len(order))
    out = {k: v[order] for k, v in out.items()}
    out["parent"] = np.where(out["parent"] >= 0, inverse[np.maximum(out["parent"], 0)], -1)
    return PhotonPaths(**out, rays=rays, emitted=emitted)


def photon_powers(paths: PhotonPaths, params: Params) -> np.ndarray:
    """Power [M, 3] of every stored photon under the reflectance `params`: base * prod of f*cos_out/pdf (eq. 12)."""
    rho_d, rho_s, sigma = params
    rd = interpolate(rho_d, paths.corners, paths.bary)
    rs = interpolate(rho_s, paths.corners, paths.bary)
    sg = np.maximum(interpolate(sigma, paths.corners, paths.bary), 1e-6)
    f = brdf_value(paths.cos_in.astype(np.float64), paths.cos_out.astype(np.float64),
                   paths.theta_r.astype(np.float64), rd, rs, sg)
    pdf = paths.pdf
    w = np.where((pdf > 0)[:, None], f * (paths.cos_out.astype(np.float64) / np.where(pdf > 0, pdf, 1.0))[:, None], 0.0)
    power = np.empty_like(w)
    for level in np.unique(paths.level):
        m = np.nonzero(paths.level == level)[0]
        par = paths.parent[m]
        prev = np.where((par >= 0)[:, None], power[np.maximum(par, 0)], paths.base[m, None])
        power[m] = prev * w[m]
    return power


# ---------------------------------------------------------------- the gather (eq. 13), once per session geometry


@dataclass(frozen=True)
class Gather:
    """Photon <-> observation neighbourhoods at the gather points: a sparse [P*G, M] kernel and, per entry, the
    geometry of the photon's direction at the point (for the lobe).

    Row q = p*G + g is gather point g under lamp row p. E = K @ power is the indirect irradiance there; every
    surface point takes the values of its gather point (`nearest`), itself unless gather_stride > 1.
    """

    kernel: sp.csr_matrix   # [P*G, M] float32 weights: kernel(d)/area * bin interpolation weight
    row_point: np.ndarray   # [nnz] int32 gather point of each entry (for its sigma)
    lobe_weight: np.ndarray  # [nnz] float32 kernel weight / max(cos(theta_in), GRAZING_COS)
    half_theta2: np.ndarray  # [nnz] float32 -theta_r^2 / 2 (the lobe is exp(half_theta2 / sigma^2))
    gather_point: np.ndarray  # [G] surface point of each gather point
    nearest: np.ndarray     # [N] gather point each surface point takes its light from
    n_points: int
    n_lamps: int
    radius: float

    @property
    def n_gather(self) -> int:
        """G, the number of gather points."""
        return len(self.gather_point)

    def spread(self, values: np.ndarray) -> np.ndarray:
        """[P*G, 3] values at the gather points -> [P, N, 3] (float64) at every surface point."""
        return values.reshape(self.n_lamps, self.n_gather, 3)[:, self.nearest].astype(np.float64)

    def apply(self, weights: sp.csr_matrix, powers: np.ndarray) -> np.ndarray:
        """weights [P*G, M] (float32, the kernel's pattern) times photon powers [M, 3], spread to [P, N, 3]; in
        float32 (the kernel's precision; relative error ~1e-6, far below the photon noise), 2-3x faster than
        letting the product upcast the whole kernel to float64."""
        return self.spread(weights @ powers.astype(np.float32))


def gather_points(points: np.ndarray, normals: np.ndarray, pixels: np.ndarray, n_cols: int, stride: int,
                  cos_compat: float) -> tuple[np.ndarray, np.ndarray]:
    """Gather points (every stride-th row and column) and, for every surface point, the nearest one [N].

    A point whose nearest gather point is farther than stride pixels' worth of surface, or faces another way
    (normal beyond acos(cos_compat)), becomes a gather point itself (folds, borders, small parts).
    """
    n = len(points)
    if stride <= 1 or n == 0:
        return np.arange(n), np.arange(n)
    rows, cols = pixels // n_cols, pixels % n_cols
    chosen = (rows % stride == 0) & (cols % stride == 0)
    if not chosen.any():
        chosen[0] = True
    gp = np.nonzero(chosen)[0]
    d, k = cKDTree(points[gp]).query(points)
    spacing = np.median(cKDTree(points).query(points, k=2)[0][:, 1]) if n > 1 else 0.0
    bad = (d > 1.5 * stride * spacing) | (np.einsum("ij,ij->i", normals, normals[gp[k]]) <= cos_compat)
    chosen |= bad
    gp = np.nonzero(chosen)[0]
    k = cKDTree(points[gp]).query(points)[1]
    index = np.full(n, -1)
    index[gp] = np.arange(len(gp))
    nearest = np.where(chosen, index, k)
    return gp, nearest


def kernel_weight(d: np.ndarray, radius: float) -> np.ndarray:
    """Epanechnikov kernel 1 - (d/r)^2 on [0, r)."""
    return np.maximum(0.0, 1.0 - (d / radius) ** 2)


@dataclass(frozen=True)
class AreaSamples:
    """Points spread over the mesh by area that measure the surface inside a kernel disc."""

    position: np.ndarray     # [S, 3]
    normal: np.ndarray       # [S, 3] interpolated vertex normals
    area: np.ndarray         # [S] the area each stands for
    face_share: np.ndarray   # [F] share of each face's samples that no other face covers (1 without samples)


def area_samples(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, per_kernel: float, radius: float,
                 seed: int, caster: RayCaster) -> AreaSamples:
    """About per_kernel samples inside a disc of the kernel radius, spread over the mesh by area.

    A sample another face covers (where the scan crosses the rotation axis a grid quad folds over
    itself, so two faces lie on the same surface) is dropped: the ray from just off the sample back onto the
    surface meets another face first. The surface there is then counted once, as the photons that land on it
    (first hits) see it.
    """
    tri = vertices[faces]
    cross = face_cross(vertices, faces)
    area = 0.5 * np.linalg.norm(cross, axis=1)
    total = float(area.sum())
    n = max(len(faces), int(math.ceil(total * per_kernel / (math.pi * radius**2))))
    rng = np.random.default_rng(np.random.SeedSequence([seed, 2]))
    f = systematic_sample(area / total, n, rng)
    w = uniform_barycentric(n, rng)
    pos = np.einsum("sc,scj->sj", w, tri[f])
    nrm = unit(np.einsum("sc,scj->sj", w, normals[faces[f]]))
    ng = unit(cross[f])
    eps = surface_offset(float(np.ptp(vertices, axis=0).max())) * 10
    hit = caster.first_hit(pos + eps * ng, -ng)
    keep = ~hit.hit | (hit.prim == f)
    counts = np.bincount(f, minlength=len(faces))
    kept = np.bincount(f[keep], minlength=len(faces))
    share = np.where(counts > 0, kept / np.maximum(counts, 1), 1.0)
    return AreaSamples(pos[keep], nrm[keep], np.full(int(keep.sum()), total / n), share)


def kernel_areas(points: np.ndarray, normals: np.ndarray, samples: AreaSamples, radius: float,
                 cos_compat: float) -> np.ndarray:
    """Kernel-weighted surface area around each point [N]: sum of K(|s - x|) a_s over the compatible area samples
    (normal within acos(cos_compat)); it replaces eq. 13's pi r^2 and is right at folds and borders too."""
    pairs = cKDTree(points).sparse_distance_matrix(cKDTree(samples.position), radius, output_type="ndarray")
    i, j, d = pairs["i"], pairs["j"], pairs["v"]
    ok = np.einsum("ij,ij->i", normals[i], samples.normal[j]) > cos_compat
    return np.bincount(i[ok], weights=kernel_weight(d[ok], radius) * samples.area[j[ok]], minlength=len(points))


def gather_photons(
    paths: PhotonPaths, points: np.ndarray, normals: np.ndarray, view: np.ndarray, columns: np.ndarray,
    area: np.ndarray, gather_point: np.ndarray, nearest: np.ndarray, boost: np.ndarray | None = None, *,
    n_lamps: int, n_cols: int, config: PhotonMapConfig,
) -> Gather:
    """Neighbours of every gather point among the photons of the two lamp-angle bins around its column (eq. 13).

    The kernel weight of photon k at point x is K(|y_k - x|) / area[x] (kernel_areas, per gather point) for
    photons on compatible surface (normal within acos(cos_compat)), times the linear bin weight; photons
    arriving from behind x are ignored, and so is a point whose kernel holds no surface. boost [N] multiplies a
    point's weights (the gap correction).
    """
    bins, radius, cos_compat = config.bins, config.radius, config.cos_compat
    g_n = len(gather_point)
    pts, nrm, vw = points[gather_point], normals[gather_point], view[gather_point]
    b0, b1, t = column_bins(n_cols, bins)
    cg = columns[gather_point]
    pb0, pb1, pt = b0[cg], b1[cg], t[cg]
    inv_area = np.where(area > 0, 1.0 / np.where(area > 0, area, 1.0), 0.0)
    if boost is not None:
        inv_area = inv_area * boost[gather_point]
    rows, cols_, vals, icos, thr, rp = [], [], [], [], [], []
    nrm32, vw32 = nrm.astype(np.float32), vw.astype(np.float32)   # the per-pair geometry in the stored precision
    order = np.lexsort((paths.bin, paths.lamp_row))
    key = paths.lamp_row[order].astype(np.int64) * bins + paths.bin[order]
    starts = np.searchsorted(key, np.arange(n_lamps * bins))
    ends = np.searchsorted(key, np.arange(n_lamps * bins), side="right")
    for b in range(bins):
        w_bin = np.where(pb0 == b, 1.0 - pt, 0.0) + np.where((pb1 == b) & (pt > 0), pt, 0.0)
        q = np.nonzero(w_bin > 0)[0]
        if len(q) == 0:
            continue
        tree_q = cKDTree(pts[q])
        for p in range(n_lamps):
            ph = order[starts[p * bins + b]:ends[p * bins + b]]
            if len(ph) == 0:
                continue
            pairs = tree_q.sparse_distance_matrix(cKDTree(paths.position[ph]), radius, output_type="ndarray")
            if len(pairs) == 0:
                continue
            x, k, d = q[pairs["i"]], ph[pairs["j"]], pairs["v"]
            nx = nrm32[x]
            w_dir = paths.direction[k]
            cos_x = np.einsum("ij,ij->i", nx, w_dir)
            ok = (cos_x > COS_EPS) & (np.einsum("ij,ij->i", nx, paths.normal[k]) > cos_compat)
            x, k, d, cos_x, w_dir = x[ok], k[ok], d[ok], cos_x[ok], w_dir[ok]
            rows.append(p * g_n + x)
            cols_.append(k.astype(np.int32))
            w = (kernel_weight(d, radius) * w_bin[x] * inv_area[x]).astype(np.float32)
            vals.append(w)
            icos.append(w / np.maximum(cos_x, np.float32(GRAZING_COS)))
            h = w_dir + vw32[x]
            nh = np.einsum("ij,ij->i", nx[ok], h)
            thr.append(np.arctan2(np.sqrt(np.maximum(np.einsum("ij,ij->i", h, h) - nh * nh, 0.0)), nh))
            rp.append(x.astype(np.int32))
    if rows:
        r, c, v = np.concatenate(rows), np.concatenate(cols_), np.concatenate(vals)
        ic, th, rpt = np.concatenate(icos), np.concatenate(thr), np.concatenate(rp)
    else:
        r, c, v = np.zeros(0, np.int64), np.zeros(0, np.int32), np.zeros(0, np.float32)
        ic = th = np.zeros(0, np.float32)
        rpt = np.zeros(0, np.int32)
    o = np.argsort(r, kind="stable")
    r, c, v, ic, th, rpt = r[o], c[o], v[o], ic[o], th[o], rpt[o]
    indptr = np.searchsorted(r, np.arange(n_lamps * g_n + 1))
    kernel = sp.csr_matrix((v, c, indptr), shape=(n_lamps * g_n, len(paths)))
    return Gather(kernel, rpt, ic, (-0.5 * th.astype(np.float32) ** 2).astype(np.float32), np.asarray(gather_point),
                  np.asarray(nearest), len(points), n_lamps, radius)


def restrict_gather(gather: Gather, points: np.ndarray) -> Gather:
    """The gather with only the rows of the gather points that the surface points `points` [N] bool take their
    light from (the other rows empty): a cheaper product where only those points need the values."""
    keep = np.zeros(gather.n_gather, bool)
    keep[gather.nearest[points]] = True
    k = gather.kernel
    per_row = np.diff(k.indptr)
    rows = np.tile(keep, gather.n_lamps)
    entry = np.repeat(rows, per_row)
    indptr = np.concatenate([[0], np.cumsum(per_row * rows)])
    kernel = sp.csr_matrix((k.data[entry], k.indices[entry], indptr), shape=k.shape)
    return replace(gather, kernel=kernel, row_point=gather.row_point[entry], lobe_weight=gather.lobe_weight[entry],
                   half_theta2=gather.half_theta2[entry])


def indirect_irradiance(gather: Gather, powers: np.ndarray) -> np.ndarray:
    """E [P, N, 3]: the indirect irradiance of every observation, the kernel estimate of eq. 13's I_x."""
    return gather.apply(gather.kernel, powers)


def specular_gather(gather: Gather, powers: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """S [P, N, 3] = sum_k K_k Phi_k lobe(theta_r, sigma_x)/cos(theta_in) for per-point sigma [N] (each gather
    point at its own point's sigma)."""
    k = gather.kernel
    if np.ndim(sigma) == 0 or np.all(sigma == np.ravel(sigma)[0]):
        data = gather.half_theta2 * np.float32(1.0 / max(float(np.ravel(sigma)[0]), 1e-6) ** 2)
    else:
        inv_s2 = (1.0 / np.maximum(np.asarray(sigma)[gather.gather_point], 1e-6) ** 2).astype(np.float32)
        data = gather.half_theta2 * inv_s2[gather.row_point]
    np.exp(data, out=data)
    data *= gather.lobe_weight
    return gather.apply(sp.csr_matrix((data, k.indices, k.indptr), shape=k.shape), powers)


def indirect_radiance(e: np.ndarray, s: np.ndarray, cos_v: np.ndarray, rho_d: np.ndarray,
                      rho_s: np.ndarray) -> np.ndarray:
    """Eq. 13 for the indirect light: rho_d/pi E + rho_s S / cos(theta_v), [P, N, 3].

    E = indirect_irradiance, S = specular_gather: the radiance the point reflects towards the camera.
    """
    cv = np.where(cos_v > COS_EPS, cos_v, np.inf)
    return rho_d[None] / np.pi * e + rho_s[None] * s / cv[None, :, None]


# ---------------------------------------------------------------- the whole forward model of a session


@dataclass(frozen=True)
class PhotonModel:
    """Everything traced once per session geometry: the photon paths and the gather, and what it cost."""

    paths: PhotonPaths
    gather: Gather
    bins: int
    interreflection: bool      # False: no point sees another (the model is empty, indirect light is 0)
    seconds: dict[str, float]
    param_weights: sp.csr_matrix  # [T, N] the surface points' parameters each transport-mesh point takes


def build_photon_model(
    mesh: GridMesh, point_vertex: np.ndarray, view: np.ndarray, rig: RigConfig, lamps: np.ndarray,
    gains: np.ndarray, proposal: Params, *, config: PhotonMapConfig, gap_test: GapTest | None = None,
    transport: GridMesh | None = None,
) -> PhotonModel:
    """Trace and gather the photons of every lamp (surface points = mesh vertices point_vertex, obs order).

    transport: the mesh photons travel on (default: mesh), e.g. the same range grid with a larger depth jump so
    steep faces sampled only every few centimetres still reflect light; its vertices take the parameters of the
    surface point at the same pixel (or the nearest one). The gather is at the surface points of `mesh`.
    config.stride > 1 gathers at every stride-th row and column only (the kernel spans many pixels at high
    resolution, so neighbouring estimates are nearly the same) and gives the other points their nearest one's.
    config.gap_cap > 1 scales each point's incoming indirect light by Hemisphere.gap_boost (at most gap_cap):
    light from surface the scan never saw (1 = no correction); gap_test is then method II's test of rays that
    leave through a gap (hemisphere).
    """
    c = config
    sec: dict[str, float] = {}
    t0 = time.perf_counter()
    mt = transport if transport is not None else mesh
    pv_t = np.nonzero(np.isfinite(mt.normals).all(axis=1))[0]
    caster = RayCaster(mt.vertices, mt.faces)
    samples = area_samples(mt.vertices, mt.faces, mt.normals, c.area_samples, c.radius, c.seed, caster)
    surf = photon_surface(mt, pv_t, caster, samples.face_share)
    points, normals = mesh.vertices[point_vertex], mesh.normals[point_vertex]
    param_weights = transport_weights(mesh.vertex_pixel[point_vertex], points, normals, mt.vertex_pixel[pv_t],
                                      surf.points, surf.normals)
    to_points = transport_weights(mt.vertex_pixel[pv_t], surf.points, surf.normals,
                                  mesh.vertex_pixel[point_vertex], points, normals)
    hemi = hemisphere(surf, c.bins, c.open_rays, c.seed, gap_test if c.gap_cap > 1 else None)
    share = smooth_over(hemi.open_share, surf.points, surf.areas, c.radius)
    sec["photon_open"] = time.perf_counter() - t0
    p = len(lamps)
    inter = bool(share.max() > 0) if share.size else False
    t0 = time.perf_counter()
    if inter:
        paths = trace_photons(surf, rig, lamps, gains, on_transport(param_weights, proposal), share, config=c)
    else:
        paths = _assemble({k: [] for k in _PATH_FIELDS}, 0, 0, len(pv_t))
    sec["photon_trace"] = time.perf_counter() - t0
    t0 = time.perf_counter()
    pixels = mesh.vertex_pixel[point_vertex]
    columns = pixels % mesh.shape[1]
    gp, nearest = gather_points(points, normals, pixels, mesh.shape[1], c.stride, c.cos_compat)
    area = kernel_areas(points[gp], normals[gp], samples, c.radius, c.cos_compat) if inter else np.zeros(len(gp))
    boost = None
    if c.gap_cap > 1:
        boost = to_points @ smooth_over(hemi.gap_boost(c.gap_cap)[None], surf.points, surf.areas, c.radius)[0]
    gather = gather_photons(paths, points, normals, view, columns, area, gp, nearest, boost, n_lamps=p,
                            n_cols=mesh.shape[1], config=c)
    sec["photon_gather"] = time.perf_counter() - t0
    return PhotonModel(paths, gather, c.bins, inter, sec, param_weights)


def transport_weights(src_pixels: np.ndarray, src_points: np.ndarray, src_normals: np.ndarray,
                      dst_pixels: np.ndarray, dst_points: np.ndarray, dst_normals: np.ndarray,
                      cos_min: float = 0.9, average: int = 16, k: int = 256) -> sp.csr_matrix:
    """[M, S] rows summing to 1: each dst point takes the src point at its pixel, else the mean of the `average`
    nearest src points (of the k nearest) whose normals are within acos(cos_min) of its own (the same face, not the
    one across an edge), else the nearest. A dst point no src point sees (a steep face the scan samples sparsely)
    so takes the surface around it, and no single point gets the leverage of a large unseen area."""
    lookup = dict(zip(src_pixels.tolist(), range(len(src_pixels)), strict=True))
    same = np.array([lookup.get(int(px), -1) for px in dst_pixels], np.int64)
    hit = np.nonzero(same >= 0)[0]
    rows, cols, vals = [hit], [same[hit]], [np.ones(len(hit))]
    miss = np.nonzero(same < 0)[0]
    if miss.size and len(src_points):
        k = min(k, len(src_points))
        idx = cKDTree(src_points).query(dst_points[miss], k=k)[1].reshape(len(miss), k)
        face = np.einsum("mkc,mc->mk", src_normals[idx], dst_normals[miss]) >= cos_min
        face[~face.any(axis=1), 0] = True
        take = face & (np.cumsum(face, axis=1) <= average)
        r, c = np.nonzero(take)
        rows.append(miss[r])
        cols.append(idx[r, c])
        vals.append(1.0 / take.sum(axis=1)[r])
    return sp.csr_matrix((np.concatenate(vals), (np.concatenate(rows), np.concatenate(cols))),
                         shape=(len(dst_pixels), len(src_points)))


def on_transport(weights: sp.csr_matrix, params: Params) -> Params:
    """Per-surface-point params mapped onto the transport mesh's points."""
    return tuple(np.asarray(weights @ np.asarray(x, np.float64)) for x in params)


def model_powers(model: PhotonModel, params: Params) -> np.ndarray:
    """Photon powers [M, 3] for per-surface-point params (mapped onto the transport mesh's points)."""
    return photon_powers(model.paths, on_transport(model.param_weights, params))
