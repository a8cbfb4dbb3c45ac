"""`refscan stress`: the stiff and extreme cases of DESIGN.md on small generated sessions, one line each.

Each case renders a small session (40 x 40 pixels, a few lamps) of a generated or built-in scene, damages it
where the case says so (clipped, NaN or inf pixels, holes and spikes in the range image), estimates it with
every registered method and checks: every surface pixel's parameters are finite, what could not be
estimated is flagged, the interreflection solvers say whether they converged, and the case's own figure.
A method that is not registered yet is skipped with a note, and picked up as soon as it is registered.
"""

from __future__ import annotations

import dataclasses
import math
import shutil
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh

from app.methods.method_report import MethodReport
from app.methods.pipeline import METHODS, EstimationConfig, estimate_session, with_variant
from app.methods.prepared import prepare
from app.session.store import Results, Session
from estimation.core.observe import T_BOTH
from estimation.core.rig import RigConfig
from estimation.core.states import (
    ESTIMATED,
    NO_SURFACE,
    NOTE_CLIPPED_EXCLUDED,
    NOTE_DIVERGED,
    NOTE_MISFIT,
    NOTE_SPECULAR_NOT_DETECTED,
    diffuse_state,
    overall_state,
    specular_state,
)
from sim.render import Renderer, RenderSettings
from sim.scenes import Scene, get_scene
from sim.sensor import expose

SIZE = 40
NOTE_FLAGS = np.uint32(NOTE_MISFIT | NOTE_DIVERGED)   # the notes that mark a value the model cannot vouch for
NEGATIVE_TOL = 1e-9        # rho below -this counts as negative (round-off of a subtraction is not)
INTERREFLECTION_METHODS = ("radiosity", "photon")
ALL_METHODS = ("local", "radiosity", "photon")


@dataclass(frozen=True)
class Case:
    """One stress case: how to make its session and how to judge the estimates (pass, figure)."""

    name: str
    build: Callable[[Path], Session]
    judge: Callable[[Session, dict[str, Results]], tuple[bool, str]]
    as_cli: bool = False     # estimate as `refscan estimate` does (with the savings samples), not savings=False


@dataclass(frozen=True)
class CaseResult:
    """The outcome of one case."""

    name: str
    passed: bool
    figure: str
    problems: tuple[str, ...]
    notes: tuple[str, ...]
    seconds: float

    def line(self) -> str:
        """The one line `refscan stress` prints."""
        text = f"{'PASS' if self.passed else 'FAIL'}  {self.name:<44} {self.figure}"
        extra = list(self.problems) + list(self.notes)
        return text + (f"  [{'; '.join(extra)}]" if extra else "") + f"  ({self.seconds:.1f} s)"


# ---------------------------------------------------------------- scenes and sessions


def uniform(rho_d: tuple, rho_s: tuple, sigma: float) -> Callable:
    """A material with the same reflectance everywhere."""
    def material(prim: np.ndarray, bary: np.ndarray, points: np.ndarray):
        n = len(prim)
        return np.tile(np.asarray(rho_d, float), (n, 1)), np.tile(np.asarray(rho_s, float), (n, 1)), np.full(n, sigma)
    return material


def sphere(rho_d: tuple = (0.7, 0.45, 0.3), rho_s: tuple = (0.25,) * 3, sigma: float = 0.12) -> Scene:
    """The built-in analytic sphere with another uniform material."""
    return dataclasses.replace(get_scene("sphere"), material=uniform(rho_d, rho_s, sigma))


def vgroove(albedo: float) -> Scene:
    """The built-in deep V groove with both V faces at the given (grey) albedo."""
    base = get_scene("vgroove")

    def material(prim: np.ndarray, bary: np.ndarray, points: np.ndarray):
        d, s, g = base.material(prim, bary, points)
        return np.where(np.isclose(d, 0.95), albedo, d), s, g
    return dataclasses.replace(base, material=material, description=f"vgroove, V faces albedo {albedo}")


