"""Light-source selection (seed paper 2.3.2, Table 1, Fig. 8): the greedy coverage planner and its config.

Made precise (docs/planner.md):

* A point is diffuse-estimable when at least `min_diffuse` (1) chosen lamps see it as T_DIFF, and
  specular-estimable when at least `min_specular` (2) chosen lamps see it as T_BOTH (one observation per lamp,
  so they come from different lamps). NOT_VISIBLE (eq. 2 fails or shadowed) never counts, so a point lit by
  no candidate lamp is never covered.
* Picks alternate: even picks (1st, 3rd, ...) take the lamp with the largest marginal gain in
  diffuse-estimable points, odd picks the lamp with the largest marginal gain in specular-estimable points,
  among the lamps not chosen yet. Ties go to the larger gain of the other kind, then to the lower index.
* The threshold th is set from the specular measurability of all candidate lamps:
  th = max(1, ceil(stop_fraction * S_all)), S_all the number of points specular-estimable with every
  candidate. A specular pick needs a gain >= th; a diffuse pick needs a gain >= diffuse_min_gain (1: diffuse
  picks go on until the reachable diffuse coverage is complete).
* Look-ahead: no single lamp can make a point with no T_BOTH observation specular-estimable (it needs two),
  so at the start every specular gain is 0. When the best single specular gain is below th, the specular turn
  looks one lamp ahead: the pair of unchosen lamps with the largest joint gain G (from one matrix product);
  if G >= 2 th, the member of the pair with the larger single gain (then more T_BOTH observations still
  needed, then lower index) is picked, and its partner usually follows at the next specular turn.
* When the kind whose turn it is has no eligible lamp the turn passes to the other kind; selection stops
  when neither has one, or at max_lamps.
* Coverage is a fraction of `n_points`, the pixels that see the object (default: the N points observed).
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np

from estimation.core.config_table import EstimationConfigError, config_from_table
from estimation.core.observe import T_BOTH, T_DIFF
from estimation.planning.classify import ModelClassConfig
from estimation.planning.uncertainty import UncertaintyConfig

DIFFUSE, SPECULAR = "diffuse", "specular"
PLANNERS = ("paper", "uncertainty")
CLASSIFICATIONS = ("paper", "model")


@dataclass(frozen=True)
class PlannerConfig:
    """The [planner] section of configs/estimation.toml (with [planner.model] and [planner.uncertainty])."""

    method: str = "paper"             # "paper" (2.3.2 greedy coverage) or "uncertainty" (Lensch-style)
    classify: str = "paper"           # "paper" (eqs. 3, 4 angles) or "model" (specular below the noise)
    min_diffuse: int = 1              # T_DIFF observations a point needs for rho_d
    min_specular: int = 2             # T_BOTH observations (different lamps) a point needs for rho_s, sigma
    stop_fraction: float = 0.01       # th = max(1, ceil(stop_fraction * S_all))
    diffuse_min_gain: int = 1         # smallest diffuse gain (points) worth a lamp
    max_lamps: int = 0                # cap on the lamps chosen; 0 = none
    facing_deg: float = 30.0          # a point "faces the camera" when theta_v <= this (report only)
    model: ModelClassConfig = field(default_factory=ModelClassConfig)
    uncertainty: UncertaintyConfig = field(default_factory=UncertaintyConfig)

    def __post_init__(self) -> None:
        _check_fields("planner", self, _SPEC)
        _check_fields("planner.model", self.model, _MODEL_SPEC)
        _check_fields("planner.uncertainty", self.uncertainty, _UNC_SPEC)


@dataclass(frozen=True)
class Selection:
    """The greedy planner's picks and the coverage after each."""

    rows: np.ndarray        # [m] rows of the chosen lamps in the [P, N] class array, in pick order
    kinds: tuple[str, ...]  # [m] DIFFUSE or SPECULAR: the criterion that chose each pick
    gains: np.ndarray       # [m] marginal gain (points) of each pick in its criterion
    diffuse: np.ndarray     # [m + 1] diffuse-estimable points after 0..m picks
    specular: np.ndarray    # [m + 1] specular-estimable points after 0..m picks
    diffuse_all: int        # diffuse-estimable points with every candidate lamp
    specular_all: int       # specular-estimable points with every candidate lamp (S_all)
    threshold: int          # th, the smallest specular gain that earns a pick
    n_points: int           # coverage denominator: pixels that see the object


# ---------------------------------------------------------------- counting


