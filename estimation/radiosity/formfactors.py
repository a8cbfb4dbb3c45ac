"""Patch-to-patch form factors F_uv (seed paper eq. 8) by cosine-distributed rays through Embree.

F_uv is the share of the energy leaving patch u diffusely that arrives at patch v first. It is estimated as
the share of u's rays that first hit the front of v, with ray origins uniform over u's area and directions
cosine-distributed about the normal of the triangle they start on, stratified on an a x b grid of the unit
square per patch. Rays that leave the object end in the dark room (reflectance 0, 4.2). A ray that reaches
the back of a patch, or passes behind the scanned surface before leaving (estimation/radiosity/freespace.py), went
through a gap in the scanned surface (a part no camera column sampled, e.g. a face seen only at grazing
angles); it takes the target of a neighbouring stratum of the same patch (fill_gaps: the surface is taken
to continue across the gap) or, failing that, ends in the dark room. The result is sparse: a patch only
holds the patches its rays reached.
"""

from __future__ import annotations

import hashlib
import math
import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from estimation.core.brdf import tangent_frame
from estimation.core.raycast import RayCaster, surface_offset
from estimation.core.rig import RigConfig
from estimation.radiosity.freespace import behind_scan, cylinder_exit
from estimation.radiosity.patches import triangle_area_normals

FORMAT = "refscan-form-factors-1"


@dataclass(frozen=True)
class FormFactors:
    """Sparse form factors and how they were computed."""

    matrix: sp.csr_matrix    # [U, U] F_uv, each row sums to <= 1
    rays_per_patch: int
    seed: int
    rays: int                # rays cast
    seconds: float
    gap_rays: int           # rays that went through a gap in the scan (reached a patch's back, or passed
                             # behind the scanned surface before leaving)
    gaps_filled: int = 0     # of those, how many took a neighbouring stratum's target (fill_gaps)

    @property
    def row_sums(self) -> np.ndarray:
        """[U] share of each patch's rays that reached another patch."""
        return np.asarray(self.matrix.sum(axis=1)).reshape(-1)

    def mass(self, area: np.ndarray) -> float:
        """Area-weighted mean row sum: the share of all diffusely reflected light that stays on the object."""
        a = np.asarray(area, np.float64)
        return float(np.sum(a * self.row_sums) / max(np.sum(a), 1e-300))


def strata_shape(k: int) -> tuple[int, int]:
    """The most nearly square a x b = k grid (a <= b) used to stratify k samples on the unit square."""
    a = max(d for d in range(1, math.isqrt(k) + 1) if k % d == 0)
    return a, k // a


