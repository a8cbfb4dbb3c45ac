"""A method's report: the fields every method shares, typed, and its own fields; report.json as to_json() gives it.

The JSON keys of results/<method>/report.json are an interface (docs/session-format.md, docs/report.md): to_json
gives exactly the dict the pipeline has always written (same keys, order and values): the common fields, then the
method's own (`extra`), then image_error and truth_error. from_json reads a recorded report.json back; fields an
older session lacks take their defaults, and a field of the wrong shape is a one-line ReportError.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

PARAMETERS = ("rho_d", "rho_s", "sigma")
CHANNELS = ("R", "G", "B")
COVERAGE_STATES = ("estimated", "window_filled", "column_interpolated", "not_estimable")
# The common keys in the order report.json has them; the method's own fields go before image_error.
COMMON_KEYS = ("method", "session", "size", "lamps", "wall_s", "shadow_rays", "pruned", "full_path",
               "dropped_lamps", "skipped", "coverage", "diffuse_coverage", "specular_coverage")
ERROR_KEYS = ("image_error", "truth_error", "floors")


class ReportError(ValueError):
    """A report.json that is not a method report; the message says where and what, in one line."""


# ---------------------------------------------------------------- checking recorded values


def _kind(value: object) -> str:
    """The JSON name of a value's type, for error messages."""
    if value is None:
        return "null"
    if isinstance(value, bool):
        return "a boolean"
    if isinstance(value, (int, float)):
        return "a number"
    if isinstance(value, str):
        return "a string"
    if isinstance(value, list):
        return "an array"
    if isinstance(value, dict):
        return "an object"
    return type(value).__name__


def _is_number(value: object) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _number(where: str, value: object, optional: bool = True) -> float | int | None:
    """A number (or null where optional), as recorded."""
    if (value is None and optional) or _is_number(value):
        return value
    raise ReportError(f"{where}: expected a number{' or null' if optional else ''}, got {_kind(value)}")


def _integer(where: str, value: object, optional: bool = False) -> int | None:
    if (value is None and optional) or (isinstance(value, int) and not isinstance(value, bool)):
        return value
    raise ReportError(f"{where}: expected an integer{' or null' if optional else ''}, got {_kind(value)}")


def _object(where: str, value: object) -> Mapping:
    if not isinstance(value, Mapping):
        raise ReportError(f"{where}: expected an object, got {_kind(value)}")
    return value


def _string(where: str, value: object, optional: bool = False) -> str | None:
    if (value is None and optional) or isinstance(value, str):
        return value
    raise ReportError(f"{where}: expected a string{' or null' if optional else ''}, got {_kind(value)}")


def _integers(where: str, value: object) -> tuple[int, ...]:
    if not isinstance(value, (list, tuple)):
        raise ReportError(f"{where}: expected an array of integers, got {_kind(value)}")
    return tuple(_integer(f"{where}[{i}]", v) for i, v in enumerate(value))


def _get(data: Mapping, where: str, key: str) -> object:
    if key not in data:
        raise ReportError(f"{where + ': ' if where else ''}'{key}' is missing")
    return data[key]


# ---------------------------------------------------------------- the parts


@dataclass(frozen=True)
class LampImageError:
    """One capture's image error (Table 3's scale): mean and variance of the RGB-summed difference, its 255."""

    mean: float
    variance: float
    scale_255: float

    def to_json(self) -> dict:
        """The per_lamp entry of report.json."""
        return {"mean": self.mean, "variance": self.variance, "scale_255": self.scale_255}

    @classmethod
    def from_json(cls, data: object, where: str = "per_lamp") -> LampImageError:
        """A recorded per_lamp entry."""
        d = _object(where, data)
        return cls(*(_number(f"{where}.{k}", _get(d, where, k)) for k in ("mean", "variance", "scale_255")))


