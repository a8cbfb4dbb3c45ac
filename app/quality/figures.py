"""The figures of `refscan report` (matplotlib, Agg canvas, no global backend): each draws from plain arrays."""

from __future__ import annotations

from pathlib import Path

import numpy as np
from matplotlib import colormaps
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.colors import ListedColormap
from matplotlib.figure import Figure

from app.session import atomic
from app.session.store import Session
from estimation.core.states import STATE_NAMES, overall_state

STATE_COLOURS = ("#000000", "#2ca02c", "#1f77b4", "#ff7f0e", "#d62728")   # by state value 0..4
TIME_KEYS = ("elapsed_s", "wall_s", "seconds", "time_s")


def srgb_encode(x: np.ndarray) -> np.ndarray:
    """Linear [0, 1] to sRGB-encoded [0, 1] (IEC 61966-2-1), for display only."""
    x = np.clip(np.nan_to_num(x), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def _new_figure(n_rows: int, n_cols: int, width: float = 3.2, height: float = 2.6) -> tuple[Figure, np.ndarray]:
    """A figure with an Agg canvas and a grid of axes."""
    fig = Figure(figsize=(width * n_cols, height * n_rows), layout="constrained")
    FigureCanvasAgg(fig)
    return fig, np.asarray(fig.subplots(n_rows, n_cols, squeeze=False))


def _image(ax, img: np.ndarray, session: Session, title: str, **kw) -> object:
    """Draw a cylindrical image upright (row 0 = z_min at the bottom) with phi and z axes."""
    rig = session.rig
    h = ax.imshow(img, origin="lower", aspect="auto", interpolation="nearest",
                  extent=(0.0, 360.0, rig.z_min, rig.z_max), **kw)
    ax.set_title(title, fontsize=9)
    ax.set_xlabel("rig angle phi (deg)", fontsize=8)
    ax.set_ylabel("height z (m)", fontsize=8)
    ax.tick_params(labelsize=7)
    return h


def save_figure(fig: Figure, path: Path) -> Path:
    """Write the figure as PNG atomically."""
    with atomic.atomic_path(path) as tmp:
        fig.savefig(tmp, dpi=110, format="png")
    return path


def param_figure(session: Session, name: str, params: dict[str, np.ndarray], flags: np.ndarray,
                 truth: tuple | None) -> Figure:
    """Fig. 10/11 style maps: rho_d (colour), mean rho_s, sigma, flags state; truth in a second row."""
    rows = [("estimated", params["rho_d"], params["rho_s"], params["sigma"])]
    if truth is not None:
        rows.append(("truth", *truth))
    rs_all = np.concatenate([np.nan_to_num(np.asarray(x[2]).mean(-1)).ravel() for x in rows])
    sg_all = np.concatenate([np.asarray(x[3])[np.isfinite(x[3])].ravel() for x in rows] + [np.zeros(1)])
    rs_max = max(float(np.percentile(rs_all, 99.5)), 1e-3)
    sg_max = max(float(np.percentile(sg_all, 99.5)), 1e-3)
    fig, axes = _new_figure(len(rows), 4)
    for k, (label, rho_d, rho_s, sigma) in enumerate(rows):
        surface = np.isfinite(np.asarray(sigma))
        rgb = np.where(surface[..., None], srgb_encode(np.asarray(rho_d)), 1.0)
        _image(axes[k, 0], rgb, session, f"{label} rho_d (RGB)")
        h = _image(axes[k, 1], np.where(surface, np.asarray(rho_s).mean(-1), np.nan), session,
                   f"{label} rho_s (mean of R, G, B)", cmap="magma", vmin=0, vmax=rs_max)
        fig.colorbar(h, ax=axes[k, 1], label="rho_s (1)")
        h = _image(axes[k, 2], np.where(surface, sigma, np.nan), session, f"{label} sigma", cmap="viridis",
                   vmin=0, vmax=sg_max)
        fig.colorbar(h, ax=axes[k, 2], label="sigma (rad)")
        if label == "estimated":
            st = overall_state(flags).astype(float)
            h = _image(axes[k, 3], st, session, "state (flags bits 0-3)", cmap=ListedColormap(STATE_COLOURS),
                       vmin=-0.5, vmax=4.5)
            cb = fig.colorbar(h, ax=axes[k, 3], ticks=range(5))
            cb.ax.set_yticklabels([STATE_NAMES[i] for i in range(5)], fontsize=7)
        else:
            axes[k, 3].axis("off")
    fig.suptitle(f"{name}: parameter maps", fontsize=10)
    return fig


def difference_figure(session: Session, diffs: dict[str, np.ndarray], lamp: int, title: str) -> Figure:
    """Fig. 22/23 style: one difference image per method on a common colour scale."""
    finite = [d[np.isfinite(d)] for d in diffs.values()]
    top = max([float(np.percentile(f, 99)) for f in finite if f.size] + [1.0])
    fig, axes = _new_figure(1, len(diffs), width=3.6)
    for ax, (name, d) in zip(axes[0], diffs.items(), strict=True):
        h = _image(ax, d, session, f"{name}: lamp {lamp}", cmap="inferno", vmin=0, vmax=top)
        fig.colorbar(h, ax=ax, label="RGB sum, 0-255 scale")
    fig.suptitle(title, fontsize=10)
    return fig


def relit_figure(session: Session, rows: list[tuple[str, list[np.ndarray]]], lights: list[tuple[str, np.ndarray]],
                 view_deg: float) -> tuple[Figure, float]:
    """Fig. 25 style: re-lit front views, one row per parameter set, one column per light; and the exposure."""
    values = np.concatenate([np.concatenate([im[im.max(-1) > 0].ravel() for im in ims] + [np.zeros(1)])
                             for _, ims in rows])
    top = float(np.percentile(values[values > 0], 99.5)) if (values > 0).any() else 1.0
    rig = session.rig
    fig, axes = _new_figure(len(rows), len(lights), width=2.3, height=2.5)
    for k, (label, ims) in enumerate(rows):
        for ax, (name, _), im in zip(axes[k], lights, ims, strict=True):
            ax.imshow(srgb_encode(im / top), origin="lower", interpolation="nearest",
                      extent=(-rig.object_radius, rig.object_radius, rig.z_min, rig.z_max))
            ax.set_title(f"{label}, {name}", fontsize=8)
            ax.set_xlabel("across the view (m)", fontsize=7)
            ax.set_ylabel("height z (m)", fontsize=7)
            ax.tick_params(labelsize=6)
    fig.suptitle(f"re-lit, seen from azimuth {view_deg:g} deg (orthographic; direct light with shadows)",
                 fontsize=10)
    return fig, top


def wall_figure(walls: dict[str, dict[str, float]]) -> Figure:
    """Wall time per method (name -> its report's wall_s), stacked by stage."""
    stages: list[str] = []
    for w in walls.values():
        stages += [k for k in w if k not in ("total", "method_total") and k not in stages]
    fig, axes = _new_figure(1, 1, width=8.0, height=max(2.2, 0.5 + 0.5 * len(walls), 0.16 * len(stages)))
    ax = axes[0, 0]
    colours = colormaps["tab20"].resampled(max(len(stages), 2))
    for i, st in enumerate(stages):
        left = [sum(float(w.get(s, 0.0) or 0.0) for s in stages[:i]) for w in walls.values()]
        ax.barh(list(walls), [float(w.get(st, 0.0) or 0.0) for w in walls.values()], left=left, label=st,
                color=colours(i))
    ax.set_xlabel("wall time (s)")
    ax.legend(fontsize=7, loc="center left", bbox_to_anchor=(1.01, 0.5))
    ax.set_title("wall time per method and stage", fontsize=10)
    return fig


def pareto_figure(curves: dict[str, list[tuple[float, float]]], ylabel: str, title: str) -> Figure:
    """Error against run time, one curve (or point) per method: the hook `refscan bench --sweep` draws with.

    curves: method -> [(wall seconds, error), ...] in the order of the swept setting.
    """
    fig, axes = _new_figure(1, 1, width=5.0, height=3.6)
    ax = axes[0, 0]
    for name, pts in curves.items():
        if not pts:
            continue
        t, e = zip(*pts, strict=True)
        ax.plot(t, e, marker="o", label=name)
        ax.annotate(name, (t[-1], e[-1]), fontsize=8, xytext=(4, 4), textcoords="offset points")
    ax.set_xlabel("wall time (s)")
    ax.set_ylabel(ylabel)
    ax.set_title(title, fontsize=10)
    ax.grid(alpha=0.3)
    if any(len(p) > 1 for p in curves.values()):
        ax.legend(fontsize=7)
    return fig


def iteration_series(iterations: object) -> dict[str, list[float]]:
    """Numeric series of a report's "iterations" field: a list of numbers, of dicts, or a dict of lists."""
    if isinstance(iterations, dict):
        return {k: [float(x) for x in v] for k, v in iterations.items()
                if isinstance(v, list) and v and all(isinstance(x, (int, float)) and x is not None for x in v)}
    if isinstance(iterations, list) and iterations:
        if all(isinstance(x, (int, float)) for x in iterations):
            return {"error": [float(x) for x in iterations]}
        if all(isinstance(x, dict) for x in iterations):
            keys = [k for k in iterations[0] if all(isinstance(it.get(k), (int, float)) and
                                                    not isinstance(it.get(k), bool) for it in iterations)]
            return {k: [float(it[k]) for it in iterations] for k in keys}
    return {}


def iteration_figure(name: str, series: dict[str, list[float]]) -> Figure:
    """Fig. 24 style: each error measure against the iteration (own axis each), and error against elapsed time."""
    x = series.get("iteration")
    curves = {k: v for k, v in series.items() if k != "iteration" and k not in TIME_KEYS}
    t_key = next((k for k in TIME_KEYS if k in series), None)
    n = len(curves) + (1 if t_key and "error" in curves else 0)
    fig, axes = _new_figure(1, max(n, 1), width=3.6, height=3.0)
    for ax, (k, v) in zip(axes[0], curves.items(), strict=False):
        ax.plot(x if x is not None and len(x) == len(v) else range(len(v)), v, marker="o")
        if min(v) > 0 and max(v) / min(v) > 100:
            ax.set_yscale("log")
        ax.set_xlabel("iteration")
        ax.set_ylabel(k)
        ax.set_title(f"{name}: {k} per iteration", fontsize=9)
        ax.grid(alpha=0.3)
    if t_key and "error" in curves:
        ax = axes[0, -1]
        ax.plot(series[t_key], curves["error"], marker="o")
        ax.set_xlabel(f"{t_key} (s)")
        ax.set_ylabel("error")
        ax.set_title(f"{name}: error against run time", fontsize=9)
        ax.grid(alpha=0.3)
    return fig
