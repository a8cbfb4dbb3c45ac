"""Simulated sessions: render a built-in scene on the rig and record it as a session directory."""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.image_size import ImageSizeError, check_fits
from app.session.atomic import atomic_dir
from app.session.store import Session, SessionError
from estimation.core.rig import RigConfig
from sim.render import Renderer, RenderSettings
from sim.scenes import Scene, get_scene
from sim.sensor import expose, range_noise

# The range scan's noise stream: a spawn key of the session seed, apart from every capture's (seed, key) stream.
RANGE_NOISE_STREAM = 1


@dataclass(frozen=True)
class SimOptions:
    """How a simulated session is rendered and exposed."""

    spp: int = 16
    bounces: int = 3
    noise: str = "default"    # "none" (exact radiance, clipped) or "default" (the rig's sensor model)
    seed: int = 0
    range_noise: float = 0.0  # sd (m) of Gaussian range noise along each ray; 0 = exact ranges
    renderer: str = "refscan"  # "refscan" (sim/render.py) or "mitsuba" (sim/mitsuba/, the optional extra)

    def __post_init__(self) -> None:
        """Every option checked by the name of its command-line flag; 0 is a value, never "the default"."""
        _check_int("--spp", self.spp, 1, "indirect paths per pixel")
        _check_int("--bounces", self.bounces, 0, "reflections after the first; 0 = direct only")
        _check_int("--seed", self.seed, 0, "the random seed of renders and sensor noise")
        if self.noise not in ("none", "default"):
            raise ValueError(f"--noise must be 'none' or 'default', not {self.noise!r}")
        if (not isinstance(self.range_noise, (int, float)) or isinstance(self.range_noise, bool)
                or not math.isfinite(self.range_noise) or self.range_noise < 0):
            raise ValueError(f"--range-noise {self.range_noise!r} is invalid; expected metres >= 0 (0 = exact ranges)")
        if self.renderer not in RENDERERS:
            raise ValueError(f"--renderer must be one of {', '.join(RENDERERS)}, not {self.renderer!r}")

    def render_table(self) -> dict:
        """The session's [render] table: how its range and captures were simulated (a resume repeats it)."""
        return {"spp": self.spp, "bounces": self.bounces, "noise": self.noise, "range_noise": float(self.range_noise)}


# The forward renderers a simulated session can be made with.
RENDERERS = ("refscan", "mitsuba")


def make_renderer(scene: Scene, rig: RigConfig, renderer: str) -> Renderer:
    """refscan's path tracer, or Mitsuba 3's (MitsubaUnavailable, one line, when the extra is not installed)."""
    if renderer == "mitsuba":
        from sim.mitsuba.render import MitsubaRenderer  # lazy: Mitsuba is the optional extra refscan[mitsuba]

        return MitsubaRenderer(scene, rig)
    return Renderer(scene, rig)


# The largest seed a session records: session.toml stores it as a TOML (64-bit signed) integer.
MAX_SEED = 2**63 - 1


def _check_int(flag: str, value: object, minimum: int, meaning: str) -> None:
    """An integer option in minimum..MAX_SEED, or a one-line ValueError naming the flag."""
    if not isinstance(value, int) or isinstance(value, bool) or not minimum <= value <= MAX_SEED:
        raise ValueError(f"{flag} {value!r} is invalid; expected an integer >= {minimum} ({meaning})")


def capture_seeds(seed: int, lamp: int) -> tuple[int, int]:
    """Independent render and sensor seeds for one lamp's capture (deterministic in seed and lamp)."""
    a, b = np.random.SeedSequence([seed, lamp]).generate_state(2)
    return int(a), int(b)


def simulated_capture(renderer: Renderer, lamps: Sequence[int], options: SimOptions, key: int) -> np.ndarray:
    """One exposed texture image with `lamps` lit; `key` picks the noise stream (e.g. the lamp index)."""
    render_seed, noise_seed = capture_seeds(options.seed, key)
    rad = renderer.capture(lamps, RenderSettings(spp=options.spp, bounces=options.bounces, seed=render_seed))
    rng = None if options.noise == "none" else np.random.default_rng(noise_seed)
    return expose(rad, renderer.rig.sensor, rng)


def simulated_range(renderer: Renderer, options: SimOptions) -> np.ndarray:
    """The range scan [R, C] float32 with the options' range noise (deterministic in the seed)."""
    seq = np.random.SeedSequence(options.seed, spawn_key=(RANGE_NOISE_STREAM,))
    rng = np.random.default_rng(seq) if options.range_noise > 0 else None
    return range_noise(renderer.range_image(), options.range_noise, rng)


def parse_lamps(text: str, n_lamps: int) -> list[int]:
    """'all' or a comma list like '0,5,11' -> lamp indices, checked against the rig."""
    if text.strip().lower() == "all":
        return list(range(n_lamps))
    try:
        lamps = [int(t) for t in text.split(",") if t.strip()]
    except ValueError:
        raise ValueError(f"--lamps must be 'all' or comma-separated integers, not {text!r}") from None
    bad = [p for p in lamps if not 0 <= p < n_lamps]
    if bad or not lamps:
        raise ValueError(f"--lamps: {bad or text!r} not in 0..{n_lamps - 1}")
    return list(dict.fromkeys(lamps))


def simulate_session(out: str | Path, scene_name: str, lamps: Sequence[int], rig: RigConfig,
                     options: SimOptions, held_out: Sequence[int] = (),
                     progress: Callable[[int, int, int], None] | None = None, *, operator: str | None = None,
                     notes: str | None = None) -> Session:
    """Render range, truth and one capture per lamp of a built-in scene into a new session at `out`.

    The session is built in a hidden temp directory beside `out` and renamed to `out` when complete, so a failure
    (MemoryError included, raised as ImageSizeError) or an interrupt leaves `out` as it was, never half made.
    """
    out = Path(out)
    scene = get_scene(scene_name)
    check_fits(rig)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise SessionError(f"session {out}: a non-empty directory (or a file) already exists; choose another --out")
    try:
        with atomic_dir(out) as tmp:
            _render_session(tmp, scene, rig, options, lamps, held_out, progress, operator=operator, notes=notes)
    except MemoryError:
        raise ImageSizeError(f"simulating {rig.n_rows}x{rig.n_cols} ran out of memory; nothing was written to {out}:"
                             " choose a smaller --rows/--cols") from None
    return Session.open(out)


def _render_session(path: Path, scene: Scene, rig: RigConfig, options: SimOptions, lamps: Sequence[int],
                    held_out: Sequence[int], progress: Callable[[int, int, int], None] | None, *,
                    operator: str | None, notes: str | None) -> None:
    """The whole simulated session written into the (new, empty) directory `path`."""
    renderer = make_renderer(scene, rig, options.renderer)
    session = Session.create(path, rig, scene.name, scene=scene.name, seed=options.seed, operator=operator,
                             notes=notes, extra={"render": options.render_table()})
    session.write_range(simulated_range(renderer, options))
    session.write_truth(*renderer.truth())
    session.set_plan(list(lamps))
    if held_out:
        session.set_held_out(list(held_out))
    todo = list(lamps) + [p for p in held_out if p not in lamps]
    for k, lamp in enumerate(todo):
        img = simulated_capture(renderer, [lamp], options, lamp)
        session.write_capture(lamp, img, spp=options.spp, bounces=options.bounces, noise=options.noise,
                              renderer=options.renderer)
        session.log("capture", lamp=lamp)
        if progress:
            progress(k + 1, len(todo), lamp)
