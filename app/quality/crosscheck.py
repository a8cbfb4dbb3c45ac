"""`refscan bench --crosscheck`: refscan's renderer against Mitsuba 3's on every built-in scene, and their speed.

For each scene both renderers see the same geometry (sim.mitsuba.scene.as_intersected: the vase's faceted mesh;
the sphere and the duck's ellipsoids exact in both) and the same rig, lamps and material:
- range: equal to `range_tol` metres where both hit, and the same pixels hit;
- direct light only (bounces = 0, deterministic in both): relative difference per lit pixel, median below
  `direct_tol`, the worst pixel named;
- pixels whose ray runs exactly through an edge between two flat-shaded faces at an angle (the vfold's and the
  vgroove's corner edges, met by the columns at 135 and 225 degrees) may be shaded with either face, and are, by
  either renderer (Mitsuba even differs between its direct and its GI kernel there); they are counted
  (`edge_ties`: hit within range_tol of such an edge) and left out of the GI regions;
- full GI: per image region, the difference of the region means of the indirect light (full GI minus the
  renderer's own direct image) in units of their combined standard error (refscan's from `ref_runs` independent
  renders, Mitsuba's from the spread of its spp samples per pixel; plus `direct_tol` times the region's direct
  light, for float32 rounding between Mitsuba's full and direct kernels where no indirect light arrives).
"""

from __future__ import annotations

import dataclasses
import statistics
import time
from dataclasses import dataclass

import numpy as np

from estimation.core.rig import RigConfig
from sim.mitsuba.render import MitsubaRenderer
from sim.mitsuba.scene import as_intersected
from sim.render import Renderer, RenderSettings
from sim.scenes import SCENE_NAMES, Scene, get_scene


@dataclass(frozen=True)
class CrosscheckSettings:
    """Sizes and tolerances of the cross-check (small: it runs in the test suite too)."""

    size: int = 64                  # rows and columns
    lamps: tuple[int, ...] = (29,)  # the centre lamp of the default rig
    bounces: int = 3                # reflections after the first (GI)
    spp: int = 64                   # Mitsuba's paths per pixel (GI)
    ref_runs: int = 16              # independent refscan GI renders (their spread is refscan's standard error)
    ref_spp: int = 8                # paths per pixel of each refscan run
    blocks: int = 4                 # regions: the image cut into blocks x blocks tiles, object pixels only
    min_region_pixels: int = 8      # smaller regions are left out (their standard error is not estimable)
    range_tol: float = 1e-6         # metres
    direct_tol: float = 1e-4        # median relative difference
    z_limit: float = 4.0            # |difference| / standard error per region and channel
    seed: int = 0

    def __post_init__(self) -> None:
        if self.size < 3 or self.spp < 2 or self.ref_runs < 2 or self.ref_spp < 1 or self.blocks < 1:
            raise ValueError("crosscheck: size >= 3, spp >= 2, ref_runs >= 2, ref_spp >= 1 and blocks >= 1")


def range_agreement(r_ref: np.ndarray, r_mi: np.ndarray) -> dict:
    """Where the two range images [R, C] hit, how far apart they are (max, worst pixel), and pixels hit by one only."""
    both = np.isfinite(r_ref) & np.isfinite(r_mi)
    only = int((np.isfinite(r_ref) != np.isfinite(r_mi)).sum())
    diff = np.where(both, np.abs(r_ref - r_mi), 0.0)
    worst = np.unravel_index(int(np.argmax(diff)), diff.shape)
    return {"pixels": int(both.sum()), "hit_by_one_only": only, "max_m": float(diff.max()),
            "median_m": float(np.median(diff[both])) if both.any() else 0.0,
            "worst_pixel": [int(worst[0]), int(worst[1])]}


def direct_agreement(ref: np.ndarray, mi: np.ndarray) -> dict:
    """Relative difference |mi - ref| / ref per pixel lit in either image [R, C, 3] (largest over RGB)."""
    lit = (ref.max(axis=-1) > 0) | (mi.max(axis=-1) > 0)
    scale = np.maximum(np.abs(ref).max(axis=-1), 1e-30)
    rel = np.where(lit, np.abs(mi - ref).max(axis=-1) / scale, 0.0)
    worst = np.unravel_index(int(np.argmax(rel)), rel.shape)
    return {"pixels": int(lit.sum()), "median_rel": float(np.median(rel[lit])) if lit.any() else 0.0,
            "max_rel": float(rel.max()), "worst_pixel": [int(worst[0]), int(worst[1])],
            "worst_values": {"refscan": ref[worst].tolist(), "mitsuba": mi[worst].tolist()}}


# Faces meeting at more than this angle shade differently on either side of their edge (flat-shaded meshes).
SHARP_EDGE_RAD = 1e-3
# Points per batch of the point-to-edge distances (memory: batch x edges).
EDGE_BATCH = 512


