"""The GUI's plots, drawn into a matplotlib Figure: range and normals, parameter maps, error against run time."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np
from matplotlib import colormaps
from matplotlib.colors import BoundaryNorm, ListedColormap
from matplotlib.figure import Figure

from app.methods.method_report import MethodReport
from estimation.core.rig import RigConfig
from estimation.core.states import NO_SURFACE, NOTE_NAMES, STATE_NAMES, diffuse_state, overall_state, specular_state

STATE_COLOURS = {0: "#dddddd", 1: "#2e7d32", 2: "#9ccc65", 3: "#ffb300", 4: "#c62828"}


# Colour bars of parameter maps end at this percentile of the surface pixels' values, so a few outliers (a lobe of
# rho_s 6 at a misfit) do not wash out the rest; the bar says where it is clipped and how many pixels lie above.
CLIP_PERCENTILE = 99.5
CLIP_SLACK = 1.05       # a maximum within 5 % of that percentile is shown whole (nothing to clip)


@dataclass(frozen=True)
class ColourRange:
    """The range a colour bar shows and the share of the values beyond its top."""

    vmin: float
    vmax: float
    above: float

    def label(self, name: str) -> str:
        """The colour bar's label: the quantity, and the clip when there is one."""
        if self.above <= 0:
            return name
        return f"{name}\nclipped at the {CLIP_PERCENTILE:g}th pct.: {100 * self.above:.1f}% above"


def robust_range(values: np.ndarray, *, percentile: float = CLIP_PERCENTILE) -> ColourRange:
    """0 .. the percentile of the finite values (at least 1e-3), and the share of them above it."""
    v = np.asarray(values, np.float64)
    v = v[np.isfinite(v)]
    if v.size == 0:
        return ColourRange(0.0, 1.0, 0.0)
    top = max(float(np.percentile(v, percentile)), 1e-3)
    if float(v.max()) <= top * CLIP_SLACK:
        return ColourRange(0.0, max(float(v.max()), 1e-3), 0.0)
    return ColourRange(0.0, top, float((v > top).mean()))


def pixel_of(rig: RigConfig, phi_deg: float, z: float) -> tuple[int, int] | None:
    """The (row, column) of the cylindrical image at scan angle phi (deg) and height z (m), None outside it."""
    col = int(np.floor(phi_deg / 360.0 * rig.n_cols))
    row = int(np.floor((z - rig.z_min) / (rig.z_max - rig.z_min) * rig.n_rows))
    return (row, col) if 0 <= row < rig.n_rows and 0 <= col < rig.n_cols else None


def pixel_readout(row: int, col: int, params: dict[str, np.ndarray], flags: np.ndarray,
                  captures: dict[int, np.ndarray] | None = None) -> str:
    """One pixel as text: its parameters, its flags in words, and what each capture recorded there."""
    f = int(flags[row, col])
    if overall_state(np.uint32(f)) == NO_SURFACE:
        return f"row {row}, col {col}: no surface"
    rd, rs, sg = params["rho_d"][row, col], params["rho_s"][row, col], float(params["sigma"][row, col])
    notes = [name for bit, name in NOTE_NAMES.items() if f & bit]
    d_state, s_state = (STATE_NAMES[int(fn(np.uint32(f)))] for fn in (diffuse_state, specular_state))
    text = (f"row {row}, col {col}: rho_d ({rd[0]:.3f}, {rd[1]:.3f}, {rd[2]:.3f}), rho_s ({rs[0]:.3f}, {rs[1]:.3f},"
            f" {rs[2]:.3f}), sigma {sg:.3f} rad · rho_d {d_state}, rho_s/sigma {s_state}"
            + (f" ({', '.join(notes)})" if notes else ""))
    if captures:
        seen = ", ".join(f"{lamp}: {float(np.mean(img[row, col])):.3g}" for lamp, img in sorted(captures.items()))
        text += f" · captured (mean RGB) per lamp {seen}"
    return text


