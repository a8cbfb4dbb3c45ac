"""Crease-aware normals and their confidence (estimation/core/normals.py)."""

import numpy as np

from estimation.core.normals import NormalConfig, axis_pixels, crease_normals, depth_edge_pixels
from estimation.core.rig import RigConfig, pixel_to_xyz, view_vectors
from estimation.core.surface import valid_range

H = 0.002          # grid pitch (m) of the synthetic range images
N = 40
VIEW = np.array([0.0, -1.0, 0.0])   # e_r of the synthetic frame: e_t = x, e_z = z, e_t x e_z = e_r


def grid(depth: np.ndarray) -> np.ndarray:
    """Points r*e_r + t*e_t + z*e_z of a depth map r[i, j] on the pitch H, its outer columns cut (no wrap)."""
    t, z = np.meshgrid(np.arange(N) * H, np.arange(N) * H)
    pts = np.stack([t, -depth, z], -1)
    pts[:, [0, -1]] = np.nan
    return pts


def estimate(pts: np.ndarray, jump: float = 0.01):
    r = -pts[..., 1]
    valid = np.isfinite(r)
    return crease_normals(pts, np.broadcast_to(VIEW, pts.shape), depth_edge_pixels(r, valid, jump))


def face_normal(slope: float) -> np.ndarray:
    """Unit normal of r = const - slope*t, facing the camera."""
    n = np.array([slope, -1.0, 0.0])
    return n / np.linalg.norm(n)


def err_deg(n: np.ndarray, ref: np.ndarray) -> np.ndarray:
    return np.degrees(np.arccos(np.clip(np.einsum("...k,...k", n, ref), -1, 1)))


def fold(t0: float, slope: float = 0.5) -> tuple[np.ndarray, np.ndarray]:
    """A convex fold along t = t0 and the true normal of every pixel's face."""
    t = np.arange(N) * H
    depth = np.repeat((0.1 - slope * np.abs(t - t0))[None], N, axis=0)
    right = np.repeat((t >= t0)[None], N, axis=0)
    truth = np.where(right[..., None], face_normal(slope), face_normal(-slope))
    return depth, truth


def test_planar_faces_exact_next_to_a_crease():
    depth, truth = fold(20.3 * H)
    sn = estimate(grid(depth))
    inner = np.zeros((N, N), bool)
    inner[:, 2:-2] = True
    assert np.isfinite(sn.normals[inner]).all()
    assert err_deg(sn.normals, truth)[inner].max() < 0.2


def test_planar_faces_exact_next_to_a_depth_edge():
    t = np.arange(N) * H
    depth = np.where(t < 20.5 * H, 0.1 - 0.3 * t, 0.06)[None].repeat(N, axis=0)
    truth = np.where((t < 20.5 * H)[None, :, None], face_normal(0.3), face_normal(0.0))
    sn = estimate(grid(depth))
    inner = np.zeros((N, N), bool)
    inner[:, 2:-2] = True
    assert err_deg(sn.normals, truth)[inner].max() < 0.2


def test_sphere_normals_smooth():
    rig = RigConfig(n_rows=64, n_cols=64)
    z = (np.arange(64) + 0.5) * 0.3 / 64
    inside = 0.1**2 - (z - 0.15) ** 2
    r = np.repeat(np.where(inside > 0, np.sqrt(np.abs(inside)), np.nan)[:, None], 64, axis=1)
    pts = pixel_to_xyz(rig, r)
    valid = valid_range(r, rig)
    edge = depth_edge_pixels(r, valid, rig.depth_jump)
    sn = crease_normals(pts, view_vectors(rig), edge)
    analytic = (pts - [0, 0, 0.15]) / 0.1
    e = err_deg(sn.normals, analytic)[valid & ~edge]
    assert np.median(e) < 0.2
    assert np.percentile(e, 90) < 1.0


def test_noise_averaged_over_larger_windows():
    depth, truth = fold(20.0 * H, slope=0.3)
    noisy = depth + np.random.default_rng(0).normal(0, 0.1 * H, depth.shape)   # 0.2 mm on a 2 mm pitch
    sn = estimate(grid(noisy))
    small = crease_normals(grid(noisy), np.broadcast_to(VIEW, (N, N, 3)), np.zeros((N, N), bool),
                           config=NormalConfig(scales=(1,)))
    face = np.zeros((N, N), bool)
    face[3:-3, 3:16] = face[3:-3, 25:-3] = True
    assert np.median(err_deg(sn.normals, truth)[face]) < 0.6 * np.median(err_deg(small.normals, truth)[face])


def test_confidence_low_at_a_crease_high_on_faces():
    depth, _ = fold(20.0 * H)
    sn = estimate(grid(depth))
    assert (sn.confidence[:, 20] < NormalConfig().low_confidence).all()
    assert (sn.confidence[2:-2, 3:17] > 0.9).all() and (sn.confidence[2:-2, 24:-3] > 0.9).all()


def test_spikes_holes_and_a_ridge_give_finite_normals_flagged_where_unsure():
    depth = np.full((N, N), 0.1)
    spikes = [(10, 10), (25, 30), (30, 8)]
    for i, j in spikes:
        depth[i, j] += 0.005
    depth[5:35, 22] += 0.003                      # a 1-pixel-wide ridge
    depth[15:17, 12:15] = np.nan                  # a hole
    sn = estimate(grid(depth), jump=0.002)
    valid = np.isfinite(depth)
    valid[:, [0, -1]] = False
    assert np.isfinite(sn.normals[valid]).all()
    low = NormalConfig().low_confidence
    assert all(sn.confidence[i, j] < low for i, j in spikes)
    assert (sn.confidence[5:35, 22] < low).all()


def test_a_cap_near_the_axis_gets_its_true_normal_or_the_fallback_unsure():
    # every column of the top rows hits the same few points near the axis: the windows are thin strips; a cone
    # r = 2 (0.25 - z), whose outward normal is (1, 0, 2) / sqrt(5) in each column's plane
    rig = RigConfig(n_rows=32, n_cols=32)
    z = (np.arange(32) + 0.5) * 0.3 / 32
    r = np.repeat(np.clip((0.25 - z) * 2, 1e-4, 0.1)[:, None], 32, axis=1)
    r[z > 0.25] = np.nan
    pts = pixel_to_xyz(rig, r)
    fallback = np.broadcast_to([0.0, 0.0, 1.0], pts.shape)
    valid = np.isfinite(r)
    sn = crease_normals(pts, view_vectors(rig), depth_edge_pixels(r, valid, rig.depth_jump), fallback=fallback)
    assert np.isfinite(sn.normals[valid]).all()
    axis = axis_pixels(np.where(valid[..., None], pts, np.nan)) & valid
    phi = np.arctan2(pts[..., 1], pts[..., 0])
    true = np.stack([np.cos(phi), np.sin(phi), np.full_like(phi, 2.0)], -1) / np.sqrt(5)
    err = np.degrees(np.arccos(np.clip(np.einsum("...k,...k", sn.normals, true), -1, 1)))
    used = (sn.normals[..., 2] == 1.0) & (sn.confidence == 0)
    assert axis.sum() >= 16
    assert ((err[axis] < 1.0) | used[axis]).all()      # measured: every axis pixel within 0.7 degrees
