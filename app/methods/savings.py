"""Time a skipped stage would have taken, estimated from a timed sample of its work (the report's "saved_s")."""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from app.session.store import Session
from estimation.core.observe import Observations, select_points
from estimation.core.raycast import RayCaster, offset_origins, surface_offset
from estimation.core.rig import RigConfig, SensorConfig, lamp_positions
from estimation.core.surface import GridMesh
from estimation.local import LocalConfig, estimate_local


def sample_indices(n: int, fraction: float, minimum: int, seed: int = 0) -> np.ndarray:
    """A sorted random sample of range(n): fraction of it, at least `minimum` (all when n is small)."""
    k = min(n, max(minimum, int(round(n * fraction))))
    return np.sort(np.random.default_rng(seed).choice(n, k, replace=False))


def linear_extrapolation(sizes: Sequence[float], seconds: Sequence[float], full: float) -> float:
    """t(full) from two timed samples of t = a + b * size (a, b >= 0): fixed costs are not scaled up."""
    (n1, n2), (t1, t2) = sizes, seconds
    b = max(0.0, (t2 - t1) / (n2 - n1)) if n2 != n1 else t2 / max(n2, 1)
    a = max(0.0, t2 - b * n2)
    return a + b * full


def shadow_rays_seconds(mesh: GridMesh, obs: Observations, rig: RigConfig, fraction: float = 0.05) -> float:
    """Seconds the shadow rays of obs would take: a BVH over samples of the faces and samples of the rays.

    Every observation with eq. 2 true would cast one occlusion ray (estimation/core/observe.py). Building the Embree
    scene and casting are each timed on `fraction` and 2 x `fraction` of their work and extrapolated linearly
    (so their fixed costs are not multiplied).
    """
    eq2 = (obs.cos_v[None] > 0) & (obs.cos_d > 0)
    n_rays = int(eq2.sum())
    if n_rays == 0 or len(mesh.faces) == 0:
        return 0.0
    b_all, n_all = np.nonzero(eq2)
    eps = surface_offset(float(np.ptp(obs.points, axis=0).max())) * 10
    build, cast, n_faces, n_cast = [], [], [], []
    for k, f in enumerate((fraction, 2 * fraction)):
        fs = mesh.faces[sample_indices(len(mesh.faces), f, 64, seed=k)]
        used, local = np.unique(fs, return_inverse=True)
        t0 = time.perf_counter()
        caster = RayCaster(mesh.vertices[used], local.reshape(fs.shape))
        build.append(time.perf_counter() - t0)
        pick = sample_indices(n_rays, f, 2000, seed=10 + k)
        b_idx, n_idx = b_all[pick], n_all[pick]
        to_lamp = lamp_positions(rig)[obs.lamps[b_idx], obs.pixels[n_idx] % rig.n_cols] - obs.points[n_idx]
        dist = np.linalg.norm(to_lamp, axis=1)
        dirs = to_lamp / dist[:, None]
        origins = offset_origins(obs.points[n_idx], obs.normals[n_idx], dirs, eps)
        t0 = time.perf_counter()
        caster.occluded(origins, dirs, dist - 2 * eps)
        cast.append(time.perf_counter() - t0)
        n_faces.append(len(fs))
        n_cast.append(len(pick))
    return (linear_extrapolation(n_faces, build, len(mesh.faces))
            + linear_extrapolation(n_cast, cast, n_rays))


def specular_fit_seconds(obs: Observations, images: np.ndarray, sensor: SensorConfig, cfg: LocalConfig,
                         skipped: np.ndarray, fraction: float = 0.05) -> float:
    """Seconds method I's specular fit would take at the skipped points [N] bool, timed on a sample of them."""
    idx = np.nonzero(skipped)[0]
    if len(idx) == 0:
        return 0.0
    pick = idx[sample_indices(len(idx), fraction, 200)]
    sub, sub_images = select_points(obs, pick), images[:, pick]
    t0 = time.perf_counter()
    estimate_local(sub, sub_images, sensor, cfg)
    t_full = time.perf_counter() - t0
    t0 = time.perf_counter()
    estimate_local(sub, sub_images, sensor, cfg, specular=np.zeros(len(pick), bool))
    t_skip = time.perf_counter() - t0
    return max(0.0, t_full - t_skip) * len(idx) / len(pick)


def decimated_session(session: Session, lamps: Sequence[int], out: Path, step: int) -> Session:
    """A copy of the session with every step-th row and column (range and the lamps' captures) at `out`."""
    rig = session.rig
    small = rig.with_size(max(2, rig.n_rows // step), max(3, rig.n_cols // step))
    rows = np.minimum(np.arange(small.n_rows) * step + step // 2, rig.n_rows - 1)
    cols = np.arange(small.n_cols) * step
    sample = Session.create(out, small, session.object_name)
    sample.write_range(np.ascontiguousarray(session.read_range()[rows][:, cols]))
    for p in lamps:
        sample.write_capture(int(p), np.ascontiguousarray(session.read_capture(int(p))[rows][:, cols]))
    sample.set_plan([int(p) for p in lamps])
    return sample


def sample_steps(rig: RigConfig, steps: tuple[int, ...]) -> tuple[int, ...]:
    """The decimation steps that leave a valid rig (>= 2 rows, >= 3 columns); () when the session is too small."""
    return tuple(s for s in steps if rig.n_rows // s >= 2 and rig.n_cols // s >= 3)


def method_seconds_on_sample(session: Session, lamps: Sequence[int], run: Callable[[object], float],
                             prepare_full: Callable[[Session], object], steps: tuple[int, int] = (6, 3)
                             ) -> tuple[float, str]:
    """Seconds a method's full path would take, and how they were found: timed on pixel subsamples.

    Every step-th row and column for each step; t = a + b * pixels is fitted to the two runs, so a cost that
    does not grow with the pixels (a photon count) is not scaled up. A session too small for two subsamples is
    timed whole (it is as cheap as a sample). run(prepared) runs the method and returns its seconds;
    prepare_full(session) prepares with nothing left out.
    """
    usable = sample_steps(session.rig, steps)
    if len(usable) < len(steps):
        usable = (1,)
    sizes, seconds = [], []
    with tempfile.TemporaryDirectory(prefix="refscan-sample-") as tmp:
        for step in usable:
            sample = decimated_session(session, lamps, Path(tmp) / f"sample-{step}", step)
            seconds.append(run(prepare_full(sample)))
            sizes.append(sample.rig.n_rows * sample.rig.n_cols)
    if len(usable) == 1:
        return seconds[0], "timed: the method's full path (nothing left out) on the whole session"
    how = (f"timed samples: the method's full path (nothing left out) on every {' and every '.join(map(_nth, usable))}"
           " row and column of the session, extrapolated linearly in the pixel count")
    return linear_extrapolation(sizes, seconds, session.rig.n_rows * session.rig.n_cols), how


def _nth(k: int) -> str:
    """6 -> '6th', 3 -> '3rd'."""
    return f"{k}{ {1: 'st', 2: 'nd', 3: 'rd'}.get(k if k < 20 else k % 10, 'th')}"