def edge_ties(points: np.ndarray, scene: Scene, tol: float) -> np.ndarray:
    """Pixels [R, C] whose first hit (points [R, C, 3], NaN on a miss) lies within tol of an edge between two
    flat-shaded faces at an angle: the ray runs through the edge, and either face's shading is right."""
    hit = np.isfinite(points).all(axis=-1)
    out = np.zeros(hit.shape, bool)
    if scene.smooth_normals or scene.sphere is not None or scene.ellipsoids:
        return out
    mesh = scene.mesh
    edges = mesh.face_adjacency_edges[mesh.face_adjacency_angles > SHARP_EDGE_RAD]
    if len(edges) == 0:
        return out
    a, b = mesh.vertices[edges[:, 0]], mesh.vertices[edges[:, 1]]
    ab = b - a
    p = points[hit]
    near = np.zeros(len(p), bool)
    for k in range(0, len(p), EDGE_BATCH):
        q = p[k:k + EDGE_BATCH, None, :] - a[None]
        t = np.clip(np.einsum("nek,ek->ne", q, ab) / np.einsum("ek,ek->e", ab, ab), 0.0, 1.0)
        d = np.linalg.norm(q - t[..., None] * ab[None], axis=-1)
        near[k:k + EDGE_BATCH] = d.min(axis=1) <= tol
    out[hit] = near
    return out