@dataclass(frozen=True)
class ImageError:
    """The paper's Table 3 for one method: mean, variance (0-255 scale) and relative RMSE, and per capture."""

    mean: float | None
    variance: float | None
    relative_rmse: float | None
    per_lamp: tuple[LampImageError | None, ...] = ()     # None: the capture had no usable pixel

    def to_json(self) -> dict:
        """report.json's image_error."""
        return {"mean": self.mean, "variance": self.variance, "relative_rmse": self.relative_rmse,
                "per_lamp": [None if e is None else e.to_json() for e in self.per_lamp]}

    @classmethod
    def from_json(cls, data: object, where: str = "image_error") -> ImageError:
        """A recorded (or estimation.core.metrics.image_error's) image error; per_lamp may be absent."""
        d = _object(where, data)
        per = d.get("per_lamp", [])
        if not isinstance(per, list):
            raise ReportError(f"{where}.per_lamp: expected an array, got {_kind(per)}")
        return cls(*(_number(f"{where}.{k}", d.get(k)) for k in ("mean", "variance", "relative_rmse")),
                   tuple(None if e is None else LampImageError.from_json(e, f"{where}.per_lamp[{i}]")
                         for i, e in enumerate(per)))


@dataclass(frozen=True)
class ParameterError:
    """Error of one parameter against truth over a mask: RMSE, mean absolute, mean relative, count, per channel."""

    rmse: float | None
    mean_abs: float | None
    mean_rel: float | None      # over truths above the floor; None when there are none
    n: int
    channels: tuple[ParameterError, ...] = ()     # R, G, B for rho_d and rho_s; none for sigma

    def to_json(self) -> dict:
        """One parameter's entry of truth_error."""
        out: dict = {"rmse": self.rmse, "mean_abs": self.mean_abs, "mean_rel": self.mean_rel, "n": self.n}
        out.update({c: e.to_json() for c, e in zip(CHANNELS, self.channels, strict=False)})
        return out

    @classmethod
    def from_json(cls, data: object, where: str) -> ParameterError:
        """A recorded parameter error (R, G, B all present or all absent)."""
        d = _object(where, data)
        present = [c for c in CHANNELS if c in d]
        if present and len(present) != len(CHANNELS):
            raise ReportError(f"{where}: has channels {', '.join(present)} but not all of R, G, B")
        return cls(*(_number(f"{where}.{k}", d.get(k)) for k in ("rmse", "mean_abs", "mean_rel")),
                   _integer(f"{where}.n", d.get("n", 0)),
                   tuple(cls.from_json(d[c], f"{where}.{c}") for c in present))


@dataclass(frozen=True)
class ParameterErrors:
    """rho_d, rho_s and sigma against truth over one set of pixels."""

    rho_d: ParameterError
    rho_s: ParameterError
    sigma: ParameterError

    def to_json(self) -> dict:
        """truth_error's 'estimated' or 'all'."""
        return {name: getattr(self, name).to_json() for name in PARAMETERS}

    @classmethod
    def from_json(cls, data: object, where: str) -> ParameterErrors:
        """A recorded set of parameter errors (estimation.core.metrics.parameter_errors's dict)."""
        d = _object(where, data)
        return cls(*(ParameterError.from_json(_get(d, where, k), f"{where}.{k}") for k in PARAMETERS))


@dataclass(frozen=True)
class TruthError:
    """Parameter errors against truth.exr: over each parameter's own estimated pixels, and over all surface ones."""

    estimated: ParameterErrors
    all: ParameterErrors

    def to_json(self) -> dict:
        """report.json's truth_error."""
        return {"estimated": self.estimated.to_json(), "all": self.all.to_json()}

    @classmethod
    def from_json(cls, data: object, where: str = "truth_error") -> TruthError:
        """A recorded truth error."""
        d = _object(where, data)
        return cls(*(ParameterErrors.from_json(_get(d, where, k), f"{where}.{k}") for k in ("estimated", "all")))


@dataclass(frozen=True)
class Coverage:
    """Share of surface pixels in each overall state."""

    estimated: float
    window_filled: float
    column_interpolated: float
    not_estimable: float

    def to_json(self) -> dict:
        """report.json's coverage."""
        return {k: getattr(self, k) for k in COVERAGE_STATES}

    @classmethod
    def from_json(cls, data: object, where: str = "coverage") -> Coverage:
        """A recorded (or app.methods.prepared.coverage's) coverage."""
        d = _object(where, data)
        return cls(*(_number(f"{where}.{k}", _get(d, where, k), optional=False) for k in COVERAGE_STATES))


