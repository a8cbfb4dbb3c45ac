"""Built-in test scenes with ground-truth reflectance, each inside the rig's cylinder (RIG.md)."""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import PIL.Image
import trimesh

MaterialOut = tuple[np.ndarray, np.ndarray, np.ndarray]
Material = Callable[[np.ndarray, np.ndarray, np.ndarray], MaterialOut]

SCENE_NAMES: tuple[str, ...] = ("sphere", "vase", "vfold", "vfold-glossy", "duck", "spot", "vgroove", "facets",
                                "grooves", "spot-smooth")

SPOT_DIR = Path(__file__).parent / "data" / "spot"
SPOT_RHO_S, SPOT_SIGMA = (0.15, 0.15, 0.15), 0.15
# Loop levels of spot-smooth: two (as issue 21 measured) bring the interpolated normal to a median 0.73 degrees of
# the hit triangle's own at 128x128 (3.46 on spot); a third halves that again at 4x the triangles (375k).
SPOT_SMOOTH_LEVELS = 2
GREY = (0.5, 0.5, 0.5)
VASE_FILLET_Z = 0.004  # height of the rounded rims between the vase's side and its flat caps
VASE_FILLET_R = 0.006  # radial width of those rims
# Hits this close (m) in height to a flat cap of a body of revolution are on the cap, not on its profile: a cap hit
# is at the cap's height to rounding (~1e-17 m), and the profile meets the cap tangentially there.
CAP_EPS = 1e-9


@dataclass(frozen=True)
class Ellipsoid:
    """An exact ellipsoid: points c + R diag(axes) u with |u| = 1; `first_face` is one of its mesh faces."""

    centre: tuple[float, float, float]
    axes: tuple[float, float, float]
    rotation: np.ndarray   # [3, 3]
    first_face: int        # a face of this component in Scene.mesh (for the material lookup)


@dataclass(frozen=True)
class Scene:
    """A test object: geometry in world metres (z up) and its ground-truth reflectance."""

    name: str
    description: str
    mesh: trimesh.Trimesh
    sphere: tuple[tuple[float, float, float], float] | None
    # True: shade with area-weighted vertex normals interpolated across each triangle, for a mesh that stands for a
    # smooth object it cannot describe exactly (spot); False: the true normal of the hit surface, i.e. the face
    # normal, or the analytic one (sphere, ellipsoids, revolution). docs/simulator.md lists each scene's.
    smooth_normals: bool
    convex: bool
    material: Material
    # exact surface of revolution behind a faceted mesh: (r(z), z_lo, z_hi); hits with z_lo <= z <= z_hi are
    # moved onto it radially and shaded with its exact normal (from the slope of r), so range and shading match
    # the exact body; hits outside [z_lo, z_hi] (flat caps) keep their face's normal
    revolution: tuple[Callable[[np.ndarray], np.ndarray], float, float] | None = None
    # exact ellipsoids behind a mesh of icospheres: the renderer intersects these instead of the mesh
    ellipsoids: tuple[Ellipsoid, ...] = ()
    # the smooth shading's vertex normals [V, 3] where the mesh brings its own (a scan's grid mesh, shaded with the
    # normals refscan estimated for it); None: area-weighted
    shading_normals: np.ndarray | None = None

    def vertex_normals(self) -> np.ndarray:
        """Unit outward vertex normals of the smooth shading: shading_normals where given, else area-weighted ones
        shared across vertices at the same position."""
        welded = _welded_vertex_normals(np.asarray(self.mesh.vertices), np.asarray(self.mesh.faces))
        if self.shading_normals is None:
            return welded
        return np.where(np.isfinite(self.shading_normals).all(1)[:, None], self.shading_normals, welded)


class UnknownSceneError(ValueError):
    """The requested scene name is not one of SCENE_NAMES."""


def get_scene(name: str) -> Scene:
    """Build the named scene afresh."""
    builders: dict[str, Callable[[], Scene]] = {
        "sphere": _sphere_scene,
        "vase": _vase_scene,
        "vfold": lambda: _vfold_scene(glossy=False),
        "vfold-glossy": lambda: _vfold_scene(glossy=True),
        "duck": _duck_scene,
        "spot": _spot_scene,
        "vgroove": _vgroove_scene,
        "facets": _facets_scene,
        "grooves": _grooves_scene,
        "spot-smooth": _spot_smooth_scene,
    }
    if name not in builders:
        raise UnknownSceneError(f"unknown scene {name!r}; choose one of: {', '.join(SCENE_NAMES)}")
    return builders[name]()


def srgb_to_linear(c: np.ndarray | float) -> np.ndarray:
    """Decode sRGB-encoded values in [0, 1] to linear values (IEC 61966-2-1)."""
    c = np.asarray(c, dtype=np.float64)
    return np.where(c <= 0.04045, c / 12.92, ((c + 0.055) / 1.055) ** 2.4)