def _extent(rig: RigConfig) -> list[float]:
    """imshow extent of a cylindrical image: scan angle 0..360 deg across, height z_min..z_max up."""
    return [0.0, 360.0, rig.z_min, rig.z_max]


def _image_axes(ax, rig: RigConfig, title: str) -> None:
    """Label a cylindrical image's axes."""
    ax.set_title(title, fontsize=10)
    ax.set_xlabel("scan angle phi (deg)")
    ax.set_ylabel("height z (m)")
    ax.set_xticks([0, 90, 180, 270, 360])


def _cmap(name: str):
    """A matplotlib colour map whose NaN colour is a light grey (no surface)."""
    return colormaps[name].with_extremes(bad="#eeeeee")


def shade(normals: np.ndarray, rig: RigConfig) -> np.ndarray:
    """Lambert shading [R, C] of the normals under a light above-left of the camera (turning with it)."""
    phi = 2.0 * np.pi * np.arange(rig.n_cols) / rig.n_cols
    e_r = np.stack([np.cos(phi), np.sin(phi), np.zeros_like(phi)], -1)
    e_t = np.stack([-np.sin(phi), np.cos(phi), np.zeros_like(phi)], -1)
    light = e_r + 0.6 * np.array([0.0, 0.0, 1.0]) - 0.4 * e_t
    light /= np.linalg.norm(light, axis=-1, keepdims=True)
    return np.clip(np.einsum("rck,ck->rc", normals, light), 0.0, 1.0)


def draw_range(fig: Figure, range_image: np.ndarray, normals: np.ndarray, rig: RigConfig,
               readout: Callable[[int, int], str] | None = None) -> None:
    """Range image with its colour bar, and the mesh normals as a shaded view; readout as in draw_params."""
    ax1, ax2 = fig.subplots(1, 2)
    r = np.where(np.isfinite(range_image), np.abs(range_image), np.nan)
    im = ax1.imshow(r, origin="lower", extent=_extent(rig), aspect="auto", cmap=_cmap("viridis"))
    _image_axes(ax1, rig, f"range image ({rig.n_rows} x {rig.n_cols})")
    fig.colorbar(im, ax=ax1, label="distance from the rotation axis (m)")
    im2 = ax2.imshow(shade(normals, rig), origin="lower", extent=_extent(rig), aspect="auto", cmap=_cmap("gray"),
                     vmin=0, vmax=1)
    _image_axes(ax2, rig, "mesh normals, shaded (light above-left of the camera)")
    fig.colorbar(im2, ax=ax2, label="shading cos(N, L)")
    _set_readout(fig, rig, readout)
    fig.tight_layout()


def _state_bar(fig: Figure, ax, im) -> None:
    """A colour bar labelled with the state names."""
    bar = fig.colorbar(im, ax=ax, ticks=list(STATE_NAMES))
    bar.ax.set_yticklabels([STATE_NAMES[k] for k in STATE_NAMES], fontsize=8)