def cone() -> Scene:
    """A 45-degree cone (exact surface of revolution): every normal tilts 45 degrees up, far from every mirror."""
    z0, h, r = 0.06, 0.12, 0.12
    mesh = trimesh.creation.cone(radius=r, height=h, sections=128)
    mesh.apply_translation([0, 0, z0])
    return Scene(name="cone", description="45-degree cone", mesh=mesh, sphere=None, smooth_normals=False,
                 convex=True, material=uniform((0.6, 0.5, 0.4), (0.3,) * 3, 0.1),
                 revolution=(lambda z: r * (1 - (np.asarray(z) - z0) / h), z0 + 1e-3, z0 + h - 1e-3))


def render_session(out: Path, scene: Scene, lamps: list[int], spp: int = 1, bounces: int = 0,
                   seed: int = 0, rows: int = SIZE, cols: int = SIZE) -> Session:
    """A simulated session of a generated scene (range, truth, one capture per lamp with sensor noise)."""
    rig = RigConfig(n_rows=rows, n_cols=cols)
    session = Session.create(out, rig, scene.name, scene=scene.name, seed=seed)
    renderer = Renderer(scene, rig)
    session.write_range(renderer.range_image().astype(np.float32))
    session.write_truth(*renderer.truth())
    session.set_plan(lamps)
    for lamp in lamps:
        rad = renderer.capture([lamp], RenderSettings(spp=spp, bounces=bounces, seed=seed + lamp))
        session.write_capture(lamp, expose(rad, rig.sensor, np.random.default_rng([seed, lamp])))
    return session


def damage_captures(session: Session, fn: Callable[[np.ndarray, np.random.Generator, np.ndarray], np.ndarray]
                    ) -> None:
    """Rewrite every capture as fn(image, rng, surface mask)."""
    surface = np.isfinite(session.read_range())
    for k, lamp in enumerate(session.captured_lamps()):
        img = session.read_capture(lamp)
        session.write_capture(lamp, fn(img.copy(), np.random.default_rng(100 + k), surface))


def clip_some(fraction: float) -> Callable:
    """Set `fraction` of the surface pixels of an image to the sensor's saturation value."""
    def fn(img: np.ndarray, rng: np.random.Generator, surface: np.ndarray) -> np.ndarray:
        i, j = np.nonzero(surface)
        pick = rng.random(len(i)) < fraction
        img[i[pick], j[pick]] = RigConfig().sensor.saturation
        return img
    return fn


def nan_inf(img: np.ndarray, rng: np.random.Generator, surface: np.ndarray) -> np.ndarray:
    """3% of the surface pixels NaN, 2% +inf or -inf (in one channel or all)."""
    i, j = np.nonzero(surface)
    u = rng.random(len(i))
    img[i[u < 0.03], j[u < 0.03]] = np.nan
    inf = (u >= 0.03) & (u < 0.05)
    img[i[inf], j[inf], rng.integers(0, 3, int(inf.sum()))] = np.where(rng.random(int(inf.sum())) < 0.5,
                                                                        np.inf, -np.inf)
    return img


def holes_and_spikes(session: Session) -> tuple[np.ndarray, np.ndarray]:
    """Cut a hole block and scattered holes into range.exr and raise scattered spikes; returns both masks."""
    r = session.read_range().astype(np.float64)
    rng = np.random.default_rng(7)
    surface = np.isfinite(r)
    holes = np.zeros_like(surface)
    holes[18:22, 8:12] = True
    holes |= surface & (rng.random(r.shape) < 0.02)
    holes &= surface
    spikes = surface & ~holes & (rng.random(r.shape) < 0.01)
    r[holes] = np.nan
    r[spikes] += 0.03
    session.write_range(r.astype(np.float32))
    return holes, spikes


def saturate_all(img: np.ndarray, rng: np.random.Generator, surface: np.ndarray) -> np.ndarray:
    """Every surface pixel at the sensor's saturation value (an exposure far too long)."""
    img[surface] = RigConfig().sensor.saturation
    return img


