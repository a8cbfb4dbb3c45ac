"""Error measures: image error as the paper's Table 3, and parameter error against ground truth."""

from __future__ import annotations

import numpy as np

from estimation.core.noise import noise_sd
from estimation.core.rig import SensorConfig


def scale_255(values: np.ndarray) -> tuple[float, float]:
    """Table 3's scale of one capture: its 99.9th percentile of usable values and the factor that maps it to 255."""
    top = float(np.percentile(values, 99.9))
    return top, 255.0 / top if top > 0 else 0.0


def image_error(captured: np.ndarray, predicted: np.ndarray, usable: np.ndarray) -> dict:
    """Table 3: mean and variance of |captured - predicted| summed over RGB on a 0-255 scale, and relative RMSE.

    captured, predicted [P, N, 3] linear radiance; usable [P, N] (finite, unclipped). Each capture p is scaled
    so that 255 is its own 99.9th percentile over usable pixel values; the relative RMSE is on linear
    radiance: sqrt(sum (c - p)^2 / sum c^2) over all usable pixels of all captures.
    """
    diffs, rel_num, rel_den, per_lamp = [], 0.0, 0.0, []
    for p in range(captured.shape[0]):
        m = usable[p]
        if not m.any():
            per_lamp.append(None)
            continue
        c, q = captured[p][m], predicted[p][m]
        top, scale = scale_255(c)
        d = np.abs(c - q).sum(axis=1) * scale
        diffs.append(d)
        rel_num += float(np.sum((c - q) ** 2))
        rel_den += float(np.sum(c**2))
        per_lamp.append({"mean": float(d.mean()), "variance": float(d.var()), "scale_255": top})
    if not diffs:
        return {"mean": None, "variance": None, "relative_rmse": None, "per_lamp": per_lamp}
    d = np.concatenate(diffs)
    return {"mean": float(d.mean()), "variance": float(d.var()),
            "relative_rmse": float(np.sqrt(rel_num / rel_den)) if rel_den > 0 else None, "per_lamp": per_lamp}


def _stats(est: np.ndarray, true: np.ndarray, rel_floor: float) -> dict:
    """RMSE, mean absolute and mean relative error (relative where |truth| > rel_floor)."""
    if est.size == 0:
        return {"rmse": None, "mean_abs": None, "mean_rel": None, "n": 0}
    err = est - true
    rel_mask = np.abs(true) > rel_floor
    rel = np.abs(err[rel_mask]) / np.abs(true[rel_mask])
    return {"rmse": float(np.sqrt(np.mean(err**2))), "mean_abs": float(np.mean(np.abs(err))),
            "mean_rel": float(rel.mean()) if rel.size else None, "n": int(est.size)}


def noise_floor(captured: np.ndarray, usable: np.ndarray, sensor: SensorConfig) -> dict:
    """The image error (as image_error, Table 3) a perfect estimate would have: the sensor noise alone.

    Per usable value the noise is Gaussian with noise_sd of the captured value (the rig's sensor model, in
    radiance units), so |captured - truth| per channel is half-normal: mean sd sqrt(2/pi), variance sd^2 (1 -
    2/pi); each capture is scaled to 0-255 as image_error scales it. The relative RMSE is sqrt(sum sd^2 / sum c^2).
    """
    means, variances, sd2, c2, per_lamp = [], [], 0.0, 0.0, []
    for p in range(captured.shape[0]):
        m = usable[p]
        if not m.any():
            per_lamp.append(None)
            continue
        c = captured[p][m]
        top, scale = scale_255(c)
        sd = noise_sd(c * sensor.gain, sensor) / sensor.gain                  # [n, 3] radiance units
        mean = np.sqrt(2 / np.pi) * sd.sum(axis=1) * scale
        var = (1 - 2 / np.pi) * (sd**2).sum(axis=1) * scale**2
        means.append(mean)
        variances.append(var)
        sd2 += float(np.sum(sd**2))
        c2 += float(np.sum(c**2))
        per_lamp.append({"mean": float(mean.mean()), "variance": float(var.mean() + mean.var()), "scale_255": top})
    if not means:
        return {"mean": None, "variance": None, "relative_rmse": None, "per_lamp": per_lamp}
    mean, var = np.concatenate(means), np.concatenate(variances)
    return {"mean": float(mean.mean()), "variance": float(var.mean() + mean.var()),
            "relative_rmse": float(np.sqrt(sd2 / c2)) if c2 > 0 else None, "per_lamp": per_lamp}