def draw_params(fig: Figure, params: dict[str, np.ndarray], flags: np.ndarray, rig: RigConfig, method: str,
                readout: Callable[[int, int], str] | None = None) -> None:
    """rho_d as RGB; rho_s and sigma with colour bars clipped at a robust percentile (the clip shown); the flags'
    overall state per pixel; the normal confidence (params.exr's normal_confidence) as a fifth panel where the
    result has it. readout(row, col) is the text a pointer over any map shows (the toolbar's read-out)."""
    conf = params.get("normal_confidence")
    axes = fig.subplots(2, 2) if conf is None else fig.subplots(2, 3)
    no_surface = overall_state(flags) == 0
    rho_d = np.clip(np.nan_to_num(params["rho_d"], nan=0.93), 0, 1)
    rho_d[no_surface] = 0.93
    axes[0, 0].imshow(rho_d, origin="lower", extent=_extent(rig), aspect="auto")
    _image_axes(axes[0, 0], rig, f"{method}: diffuse albedo rho_d (RGB, 0..1)")
    rho_s = np.where(no_surface, np.nan, np.mean(params["rho_s"], axis=-1))
    _clipped_map(fig, axes[0, 1], rho_s, rig, "magma", "specular coefficient rho_s", "rho_s (mean of R, G, B)")
    sigma = np.where(no_surface, np.nan, params["sigma"])
    _clipped_map(fig, axes[1, 0], sigma, rig, "cividis", "roughness sigma", "sigma (rad)")
    cmap = ListedColormap([STATE_COLOURS[k] for k in STATE_NAMES])
    norm = BoundaryNorm([k - 0.5 for k in STATE_NAMES] + [max(STATE_NAMES) + 0.5], cmap.N)
    im = axes[1, 1].imshow(overall_state(flags), origin="lower", extent=_extent(rig), aspect="auto", cmap=cmap,
                           norm=norm, interpolation="nearest")
    _image_axes(axes[1, 1], rig, "flags: how each pixel was determined")
    _state_bar(fig, axes[1, 1], im)
    if conf is not None:
        shown = np.where(no_surface, np.nan, conf)
        im = axes[0, 2].imshow(shown, origin="lower", extent=_extent(rig), aspect="auto", cmap=_cmap("viridis"),
                               vmin=0, vmax=1, interpolation="nearest")
        _image_axes(axes[0, 2], rig, "normal confidence (range scan)")
        fig.colorbar(im, ax=axes[0, 2], label="confidence 0..1")
        axes[1, 2].axis("off")
    _set_readout(fig, rig, readout)
    fig.tight_layout()


def _clipped_map(fig: Figure, ax, values: np.ndarray, rig: RigConfig, cmap: str, title: str, name: str) -> None:
    """A parameter map whose colour bar ends at the robust range, with an arrow and a label where it clips."""
    rng = robust_range(values)
    im = ax.imshow(values, origin="lower", extent=_extent(rig), aspect="auto", cmap=_cmap(cmap), vmin=rng.vmin,
                   vmax=rng.vmax)
    _image_axes(ax, rig, title)
    fig.colorbar(im, ax=ax, label=rng.label(name), extend="max" if rng.above > 0 else "neither")


def _set_readout(fig: Figure, rig: RigConfig, readout: Callable[[int, int], str] | None) -> None:
    """Every image of the figure reads out its pixel with readout(row, col) (nothing when None)."""
    if readout is not None:
        for ax in fig.axes:
            if ax.images:
                ax.format_coord = _format_coord(rig, readout)


def _format_coord(rig: RigConfig, readout: Callable[[int, int], str]) -> Callable[[float, float], str]:
    """A matplotlib format_coord: the pixel under the pointer as readout() says it."""
    def fmt(x: float, y: float) -> str:
        at = pixel_of(rig, x, y)
        return readout(*at) if at is not None else ""
    return fmt


def _truth_rel(report: MethodReport, name: str) -> float | None:
    """Mean relative error of a parameter against truth over estimated pixels, or None."""
    value = report.truth_rel(name)
    return None if value is None else float(value)


def _by_time(reports: dict[str, MethodReport]) -> list[tuple[str, MethodReport]]:
    """The reports in order of run time."""
    return sorted(reports.items(), key=lambda kv: kv[1].wall_s["total"])


def draw_image_error(ax, reports: dict[str, MethodReport]) -> None:
    """Table 3's image error of each method against its run time."""
    drawn = [(name, r.wall_s["total"], r.image_error.mean) for name, r in _by_time(reports)
             if r.image_error is not None and r.image_error.mean is not None]
    for name, t, e in drawn:
        ax.plot([t], [e], "o", ms=8)
        ax.annotate(name, (t, e), textcoords="offset points", xytext=(6, 4), fontsize=9)
    if not drawn:
        ax.text(0.5, 0.5, "no image error:\nno usable pixel was re-rendered", transform=ax.transAxes, ha="center",
                va="center", color="0.4")
    ax.set_xlabel("run time (s)")
    ax.set_ylabel("mean |captured - re-rendered|\n(RGB sum, 0-255 scale)")
    ax.set_title("image error against run time", fontsize=10)
    t_max = max((r.wall_s["total"] for r in reports.values()), default=1.0)
    e_max = max((e for _, _, e in drawn), default=1.0)
    ax.set_xlim(-0.05 * t_max, 1.35 * t_max + 1e-3)
    ax.set_ylim(0, 1.25 * e_max + 1e-6)
    ax.grid(alpha=0.3)