# ---------------------------------------------------------------- normals


def _welded_vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted vertex normals accumulated over vertices merged by exact position."""
    _, weld = np.unique(vertices, axis=0, return_inverse=True)
    weld = weld.ravel()
    tri = vertices[faces]
    area_normals = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # 2 * area * unit normal
    corners = weld[faces].ravel()
    sums = np.stack([np.bincount(corners, np.repeat(area_normals[:, k], 3), weld.max() + 1) for k in range(3)], axis=1)
    normals = sums[weld]
    length = np.linalg.norm(normals, axis=1, keepdims=True)
    return normals / np.maximum(length, 1e-300)


# ---------------------------------------------------------------- materials


def _check_prims(prim_ids: np.ndarray, n_faces: int) -> np.ndarray:
    """Return prim_ids as int64, raising ValueError when one is not a triangle of the mesh."""
    prim_ids = np.asarray(prim_ids, dtype=np.int64)
    if prim_ids.size and (prim_ids.min() < 0 or prim_ids.max() >= n_faces):
        raise ValueError(f"prim_ids must index the mesh's {n_faces} faces")
    return prim_ids


def _uniform_material(rho_d: tuple, rho_s: tuple, sigma: float) -> Material:
    """A material with the same reflectance everywhere."""

    def material(prim_ids: np.ndarray, bary: np.ndarray, points: np.ndarray) -> MaterialOut:
        n = len(prim_ids)
        return (
            np.tile(np.asarray(rho_d, dtype=np.float64), (n, 1)),
            np.tile(np.asarray(rho_s, dtype=np.float64), (n, 1)),
            np.full(n, float(sigma)),
        )

    return material


def _labelled_material(labels: np.ndarray, rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray) -> Material:
    """A material looked up per face: labels[face] indexes the rows of the tables."""
    rho_d, rho_s, sigma = (np.asarray(a, dtype=np.float64) for a in (rho_d, rho_s, sigma))

    def material(prim_ids: np.ndarray, bary: np.ndarray, points: np.ndarray) -> MaterialOut:
        lab = labels[_check_prims(prim_ids, len(labels))]
        return rho_d[lab], rho_s[lab], sigma[lab]

    return material


def _banded_material(z_edges: np.ndarray, colours: np.ndarray, rho_s: tuple, sigma: float) -> Material:
    """A material whose rho_d is piecewise constant in height; z_edges are the inner band boundaries."""
    colours = np.asarray(colours, dtype=np.float64)
    uniform = _uniform_material(GREY, rho_s, sigma)

    def material(prim_ids: np.ndarray, bary: np.ndarray, points: np.ndarray) -> MaterialOut:
        _, rs, sg = uniform(prim_ids, bary, points)
        band = np.searchsorted(z_edges, np.asarray(points, dtype=np.float64)[:, 2])
        return colours[band], rs, sg

    return material


def _texture_material(corner_uv: np.ndarray, albedo: np.ndarray, rho_s: tuple, sigma: float) -> Material:
    """A material whose rho_d is the albedo image [H,W,3] sampled bilinearly at the hit's UV (corner_uv [F,3,2])."""
    uniform = _uniform_material(GREY, rho_s, sigma)

    def material(prim_ids: np.ndarray, bary: np.ndarray, points: np.ndarray) -> MaterialOut:
        _, rs, sg = uniform(prim_ids, bary, points)
        c = corner_uv[_check_prims(prim_ids, len(corner_uv))]
        b = np.asarray(bary, dtype=np.float64)
        hit_uv = (1 - b[:, :1] - b[:, 1:]) * c[:, 0] + b[:, :1] * c[:, 1] + b[:, 1:] * c[:, 2]
        return _sample_bilinear(albedo, hit_uv), rs, sg

    return material