@dataclass(frozen=True)
class Floors:
    """How low the image error can go: the truth rendered by the method's own forward model (None without truth)
    and the expected error of a perfect estimate under the sensor's noise (estimation.core.metrics.noise_floor)."""

    truth: ImageError | None
    noise: ImageError | None

    def to_json(self) -> dict:
        """report.json's floors."""
        return {"truth": None if self.truth is None else self.truth.to_json(),
                "noise": None if self.noise is None else self.noise.to_json()}

    @classmethod
    def from_json(cls, data: object, where: str = "floors") -> Floors:
        """A recorded floors object."""
        d = _object(where, data)
        return cls(*(None if d.get(k) is None else ImageError.from_json(d[k], f"{where}.{k}")
                     for k in ("truth", "noise")))


@dataclass(frozen=True)
class FullPathTimes:
    """What a full-path run (nothing left out) took on this session: the method and the observation geometry."""

    method_s: float
    observation_geometry_s: float

    def to_json(self) -> dict:
        """report.json's full_path."""
        return {"method_s": self.method_s, "observation_geometry_s": self.observation_geometry_s}

    @classmethod
    def from_json(cls, data: object, where: str = "full_path") -> FullPathTimes:
        """Recorded full-path times."""
        d = _object(where, data)
        return cls(*(_number(f"{where}.{k}", _get(d, where, k), optional=False)
                     for k in ("method_s", "observation_geometry_s")))


@dataclass(frozen=True)
class SkippedStage:
    """A stage left out: what, why, and (where known) the time it saved and how that was found."""

    stage: str
    why: str
    saved_s: float | None = None        # None with saved_how: the estimate failed (saved_how says why)
    saved_how: str | None = None        # None: the saving was not measured (neither key is written)

    def to_json(self) -> dict:
        """One entry of report.json's skipped."""
        out: dict = {"stage": self.stage, "why": self.why}
        if self.saved_s is not None or self.saved_how is not None:
            out["saved_s"] = self.saved_s
        if self.saved_how is not None:
            out["saved_how"] = self.saved_how
        return out

    @classmethod
    def from_json(cls, data: object, where: str = "skipped") -> SkippedStage:
        """A recorded skipped entry."""
        d = _object(where, data)
        return cls(_string(f"{where}.stage", _get(d, where, "stage")),
                   _string(f"{where}.why", _get(d, where, "why")),
                   _number(f"{where}.saved_s", d.get("saved_s")),
                   _string(f"{where}.saved_how", d.get("saved_how"), optional=True))


# ---------------------------------------------------------------- the report