def draw_parameter_errors(ax, reports: dict[str, MethodReport]) -> None:
    """Mean relative errors against truth per method (ordered by run time), grouped bars."""
    rows = _by_time(reports)
    names = ("rho_d", "rho_s", "sigma")
    x = np.arange(len(rows))
    drawn = False
    for k, p in enumerate(names):
        vals = [_truth_rel(r, p) for _, r in rows]
        heights = [100 * v if v is not None else 0.0 for v in vals]
        drawn |= any(v is not None for v in vals)
        ax.bar(x + (k - 1) * 0.26, heights, 0.26, label=p)
    ax.set_xticks(x, [f"{n}\n{r.wall_s['total']:.1f} s" for n, r in rows], fontsize=8)
    ax.set_xlabel("method (run time)")
    ax.set_ylabel("mean relative error against truth (%)")
    ax.set_title("parameter errors (simulated truth)", fontsize=10)
    ax.grid(alpha=0.3, axis="y")
    if drawn:
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no ground truth in this session", transform=ax.transAxes, ha="center", color="0.4")


def iteration_series(iterations: Sequence[dict]) -> tuple[np.ndarray, np.ndarray, str]:
    """(elapsed seconds, error, error label) from method III's per-iteration records, whatever their key names."""
    if not iterations:
        return np.zeros(0), np.zeros(0), "error"
    keys = [k for k, v in iterations[0].items() if isinstance(v, (int, float)) and not isinstance(v, bool)]
    err_key = next((k for k in keys if "error" in k.lower() or "objective" in k.lower()), None)
    time_key = next((k for k in keys if any(w in k.lower() for w in ("elapsed", "second", "time", "wall"))), None)
    err = np.array([float(it.get(err_key, math.nan)) if err_key else math.nan for it in iterations])
    t = np.array([float(it.get(time_key, math.nan)) if time_key else float(k) for k, it in enumerate(iterations)])
    return t, err, err_key or "error"


def draw_iterations(ax, curves: dict[str, Sequence[dict]]) -> None:
    """Error after each iteration against elapsed time, one curve per iterative method run."""
    label = "error"
    for name, its in curves.items():
        t, err, label = iteration_series(its)
        if len(err):
            ax.plot(t, err, "o-", ms=3, label=name)
            if np.isfinite(err).any():
                best = int(np.nanargmin(err))
                ax.plot([t[best]], [err[best]], "*", ms=12, color="k")
    ax.set_xlabel("elapsed time (s)")
    ax.set_ylabel(f"{label.replace('_', ' ')} after each iteration")
    ax.set_title("method III per iteration (* = kept)", fontsize=10)
    ax.grid(alpha=0.3)
    if any(len(v) for v in curves.values()):
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no iterative method\nhas run yet", transform=ax.transAxes, ha="center", va="center",
                color="0.4")


def draw_estimates(fig: Figure, reports: dict[str, MethodReport], live: Sequence[dict] = ()) -> None:
    """The iteration curve (live while method III runs), image error and parameter errors against run time."""
    a1, a2, a3 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [1, 1, 1.2]})
    curves = {n: r.extra["iterations"] for n, r in reports.items() if r.extra.get("iterations")}
    draw_iterations(a1, {"running": live} if live else curves)
    if reports:
        draw_image_error(a2, reports)
        draw_parameter_errors(a3, reports)
    else:
        for ax in (a2, a3):
            ax.set_axis_off()
            ax.text(0.5, 0.5, "no estimate yet", transform=ax.transAxes, ha="center", color="0.4")
    fig.tight_layout()