def parameter_errors(est: dict[str, np.ndarray], truth: dict[str, np.ndarray], masks: dict[str, np.ndarray]) -> dict:
    """Errors of rho_d (per channel and overall), rho_s and sigma, each over its own mask [R, C].

    Relative errors skip truths below 0.01; sigma is compared only where the true rho_s > 0 (elsewhere the
    lobe does not exist and sigma has no meaning).
    """
    out = {}
    for name in ("rho_d", "rho_s"):
        e, t = est[name][masks[name]], truth[name][masks[name]]
        out[name] = _stats(e, t, 0.01)
        for k, ch in enumerate("RGB"):
            out[name][ch] = _stats(e[:, k], t[:, k], 0.01)
    lobe = masks["sigma"] & (np.nan_to_num(truth["rho_s"]).max(axis=-1) > 0)
    out["sigma"] = _stats(est["sigma"][lobe], truth["sigma"][lobe], 1e-6)
    return out


def psnr(captured: np.ndarray, predicted: np.ndarray, peak: float) -> float | None:
    """10 log10(peak^2 / MSE) in dB over all values given (None when there are none; inf when exact)."""
    if captured.size == 0 or peak <= 0:
        return None
    mse = float(np.mean((captured - predicted) ** 2))
    return float("inf") if mse == 0 else float(10 * np.log10(peak**2 / mse))


def channel_scale(captured: np.ndarray, predicted: np.ndarray) -> np.ndarray:
    """Per-channel least-squares scale s [3] minimising |captured - s * predicted|^2 (1 where predicted is 0)."""
    den = np.sum(predicted**2, axis=0)
    return np.where(den > 0, np.sum(captured * predicted, axis=0) / np.where(den > 0, den, 1.0), 1.0)


def heldout_errors(captured: np.ndarray, predicted: np.ndarray, usable: np.ndarray) -> dict:
    """Prediction error of images not used for estimation, on linear radiance, per lamp and pooled.

    captured, predicted [P, N, 3]; usable [P, N]. mean_abs: mean |c - p| over usable values (all channels);
    relative_rmse: sqrt(sum (c - p)^2 / sum c^2); psnr: 10 log10(peak^2 / MSE) with peak the largest usable
    captured value of that lamp (pooled: of all lamps); si_psnr: the same after scaling each channel of the
    prediction by its least-squares optimal factor (Stanford-ORB's scale-invariant comparison).
    """
    def one(c: np.ndarray, q: np.ndarray) -> dict:
        if c.size == 0:
            return {"mean_abs": None, "relative_rmse": None, "psnr": None, "si_psnr": None, "scale": None, "n": 0}
        s = channel_scale(c, q)
        peak = float(c.max())
        den = float(np.sum(c**2))
        return {"mean_abs": float(np.mean(np.abs(c - q))),
                "relative_rmse": float(np.sqrt(np.sum((c - q) ** 2) / den)) if den > 0 else None,
                "psnr": psnr(c, q, peak), "si_psnr": psnr(c, q * s, peak), "scale": s.tolist(), "n": int(len(c))}

    per_lamp = [one(captured[p][usable[p]], predicted[p][usable[p]]) for p in range(captured.shape[0])]
    pooled = one(captured[usable], predicted[usable])
    return {**pooled, "per_lamp": per_lamp}