def keep_one_pixel(session: Session) -> None:
    """Cut range.exr down to one surface pixel (the middle one): an object one pixel large."""
    r = session.read_range()
    surface = np.argwhere(np.isfinite(r))
    i, j = surface[len(surface) // 2]
    one = np.full_like(r, np.nan)
    one[i, j] = r[i, j]
    session.write_range(one)


# ---------------------------------------------------------------- judging


def surface_pixels(res: Results) -> np.ndarray:
    """[R, C] pixels the method treats as surface."""
    return overall_state(res.flags) != NO_SURFACE


def finite_problems(name: str, res: Results) -> list[str]:
    """Non-finite parameters at surface pixels, or a negative rho / non-positive sigma."""
    s = surface_pixels(res)
    out = []
    for k in ("rho_d", "rho_s", "sigma"):
        v = np.asarray(res.params[k])[s]
        if not np.isfinite(v).all():
            out.append(f"{name}: {int((~np.isfinite(v)).sum())} non-finite {k} values")
        elif k != "sigma" and (v < -NEGATIVE_TOL).any():
            out.append(f"{name}: {int((v < -NEGATIVE_TOL).sum())} negative {k} values (min {float(v.min()):.3g})")
        elif k == "sigma" and (v <= 0).any():
            out.append(f"{name}: sigma <= 0")
    return out


def convergence(report: dict) -> list[bool] | None:
    """Every boolean 'converged' in a report (nested), or None when it says nothing."""
    found: list[bool] = []

    def walk(x: object) -> None:
        if isinstance(x, dict):
            for k, v in x.items():
                if k == "converged" and isinstance(v, bool):
                    found.append(v)
                walk(v)
        elif isinstance(x, list):
            for v in x:
                walk(v)
    walk(report)
    return found or None


def solver_problems(name: str, res: Results) -> tuple[list[str], list[str]]:
    """An interreflection method must say whether its solver converged (or that it skipped the solve)."""
    if name not in INTERREFLECTION_METHODS:
        return [], []
    own = MethodReport.from_json(res.report).extra       # the method's own fields say it (the common ones cannot)
    said = convergence(own)
    if own.get("interreflection_skipped"):
        return [], [f"{name}: interreflection skipped"]
    if said is not None:
        return [], [f"{name}: solver {'converged' if all(said) else 'did NOT converge (says so)'}"]
    curve = iteration_statement(own)
    if curve is not None:
        return [], [f"{name}: {curve}"]
    return [f"{name}: the report does not say whether its solver converged"], []


def iteration_statement(report: dict) -> str | None:
    """What an iterative method's error curve (report 'iterations', each with 'error') says, or None."""
    its = report.get("iterations")
    if not isinstance(its, list) or not its or not all(isinstance(i, dict) and "error" in i for i in its):
        return None
    err = [float(i["error"]) for i in its]
    best = int(np.argmin(err))
    settled = abs(err[-1] - err[best]) <= 0.01 * max(err[best], 1e-300)
    return (f"{len(err) - 1} iterations, error {err[0]:.4g} -> {err[best]:.4g} (best at {best}); "
            f"{'settled' if settled else 'did NOT settle (says so: best iterate kept)'}")


def rel_error(est: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> float | None:
    """Mean relative error of RGB sums over mask (None when empty)."""
    if not mask.any():
        return None
    e, t = np.asarray(est)[mask].sum(-1), np.asarray(truth)[mask].sum(-1)
    return float(np.mean(np.abs(e - t) / np.maximum(t, 1e-6)))


def method_one(results: dict[str, Results]) -> dict[str, Results]:
    """Method I's results under each variant run (the figures are judged on these; all methods stay finite)."""
    return {k: v for k, v in results.items() if k.startswith("local")}


def per_variant(judge: Callable[[Session, Results], tuple[bool, str]]
                ) -> Callable[[Session, dict[str, Results]], tuple[bool, str]]:
    """Judge each of method I's variants; the case passes when all do, the figure lists each."""
    def run(session: Session, results: dict[str, Results]) -> tuple[bool, str]:
        outs = {k: judge(session, r) for k, r in method_one(results).items()}
        return all(ok for ok, _ in outs.values()), "; ".join(f"{k}: {fig}" for k, (_, fig) in outs.items())
    return run


def _pct(x: float | None) -> str:
    return "-" if x is None else f"{100 * x:.1f}%"


def judge_grazing(session: Session, res: Results) -> tuple[bool, str]:
    """Grazing view and light: rho_d where theta_v > 70 deg is estimated within 10% or flagged for the fill."""
    prep = prepare(session)
    cos_v = np.full(prep.surface.size, np.nan)
    cos_v[prep.obs.pixels] = prep.obs.cos_v
    cos_v = cos_v.reshape(prep.surface.shape)
    grazing = np.isfinite(cos_v) & (cos_v < math.cos(math.radians(70)))
    est = grazing & (diffuse_state(res.flags) == ESTIMATED)
    err = rel_error(res.params["rho_d"], session.read_truth()[0], est)
    min_cos = float(np.nanmin(np.where(prep.obs.visible, prep.obs.cos_d, np.nan)))
    return err is None or err < 0.10, (
        f"theta_v > 70 deg at {int(grazing.sum())} px (min cos_v {float(np.nanmin(cos_v)):.3f}), "
        f"{int(est.sum())} estimated, rho_d error {_pct(err)}; smallest lit cos(theta_d) {min_cos:.3f}")


def judge_sigma(session: Session, res: Results) -> tuple[bool, str]:
    """Extreme roughness: sigma inside its search range; rho_d within 5% where diffuse and lobe are both settled.

    The figure also gives rho_d's error where only the diffuse state is 'estimated' (no lobe measured there).
    """
    truth = session.read_truth()
    d_est = diffuse_state(res.flags) == ESTIMATED
    s_est = specular_state(res.flags) == ESTIMATED
    lobe = s_est & (np.asarray(res.params["rho_s"]).max(-1) > 0)
    err = rel_error(res.params["rho_d"], truth[0], d_est & s_est)
    err_d = rel_error(res.params["rho_d"], truth[0], d_est & ~s_est)
    sig = np.asarray(res.params["sigma"])[lobe]
    true_sigma = float(np.nanmax(truth[2]))
    sig_err = float(np.median(np.abs(sig - true_sigma) / true_sigma)) if sig.size else None
    ok = (err is None or err < 0.05) and bool(np.all((sig > 0) & (sig <= 1.2)))
    return ok, (f"rho_d error {_pct(err)} ({int((d_est & s_est).sum())} px with both settled; "
                f"{_pct(err_d)} at {int((d_est & ~s_est).sum())} diffuse-only px); lobe at {int(lobe.sum())} px, "
                f"median sigma error {_pct(sig_err)}")


def judge_no_lobe(session: Session, res: Results) -> tuple[bool, str]:
    """rho_s = 0: no lobe invented (mean estimated rho_s < 0.02), rho_d within 3%."""
    truth = session.read_truth()
    s_est = specular_state(res.flags) == ESTIMATED
    mean_rs = float(np.asarray(res.params["rho_s"])[s_est].mean()) if s_est.any() else 0.0
    err = rel_error(res.params["rho_d"], truth[0], diffuse_state(res.flags) == ESTIMATED)
    return (err is None or err < 0.03) and mean_rs < 0.02, (
        f"mean estimated rho_s {mean_rs:.4f} over {int(s_est.sum())} px; rho_d error {_pct(err)}")


def judge_concavity(session: Session, results: dict[str, Results]) -> tuple[bool, str]:
    """Deep concavity: each method's rho_d bias on the V faces; an estimated albedo above 1 must be flagged."""
    truth = session.read_truth()
    v_faces = np.isfinite(truth[0]).all(-1) & (np.abs(truth[0].mean(-1) - 0.5) > 0.01)
    parts, ok = [], True
    for name, res in results.items():
        est = v_faces & (diffuse_state(res.flags) == ESTIMATED)
        over = est & (np.asarray(res.params["rho_d"]).max(-1) > 1.05)
        unflagged = int((over & ((res.flags & NOTE_FLAGS) == 0)).sum())
        ok &= unflagged == 0
        e = np.asarray(res.params["rho_d"])[est].mean(-1) - truth[0][est].mean(-1)
        parts.append((f"{name} rho_d bias {float(e.mean()):+.3f} ({int(est.sum())} px, {int(over.sum())} above 1, "
                      f"{unflagged} of them unflagged)") if est.any() else f"{name}: none estimated")
    return ok, "; ".join(parts)


def judge_equal_theta(session: Session, res: Results) -> tuple[bool, str]:
    """Two T_both observations with theta_r < 0.1 deg apart: no lobe is claimed from the singular pair."""
    prep = prepare(session)
    both = (prep.obs.cls == T_BOTH).all(axis=0)
    dth = np.degrees(np.abs(prep.obs.theta_r[0] - prep.obs.theta_r[1]))[both]
    s_est = (specular_state(res.flags) == ESTIMATED) & ((res.flags & NOTE_SPECULAR_NOT_DETECTED) == 0)
    share = float(s_est.sum() / max(1, surface_pixels(res).sum()))
    med = float(np.median(dth)) if dth.size else float("nan")
    return bool(dth.size) and med < 0.1 and share < 0.01, (
        f"{int(both.sum())} points with both T_both, median |dtheta_r| {med:.2e} deg; lobe claimed at "
        f"{_pct(share)} of the surface")


def judge_clipped(session: Session, res: Results) -> tuple[bool, str]:
    """5% clipped: the points with a clipped visible observation are flagged, rho_d within 5% elsewhere."""
    prep = prepare(session)
    sat = session.rig.sensor.saturation * (1 - 1e-6)
    clipped = ((np.nan_to_num(prep.images) >= sat).any(-1) & prep.obs.visible).any(axis=0)
    flagged = (res.flags.reshape(-1)[prep.obs.pixels] & NOTE_CLIPPED_EXCLUDED) != 0
    share = float(flagged[clipped].mean()) if clipped.any() else 1.0
    err = rel_error(res.params["rho_d"], session.read_truth()[0], diffuse_state(res.flags) == ESTIMATED)
    return share > 0.99 and (err is None or err < 0.05), (
        f"{int(clipped.sum())} points with a clipped observation, {_pct(share)} flagged; rho_d error {_pct(err)}")


def judge_nan_inf(session: Session, res: Results) -> tuple[bool, str]:
    """NaN and inf pixels: outputs finite, rho_d within 5% on estimated pixels."""
    err = rel_error(res.params["rho_d"], session.read_truth()[0], diffuse_state(res.flags) == ESTIMATED)
    share = float((diffuse_state(res.flags) == ESTIMATED).sum() / max(1, surface_pixels(res).sum()))
    return err is None or err < 0.05, f"rho_d error {_pct(err)} on {_pct(share)} estimated"


def judge_range(masks: dict[str, np.ndarray]) -> Callable[[Session, Results], tuple[bool, str]]:
    """Holes are no surface, spikes are never estimated from their own (wrong) geometry."""
    def judge(session: Session, res: Results) -> tuple[bool, str]:
        holes, spikes = masks["holes"], masks["spikes"]
        hole_ok = bool((overall_state(res.flags)[holes] == NO_SURFACE).all())
        spike_est = int((diffuse_state(res.flags)[spikes] == ESTIMATED).sum())
        return hole_ok and spike_est == 0, (f"{int(holes.sum())} hole px all no-surface: {hole_ok}; "
                                            f"{int(spikes.sum())} spikes, {spike_est} estimated")
    return judge


def judge_single(session: Session, res: Results) -> tuple[bool, str]:
    """One lamp: no lobe from one observation per point; what is estimated is within 5%."""
    s_lobe = (specular_state(res.flags) == ESTIMATED) & (np.asarray(res.params["rho_s"]).max(-1) > 0)
    d_est = diffuse_state(res.flags) == ESTIMATED
    err = rel_error(res.params["rho_d"], session.read_truth()[0], d_est)
    n = max(1, surface_pixels(res).sum())
    return int(s_lobe.sum()) == 0 and (err is None or err < 0.05), (
        f"rho_d estimated at {_pct(d_est.sum() / n)} (error {_pct(err)}); lobes estimated at {int(s_lobe.sum())} px")


def judge_unmeasurable(session: Session, results: dict[str, Results]) -> tuple[bool, str]:
    """No pixel specular-measurable: the specular fit is left out and no pixel claims an estimated lobe."""
    prep = prepare(session)
    measurable = int(prep.analysis.specular_measurable(min_tboth=1, use_signal=True).sum())
    skipped = all(any(e.stage.startswith("specular fit") for e in MethodReport.from_json(r.report).skipped)
                  for r in method_one(results).values())
    est = {n: int((specular_state(r.flags) == ESTIMATED).sum()) for n, r in results.items()}
    return measurable == 0 and skipped and not any(est.values()), (
        f"{measurable} measurable points; specular fit skipped: {skipped}; specular estimated px {est}")


def judge_degenerate(session: Session, results: dict[str, Results]) -> tuple[bool, str]:
    """Every method ends with results; what cannot be estimated is flagged (finite values are checked for all)."""
    missing = [m for m in ALL_METHODS if m in METHODS and not any(k.startswith(m) for k in results)]
    shares = {k: float((overall_state(r.flags) == ESTIMATED).sum() / max(1, surface_pixels(r).sum()))
              for k, r in results.items()}
    n = int(max(surface_pixels(r).sum() for r in results.values()))
    return not missing, (f"{session.rig.n_rows}x{session.rig.n_cols}, {n} surface px; estimated "
                         + ", ".join(f"{k} {_pct(v)}" for k, v in shares.items())
                         + (f"; no results from {', '.join(missing)}" if missing else ""))


def judge_saturated(session: Session, results: dict[str, Results]) -> tuple[bool, str]:
    """Every capture saturated: results from every method, and no pixel claims an estimate from clipped data."""
    ok, figure = judge_degenerate(session, results)
    claimed = {k: int((diffuse_state(r.flags) == ESTIMATED).sum()) for k, r in results.items()}
    return ok and not any(claimed.values()), f"{figure}; rho_d estimated px {claimed}"


def cases() -> tuple[Case, ...]:
    """The stress suite, in the order printed."""
    ring = [0, 11, 24, 29, 35, 48, 59]
    spread = [5, 17, 29, 41, 53, 18, 30, 26, 33]
    masks: dict[str, np.ndarray] = {}

    def range_build(out: Path) -> Session:
        s = render_session(out, sphere(), spread)
        masks["holes"], masks["spikes"] = holes_and_spikes(s)
        return s

    def one_pixel(out: Path) -> Session:
        s = render_session(out, sphere(), spread)
        keep_one_pixel(s)
        return s

    def damaged(fn: Callable) -> Callable[[Path], Session]:
        def build(out: Path) -> Session:
            s = render_session(out, sphere(), spread)
            damage_captures(s, fn)
            return s
        return build

    return (
        Case("grazing view and light", lambda o: render_session(o, sphere(), ring, rows=3 * SIZE),
             per_variant(judge_grazing)),
        Case("sigma 0.005 rad", lambda o: render_session(o, sphere(sigma=0.005), spread), per_variant(judge_sigma)),
        Case("sigma 0.8 rad", lambda o: render_session(o, sphere(sigma=0.8), spread), per_variant(judge_sigma)),
        Case("rho_s = 0", lambda o: render_session(o, sphere(rho_s=(0.0,) * 3), spread), per_variant(judge_no_lobe)),
        Case("rho_d 0.02 in a deep concavity (vgroove)",
             lambda o: render_session(o, vgroove(0.02), spread, spp=8, bounces=2, rows=3 * SIZE,
                                      cols=3 * SIZE // 2), judge_concavity),
        Case("rho_d 0.95 in a deep concavity (vgroove)",
             lambda o: render_session(o, vgroove(0.95), spread, spp=8, bounces=2, rows=3 * SIZE,
                                      cols=3 * SIZE // 2), judge_concavity),
        Case("two T_both with theta_r < 0.1 deg apart", lambda o: render_session(o, sphere(), [29, 30]),
             per_variant(judge_equal_theta)),
        Case("5% of pixels clipped", damaged(clip_some(0.05)), per_variant(judge_clipped)),
        Case("NaN and inf pixels", damaged(nan_inf), per_variant(judge_nan_inf)),
        Case("range image with holes and spikes", range_build, per_variant(judge_range(masks))),
        Case("a single captured lamp", lambda o: render_session(o, sphere(), [29]), per_variant(judge_single)),
        Case("no pixel specular-measurable (45-deg cone)", lambda o: render_session(o, cone(), spread),
             judge_unmeasurable),
        Case("every capture saturated", damaged(saturate_all), judge_saturated, as_cli=True),
        Case("a single surface pixel", one_pixel, judge_degenerate, as_cli=True),
        Case("a 2x3 session (the smallest rig)", lambda o: render_session(o, sphere(), spread, rows=2, cols=3),
             judge_degenerate, as_cli=True),
        Case("an 8x8 session", lambda o: render_session(o, sphere(), spread, rows=8, cols=8), judge_degenerate,
             as_cli=True),
    )


def run_case(case: Case, root: Path, cfg: EstimationConfig) -> CaseResult:
    """Build, estimate with every registered method (method I in both variants) and judge one case.

    A crash counts as the case's failure and is reported on its line.
    """
    t0 = time.perf_counter()
    methods = [m for m in METHODS]
    notes = [f"{m}: not registered yet, skipped" for m in ALL_METHODS if m not in METHODS]
    problems: list[str] = []
    other = "robust" if cfg.local.variant == "paper" else "paper"
    try:
        folder = root / "".join(c if c.isalnum() else "_" for c in case.name)
        session = case.build(folder)
        twin = Session.open(shutil.copytree(session.path, folder.with_name(folder.name + "-" + other)))
        estimate_session(session, methods, cfg, savings=case.as_cli)
        estimate_session(twin, ["local"], with_variant(cfg, other), savings=case.as_cli)
        results = {f"local ({cfg.local.variant})": session.read_results("local"),
                   **{m: session.read_results(m) for m in methods if m != "local"},
                   f"local ({other})": twin.read_results("local")}
        for name, res in results.items():
            problems += finite_problems(name, res)
            p, n = solver_problems(name, res)
            problems += p
            notes += n
        ok, figure = case.judge(session, results)
    except Exception as e:  # a crash is this case's failure, reported on its line
        ok, figure = False, f"crashed: {type(e).__name__}: {str(e).splitlines()[0] if str(e) else ''}"
    return CaseResult(case.name, ok and not problems, figure, tuple(problems), tuple(notes),
                      time.perf_counter() - t0)


def run_stress(cfg: EstimationConfig, names: list[str] | None = None,
               on_result: Callable[[CaseResult], None] | None = None) -> list[CaseResult]:
    """Run the suite (or the named cases) in a temporary directory."""
    out = []
    with tempfile.TemporaryDirectory(prefix="refscan-stress-") as tmp:
        for case in cases():
            if names and case.name not in names:
                continue
            r = run_case(case, Path(tmp), cfg)
            out.append(r)
            if on_result:
                on_result(r)
    return out
