"""How far the glTF material is from eq. 1: relative BRDF differences at the rig's directions and over the
hemisphere, for one session's estimated parameters."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.methods.export.gltf_brdf import GltfMaterial, radiance_difference
from app.methods.export.surface import ExportSurface
from estimation.core.brdf import normalize, tangent_frame
from estimation.core.rig import RigConfig, lamp_positions, rig_frames

# Direction pairs per vertex of the hemisphere figure: (L, V) drawn uniformly over the solid angle above N.
HEMISPHERE_PAIRS = 64
# Seed of those draws, so the figure is the same on every export of a session.
HEMISPHERE_SEED = 0
# The per-point figures (median, p95) leave out points that reflect less than this share of the median point's
# eq. 1 radiance: on a near-black point the relative difference measures only glTF's lobe tail over ~0 (on a 32x32
# duck a few such points reach 1e3). The mean, weighted by radiance, keeps every point.
PER_POINT_FLOOR = 1e-3


@dataclass(frozen=True)
class DifferenceStats:
    """Relative L1 differences of the reflected radiance, glTF against eq. 1, over a set of direction pairs.

    mean: sum over points and pairs of |L_glTF - L_eq1| / sum of |L_eq1| (the mean of the per-point relative
    differences weighted by each point's eq. 1 radiance); median and p95: of the per-point relative differences
    (points above PER_POINT_FLOOR).
    """

    points: int
    pairs: int
    mean: float
    median: float
    p95: float

    def to_json(self) -> dict:
        """The figures as a JSON object."""
        return {"points": self.points, "pairs_per_point": self.pairs, "mean": self.mean, "median": self.median,
                "p95": self.p95}


@dataclass(frozen=True)
class MappingError:
    """The glTF mapping's error at the rig's captured lamps (the directions the estimate was made from) and over
    the hemisphere."""

    rig: DifferenceStats
    hemisphere: DifferenceStats

    def to_json(self) -> dict:
        """Both figures as a JSON object."""
        return {"rig_directions": self.rig.to_json(), "hemisphere": self.hemisphere.to_json()}


def stats(diff: np.ndarray, ref: np.ndarray, pairs: int) -> DifferenceStats:
    """The figures of per-point difference and reference sums [V] (points where eq. 1 reflects nothing left out)."""
    ok = np.isfinite(diff) & np.isfinite(ref) & (ref > 0)
    if not ok.any():
        return DifferenceStats(0, pairs, float("nan"), float("nan"), float("nan"))
    bright = ok & (ref >= PER_POINT_FLOOR * np.median(ref[ok]))
    rel = diff[bright] / ref[bright]
    return DifferenceStats(int(ok.sum()), pairs, float(diff[ok].sum() / ref[ok].sum()), float(np.median(rel)),
                           float(np.percentile(rel, 95)))


def vertex_material(m: GltfMaterial, pixels: np.ndarray) -> GltfMaterial:
    """A material of maps [R, C, ...] sampled at flat pixels [V]."""
    def at(a: np.ndarray) -> np.ndarray:
        return a.reshape(-1, *a.shape[2:])[pixels]
    return GltfMaterial(at(m.base_color), at(m.roughness), at(m.specular_color), at(m.specular))


def rig_directions(s: ExportSurface, rig: RigConfig, lamps: list[int]) -> tuple[np.ndarray, np.ndarray]:
    """Unit L [P, V, 3] towards each lamp at the vertex's column and V [V, 3] = e_r of that column."""
    cols = s.pixels % rig.n_cols
    e_r, _ = rig_frames(rig)
    pos = lamp_positions(rig)[np.asarray(lamps, np.int64)][:, cols]      # [P, V, 3]
    return normalize(pos - s.vertices[None]), e_r[cols]


def hemisphere_directions(normals: np.ndarray, pairs: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(L, V) [pairs, V, 3] each uniform over the hemisphere above every normal."""
    rng = np.random.default_rng(seed)
    t1, t2 = tangent_frame(normals)

    def draw() -> np.ndarray:
        z = rng.uniform(0.0, 1.0, (pairs, len(normals)))
        phi = rng.uniform(0.0, 2 * np.pi, (pairs, len(normals)))
        r = np.sqrt(1 - z ** 2)
        return ((r * np.cos(phi))[..., None] * t1 + (r * np.sin(phi))[..., None] * t2 + z[..., None] * normals)
    return draw(), draw()


def mapping_error(s: ExportSurface, m: GltfMaterial, rig: RigConfig, lamps: list[int]) -> MappingError:
    """The relative BRDF difference of the glTF material m (maps [R, C, ...], as a viewer decodes them) from eq. 1
    with the session's parameters: at every vertex under the given rig lamps, and over the hemisphere."""
    mv = vertex_material(m, s.pixels)
    rho_d, rho_s, sigma = (np.nan_to_num(a.astype(np.float64)) for a in (s.rho_d, s.rho_s, s.sigma))
    ok = sigma > 0
    n = s.normals
    if lamps:
        l_dir, v_dir = rig_directions(s, rig, lamps)
        rig_sums = radiance_difference(n[None], l_dir, v_dir[None], rho_d, rho_s, sigma, mv)
    else:
        rig_sums = (np.zeros(len(n)), np.zeros(len(n)))
    l_dir, v_dir = hemisphere_directions(n, HEMISPHERE_PAIRS, HEMISPHERE_SEED)
    hemi_sums = radiance_difference(n[None], l_dir, v_dir, rho_d, rho_s, sigma, mv)
    return MappingError(stats(rig_sums[0][ok], rig_sums[1][ok], len(lamps)),
                        stats(hemi_sums[0][ok], hemi_sums[1][ok], HEMISPHERE_PAIRS))