def region_labels(hit: np.ndarray, blocks: int, min_pixels: int) -> np.ndarray:
    """Region id of every object pixel [R, C] (tiles of a blocks x blocks grid), -1 outside or in too small a tile."""
    r, c = hit.shape
    tile = (np.arange(r)[:, None] * blocks // r) * blocks + (np.arange(c)[None, :] * blocks // c)
    lab = np.where(hit, tile, -1)
    counts = np.bincount(lab[lab >= 0], minlength=blocks * blocks)
    return np.where((lab >= 0) & (counts[np.maximum(lab, 0)] >= min_pixels), lab, -1)


def gi_agreement(ref_runs: np.ndarray, mi_mean: np.ndarray, mi_var: np.ndarray, labels: np.ndarray,
                 floor: np.ndarray) -> dict:
    """Per region and channel: z = (mean_mi - mean_ref) / sqrt(se_mi^2 + se_ref^2 + floor^2), region means over its
    pixels; ref_runs [K, R, C, 3] independent renders, mi_var the variance of Mitsuba's per-pixel mean, floor
    [R, C, 3] a deterministic tolerance averaged over the region (float32 rounding where there is no noise)."""
    regions = [k for k in np.unique(labels) if k >= 0]
    rows = []
    for k in regions:
        m = labels == k
        n = int(m.sum())
        run_means = ref_runs[:, m].mean(axis=1)                     # [K, 3]
        ref_mean = run_means.mean(axis=0)
        ref_se = run_means.std(axis=0, ddof=1) / np.sqrt(len(ref_runs))
        mi_m = mi_mean[m].mean(axis=0)
        mi_se = np.sqrt(mi_var[m].sum(axis=0)) / n
        se = np.sqrt(ref_se**2 + mi_se**2 + floor[m].mean(axis=0) ** 2)
        diff = mi_m - ref_mean
        z = np.where(se > 0, diff / np.where(se > 0, se, 1.0), np.where(diff == 0, 0.0, np.inf))
        rows.append({"region": int(k), "pixels": n, "refscan": ref_mean.tolist(), "mitsuba": mi_m.tolist(),
                     "se": se.tolist(), "z": z.tolist()})
    worst = max(rows, key=lambda r: max(abs(v) for v in r["z"])) if rows else None
    return {"regions": rows, "max_abs_z": max(abs(v) for v in worst["z"]) if worst else 0.0,
            "worst_region": worst["region"] if worst else None}


def crosscheck_scene(name: str, rig: RigConfig, settings: CrosscheckSettings) -> dict:
    """The three agreements of one built-in scene (see the module docstring), with wall times."""
    s = settings
    rig = rig.with_size(s.size, s.size)
    scene = get_scene(name)
    t0 = time.perf_counter()
    mit = MitsubaRenderer(scene, rig)
    ref = Renderer(as_intersected(scene), rig)
    out: dict = {"scene": name, "variant": mit.variant, "material": mit.built.material_kind}
    out["range"] = range_agreement(ref.range_image(), mit.range_image())
    ties = edge_ties(mit.hit_points(), as_intersected(scene), s.range_tol)
    out["edge_ties"] = [[int(i), int(j)] for i, j in np.argwhere(ties)]
    if as_intersected(scene) is not scene:
        analytic = range_agreement(Renderer(scene, rig).range_image(), mit.range_image())
        out["range_vs_exact_surface_m"] = analytic["max_m"]
    direct = RenderSettings(bounces=0, seed=s.seed)
    ref_direct, mi_direct = ref.capture(s.lamps, direct), mit.capture(s.lamps, direct)
    out["direct"] = direct_agreement(ref_direct, mi_direct)
    # GI is compared on its indirect part (full minus each renderer's own direct image): the direct parts are
    # deterministic and already compared above, so what is left differs by Monte Carlo noise alone.
    runs = np.stack([ref.capture(s.lamps, RenderSettings(spp=s.ref_spp, bounces=s.bounces, seed=s.seed + 1 + k))
                     for k in range(s.ref_runs)]) - ref_direct
    stats = mit.capture_stats(s.lamps, RenderSettings(spp=s.spp, bounces=s.bounces, seed=s.seed))
    labels = region_labels(np.isfinite(mit.range_image()) & ~ties, s.blocks, s.min_region_pixels)
    out["gi"] = gi_agreement(runs, stats.mean - mi_direct, stats.variance, labels, s.direct_tol * ref_direct)
    out["wall_s"] = round(time.perf_counter() - t0, 2)
    out["pass"] = {"range": out["range"]["max_m"] <= s.range_tol and out["range"]["hit_by_one_only"] == 0,
                   "direct": out["direct"]["median_rel"] < s.direct_tol,
                   # no tile left (every pixel an edge tie, or too few pixels) is no agreement shown
                   "gi": bool(out["gi"]["regions"]) and out["gi"]["max_abs_z"] < s.z_limit}
    return out


# The speed comparison: the bench's standard capture (vfold, centre lamp, 3 bounces) at 128x128, 256 spp.
SPEED_SCENE, SPEED_LAMP, SPEED_SIZE, SPEED_SPP, SPEED_BOUNCES = "vfold", 29, 128, 256, 3


def bench_speed(rig: RigConfig, repeat: int = 3) -> dict:
    """Seconds per capture of both renderers, side by side in this run (median of `repeat`; setup apart)."""
    rig = rig.with_size(SPEED_SIZE, SPEED_SIZE)
    scene = get_scene(SPEED_SCENE)
    out = {"scene": SPEED_SCENE, "lamp": SPEED_LAMP, "size": f"{SPEED_SIZE}x{SPEED_SIZE}", "spp": SPEED_SPP,
           "bounces": SPEED_BOUNCES, "repeat": repeat, "renderers": {}}
    variant = None
    for label, make in (("refscan", lambda: Renderer(as_intersected(scene), rig)),
                        ("mitsuba", lambda: MitsubaRenderer(scene, rig))):
        t0 = time.perf_counter()
        r = make()
        setup = time.perf_counter() - t0
        times = []
        for k in range(repeat):
            t0 = time.perf_counter()
            r.capture([SPEED_LAMP], RenderSettings(spp=SPEED_SPP, bounces=SPEED_BOUNCES, seed=k))
            times.append(time.perf_counter() - t0)
        variant = getattr(r, "variant", variant)
        out["renderers"][label] = {"setup_s": round(setup, 3), "capture_s_median": round(statistics.median(times), 3),
                                   "capture_s_all": [round(t, 3) for t in times]}
    out["variant"] = variant
    return out


def run_crosscheck(rig: RigConfig, settings: CrosscheckSettings | None = None,
                   scenes: tuple[str, ...] = SCENE_NAMES, repeat: int = 3, *, speed: bool = True) -> dict:
    """The cross-check of every scene and (unless speed is False) the speed comparison."""
    settings = settings or CrosscheckSettings()
    out = {"settings": dataclasses.asdict(settings),
           "scenes": [crosscheck_scene(name, rig, settings) for name in scenes]}
    if speed:
        out["speed"] = bench_speed(rig, repeat=repeat)
    return out


def format_crosscheck(result: dict) -> str:
    """The cross-check table and the speed lines."""
    s = result["settings"]
    head = (f"{'scene':<13} {'range max m':>11} {'one-only':>8} {'direct med':>10} {'direct max':>10} "
            f"{'worst px':>9} {'ties':>4} {'GI max|z|':>9} {'regions':>7}  pass")
    lines = [f"cross-check refscan vs Mitsuba: {s['size']}x{s['size']}, lamps {s['lamps']}, GI {s['bounces']} "
             f"bounces, Mitsuba {s['spp']} spp, refscan {s['ref_runs']} x {s['ref_spp']} spp", head, "-" * len(head)]
    for r in result["scenes"]:
        px = ",".join(map(str, r["direct"]["worst_pixel"]))
        ok = "/".join(k for k, v in r["pass"].items() if v) or "-"
        bad = [k for k, v in r["pass"].items() if not v]
        lines.append(f"{r['scene']:<13} {r['range']['max_m']:11.2e} {r['range']['hit_by_one_only']:8d} "
                     f"{r['direct']['median_rel']:10.2e} {r['direct']['max_rel']:10.2e} "
                     f"{px:>9} {len(r['edge_ties']):4d} {r['gi']['max_abs_z']:9.2f} "
                     f"{len(r['gi']['regions']):7d}  {ok}" + (f" (FAIL {', '.join(bad)})" if bad else ""))
    sp = result.get("speed")
    if sp is None:
        return "\n".join(lines)
    lines.append(f"speed: {sp['scene']} lamp {sp['lamp']}, {sp['size']}, {sp['spp']} spp, {sp['bounces']} bounces, "
                 f"median of {sp['repeat']} ({sp['variant']})")
    for name, t in sp["renderers"].items():
        lines.append(f"  {name:<8} {t['capture_s_median']:.2f} s/capture (setup {t['setup_s']:.2f} s)")
    return "\n".join(lines)