@dataclass(frozen=True)
class MethodReport:
    """One method's report: the pipeline's common fields, the method's own fields (`extra`) and its errors."""

    method: str
    session: str | None = None
    size: tuple[int, int] | None = None                 # rows, columns
    lamps: tuple[int, ...] = ()                          # the captures used, in estimation order
    wall_s: dict[str, float] = field(default_factory=dict)      # seconds per stage, method_total, total
    shadow_rays: int | None = None
    pruned: bool | None = None                           # None: an older report that does not say
    full_path: FullPathTimes | None = None
    dropped_lamps: tuple[int, ...] = ()
    skipped: tuple[SkippedStage, ...] = ()
    coverage: Coverage | None = None
    diffuse_coverage: Coverage | None = None             # the same by the diffuse (rho_d) state alone
    specular_coverage: Coverage | None = None            # ... and by the specular (rho_s, sigma) state alone
    extra: dict[str, object] = field(default_factory=dict)      # the method's own fields (MethodOutput.report)
    image_error: ImageError | None = None
    truth_error: TruthError | None = None               # None: the session has no truth.exr
    floors: Floors | None = None                         # None: an older report that does not say

    def to_json(self) -> dict:
        """report.json as the pipeline writes it: common fields, the method's own, then the errors."""
        return {
            "method": self.method, "session": self.session, "size": None if self.size is None else list(self.size),
            "lamps": list(self.lamps), "wall_s": dict(self.wall_s), "shadow_rays": self.shadow_rays,
            "pruned": self.pruned, "full_path": None if self.full_path is None else self.full_path.to_json(),
            "dropped_lamps": list(self.dropped_lamps), "skipped": [e.to_json() for e in self.skipped],
            "coverage": None if self.coverage is None else self.coverage.to_json(),
            "diffuse_coverage": None if self.diffuse_coverage is None else self.diffuse_coverage.to_json(),
            "specular_coverage": None if self.specular_coverage is None else self.specular_coverage.to_json(),
            **self.extra,
            "image_error": None if self.image_error is None else self.image_error.to_json(),
            "truth_error": None if self.truth_error is None else self.truth_error.to_json(),
            "floors": None if self.floors is None else self.floors.to_json(),
        }

    @classmethod
    def from_json(cls, data: object, *, source: str = "report.json") -> MethodReport:
        """A recorded report.json (parsed); fields an older report lacks take their defaults.

        Raises ReportError, one line naming `source` and the field, when a field has the wrong shape.
        """
        if not isinstance(data, Mapping):
            raise ReportError(f"{source}: expected a JSON object, got {_kind(data)}")
        d = data
        try:
            size = d.get("size")
            if size is not None and (not isinstance(size, list) or len(size) != 2):
                raise ReportError(f"size: expected [rows, columns], got {_kind(size)}")
            wall = _object("wall_s", d.get("wall_s", {}))
            skipped = d.get("skipped", [])
            if not isinstance(skipped, list):
                raise ReportError(f"skipped: expected an array, got {_kind(skipped)}")
            pruned = d.get("pruned")
            if pruned is not None and not isinstance(pruned, bool):
                raise ReportError(f"pruned: expected a boolean or null, got {_kind(pruned)}")
            return cls(
                method=_string("method", _get(d, "", "method")),
                session=_string("session", d.get("session"), optional=True),
                size=None if size is None else _integers("size", size),
                lamps=_integers("lamps", d.get("lamps", [])),
                wall_s={str(k): _number(f"wall_s.{k}", v, optional=False) for k, v in wall.items()},
                shadow_rays=_integer("shadow_rays", d.get("shadow_rays"), optional=True),
                pruned=pruned,
                full_path=None if d.get("full_path") is None else FullPathTimes.from_json(d["full_path"]),
                dropped_lamps=_integers("dropped_lamps", d.get("dropped_lamps", [])),
                skipped=tuple(SkippedStage.from_json(e, f"skipped[{i}]") for i, e in enumerate(skipped)),
                coverage=None if d.get("coverage") is None else Coverage.from_json(d["coverage"]),
                diffuse_coverage=None if d.get("diffuse_coverage") is None
                else Coverage.from_json(d["diffuse_coverage"], "diffuse_coverage"),
                specular_coverage=None if d.get("specular_coverage") is None
                else Coverage.from_json(d["specular_coverage"], "specular_coverage"),
                extra={k: v for k, v in d.items() if k not in COMMON_KEYS and k not in ERROR_KEYS},
                image_error=None if d.get("image_error") is None else ImageError.from_json(d["image_error"]),
                truth_error=None if d.get("truth_error") is None else TruthError.from_json(d["truth_error"]),
                floors=None if d.get("floors") is None else Floors.from_json(d["floors"]),
            )
        except ReportError as e:
            raise ReportError(f"{source}: {e}") from None

    # ------------------------------------------------------------ what readers ask

    @property
    def total_s(self) -> float | None:
        """The run's total wall seconds (observation geometry and the method), or None when not recorded."""
        return self.wall_s.get("total")

    @property
    def method_s(self) -> float | None:
        """The method's own wall seconds, or None when not recorded."""
        return self.wall_s.get("method_total")

    def truth(self, name: str, which: str = "estimated") -> ParameterError | None:
        """The error of parameter `name` (rho_d, rho_s, sigma) against truth over `which` pixels, or None."""
        if which not in ("estimated", "all"):
            raise ValueError(f"which must be 'estimated' or 'all', not {which!r}")
        if name not in PARAMETERS:
            raise ValueError(f"unknown parameter {name!r}; choose from {', '.join(PARAMETERS)}")
        if self.truth_error is None:
            return None
        return getattr(getattr(self.truth_error, which), name)

    def truth_rel(self, name: str, which: str = "estimated") -> float | None:
        """Mean relative error of parameter `name` against truth over `which` pixels, or None."""
        e = self.truth(name, which)
        return None if e is None else e.mean_rel