def observation_counts(cls: np.ndarray, chosen: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """T_DIFF and T_BOTH observations per point [N] from the chosen rows (bool [P]) of cls [P, N]."""
    sub = cls[np.asarray(chosen, bool)]
    return (sub == T_DIFF).sum(axis=0), (sub == T_BOTH).sum(axis=0)


def estimable_counts(cls: np.ndarray, chosen: np.ndarray, min_diffuse: int, min_specular: int) -> tuple[int, int]:
    """Diffuse- and specular-estimable points with the chosen rows (2.3.2: >= 1 T_diff, >= 2 T_both)."""
    n_diff, n_both = observation_counts(cls, chosen)
    return int((n_diff >= min_diffuse).sum()), int((n_both >= min_specular).sum())


def marginal_gains(is_obs: np.ndarray, counts: np.ndarray, need: int) -> np.ndarray:
    """[P] points each lamp would make estimable: those one observation short that it observes."""
    short = counts == need - 1
    return np.count_nonzero(is_obs & short[None], axis=1)


def pair_gains(is_obs: np.ndarray, counts: np.ndarray, need: int) -> np.ndarray:
    """[P, P] points lamps p and q together would make estimable (p != q; the diagonal is -1)."""
    one = (is_obs & (counts == need - 1)[None]).astype(np.float32)
    two = (is_obs & (counts == need - 2)[None]).astype(np.float32)
    single = one.sum(axis=1)
    both = two @ two.T if need >= 2 else np.zeros((len(one), len(one)), np.float32)
    g = single[:, None] + single[None, :] - one @ one.T + both
    np.fill_diagonal(g, -1)
    return np.rint(g).astype(np.int64)


def progress(is_obs: np.ndarray, counts: np.ndarray, need: int) -> np.ndarray:
    """[P] observations each lamp adds to points that still need them (counts < need)."""
    return np.count_nonzero(is_obs & (counts < need)[None], axis=1)


def specular_pick(
    is_both: np.ndarray, n_both: np.ndarray, need: int, g_s: np.ndarray, g_d: np.ndarray, available: np.ndarray,
    th: int,
) -> int | None:
    """Row of the next specular pick (largest gain >= th, else the better half of the best pair >= 2 th) or None."""
    if int(g_s[available].max()) >= th:
        return best_lamp((g_s, g_d), available)
    pairs = pair_gains(is_both, n_both, need)
    pairs[~available] = -1
    pairs[:, ~available] = -1
    p, q = np.unravel_index(int(np.argmax(pairs)), pairs.shape)
    if pairs[p, q] < 2 * th:
        return None
    pair = np.zeros(len(available), bool)
    pair[[p, q]] = True
    return best_lamp((g_s, progress(is_both, n_both, need), g_d), pair)


def next_pick(
    kind: str, is_both: np.ndarray, n_both: np.ndarray, g_d: np.ndarray, g_s: np.ndarray, available: np.ndarray,
    cfg: PlannerConfig, th: int,
) -> int | None:
    """The row a pick of this kind takes (DIFFUSE: largest gain >= diffuse_min_gain; SPECULAR: specular_pick)."""
    if kind == SPECULAR:
        return specular_pick(is_both, n_both, cfg.min_specular, g_s, g_d, available, th)
    if int(g_d[available].max()) < max(1, cfg.diffuse_min_gain):
        return None
    return best_lamp((g_d, g_s), available)


def specular_threshold(specular_all: int, stop_fraction: float) -> int:
    """th = max(1, ceil(stop_fraction * S_all)): the specular gain below which selection stops (2.3.2)."""
    return max(1, math.ceil(stop_fraction * specular_all - 1e-9))


def best_lamp(keys: tuple[np.ndarray, ...], available: np.ndarray) -> int:
    """Available row with the largest keys[0], ties to the largest keys[1], ..., then to the lowest row."""
    rows = np.nonzero(available)[0]
    order = np.lexsort((rows, *(-k[rows] for k in reversed(keys))))
    return int(rows[order[0]])


# ---------------------------------------------------------------- the greedy rule


def greedy_select(
    cls: np.ndarray, cfg: PlannerConfig, n_points: int | None = None, initial: tuple[int, ...] = (),
    threshold: int | None = None,
) -> Selection:
    """The 2.3.2 selection on classes cls [P, N] (rows = candidate lamps), as the module docstring states.

    `initial` rows count as already chosen (the curves start from their coverage); `threshold` overrides th.
    """
    n_p, n = cls.shape
    n_points = n if n_points is None else int(n_points)
    if n_points < n:
        raise ValueError(f"n_points = {n_points} is less than the {n} observed points")
    is_diff, is_both = cls == T_DIFF, cls == T_BOTH
    diffuse_all, specular_all = estimable_counts(cls, np.ones(n_p, bool), cfg.min_diffuse, cfg.min_specular)
    th = specular_threshold(specular_all, cfg.stop_fraction) if threshold is None else int(threshold)
    chosen = np.zeros(n_p, bool)
    chosen[list(initial)] = True
    n_diff, n_both = observation_counts(cls, chosen)
    curve_d = [int((n_diff >= cfg.min_diffuse).sum())]
    curve_s = [int((n_both >= cfg.min_specular).sum())]
    rows: list[int] = []
    kinds: list[str] = []
    gains: list[int] = []
    limit = n_p if cfg.max_lamps <= 0 else min(n_p, len(initial) + cfg.max_lamps)
    while chosen.sum() < limit:
        g_d = marginal_gains(is_diff, n_diff, cfg.min_diffuse)
        g_s = marginal_gains(is_both, n_both, cfg.min_specular)
        turn = (DIFFUSE, SPECULAR) if len(rows) % 2 == 0 else (SPECULAR, DIFFUSE)
        row, kind = None, DIFFUSE
        for kind in turn:
            row = next_pick(kind, is_both, n_both, g_d, g_s, ~chosen, cfg, th)
            if row is not None:
                break
        if row is None:
            break
        gains.append(int(g_d[row] if kind == DIFFUSE else g_s[row]))
        chosen[row] = True
        n_diff = n_diff + is_diff[row]
        n_both = n_both + is_both[row]
        rows.append(row)
        kinds.append(kind)
        curve_d.append(int((n_diff >= cfg.min_diffuse).sum()))
        curve_s.append(int((n_both >= cfg.min_specular).sum()))
    return Selection(rows=np.asarray(rows, np.int64), kinds=tuple(kinds), gains=np.asarray(gains, np.int64),
                     diffuse=np.asarray(curve_d), specular=np.asarray(curve_s), diffuse_all=diffuse_all,
                     specular_all=specular_all, threshold=th, n_points=n_points)


def selection_of(cls: np.ndarray, rows: np.ndarray, cfg: PlannerConfig, n_points: int | None = None) -> Selection:
    """Coverage after each lamp of a given pick order (another planner's), as a Selection with kinds 'given'."""
    n_p, n = cls.shape
    rows = np.asarray(rows, np.int64)
    is_diff, is_both = (cls[rows] == T_DIFF), (cls[rows] == T_BOTH)
    zero = np.zeros((1, n), np.int64)
    n_diff = np.concatenate([zero, np.cumsum(is_diff, axis=0)])
    n_both = np.concatenate([zero, np.cumsum(is_both, axis=0)])
    diffuse_all, specular_all = estimable_counts(cls, np.ones(n_p, bool), cfg.min_diffuse, cfg.min_specular)
    curve_d = (n_diff >= cfg.min_diffuse).sum(axis=1)
    curve_s = (n_both >= cfg.min_specular).sum(axis=1)
    return Selection(rows=rows, kinds=("given",) * len(rows), gains=np.diff(curve_d) + np.diff(curve_s),
                     diffuse=curve_d, specular=curve_s, diffuse_all=diffuse_all, specular_all=specular_all,
                     threshold=specular_threshold(specular_all, cfg.stop_fraction),
                     n_points=n if n_points is None else int(n_points))


def extend_selection(cls: np.ndarray, sel: Selection, cfg: PlannerConfig) -> Selection:
    """The same rule continued past the stop with th = 1 until no lamp adds a point (Fig. 8's plateau)."""
    free = dataclasses.replace(cfg, diffuse_min_gain=1, max_lamps=0)
    return greedy_select(cls, free, sel.n_points, initial=tuple(int(r) for r in sel.rows), threshold=1)


# ---------------------------------------------------------------- the report (Table 1)


def lamps_for_full_diffuse(sel: Selection) -> int | None:
    """Picks after which diffuse coverage first equals its all-candidate maximum (Table 1's brackets); None if never."""
    reached = np.nonzero(sel.diffuse >= sel.diffuse_all)[0]
    return int(reached[0]) if len(reached) else None


def table1_row(sel: Selection) -> dict:
    """The Table 1 row: lamps selected, (lamps for full diffuse), coverage fractions with them and with all."""
    n = max(sel.n_points, 1)
    return {
        "n_selected": len(sel.rows),
        "lamps_for_full_diffuse": lamps_for_full_diffuse(sel),
        "diffuse_coverage": sel.diffuse[-1] / n,
        "diffuse_coverage_all60": sel.diffuse_all / n,
        "specular_coverage": sel.specular[-1] / n,
        "specular_coverage_all60": sel.specular_all / n,
    }


def coverage_of(cls: np.ndarray, rows: np.ndarray, cfg: PlannerConfig, n_points: int | None = None) -> dict:
    """Diffuse and specular coverage fractions of a given set of rows, and of all rows, under classes cls."""
    n = max(cls.shape[1] if n_points is None else int(n_points), 1)
    chosen = np.zeros(len(cls), bool)
    chosen[np.asarray(rows, np.int64)] = True
    d, s = estimable_counts(cls, chosen, cfg.min_diffuse, cfg.min_specular)
    d_all, s_all = estimable_counts(cls, np.ones(len(cls), bool), cfg.min_diffuse, cfg.min_specular)
    return {"diffuse_coverage": d / n, "specular_coverage": s / n,
            "diffuse_coverage_all60": d_all / n, "specular_coverage_all60": s_all / n}


def format_table1_row(row: dict) -> str:
    """'12(5)  100.0%  85.46%  92.23%' as in the paper's Table 1 (brackets '-' when never reached)."""
    full = "-" if row["lamps_for_full_diffuse"] is None else str(row["lamps_for_full_diffuse"])
    return (f"{row['n_selected']}({full})  {100 * row['diffuse_coverage']:.1f}%  "
            f"{100 * row['specular_coverage']:.2f}%  {100 * row['specular_coverage_all60']:.2f}%")


def no_diffuse_facing(cls: np.ndarray, cos_v: np.ndarray, facing_deg: float) -> dict:
    """Points facing the camera (theta_v <= facing_deg) with no T_DIFF observation from any candidate lamp."""
    facing = cos_v >= math.cos(math.radians(facing_deg))
    none = facing & ~(cls == T_DIFF).any(axis=0)
    n_f = int(facing.sum())
    return {"facing_deg": facing_deg, "facing_points": n_f, "points": int(none.sum()),
            "fraction": int(none.sum()) / n_f if n_f else 0.0,
            "all_points_without": int((~(cls == T_DIFF).any(axis=0)).sum())}


# ---------------------------------------------------------------- configuration


_SPEC = {
    # key: (type, predicate, expected)
    "method": (str, lambda v: v in PLANNERS, f"one of {', '.join(PLANNERS)}"),
    "classify": (str, lambda v: v in CLASSIFICATIONS, f"one of {', '.join(CLASSIFICATIONS)}"),
    "min_diffuse": (int, lambda v: v >= 1, "an integer >= 1"),
    "min_specular": (int, lambda v: v >= 1, "an integer >= 1"),
    "stop_fraction": (float, lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "diffuse_min_gain": (int, lambda v: v >= 1, "an integer >= 1"),
    "max_lamps": (int, lambda v: v >= 0, "an integer >= 0 (0 = no cap)"),
    "facing_deg": (float, lambda v: 0 < v < 90, "degrees in (0, 90)"),
}
_MODEL_SPEC = {
    "sigma_max": (float, lambda v: v > 0, "radians > 0"),
    "rho_s_max": (float, lambda v: v >= 0, "a number >= 0"),
    "rho_d": (float, lambda v: 0 < v <= 1, "a number in (0, 1]"),
    "noise_k": (float, lambda v: v > 0, "a number > 0"),
}
_UNC_SPEC = {
    "rho_d": (float, lambda v: v >= 0, "a number >= 0"),
    "rho_s": (float, lambda v: v > 0, "a number > 0 (the sigma derivative vanishes at rho_s = 0)"),
    "sigma": (float, lambda v: v > 0, "radians > 0"),
    "sd_rho_d": (float, lambda v: v > 0, "a number > 0"),
    "sd_rho_s": (float, lambda v: v > 0, "a number > 0"),
    "sd_sigma": (float, lambda v: v > 0, "a number > 0"),
    "stop_fraction": (float, lambda v: 0 <= v < 1, "a number in [0, 1)"),
    "max_lamps": (int, lambda v: v >= 0, "an integer >= 0 (0 = no cap)"),
}


def _value(key: str, value: object, kind: type, ok, expected: str) -> object:
    """A checked config value (ints accepted for floats), or EstimationConfigError naming the key."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    good = isinstance(value, kind) and not isinstance(value, bool)
    if good and kind is float:
        good = math.isfinite(value)
    if not good or not ok(value):
        raise EstimationConfigError(f"{key} = {value!r} is invalid; expected {expected}")
    return value


def _check_fields(prefix: str, obj: object, spec: dict) -> None:
    """Validate the fields of a config dataclass against its spec (EstimationConfigError naming the key)."""
    for key, (kind, ok, expected) in spec.items():
        _value(f"{prefix}.{key}", getattr(obj, key), kind, ok, expected)


def planner_config_from_dict(data: dict) -> PlannerConfig:
    """PlannerConfig from the parsed configs/estimation.toml; other sections are ignored, [planner] is checked."""
    return config_from_table(PlannerConfig, data.get("planner", {}), "planner", EstimationConfigError, finite=True)