def _sample_bilinear(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Sample image [H,W,C] at OBJ UVs (v=0 at the bottom), wrapping, with trimesh's pixel mapping."""
    h, w = image.shape[:2]
    x = np.mod(uv[:, 0] * (w - 1), w)
    y = np.mod((1 - uv[:, 1]) * (h - 1), h)
    x0, y0 = np.floor(x).astype(np.int64), np.floor(y).astype(np.int64)
    fx, fy = (x - x0)[:, None], (y - y0)[:, None]
    x0, y0 = x0 % w, y0 % h
    x1, y1 = (x0 + 1) % w, (y0 + 1) % h
    top = image[y0, x0] * (1 - fx) + image[y0, x1] * fx
    bottom = image[y1, x0] * (1 - fx) + image[y1, x1] * fx
    return top * (1 - fy) + bottom * fy


# ---------------------------------------------------------------- sphere


def _sphere_scene() -> Scene:
    """A uniform glossy sphere, radius 0.10 at (0, 0, 0.15), also given analytically."""
    centre, radius = (0.0, 0.0, 0.15), 0.10
    mesh = trimesh.creation.icosphere(subdivisions=5, radius=radius)
    mesh.apply_translation(centre)
    return Scene(
        name="sphere",
        description="uniform glossy sphere, radius 0.10 m (analytic and icosphere mesh); convex",
        mesh=mesh,
        sphere=(centre, radius),
        smooth_normals=True,
        convex=True,
        material=_uniform_material((0.70, 0.45, 0.30), (0.25, 0.25, 0.25), 0.12),
    )


# ---------------------------------------------------------------- vase


def _vase_radius(z: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """The vase's concave profile r(z) = 0.11 sin(pi t)^0.6, t from 0.08 to 0.92 over [z0, z1]."""
    t = 0.08 + 0.84 * (np.asarray(z) - z0) / (z1 - z0)
    return 0.11 * np.sin(np.pi * t) ** 0.6


def _bezier(p0: np.ndarray, c: np.ndarray, p2: np.ndarray, n: int) -> np.ndarray:
    """n interior points of the quadratic Bezier curve p0 -> p2 with control point c."""
    s = np.linspace(0, 1, n + 2)[1:-1, None]
    return (1 - s) ** 2 * p0 + 2 * s * (1 - s) * c + s**2 * p2


def _vase_profile(z0: float, z1: float, n_side: int) -> np.ndarray:
    """The closed (r, z) profile from the bottom pole to the top pole, flat caps with rounded rims."""
    fillet_r, fillet_z, n_fillet = VASE_FILLET_R, VASE_FILLET_Z, 6
    zs = np.linspace(z0 + fillet_z, z1 - fillet_z, n_side + 1)
    side = np.column_stack([_vase_radius(zs, z0, z1), zs])
    r_end = float(_vase_radius(z0, z0, z1))  # r(z0) == r(z1) by symmetry
    ends = []
    for z_cap, s_pt in ((z0, side[0]), (z1, side[-1])):
        corner = np.array([r_end, z_cap])
        p0 = np.array([r_end - fillet_r, z_cap])
        cap = np.column_stack([np.linspace(0, r_end - fillet_r, 4), np.full(4, z_cap)])
        ends.append(np.vstack([cap, _bezier(p0, corner, s_pt, n_fillet)]))
    return np.vstack([ends[0], side, ends[1][::-1]])


def _revolve(profile: np.ndarray, n_theta: int) -> trimesh.Trimesh:
    """Revolve an (r, z) profile running from a pole on the axis to a pole about z (outward faces)."""
    rings = profile[1:-1]
    theta = 2 * np.pi * np.arange(n_theta) / n_theta
    ring_xyz = np.stack(
        [rings[:, :1] * np.cos(theta), rings[:, :1] * np.sin(theta), np.repeat(rings[:, 1:], n_theta, axis=1)],
        axis=-1,
    ).reshape(-1, 3)
    bottom, top = len(ring_xyz), len(ring_xyz) + 1
    vertices = np.vstack([ring_xyz, [0, 0, profile[0, 1]], [0, 0, profile[-1, 1]]])
    i = np.arange(n_theta)
    j = (i + 1) % n_theta
    faces = [np.column_stack([np.full(n_theta, bottom), j, i])]
    for k in range(len(rings) - 1):
        a, b, c, d = k * n_theta + i, k * n_theta + j, (k + 1) * n_theta + j, (k + 1) * n_theta + i
        faces += [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
    last = (len(rings) - 1) * n_theta
    faces.append(np.column_stack([last + i, last + j, np.full(n_theta, top)]))
    return trimesh.Trimesh(vertices, np.vstack(faces), process=False)


def _vase_profile_radius(z: np.ndarray, z0: float, z1: float) -> np.ndarray:
    """The vase's exact r(z) over [z0, z1]: the side r(z), and on each rim the quadratic Bezier of _vase_profile.

    On the bottom rim z = z0 + s^2 FILLET_Z (s from 0 at the cap to 1 at the side) and r is the Bezier at s; the
    top rim mirrors it. The rims meet the caps tangentially (the profile's normal there is the cap's).
    """
    z = np.asarray(z, np.float64)
    r_end, r_side = float(_vase_radius(z0, z0, z1)), float(_vase_radius(z0 + VASE_FILLET_Z, z0, z1))
    out = _vase_radius(z, z0, z1)
    for z_cap, sign in ((z0, 1.0), (z1, -1.0)):
        s = np.sqrt(np.clip(sign * (z - z_cap) / VASE_FILLET_Z, 0.0, 1.0))
        rim = (1 - s) ** 2 * (r_end - VASE_FILLET_R) + 2 * s * (1 - s) * r_end + s**2 * r_side
        out = np.where(sign * (z - z_cap) < VASE_FILLET_Z, rim, out)
    return out


def _vase_scene() -> Scene:
    """A convex vase of revolution with coloured horizontal bands and a uniform specular lobe."""
    z0, z1 = 0.02, 0.28
    mesh = _revolve(_vase_profile(z0, z1, n_side=120), n_theta=160)
    colours = np.array(
        [
            [0.70, 0.25, 0.15],  # terracotta
            [0.85, 0.80, 0.60],  # cream
            [0.15, 0.30, 0.65],  # blue
            [0.20, 0.55, 0.25],  # green
            [0.75, 0.55, 0.10],  # ochre
        ]
    )
    edges = np.linspace(z0, z1, len(colours) + 1)[1:-1]
    return Scene(
        name="vase",
        description="convex vase of revolution, 5 coloured horizontal bands, uniform grey gloss",
        mesh=mesh,
        sphere=None,
        smooth_normals=False,
        convex=True,
        material=_banded_material(edges, colours, (0.2, 0.2, 0.2), 0.15),
        revolution=(lambda z: _vase_profile_radius(z, z0, z1), z0 + CAP_EPS, z1 - CAP_EPS),
    )


# ---------------------------------------------------------------- V-shaped prisms


def _grid(p00: np.ndarray, p10: np.ndarray, p11: np.ndarray, p01: np.ndarray, nu: int, nv: int):
    """Triangles (vertices, faces) of a bilinear quad grid with nu x nv cells, wound p00->p10->p11."""
    s = np.linspace(0, 1, nu + 1)[:, None, None]
    t = np.linspace(0, 1, nv + 1)[None, :, None]
    pts = (1 - s) * (1 - t) * p00 + s * (1 - t) * p10 + s * t * p11 + (1 - s) * t * p01
    idx = np.arange((nu + 1) * (nv + 1)).reshape(nu + 1, nv + 1)
    a, b, c, d = idx[:-1, :-1], idx[1:, :-1], idx[1:, 1:], idx[:-1, 1:]
    faces = np.vstack(
        [np.column_stack([a.ravel(), b.ravel(), c.ravel()]), np.column_stack([a.ravel(), c.ravel(), d.ravel()])]
    )
    return pts.reshape(-1, 3), faces


def _fold_prism(
    fold: tuple[float, float],
    upper: tuple[float, float],
    lower: tuple[float, float],
    x_back: float,
    half_width: float,
    n_v: int = 48,
    n_flat: int = 8,
) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A prism along y over an xz polygon with a V opening to +x; labels 0 upper V, 1 lower V, 2 rest."""
    f, u, lo = (np.array([p[0], 0.0, p[1]]) for p in (fold, upper, lower))
    bt, bb, m = (np.array([x_back, 0.0, z]) for z in (upper[1], lower[1], fold[1]))
    dy = np.array([0.0, half_width, 0.0])
    # Lateral faces: each polygon edge p -> q (counter-clockwise seen from -y) swept from +w to -w.
    edges = [(f, u, n_v, 0), (u, bt, n_flat, 2), (bt, m, n_v, 2), (m, bb, n_v, 2), (bb, lo, n_flat, 2), (lo, f, n_v, 1)]
    parts = [(_grid(p + dy, q + dy, q - dy, p - dy, n, n_v), lab) for p, q, n, lab in edges]
    # End caps at y = -w and y = +w, split at the fold height into two convex quads q0..q3
    # with (q1 - q0) x (q3 - q0) along -y and n01, n03 cells on the edges q0q1, q0q3.
    for q0, q1, q2, q3, n01, n03 in ((f, u, bt, m, n_v, n_flat), (f, m, bb, lo, n_flat, n_v)):
        parts.append((_grid(q0 - dy, q1 - dy, q2 - dy, q3 - dy, n01, n03), 2))
        parts.append((_grid(q0 + dy, q3 + dy, q2 + dy, q1 + dy, n03, n01), 2))
    return _merge_parts(parts)


def _merge_parts(parts: list[tuple[tuple[np.ndarray, np.ndarray], int]]) -> tuple[trimesh.Trimesh, np.ndarray]:
    """Concatenate ((vertices, faces), label) parts, merge coincident vertices, keep the face order."""
    vertices, faces, labels, offset = [], [], [], 0
    for (v, fc), lab in parts:
        vertices.append(v)
        faces.append(fc + offset)
        labels.append(np.full(len(fc), lab, dtype=np.int64))
        offset += len(v)
    mesh = trimesh.Trimesh(np.vstack(vertices), np.vstack(faces), process=False)
    mesh.merge_vertices()
    return mesh, np.concatenate(labels)


def _vfold_scene(glossy: bool) -> Scene:
    """The seed paper's object E: a 90-degree concave fold facing +x, diffuse or with gloss."""
    mesh, labels = _fold_prism((-0.05, 0.15), (0.07, 0.27), (0.07, 0.03), x_back=-0.10, half_width=0.10)
    rho_d = np.array([(0.75, 0.60, 0.45), (0.45, 0.60, 0.75), GREY])
    rho_s = np.full((3, 3), 0.3 if glossy else 0.0)
    name = "vfold-glossy" if glossy else "vfold"
    setup = "uniform gloss rho_s 0.3, sigma 0.10" if glossy else "diffuse only"
    return Scene(
        name=name,
        description=f"paper's object E: two flat faces at 45 deg meeting in a 90-deg concave fold facing +x; {setup}",
        mesh=mesh,
        sphere=None,
        smooth_normals=False,
        convex=False,
        material=_labelled_material(labels, rho_d, rho_s, np.full(3, 0.10)),
    )


def _vgroove_scene() -> Scene:
    """A deep, narrow 30-degree V groove facing +x with near-white diffuse faces (strong interreflection)."""
    half, length, fold = np.radians(15.0), 0.19, (-0.09, 0.15)
    dx, dz = length * np.cos(half), length * np.sin(half)
    upper, lower = (fold[0] + dx, fold[1] + dz), (fold[0] + dx, fold[1] - dz)
    mesh, labels = _fold_prism(fold, upper, lower, x_back=-0.11, half_width=0.08)
    rho_d = np.array([(0.95, 0.95, 0.95), (0.95, 0.95, 0.95), GREY])
    return Scene(
        name="vgroove",
        description="deep narrow V groove (30-deg opening, faces 0.19 m long) facing +x, albedo 0.95, diffuse",
        mesh=mesh,
        sphere=None,
        smooth_normals=False,
        convex=False,
        material=_labelled_material(labels, rho_d, np.zeros((3, 3)), np.full(3, 0.10)),
    )


# ---------------------------------------------------------------- facets: a flat-shaded low-poly star


# (z, scale of the star, twist in units of half a star point) of each tier, bottom to top: narrow chamfers next to
# the caps (facets 3-5 rows tall at 128x128), the waist at z = 0.14 folds inwards (a concave ring of edges), the
# tiers at 0.08 and 0.20 outwards (convex rings); the twist splits each side quad into two triangles that meet at an
# edge (convex or concave).
_FACET_TIERS = ((0.02, 0.6, 0.0), (0.028, 0.75, 0.0), (0.08, 1.0, 0.5), (0.14, 0.78, 0.0), (0.20, 1.0, 0.5),
                (0.27, 0.75, 0.0), (0.28, 0.6, 0.0))
_FACET_COLOURS = np.array([[0.80, 0.35, 0.20], [0.25, 0.45, 0.75], [0.85, 0.75, 0.30], [0.30, 0.65, 0.35],
                           [0.70, 0.30, 0.55], [0.40, 0.70, 0.70], [0.90, 0.55, 0.25]])
FACET_POINTS, FACET_R_OUT, FACET_R_IN = 7, 0.13, 0.08   # star points; outer and inner radius at scale 1


def _star_tiers(tiers: tuple, points: int, r_out: float, r_in: float) -> np.ndarray:
    """Vertices [T, 2*points, 3] of a star polygon (alternating outer and inner corners, counter-clockwise) per tier."""
    k = np.arange(2 * points)
    radius = np.where(k % 2 == 0, r_out, r_in)
    out = []
    for z, scale, twist in tiers:
        a = np.pi * (k + twist) / points
        out.append(np.column_stack([scale * radius * np.cos(a), scale * radius * np.sin(a), np.full(len(k), z)]))
    return np.stack(out)


def _star_mesh(ring: np.ndarray) -> tuple[trimesh.Trimesh, np.ndarray]:
    """A closed mesh over star tiers [T, K, 3]: two triangles per side quad, a fan on each flat end cap.

    Labels: 2*(tier band) + (0 on the faces that start at an outer corner, 1 at an inner one); both caps 2*(T-1).
    """
    n_t, n_k, _ = ring.shape
    idx = np.arange(n_t * n_k).reshape(n_t, n_k)
    m = np.arange(n_k)
    faces, labels = [], []
    for t in range(n_t - 1):
        a, b, c, d = idx[t, m], idx[t, (m + 1) % n_k], idx[t + 1, (m + 1) % n_k], idx[t + 1, m]
        faces += [np.column_stack([a, b, c]), np.column_stack([a, c, d])]
        labels += [2 * t + m % 2] * 2
    bottom, top = n_t * n_k, n_t * n_k + 1
    faces += [np.column_stack([np.full(n_k, bottom), idx[0, (m + 1) % n_k], idx[0, m]]),
              np.column_stack([np.full(n_k, top), idx[-1, m], idx[-1, (m + 1) % n_k]])]
    cap = 2 * (n_t - 1)
    labels += [np.full(n_k, cap), np.full(n_k, cap)]
    vertices = np.vstack([ring.reshape(-1, 3), [0, 0, ring[0, 0, 2]], [0, 0, ring[-1, 0, 2]]])
    return trimesh.Trimesh(vertices, np.vstack(faces), process=False), np.concatenate(
        [np.broadcast_to(lab, (n_k,)) for lab in labels])


def _facets_scene() -> Scene:
    """A low-poly star prism of flat facets (3 to 30 pixels at 128x128), convex and concave edges, face normals."""
    mesh, labels = _star_mesh(_star_tiers(_FACET_TIERS, FACET_POINTS, FACET_R_OUT, FACET_R_IN))
    n = int(labels.max()) + 1   # 2 groups per band (faces from outer / inner corners), then the end caps
    palette = np.vstack([_FACET_COLOURS[np.arange(n - 1) % len(_FACET_COLOURS)], [GREY]])
    return Scene(
        name="facets",
        description=f"low-poly {FACET_POINTS}-point star of {len(mesh.faces)} flat facets in {len(_FACET_TIERS) - 1} "
                    "tiers (concave star corners, a concave waist, twisted quads), colour per facet group, gloss; "
                    "face normals",
        mesh=mesh,
        sphere=None,
        smooth_normals=False,
        convex=False,
        material=_labelled_material(labels, palette, np.full((n, 3), 0.2), np.full(n, 0.15)),
    )


# ---------------------------------------------------------------- grooves: sharp steps and grooves of revolution


# The side profile (z, r), bottom to top, straight segments meeting at sharp creases: a cylinder, a 45-degree V
# groove (concave bottom, convex lips), a steep step out, a square-ish groove, a steep step in, a cylinder.
_GROOVE_PROFILE = np.array([
    (0.020, 0.100), (0.050, 0.100), (0.065, 0.085), (0.080, 0.100), (0.110, 0.100), (0.120, 0.120),
    (0.150, 0.120), (0.154, 0.105), (0.176, 0.105), (0.180, 0.120), (0.220, 0.120), (0.230, 0.090),
    (0.280, 0.090),
])
GROOVE_SECTORS = 16        # colour sectors round the axis
GROOVE_PHASE = 0.1         # rad: sector edges sit between the columns of the usual power-of-two scan widths
GROOVE_BANDS_Z = np.array([0.035, 0.095, 0.135, 0.165, 0.200, 0.255])  # colour band edges, off the creases


def _grooves_material(rho_s: tuple, sigma: float) -> Material:
    """Albedo in sharp-edged patches: GROOVE_SECTORS sectors in phi times the bands of GROOVE_BANDS_Z."""
    palette = np.array([[0.85, 0.80, 0.70], [0.15, 0.20, 0.45], [0.75, 0.30, 0.15], [0.25, 0.60, 0.30],
                        [0.90, 0.70, 0.20], [0.40, 0.15, 0.35]])
    uniform = _uniform_material(GREY, rho_s, sigma)

    def material(prim_ids: np.ndarray, bary: np.ndarray, points: np.ndarray) -> MaterialOut:
        _, rs, sg = uniform(prim_ids, bary, points)
        p = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        phi = np.mod(np.arctan2(p[:, 1], p[:, 0]) - GROOVE_PHASE, 2 * np.pi)
        sector = np.floor(phi / (2 * np.pi / GROOVE_SECTORS)).astype(np.int64) % GROOVE_SECTORS
        band = np.searchsorted(GROOVE_BANDS_Z, p[:, 2])
        return palette[(sector % 2 + 2 * band) % len(palette)], rs, sg

    return material


def _grooves_scene() -> Scene:
    """A body of revolution with sharp V grooves and steps all round (exact profile) and a sharp-edged texture."""
    z, r = _GROOVE_PROFILE[:, 0], _GROOVE_PROFILE[:, 1]
    profile = np.vstack([[0.0, z[0]], np.column_stack([r, z]), [0.0, z[-1]]])
    mesh = _revolve(profile, n_theta=256)
    return Scene(
        name="grooves",
        description="body of revolution with a V groove, a square groove and steep steps (sharp convex and concave "
                    "creases all round), albedo in sharp-edged sectors and bands, gloss; exact profile normals",
        mesh=mesh,
        sphere=None,
        smooth_normals=False,
        convex=False,
        material=_grooves_material((0.15, 0.15, 0.15), 0.12),
        revolution=(lambda zz: np.interp(zz, z, r), float(z[0]) + CAP_EPS, float(z[-1]) - CAP_EPS),
    )


# ---------------------------------------------------------------- duck


def _pitch(pitch_deg: float) -> np.ndarray:
    """Rotation about y by -pitch (positive lifts +x), 3x3."""
    return trimesh.transformations.rotation_matrix(-np.radians(pitch_deg), [0, 1, 0])[:3, :3]


def _ellipsoid(
    centre: tuple[float, float, float], axes: tuple[float, float, float], subdivisions: int, pitch_deg: float = 0.0
) -> trimesh.Trimesh:
    """An icosphere scaled per axis, pitched about y (positive lifts +x), then moved to centre."""
    mesh = trimesh.creation.icosphere(subdivisions=subdivisions)
    mesh.apply_scale(axes)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(-np.radians(pitch_deg), [0, 1, 0]))
    mesh.apply_translation(centre)
    return mesh


_DUCK = [  # centre, axes, icosphere subdivisions, pitch (deg), material id (0 plumage, 1 beak and legs)
    ((-0.01, 0.0, 0.125), (0.095, 0.065, 0.055), 4, 0.0, 0),  # body
    ((0.045, 0.0, 0.235), (0.045, 0.045, 0.045), 4, 0.0, 0),  # head
    ((0.04, 0.0, 0.185), (0.032, 0.030, 0.050), 3, -20.0, 0),  # neck
    ((-0.105, 0.0, 0.150), (0.035, 0.030, 0.014), 3, -30.0, 0),  # tail
    ((0.100, 0.0, 0.228), (0.035, 0.018, 0.009), 3, -8.0, 1),  # beak
    ((0.0, 0.030, 0.050), (0.010, 0.010, 0.042), 3, 0.0, 1),  # left leg
    ((0.0, -0.030, 0.050), (0.010, 0.010, 0.042), 3, 0.0, 1),  # right leg
    ((0.015, 0.030, 0.014), (0.026, 0.014, 0.006), 3, 0.0, 1),  # left foot
    ((0.015, -0.030, 0.014), (0.026, 0.014, 0.006), 3, 0.0, 1),  # right foot
]


def _duck_parts() -> list[tuple[trimesh.Trimesh, int]]:
    """The duck's components facing +x and their material ids (0 plumage, 1 beak and legs)."""
    return [(_ellipsoid(c, a, sub, pitch_deg=p), lab) for c, a, sub, p, lab in _DUCK]


def _duck_ellipsoids(parts: list[tuple[trimesh.Trimesh, int]]) -> tuple[Ellipsoid, ...]:
    """The exact ellipsoids of the duck, each pointing at its first face in the concatenated mesh."""
    first = np.cumsum([0] + [len(m.faces) for m, _ in parts])[:-1]
    return tuple(Ellipsoid(c, a, _pitch(p), int(f)) for (c, a, _s, p, _lab), f in zip(_DUCK, first, strict=True))


def _duck_scene() -> Scene:
    """A bird-like object (the paper's object A) from overlapping ellipsoids, with a glossier beak and legs."""
    parts = _duck_parts()
    mesh = trimesh.util.concatenate([m for m, _ in parts])
    labels = np.concatenate([np.full(len(m.faces), lab, dtype=np.int64) for m, lab in parts])
    rho_d = np.array([(0.80, 0.65, 0.20), (0.85, 0.40, 0.10)])
    rho_s = np.array([(0.25, 0.25, 0.25), (0.6, 0.6, 0.6)])
    return Scene(
        name="duck",
        description="bird of overlapping ellipsoids (body, neck, head, beak, tail, legs, feet); concave junctions",
        mesh=mesh,
        sphere=None,
        smooth_normals=True,
        convex=False,
        material=_labelled_material(labels, rho_d, rho_s, np.array([0.12, 0.05])),
        ellipsoids=_duck_ellipsoids(parts),
    )


# ---------------------------------------------------------------- spot


def _load_spot(folder: Path) -> tuple[trimesh.Trimesh, PIL.Image.Image]:
    """Load Keenan Crane's spot with its texture, +Z up, centred on the axis, standing on z = 0."""
    image = PIL.Image.open(folder / "spot_texture.png").convert("RGB")
    mesh = trimesh.load(folder / "spot_triangulated.obj", process=False, force="mesh")
    mesh.visual = trimesh.visual.TextureVisuals(uv=mesh.visual.uv, image=image)
    mesh.apply_transform(trimesh.transformations.rotation_matrix(np.pi / 2, [1, 0, 0]))
    lo, hi = mesh.bounds
    mesh.apply_translation([-(lo[0] + hi[0]) / 2, -(lo[1] + hi[1]) / 2, -lo[2]])
    mesh.apply_scale(0.1724 * 0.98)
    return mesh, image


def _spot_scene() -> Scene:
    """Keenan Crane's textured cow: rho_d from the texture (0.9 x linear), uniform gloss."""
    mesh, image = _load_spot(SPOT_DIR)
    albedo = 0.9 * srgb_to_linear(np.asarray(image, dtype=np.float64) / 255.0)
    uv = np.asarray(mesh.visual.uv, dtype=np.float64)
    return Scene(
        name="spot",
        description="Keenan Crane's spot cow (public domain), textured rho_d, uniform gloss; legs and belly concave",
        mesh=mesh,
        sphere=None,
        smooth_normals=True,
        convex=False,
        material=_texture_material(uv[np.asarray(mesh.faces)], albedo, SPOT_RHO_S, SPOT_SIGMA),
    )


def _loop_subdivided(vertices: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray, levels: int
                     ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Loop subdivision of a closed mesh (vertices welded by position first), carrying per-corner UVs [F,3,2].

    trimesh.remesh.subdivide_loop splits face f into faces 4f..4f+3 = (v0, m01, m20), (m01, v1, m12),
    (m20, m12, v2), (m01, m12, m20), m_ab on edge ab; the UVs split the same way at the edge midpoints (within a
    face, so the texture's seams stay where they are).
    """
    _, weld = np.unique(vertices, axis=0, return_inverse=True)
    weld = weld.ravel()
    welded = np.zeros((weld.max() + 1, 3))
    welded[weld] = vertices
    v, f = trimesh.remesh.subdivide_loop(welded, weld[faces], iterations=levels)
    for _ in range(levels):
        a, b, c = corner_uv[:, 0], corner_uv[:, 1], corner_uv[:, 2]
        ab, bc, ca = (a + b) / 2, (b + c) / 2, (c + a) / 2
        corner_uv = np.stack([np.stack(t, axis=1) for t in ((a, ab, ca), (ab, b, bc), (ca, bc, c), (ab, bc, ca))],
                             axis=1).reshape(-1, 3, 2)
    return v, f, corner_uv


def _split_at_uv_seams(vertices: np.ndarray, faces: np.ndarray, corner_uv: np.ndarray
                       ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(vertices, faces, uv) with one vertex per distinct (vertex, UV) pair of the corners, as an OBJ stores a
    textured mesh: the same triangles at the same positions, and uv[faces] == corner_uv."""
    key = np.column_stack([faces.reshape(-1, 1).astype(np.float64), corner_uv.reshape(-1, 2)])
    pairs, corner = np.unique(key, axis=0, return_inverse=True)
    return vertices[pairs[:, 0].astype(np.int64)], corner.reshape(faces.shape), pairs[:, 1:]


def _spot_smooth_scene() -> Scene:
    """Spot Loop-subdivided twice and smooth-shaded: the smooth cow the mesh stands for, closer to its facets."""
    mesh, image = _load_spot(SPOT_DIR)
    albedo = 0.9 * srgb_to_linear(np.asarray(image, dtype=np.float64) / 255.0)
    uv = np.asarray(mesh.visual.uv, dtype=np.float64)
    v, f, corner_uv = _loop_subdivided(np.asarray(mesh.vertices), np.asarray(mesh.faces),
                                       uv[np.asarray(mesh.faces)], SPOT_SMOOTH_LEVELS)
    # Split at the texture's seams like spot's OBJ, so the mesh carries its UVs (as spot's does) for other renderers
    v, f, uv = _split_at_uv_seams(v, f, corner_uv)
    return Scene(
        name="spot-smooth",
        description=f"spot Loop-subdivided {SPOT_SMOOTH_LEVELS} times ({len(f):,} triangles), smooth-shaded, the "
                    "same texture and gloss",
        mesh=trimesh.Trimesh(v, f, process=False, visual=trimesh.visual.TextureVisuals(uv=uv, image=image)),
        sphere=None,
        smooth_normals=True,
        convex=False,
        material=_texture_material(uv[f], albedo, SPOT_RHO_S, SPOT_SIGMA),
    )


# ---------------------------------------------------------------- a scanned surface as a scene


def scanned_surface_scene(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray,
                          params: tuple[np.ndarray, np.ndarray, np.ndarray], vertex_point: np.ndarray) -> Scene:
    """A scan's grid mesh as a scene whose reflectance is params [M] at its points (vertex_point [V]: the point of
    each vertex, -1 for none), interpolated across each triangle, and shaded with the scan's own vertex `normals`;
    one-sided like refscan's model of the scan (a black copy 0.2 mm inside absorbs what reaches a back), so the
    object is exactly the surface refscan sees and a comparison with it is of the light transport and the
    inversion alone, not of the unscanned surface or the normals."""
    ok = np.isfinite(normals).all(1)
    inner = vertices - 2e-4 * np.where(ok[:, None], normals, 0.0)
    nv, nf = len(vertices), len(faces)
    mesh = trimesh.Trimesh(np.vstack([vertices, inner]), np.vstack([faces, faces[:, ::-1] + nv]), process=False)

    def material(prim: np.ndarray, bary: np.ndarray, points: np.ndarray
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        outer = prim < nf
        c = vertex_point[faces[np.where(outer, prim, prim - nf)]]
        b = np.column_stack([1 - bary[:, 0] - bary[:, 1], bary])
        rd = np.einsum("mc,mck->mk", b, params[0][c]) * outer[:, None]
        rs = np.einsum("mc,mck->mk", b, params[1][c]) * outer[:, None]
        return rd, rs, np.where(outer, np.einsum("mc,mc->m", b, params[2][c]), 0.1)

    return Scene("scanned", "a scan's grid mesh, one-sided", mesh, None, True, False, material,
                 shading_normals=np.vstack([normals, -normals]))