def stratified_square(n: int, k: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """k jittered-grid samples (u1, u2) of the unit square for each of n sources, each [n, k]."""
    a, b = strata_shape(k)
    idx = np.arange(k)
    u1 = (idx // b + rng.random((n, k))) / a
    u2 = (idx % b + rng.random((n, k))) / b
    return u1, u2


def cosine_directions(normals: np.ndarray, u1: np.ndarray, u2: np.ndarray) -> np.ndarray:
    """Directions with density cos(theta)/pi about unit normals [M, 3] from unit-square samples [M] (Malley)."""
    t1, t2 = tangent_frame(normals)
    r, phi = np.sqrt(u1), 2.0 * np.pi * u2
    return ((r * np.cos(phi))[:, None] * t1 + (r * np.sin(phi))[:, None] * t2
            + np.sqrt(np.maximum(0.0, 1.0 - u1))[:, None] * normals)


def uniform_on_triangles(tri: np.ndarray, r1: np.ndarray, r2: np.ndarray) -> np.ndarray:
    """Points uniform over triangles tri [M, 3, 3] from unit-square samples [M]."""
    s = np.sqrt(r1)
    return (1 - s)[:, None] * tri[:, 0] + (s * (1 - r2))[:, None] * tri[:, 1] + (s * r2)[:, None] * tri[:, 2]


def patch_triangle_table(face_patch: np.ndarray, face_area: np.ndarray, n_patches: int
                         ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Per patch: its first triangle, its second (-1 if none) and the area share of the second, each [U]."""
    order = np.argsort(face_patch, kind="stable")
    count = np.bincount(face_patch, minlength=n_patches)
    start = np.concatenate([[0], np.cumsum(count)[:-1]])
    if count.max(initial=0) > 2:
        raise ValueError("a patch holds more than two triangles")
    first = np.where(count > 0, order[np.minimum(start, len(order) - 1)], -1)
    second = np.where(count == 2, order[np.minimum(start + 1, len(order) - 1)], -1)
    a1 = face_area[np.maximum(first, 0)]
    a2 = np.where(second >= 0, face_area[np.maximum(second, 0)], 0.0)
    share = np.where(a1 + a2 > 0, a2 / np.where(a1 + a2 > 0, a1 + a2, 1.0), 0.0)
    return first, second, share


MISS, GAP = -1, -2


def fill_gaps(targets: np.ndarray, a: int, b: int, passes: int) -> np.ndarray:
    """Give each GAP ray the target of a neighbouring stratum that hit a patch, over up to `passes` sweeps.

    targets [n, a*b] per source in stratum order (row = u1 stratum, column = u2 stratum, which wraps in phi);
    GAPs left after the sweeps become MISS.
    """
    t = targets.reshape(-1, a, b).copy()
    for _ in range(passes):
        gap = t == GAP
        if not gap.any():
            break
        cand = [np.roll(t, 1, axis=2), np.roll(t, -1, axis=2)]
        up, down = np.full_like(t, MISS), np.full_like(t, MISS)
        up[:, 1:], down[:, :-1] = t[:, :-1], t[:, 1:]
        new = t.copy()
        for c in (*cand, up, down):
            take = gap & (new == GAP) & (c >= 0)
            new[take] = c[take]
        t = new
    t[t == GAP] = MISS
    return t.reshape(targets.shape)


@dataclass(frozen=True)
class GapTest:
    """How a ray that left the mesh is recognised as having passed through a gap of the scan (freespace.py)."""

    range_image: np.ndarray   # [n_rows, n_cols] the scan
    rig: RigConfig
    margin: float             # a point counts as behind the surface when more than this behind it
    start: float              # first sample this far along the ray (clear of the surface it left)
    samples: int = 8          # points tested per ray

    def interior(self, points: np.ndarray) -> np.ndarray:
        """[M] points behind the scanned surface along both camera lines through them."""
        return behind_scan(points, self.range_image, self.rig, self.margin)

    @property
    def radius(self) -> float:
        """The object cylinder the rays are followed in."""
        return 1.05 * self.rig.object_radius

    def key(self) -> str:
        """What the test's outcome depends on, for cache keys."""
        h = hashlib.sha256(np.ascontiguousarray(self.range_image, np.float64).tobytes()).hexdigest()[:16]
        return f"{h};{self.margin:.6g};{self.start:.6g};{self.samples};{self.radius:.6g};{self.rig.z_min};" \
            f"{self.rig.z_max}"


def through_gap(origins: np.ndarray, dirs: np.ndarray, test: GapTest, rng: np.random.Generator) -> np.ndarray:
    """[M] True where a ray that hit nothing passed a point behind the scanned surface on its way out."""
    t_end = cylinder_exit(origins, dirs, test.radius)
    dz = dirs[:, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        t_z = np.where(dz > 1e-9, (test.rig.z_max - origins[:, 2]) / dz,
                       np.where(dz < -1e-9, (test.rig.z_min - origins[:, 2]) / dz, np.inf))
    span = np.maximum(np.minimum(t_end, t_z) - test.start, 0.0)
    out = np.zeros(len(origins), bool)
    for s in range(test.samples):
        t = test.start + span * (s + rng.random(len(origins))) / test.samples
        out |= (span > 0) & test.interior(origins + t[:, None] * dirs)
    return out


def cast_patch_rays(caster: RayCaster, face_patch: np.ndarray, table: tuple[np.ndarray, np.ndarray, np.ndarray],
                    sources: np.ndarray, k: int, eps: float, rng: np.random.Generator, gap_passes: int,
                    gap_test: GapTest | None = None) -> tuple[np.ndarray, np.ndarray, int, int]:
    """k rays from each source patch: (source, target) of the rays that reach a patch front, gap rays, filled.

    A ray that reaches the back of a patch, or leaves the mesh after passing behind the scanned surface
    (gap_test), went through a gap in the scan; with gap_passes > 0 it counts as reaching what the
    neighbouring strata of the same source reach (the surface continues across the gap), else it ends in
    the dark room.
    """
    first, second, share = table
    n = len(sources)
    u1, u2 = stratified_square(n, k, rng)
    src = np.repeat(sources, k)
    use2 = (second[src] >= 0) & (rng.random(n * k) < share[src])
    tri_id = np.where(use2, second[src], first[src])
    nrm = caster.face_normals[tri_id]
    pts = uniform_on_triangles(caster.vertices[caster.faces[tri_id]], rng.random(n * k), rng.random(n * k))
    dirs = cosine_directions(nrm, u1.reshape(-1), u2.reshape(-1))
    prim = caster.first_prim(pts + eps * nrm, dirs)
    hit = prim >= 0
    front = hit.copy()
    front[hit] = np.einsum("ij,ij->i", dirs[hit], caster.face_normals[prim[hit]]) < 0
    target = np.where(front, face_patch[np.maximum(prim, 0)], np.where(hit, GAP, MISS))
    if gap_test is not None and gap_passes > 0:
        # only sources that reach some surface can have a gap worth filling (their neighbours' targets)
        sees = np.zeros(n, bool)
        sees[np.nonzero(hit)[0] // k] = True
        out = np.nonzero(~hit & np.repeat(sees, k))[0]
        target[out[through_gap(pts[out], dirs[out], gap_test, rng)]] = GAP
    gaps = int((target == GAP).sum())
    if gap_passes > 0 and gaps:
        target = fill_gaps(target.reshape(n, k), *strata_shape(k), gap_passes).reshape(-1)
    ok = target >= 0
    return src[ok], target[ok], gaps, int(ok.sum() - front.sum())


def form_factors(caster: RayCaster, face_patch: np.ndarray, n_patches: int, rays_per_patch: int, seed: int,
                 gap_passes: int = 2, gap_test: GapTest | None = None, batch_rays: int = 1 << 20) -> FormFactors:
    """F_uv for all patches (eq. 8) from rays_per_patch cosine rays each, cast in batches of ~batch_rays.

    gap_passes: sweeps of fill_gaps for rays that went through a gap in the scan (0: they leave); gap_test
    also recognises rays that left the mesh through a gap (else only rays reaching a patch's back count).
    """
    if rays_per_patch < 1:
        raise ValueError(f"rays_per_patch = {rays_per_patch} must be >= 1")
    t0 = time.perf_counter()
    face_patch = np.asarray(face_patch, np.int64)
    face_area = 0.5 * np.linalg.norm(triangle_area_normals(caster.vertices, caster.faces), axis=1)
    table = patch_triangle_table(face_patch, face_area, n_patches)
    has = np.nonzero(table[0] >= 0)[0]
    scale = float(np.ptp(caster.vertices, axis=0).max())
    eps = surface_offset(scale) * 10
    rng = np.random.default_rng(seed)
    per_batch = max(1, batch_rays // rays_per_patch)
    total = sp.csr_matrix((n_patches, n_patches))
    back = filled = 0
    for s in range(0, len(has), per_batch):
        src, dst, b, f = cast_patch_rays(caster, face_patch, table, has[s:s + per_batch], rays_per_patch, eps, rng,
                                         gap_passes, gap_test)
        back += b
        filled += f
        total = total + sp.csr_matrix((np.ones(len(src)), (src, dst)), shape=(n_patches, n_patches))
    total.sum_duplicates()
    total.data /= rays_per_patch
    return FormFactors(matrix=total.tocsr(), rays_per_patch=rays_per_patch, seed=seed,
                       rays=int(len(has) * rays_per_patch), seconds=time.perf_counter() - t0, gap_rays=back,
                       gaps_filled=filled)


def cache_key(vertices: np.ndarray, faces: np.ndarray, face_patch: np.ndarray, rays_per_patch: int,
              seed: int, gap_passes: int, gap_test: str = "") -> str:
    """SHA-256 naming one form-factor computation: the mesh (from the range image), rays per patch and seed."""
    h = hashlib.sha256(FORMAT.encode())
    for a in (np.ascontiguousarray(vertices, np.float64), np.ascontiguousarray(faces, np.int64),
              np.ascontiguousarray(face_patch, np.int64)):
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    h.update(f"rays={rays_per_patch};seed={seed};gap_passes={gap_passes};gap_test={gap_test}".encode())
    return h.hexdigest()


def to_arrays(ff: FormFactors, key: str) -> dict[str, np.ndarray]:
    """The arrays that store a FormFactors (np.savez; no pickled objects)."""
    m = ff.matrix
    return {"format": np.array(FORMAT), "key": np.array(key), "indptr": m.indptr.astype(np.int64),
            "indices": m.indices.astype(np.int64), "data": m.data.astype(np.float64),
            "shape": np.array(m.shape, np.int64),
            "stats": np.array([ff.rays_per_patch, ff.seed, ff.rays, ff.gap_rays, ff.gaps_filled], np.int64),
            "seconds": np.array(ff.seconds, np.float64)}


def from_arrays(arrays: dict[str, np.ndarray], key: str) -> FormFactors | None:
    """The stored FormFactors if the arrays are in this format and carry this key, else None."""
    try:
        if str(arrays["format"]) != FORMAT or str(arrays["key"]) != key:
            return None
        shape = tuple(int(x) for x in arrays["shape"])
        m = sp.csr_matrix((arrays["data"], arrays["indices"], arrays["indptr"]), shape=shape)
        k, seed, rays, back, filled = (int(x) for x in arrays["stats"])
        return FormFactors(m, k, seed, rays, float(arrays["seconds"]), back, filled)
    except (KeyError, ValueError, TypeError):
        return None
