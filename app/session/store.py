"""The recorded session: a directory of a TOML manifest, EXR images and a JSON-lines log.

The format is specified in docs/session-format.md; this module is its reference reader and writer.
Every file is written atomically (temp file in the same directory + os.replace), except log.jsonl,
which is appended line by line with fsync. One process writes a session at a time.
"""

from __future__ import annotations

import copy
import importlib.metadata
import json
import math
import os
import re
import time
import tomllib
import uuid
from collections.abc import Callable
from datetime import UTC, datetime
from pathlib import Path
from typing import NamedTuple

import numpy as np

from app.session import atomic
from app.session.exr import ExrError, read_exr, write_exr
from estimation.core.rig import ConfigError, RigConfig, rig_from_dict

FORMAT_VERSION = 1
SUPPORTED_VERSIONS = (1,)
MANIFEST = "session.toml"
RANGE = "range.exr"
TRUTH = "truth.exr"
LOG = "log.jsonl"
CAPTURES_DIR = "captures"
RESULTS_DIR = "results"
PARAMS = "params.exr"
REPORT = "report.json"
RGB = ("R", "G", "B")
PARAM_CHANNELS = ("rho_d.R", "rho_d.G", "rho_d.B", "rho_s.R", "rho_s.G", "rho_s.B", "sigma")
RESERVED_TABLES = ("session", "rig", "plan", "held_out", "captures")
CAPTURE_KEYS = ("file", "sha256", "captured")
_CAPTURE_KEY = re.compile(r"lamp_(\d{3,})")
_SHA256 = re.compile(r"[0-9a-f]{64}")
_METHOD = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.+-]*")
_BARE_KEY = re.compile(r"[A-Za-z0-9_-]+")
_INT64 = (-(2**63), 2**63 - 1)
# read_results: a reader that meets a rewrite in progress (publish_results) tries again this many times, pausing
# between tries; a rewrite takes milliseconds (two renames and one EXR write), so 10 x 0.1 s outlasts any of them
RESULT_READ_TRIES = 10
RESULT_READ_PAUSE_S = 0.1


class SessionError(ValueError):
    """A session is missing, malformed or inconsistent; the one-line message starts with its path."""


class Results(NamedTuple):
    """One method's recorded results: parameter maps, per-pixel flags and the report."""

    params: dict[str, np.ndarray]
    flags: np.ndarray
    report: dict


# ---------------------------------------------------------------- small helpers

def software_version() -> str:
    """The installed refscan version, or "0+unknown" when running from a source tree."""
    try:
        return importlib.metadata.version("refscan")
    except importlib.metadata.PackageNotFoundError:
        return "0+unknown"


def utc_now() -> str:
    """The current time as ISO 8601 UTC with milliseconds, e.g. 2025-01-31T14:02:03.123Z."""
    return datetime.now(UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")


def capture_key(lamp: int) -> str:
    """The manifest key of a lamp's capture: lamp_017."""
    return f"lamp_{lamp:03d}"


def capture_file(lamp: int) -> str:
    """The capture's path relative to the session directory: captures/lamp_017.exr."""
    return f"{CAPTURES_DIR}/{capture_key(lamp)}.exr"


def _is_int(value: object) -> bool:
    """True for an int that is not a bool."""
    return isinstance(value, int) and not isinstance(value, bool)


# ---------------------------------------------------------------- TOML writer (the subset we need)

def _toml_string(s: str) -> str:
    """A TOML basic string."""
    escapes = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}
    out = []
    for ch in s:
        if ch in escapes:
            out.append(escapes[ch])
        elif ord(ch) < 0x20 or ord(ch) == 0x7F:
            out.append(f"\\u{ord(ch):04x}")
        else:
            out.append(ch)
    return '"' + "".join(out) + '"'


def _toml_key(key: str) -> str:
    """A bare key where allowed, else a quoted one."""
    if not isinstance(key, str):
        raise TypeError(f"TOML key {key!r} is not a string")
    return key if _BARE_KEY.fullmatch(key) else _toml_string(key)


def _toml_value(value: object) -> str:
    """A scalar or (nested) list of scalars as TOML."""
    if isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int):
        if not _INT64[0] <= value <= _INT64[1]:
            raise TypeError(f"integer {value} does not fit TOML's 64 bits")
        return str(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "nan"
        if math.isinf(value):
            return "inf" if value > 0 else "-inf"
        return repr(value)
    if isinstance(value, str):
        return _toml_string(value)
    if isinstance(value, (list, tuple)):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"a {type(value).__name__} cannot be written to TOML")


def toml_dumps(data: dict) -> str:
    """Serialise nested dicts of scalars, strings and lists as TOML tables (tomllib reads it back)."""
    lines: list[str] = []

    def table(prefix: tuple[str, ...], d: dict) -> None:
        scalars = {k: v for k, v in d.items() if not isinstance(v, dict)}
        tables = {k: v for k, v in d.items() if isinstance(v, dict)}
        if prefix and (scalars or not tables):
            lines.append(("\n" if lines else "") + "[" + ".".join(_toml_key(k) for k in prefix) + "]")
        for k, v in scalars.items():
            lines.append(f"{_toml_key(k)} = {_toml_value(v)}")
        for k, v in tables.items():
            table((*prefix, k), v)

    table((), data)
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------- JSON helper

def _jsonable(value: object) -> object:
    """Plain JSON data: numpy to Python, tuples to lists, Paths to str, non-finite floats to null."""
    if isinstance(value, np.ndarray):
        value = value.tolist()
    elif isinstance(value, np.generic):
        value = value.item()
    if isinstance(value, dict):
        return {str(k): _jsonable(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [_jsonable(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, Path):
        return str(value)
    if value is None or isinstance(value, (str, int, float, bool)):
        return value
    raise TypeError(f"a {type(value).__name__} cannot be written to JSON")


def _json_dumps(value: object, **kw: object) -> str:
    """Strict JSON text of `value` after _jsonable."""
    return json.dumps(_jsonable(value), allow_nan=False, ensure_ascii=False, **kw)


# ---------------------------------------------------------------- the session


class Session:
    """A recorded session directory; build with Session.create or Session.open."""

    def __init__(self, path: Path, data: dict, rig: RigConfig) -> None:
        """Wrap an already validated manifest (use create/open instead)."""
        self._path = Path(path)
        self._data = data
        self._rig = rig
        self._damaged: dict[int, str] = {}

    # ------------------------------------------------------------ construction

    @classmethod
    def create(cls, path: str | Path, rig: RigConfig, object_name: str, *, scene: str | None = None,
               seed: int | None = None, held_out: list[int] | None = None, extra: dict | None = None,
               operator: str | None = None, notes: str | None = None, overwrite: bool = False) -> Session:
        """Start a new session; a non-empty directory is refused, or with overwrite moved aside (never deleted).

        Everything given here (held-out lamps, operator, notes and extra tables included) is in the first
        session.toml, with a fresh unique id, so a run killed right after creating the session resumes with all of it.
        """
        path = Path(path)
        meta = _new_session_table(path, object_name, scene, seed, operator, notes)
        extra = _check_extra(path, extra)
        lamps = {} if not held_out else {"held_out": {"lamps": _check_lamps(
            lambda m: SessionError(f"session {path}: {m}"), "held_out.lamps", held_out, rig.n_lamps)}}
        replaced = _make_room(path, overwrite)
        data = {"session": meta, "rig": rig.to_toml_dict(), "plan": {"lamps": []}, **lamps, "captures": {}, **extra}
        session = cls(path, data, rig)
        session._save()
        fields = {"object": object_name, **({"replaced": str(replaced)} if replaced else {})}
        session.log("session_created", **fields)
        return session

    @classmethod
    def open(cls, path: str | Path, *, require_range: bool = True, verify: bool = False,
             damaged_ok: bool = False) -> Session:
        """Open and validate a session (manifest, rig, images, shapes); verify also checks capture sha256.

        damaged_ok (resume): a listed capture that is missing, altered (sha256) or unreadable is not an error but
        "not done" (damaged_captures(), pending_lamps()), to be captured again after set_aside_damaged().
        """
        path = Path(path)
        if not path.is_dir():
            raise SessionError(f"session {path}: no such directory")
        data = _read_manifest(path)
        rig = _validate_manifest(path, data)
        session = cls(path, data, rig)
        session._validate_files(require_range, verify, damaged_ok)
        return session

    # ------------------------------------------------------------ manifest properties

    @property
    def path(self) -> Path:
        """The session directory."""
        return self._path

    @property
    def rig(self) -> RigConfig:
        """The rig the session was recorded with."""
        return self._rig

    @property
    def object_name(self) -> str:
        """The scanned object's name."""
        return self._data["session"]["object"]

    @property
    def id(self) -> str | None:
        """The session's unique id (a UUID), or None for a session written before ids were recorded."""
        return self._data["session"].get("id")

    @property
    def operator(self) -> str | None:
        """Who ran the session, if recorded."""
        return self._data["session"].get("operator")

    @property
    def notes(self) -> str:
        """The operator's notes on the session ('' when none)."""
        return self._data["session"].get("notes", "")

    @property
    def created(self) -> str:
        """Creation time, ISO 8601 UTC."""
        return self._data["session"]["created"]

    @property
    def scene(self) -> str | None:
        """The simulated scene's name, or None for a real object."""
        return self._data["session"].get("scene")

    @property
    def seed(self) -> int | None:
        """The simulation's random seed, or None."""
        return self._data["session"].get("seed")

    @property
    def plan(self) -> list[int]:
        """Planned lamp indices in pick order."""
        return list(self._data.get("plan", {}).get("lamps", []))

    @property
    def held_out(self) -> list[int]:
        """Lamps captured for checking only, not used for estimation."""
        return list(self._data.get("held_out", {}).get("lamps", []))

    @property
    def manifest(self) -> dict:
        """A copy of the parsed session.toml."""
        return copy.deepcopy(self._data)

    def set_plan(self, lamps: list[int]) -> None:
        """Record the planned lamps (pick order) and rewrite the manifest."""
        self._data["plan"] = {"lamps": _check_lamps(self._err, "plan.lamps", lamps, self._rig.n_lamps)}
        self._save()

    def set_held_out(self, lamps: list[int]) -> None:
        """Record the held-out lamps and rewrite the manifest."""
        self._data["held_out"] = {"lamps": _check_lamps(self._err, "held_out.lamps", lamps, self._rig.n_lamps)}
        self._save()

    # ------------------------------------------------------------ range

    def write_range(self, r: np.ndarray) -> None:
        """Store the range image [n_rows, n_cols] (metres from the z axis, NaN = no surface)."""
        r = np.asarray(r)
        self._check_image(RANGE, r, self._shape2)
        self._write_exr(RANGE, {"r": r}, {"quantity": "distance from the z axis", "units": "m"})

    def read_range(self) -> np.ndarray:
        """The range image [n_rows, n_cols] float32."""
        return self._read_image(RANGE, ("r",))["r"]

    # ------------------------------------------------------------ captures

    def write_capture(self, lamp: int, rgb: np.ndarray, **meta: object) -> None:
        """Store lamp's texture image [n_rows, n_cols, 3] and list it (sha256, time, meta) in the manifest."""
        lamp = self._check_lamp(lamp)
        rgb = np.asarray(rgb)
        name = capture_file(lamp)
        self._check_image(name, rgb, self._shape3)
        entry = _check_meta(self._err, name, meta)
        (self._path / CAPTURES_DIR).mkdir(exist_ok=True)
        self._write_exr(name, {"RGB": rgb}, {"lamp": lamp})
        entry = {"file": name, "sha256": atomic.sha256_file(self._path / name), "captured": utc_now(), **entry}
        self._data.setdefault("captures", {})[capture_key(lamp)] = entry
        self._save()

    def read_capture(self, lamp: int) -> np.ndarray:
        """A captured texture image [n_rows, n_cols, 3] float32."""
        lamp = self._check_lamp(lamp)
        if capture_key(lamp) not in self._captures:
            raise self._err(f"lamp {lamp} has not been captured ({capture_file(lamp)} is not in {MANIFEST})")
        ch = self._read_image(capture_file(lamp), RGB)
        return np.stack([ch[c] for c in RGB], axis=-1)

    def captured_lamps(self) -> list[int]:
        """Lamps listed as captured in the manifest, sorted."""
        return sorted(int(_CAPTURE_KEY.fullmatch(k).group(1)) for k in self._captures)

    def intact_lamps(self) -> list[int]:
        """Captured lamps whose capture can be read: all listed ones but those open(damaged_ok=True) found damaged."""
        return [p for p in self.captured_lamps() if p not in self._damaged]

    def capture_entry(self, lamp: int) -> dict | None:
        """The manifest entry of a lamp's capture (file, sha256, captured, meta), or None."""
        entry = self._captures.get(capture_key(lamp))
        return dict(entry) if entry is not None else None

    def verify_capture(self, lamp: int) -> bool:
        """True when the lamp is listed, its file exists and its bytes match the recorded sha256 (and open found it
        readable)."""
        entry = self._captures.get(capture_key(lamp))
        if entry is None or lamp in self._damaged:
            return False
        file = self._path / entry["file"]
        return file.is_file() and atomic.sha256_file(file) == entry["sha256"]

    def damaged_captures(self) -> dict[int, str]:
        """Listed captures that open(damaged_ok=True) found missing, altered or unreadable: lamp -> why."""
        return dict(self._damaged)

    def set_aside_damaged(self, lamps: list[int]) -> list[int]:
        """Of `lamps`, the damaged captures set aside: each file renamed to lamp_XXX.exr.damaged-<UTC stamp> (never
        deleted), its entry dropped from the manifest, one `capture_set_aside` log line; returns those lamps."""
        done = [lamp for lamp in lamps if lamp in self._damaged]
        for lamp in done:
            aside = self._move_aside(capture_file(lamp), "damaged")
            del self._data["captures"][capture_key(lamp)]
            self._save()
            self.log("capture_set_aside", lamp=lamp, file=capture_file(lamp), reason=self._damaged.pop(lamp),
                     aside=aside)
        return done

    def _move_aside(self, name: str, why: str) -> str | None:
        """Rename a session file to <name>.<why>-<UTC stamp> (never deleting it); the new name, None if absent."""
        file = self._path / name
        if not file.is_file():
            return None
        aside = _aside_name(file, why)
        try:
            os.rename(file, aside)
        except OSError as e:
            raise self._err(f"{name}: cannot move it aside to {aside.name} ({_one_line(e)})") from None
        return str(aside.relative_to(self._path))

    def pending_lamps(self) -> list[int]:
        """Planned and held-out lamps whose capture is not done (resume order: plan, then held-out)."""
        wanted = self.plan + [p for p in self.held_out if p not in self.plan]
        return [p for p in wanted if not self.verify_capture(p)]

    # ------------------------------------------------------------ truth and results

    def write_truth(self, rho_d: np.ndarray, rho_s: np.ndarray, sigma: np.ndarray) -> None:
        """Store ground-truth reflectance (simulated sessions): rho_d, rho_s [H, W, 3], sigma [H, W]."""
        self._write_params(TRUTH, {"rho_d": rho_d, "rho_s": rho_s, "sigma": sigma}, {})

    def read_truth(self) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
        """Ground truth (rho_d, rho_s, sigma), or None when the session has no truth.exr."""
        if not (self._path / TRUTH).exists():
            return None
        p = _group_params(self._read_image(TRUTH, PARAM_CHANNELS))
        return p["rho_d"], p["rho_s"], p["sigma"]

    def write_results(self, method: str, params: dict[str, np.ndarray], flags: np.ndarray,
                      report: dict) -> None:
        """Store a method's parameter maps (rho_d, rho_s, sigma, extras), flags [H, W] and report.json."""
        method = self._check_method(method)
        if not isinstance(report, dict):
            raise self._err(f"{RESULTS_DIR}/{method}/{REPORT}: report must be a dict, got {type(report).__name__}")
        flags = self._flags(f"{RESULTS_DIR}/{method}/{PARAMS}", flags)
        try:
            report_text = _json_dumps(report, indent=2) + "\n"
        except (TypeError, ValueError) as e:
            raise self._err(f"{RESULTS_DIR}/{method}/{REPORT}: report cannot be written ({e})") from None
        folder = self.results_dir(method)
        folder.mkdir(parents=True, exist_ok=True)
        self._write_params(f"{RESULTS_DIR}/{method}/{PARAMS}", params, {"flags": flags})
        atomic.write_text(folder / REPORT, report_text)

    def results_dir(self, method: str) -> Path:
        """results/<method>/ of this session (it may not exist yet); SessionError if it or results/ is a symlink
        or another link leads it out of the session, so no write or delete ever lands outside the session."""
        method = self._check_method(method)
        for relative in (RESULTS_DIR, f"{RESULTS_DIR}/{method}"):
            if (self._path / relative).is_symlink():
                raise self._err(f"{relative} is a symbolic link; refusing to write results through it "
                                f"(remove the link, or move what it points to into the session)")
        folder = self._path / RESULTS_DIR / method
        if folder.exists() and not folder.resolve().is_relative_to(self._path.resolve()):
            raise self._err(f"{RESULTS_DIR}/{method} leads out of the session (to {folder.resolve()}); refusing it")
        return folder

    def read_results(self, method: str) -> Results:
        """A method's recorded parameter maps, flags and report."""
        method = self._check_method(method)
        name = f"{RESULTS_DIR}/{method}/{PARAMS}"
        report_name = f"{RESULTS_DIR}/{method}/{REPORT}"
        file = self._path / report_name
        for attempt in range(RESULT_READ_TRIES):
            if attempt:
                time.sleep(RESULT_READ_PAUSE_S)
            try:
                before = os.stat(file)
                text = file.read_text(encoding="utf-8")
                ch = self._read_image(name, (*PARAM_CHANNELS, "flags"))
                after = os.stat(file)
            except FileNotFoundError:      # report.json moved aside: a rewrite (app/session/publish.py) is under way
                if not _rewrite_under_way(file):
                    break
                continue
            if (before.st_ino, before.st_mtime_ns) != (after.st_ino, after.st_mtime_ns):
                continue                   # a new result was published while the maps were read: read it again
            try:
                report = json.loads(text)
            except ValueError as e:
                raise self._err(f"{report_name} is not valid JSON ({_one_line(e)})") from None
            flags = ch.pop("flags")
            return Results(_group_params(ch), flags, report)
        if not file.parent.is_dir() or not (file.parent / PARAMS).is_file():
            raise self._err(f"{report_name} is missing (the method has no results)")
        raise self._err(f"{report_name} is missing or changing: the results are being rewritten; read them again "
                        "when the estimate has finished")

    def results_methods(self) -> list[str]:
        """Methods with complete results (params.exr and report.json), sorted."""
        root = self._path / RESULTS_DIR
        if not root.is_dir():
            return []
        return sorted(d.name for d in root.iterdir()
                      if d.is_dir() and (d / PARAMS).is_file() and (d / REPORT).is_file())

    # ------------------------------------------------------------ log

    def log(self, event: str, **fields: object) -> None:
        """Append {"t": now, "event": event, **fields} to log.jsonl and fsync it; a torn last line (an interrupted
        append) is finished first and reported by a log_torn_line record, so nothing glues onto it."""
        if not isinstance(event, str) or not event:
            raise self._err(f"{LOG}: event must be a non-empty string, got {event!r}")
        if "t" in fields:
            raise self._err(f"{LOG}: field name 't' is reserved for the time")
        now = utc_now()
        try:
            line = _json_dumps({"t": now, "event": event, **fields})
        except (TypeError, ValueError) as e:
            raise self._err(f"{LOG}: event {event} cannot be written ({e})") from None
        file = self._path / LOG
        torn = atomic.unterminated_tail(file)
        if torn and not _parses(torn):
            atomic.append_line(file, _json_dumps(_torn_record(now, _count_lines(file), len(torn))))
        atomic.append_line(file, line)

    def read_log(self) -> list[dict]:
        """Every log record in order. A torn line (an interrupted append: the unterminated last line, or a line
        that the next append finished and followed by its log_torn_line record) is skipped and reported by a
        log_torn_line record; any other unparseable line is an error naming it."""
        file = self._path / LOG
        if not file.exists():
            return []
        *lines, tail = file.read_bytes().split(b"\n")
        records: list = []
        torn_at = None
        for number, line in enumerate(lines, start=1):
            if not line.strip():
                continue
            ok, record = _parse_line(line)
            if torn_at is not None and not (ok and _reports_torn(record, torn_at)):
                raise self._err(f"{LOG} line {torn_at} is not valid JSON")
            torn_at = None if ok else number
            if ok:
                records.append(record)
        if torn_at is not None:
            raise self._err(f"{LOG} line {torn_at} is not valid JSON")
        if tail.strip():
            ok, record = _parse_line(tail)
            stamp = datetime.fromtimestamp(file.stat().st_mtime, UTC).isoformat(timespec="milliseconds")
            records.append(record if ok else _torn_record(stamp.replace("+00:00", "Z"), len(lines) + 1, len(tail)))
        return records

    # ------------------------------------------------------------ summary

    def info(self) -> dict:
        """A summary: object, times, versions, image size, lamps planned/captured/pending, truth, results."""
        s = self._data["session"]
        captured = self.intact_lamps()
        return {
            "path": str(self._path),
            "id": s.get("id"),
            "object": s["object"],
            "operator": s.get("operator"),
            "notes": s.get("notes", ""),
            "created": s["created"],
            "software_version": s["software_version"],
            "format_version": s["format_version"],
            "scene": s.get("scene"),
            "seed": s.get("seed"),
            "size": (self._rig.n_rows, self._rig.n_cols),
            "n_lamps": self._rig.n_lamps,
            "range": (self._path / RANGE).is_file(),
            "planned": self.plan,
            "held_out": self.held_out,
            "captured": captured,
            "damaged": sorted(self._damaged),         # listed but damaged (open(damaged_ok=True) found them)
            "missing": [p for p in self.plan if p not in captured],
            "truth": (self._path / TRUTH).is_file(),
            "results": self.results_methods(),
            "bytes": sum(f.stat().st_size for f in self._path.rglob("*") if f.is_file()),
        }

    # ------------------------------------------------------------ internals

    @property
    def _captures(self) -> dict:
        """The manifest's captures table."""
        return self._data.get("captures", {})

    @property
    def _shape2(self) -> tuple[int, int]:
        """Expected single-channel image shape."""
        return (self._rig.n_rows, self._rig.n_cols)

    @property
    def _shape3(self) -> tuple[int, int, int]:
        """Expected RGB image shape."""
        return (self._rig.n_rows, self._rig.n_cols, 3)

    def _err(self, message: str) -> SessionError:
        """A SessionError prefixed with this session's path."""
        return SessionError(f"session {self._path}: {message}")

    def _save(self) -> None:
        """Rewrite session.toml atomically (standard tables first, then extra tables)."""
        order = {k: self._data[k] for k in RESERVED_TABLES if k in self._data}
        order.update({k: v for k, v in self._data.items() if k not in order})
        atomic.write_text(self._path / MANIFEST, toml_dumps(order))

    def _check_lamp(self, lamp: int) -> int:
        """A valid lamp index, or SessionError."""
        if not (_is_int(lamp) or isinstance(lamp, np.integer)) or not 0 <= int(lamp) < self._rig.n_lamps:
            raise self._err(f"lamp {lamp!r} is invalid; expected an integer 0..{self._rig.n_lamps - 1}")
        return int(lamp)

    def _check_method(self, method: str) -> str:
        """A method name usable as a directory name, or SessionError."""
        if not isinstance(method, str) or not _METHOD.fullmatch(method):
            raise self._err(f"method name {method!r} is invalid; use letters, digits and _.+- only")
        return method

    def _check_image(self, name: str, a: np.ndarray, expected: tuple[int, ...], nan_ok: bool = False) -> None:
        """Refuse an image of the wrong shape or (unless nan_ok) one that is NaN everywhere."""
        if a.shape != expected:
            raise self._err(f"{name} has shape {a.shape}; expected {expected}")
        if not nan_ok and a.dtype.kind == "f" and np.isnan(a).all():
            raise self._err(f"{name} is NaN everywhere")

    def _flags(self, name: str, flags: np.ndarray) -> np.ndarray:
        """Flags as uint32 [H, W], refusing negative or oversized values."""
        flags = np.asarray(flags)
        if flags.shape != self._shape2:
            raise self._err(f"{name} flags have shape {flags.shape}; expected {self._shape2}")
        if flags.dtype.kind not in "biu":
            raise self._err(f"{name} flags have dtype {flags.dtype}; expected an integer type")
        if flags.size and (flags.min() < 0 or flags.max() > 2**32 - 1):
            raise self._err(f"{name} flags must be in 0..2**32-1")
        return flags.astype(np.uint32)

    def _write_params(self, name: str, params: dict, more: dict) -> None:
        """Write rho_d/rho_s [H, W, 3], sigma [H, W] and any extra maps as one EXR."""
        missing = [k for k in ("rho_d", "rho_s", "sigma") if k not in params]
        if missing:
            raise self._err(f"{name}: parameter map(s) {', '.join(missing)} missing")
        channels: dict[str, np.ndarray] = {}
        for key, value in params.items():
            a = np.asarray(value)
            if key in ("flags", "RGB") or not _METHOD.fullmatch(key) or key in more:
                raise self._err(f"{name}: parameter name {key!r} is reserved or invalid")
            rgb = key in ("rho_d", "rho_s") or (key != "sigma" and a.ndim == 3)
            self._check_image(f"{name} {key}", a, self._shape3 if rgb else self._shape2, nan_ok=True)
            channels[key] = a
        if all(np.isnan(a).all() for a in channels.values() if a.dtype.kind == "f"):
            raise self._err(f"{name} is NaN everywhere")
        self._write_exr(name, {**channels, **more}, {})

    def _write_exr(self, name: str, channels: dict, header: dict) -> None:
        """write_exr into the session, errors as SessionError."""
        try:
            write_exr(self._path / name, channels, header)
        except ExrError as e:
            raise self._err(f"{name}: {_strip_path(e, self._path / name)}") from None

    def _read_image(self, name: str, required: tuple[str, ...]) -> dict[str, np.ndarray]:
        """Read an image's channels, checking presence, required channels, shape and not all NaN."""
        file = self._path / name
        if not file.is_file():
            raise self._err(f"{name} is missing")
        try:
            ch, _ = read_exr(file)
        except ExrError as e:
            raise self._err(f"{name}: {_strip_path(e, file)}") from None
        absent = [c for c in required if c not in ch]
        if absent:
            raise self._err(f"{name} lacks channel(s) {', '.join(absent)}; expected {', '.join(required)}")
        for c in required:
            want = np.uint32 if c == "flags" else np.float32
            if ch[c].dtype != want:
                raise self._err(f"{name} channel {c} has type {ch[c].dtype}; expected {np.dtype(want)}")
        shape = ch[required[0]].shape
        if shape != self._shape2:
            rgb = required == RGB
            found, expected = ((*shape, 3), self._shape3) if rgb else (shape, self._shape2)
            raise self._err(f"{name} has shape {found}; expected {expected}")
        floats = [ch[c] for c in required if ch[c].dtype.kind == "f"]
        if floats and all(np.isnan(a).all() for a in floats):
            raise self._err(f"{name} is NaN everywhere")
        return ch

    def _capture_damage(self, lamp: int) -> str | None:
        """Why a listed capture is not done (missing, altered, unreadable), or None; the sha256 is checked before
        the file is decoded, so an altered file is never read."""
        name = capture_file(lamp)
        if not (self._path / name).is_file():
            return f"{name} is missing"
        if not self.verify_capture(lamp):
            return f"{name} does not match its sha256 in {MANIFEST} (altered or incomplete)"
        try:
            self._read_image(name, RGB)
        except SessionError as e:
            return str(e).removeprefix(f"session {self._path}: ")
        return None

    def _validate_files(self, require_range: bool, verify: bool, damaged_ok: bool) -> None:
        """Check range, every listed capture and truth against the rig (open's file checks)."""
        if require_range or (self._path / RANGE).exists():
            self._read_image(RANGE, ("r",))
        for lamp in self.captured_lamps():
            name = capture_file(lamp)
            if damaged_ok:
                damage = self._capture_damage(lamp)
                if damage is not None:
                    self._damaged[lamp] = damage
                continue
            if not (self._path / name).is_file():
                raise self._err(f"capture {name} is missing")
            self._read_image(name, RGB)
            if verify and not self.verify_capture(lamp):
                raise self._err(f"{name} does not match its sha256 in {MANIFEST} (modified or incomplete)")
        if (self._path / TRUTH).exists():
            self._read_image(TRUTH, PARAM_CHANNELS)


# ---------------------------------------------------------------- log lines

TORN_EVENT = "log_torn_line"


def _torn_record(t: str, line: int, n_bytes: int) -> dict:
    """The log record that reports a torn line (kept in the file as it was, skipped by read_log)."""
    return {"t": t, "event": TORN_EVENT, "level": "warning", "line": line, "bytes": n_bytes,
            "message": f"{LOG} line {line} was torn by an interrupted append ({n_bytes} bytes); it is skipped"}


def _reports_torn(record: object, line: int) -> bool:
    """True for the log_torn_line record of that line."""
    return isinstance(record, dict) and record.get("event") == TORN_EVENT and record.get("line") == line


def _parse_line(line: bytes) -> tuple[bool, object]:
    """(True, the JSON value) of one log line, or (False, None) when it is not UTF-8 JSON."""
    try:
        return True, json.loads(line.decode("utf-8"))
    except ValueError:
        return False, None


def _parses(line: bytes) -> bool:
    """True when a log line is complete JSON."""
    return _parse_line(line)[0]


def _count_lines(file: Path) -> int:
    """The number of lines of a file, an unterminated last one included."""
    data = file.read_bytes()
    return data.count(b"\n") + (1 if data and not data.endswith(b"\n") else 0)


# ---------------------------------------------------------------- manifest validation


def _rewrite_under_way(report: Path) -> bool:
    """True while publish_results replaces this report: the old one sits aside under a temp name next to it."""
    folder = report.parent
    return folder.is_dir() and any(atomic.is_temp_file(f) and f.name.startswith(f".{report.stem}")
                                   for f in folder.iterdir())


def _one_line(e: BaseException) -> str:
    """An exception's message on one line."""
    return " ".join(str(e).split()) or type(e).__name__


def _strip_path(e: ExrError, file: Path) -> str:
    """An ExrError's message without its leading file path (the caller names the file)."""
    text = _one_line(e)
    prefix = f"{file}: "
    return text[len(prefix):] if text.startswith(prefix) else text


def _new_session_table(path: Path, object_name: str, scene: str | None, seed: int | None,
                       operator: str | None = None, notes: str | None = None) -> dict:
    """The [session] table of a new session (with a fresh unique id), checking the arguments."""
    if not isinstance(object_name, str) or not object_name.strip():
        raise SessionError(f"session {path}: object name must be a non-empty string, got {object_name!r}")
    if operator is not None and (not isinstance(operator, str) or not operator.strip() or "\n" in operator):
        raise SessionError(f"session {path}: operator must be a non-empty one-line string, got {operator!r}")
    if notes is not None and not isinstance(notes, str):
        raise SessionError(f"session {path}: notes must be a string, got {notes!r}")
    meta: dict = {"format_version": FORMAT_VERSION, "id": str(uuid.uuid4()), "object": object_name,
                  "created": utc_now(), "software_version": software_version()}
    if operator is not None:
        meta["operator"] = operator.strip()
    if notes:
        meta["notes"] = notes
    if scene is not None:
        if not isinstance(scene, str):
            raise SessionError(f"session {path}: scene must be a string, got {scene!r}")
        meta["scene"] = scene
    if seed is not None:
        if not (_is_int(seed) or isinstance(seed, np.integer)) or not _INT64[0] <= int(seed) <= _INT64[1]:
            raise SessionError(f"session {path}: seed must be a 64-bit integer, got {seed!r}")
        meta["seed"] = int(seed)
    return meta


def _check_extra(path: Path, extra: dict | None) -> dict:
    """Extra provenance tables (e.g. {"render": {...}}): names not reserved, values TOML-writable tables."""
    extra = dict(extra or {})
    for key, value in extra.items():
        if key in RESERVED_TABLES or not isinstance(value, dict):
            raise SessionError(f"session {path}: extra table {key!r} is reserved or not a table")
        try:
            toml_dumps({key: value})
        except TypeError as e:
            raise SessionError(f"session {path}: extra table [{key}] cannot be written ({e})") from None
    return copy.deepcopy(extra)


def _aside_name(path: Path, why: str) -> Path:
    """A free sibling name to move `path` aside to: <name>.<why>-<UTC stamp>[-n]."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    aside = path.with_name(f"{path.name}.{why}-{stamp}")
    n = 1
    while aside.exists():
        n += 1
        aside = path.with_name(f"{path.name}.{why}-{stamp}-{n}")
    return aside


def _make_room(path: Path, overwrite: bool) -> Path | None:
    """Ensure `path` is an empty directory; with overwrite a non-empty one is renamed aside (returned)."""
    if path.exists() and not path.is_dir():
        raise SessionError(f"session {path}: exists and is not a directory")
    replaced = None
    if path.is_dir() and any(path.iterdir()):
        if not overwrite:
            raise SessionError(f"session {path}: a non-empty directory already exists; resume it with "
                               "Session.open, choose another path, or pass overwrite=True to move it aside")
        replaced = _aside_name(path, "replaced")
        try:
            os.rename(path, replaced)
        except OSError as e:
            raise SessionError(f"session {path}: cannot move the old contents aside to {replaced} "
                               f"({_one_line(e)})") from None
    path.mkdir(parents=True, exist_ok=True)
    return replaced


def _read_manifest(path: Path) -> dict:
    """Parse session.toml, or SessionError."""
    file = path / MANIFEST
    if not file.is_file():
        raise SessionError(f"session {path}: {MANIFEST} is missing")
    try:
        return tomllib.loads(file.read_text(encoding="utf-8"))
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as e:
        raise SessionError(f"session {path}: {MANIFEST} is not valid TOML ({_one_line(e)})") from None


def _validate_manifest(path: Path, data: dict) -> RigConfig:
    """Check every table of a parsed manifest; returns the rig."""
    def err(message: str) -> SessionError:
        return SessionError(f"session {path}: {MANIFEST}: {message}")

    s = data.get("session")
    if not isinstance(s, dict):
        raise err("[session] table is missing")
    version = s.get("format_version")
    if not _is_int(version):
        raise err(f"session.format_version = {version!r} is invalid; expected an integer")
    if version not in SUPPORTED_VERSIONS:
        raise err(f"format_version {version} is not supported; this software reads "
                  f"{', '.join(map(str, SUPPORTED_VERSIONS))}")
    for key in ("object", "created", "software_version"):
        if not isinstance(s.get(key), str):
            raise err(f"session.{key} = {s.get(key)!r} is invalid; expected a string")
    for key in ("scene", "id", "operator", "notes"):
        if key in s and not isinstance(s[key], str):
            raise err(f"session.{key} = {s[key]!r} is invalid; expected a string")
    if "seed" in s and not _is_int(s["seed"]):
        raise err(f"session.seed = {s['seed']!r} is invalid; expected an integer")
    if not isinstance(data.get("rig"), dict):
        raise err("[rig] table is missing")
    try:
        rig = rig_from_dict(data["rig"])
    except ConfigError as e:
        raise err(_one_line(e)) from None
    for table in ("plan", "held_out"):
        if table in data:
            t = data[table]
            if not isinstance(t, dict):
                raise err(f"[{table}] must be a table")
            _check_lamps(err, f"{table}.lamps", t.get("lamps", []), rig.n_lamps)
    captures = data.get("captures", {})
    if not isinstance(captures, dict):
        raise err("[captures] must be a table")
    for key, entry in captures.items():
        _check_capture_entry(err, key, entry, rig.n_lamps)
    return rig


def _check_lamps(err: Callable[[str], SessionError], key: str, lamps: object, n_lamps: int) -> list[int]:
    """A list of distinct lamp indices 0..n_lamps-1, or the error made by err(message)."""
    if not isinstance(lamps, (list, tuple, np.ndarray)):
        raise err(f"{key} = {lamps!r} is invalid; expected a list of lamp indices")
    out = []
    for v in list(lamps):
        if not (_is_int(v) or isinstance(v, np.integer)) or not 0 <= int(v) < n_lamps:
            raise err(f"{key} contains {v!r}; expected integers 0..{n_lamps - 1}")
        if int(v) in out:
            raise err(f"{key} lists lamp {int(v)} twice")
        out.append(int(v))
    return out


def _check_capture_entry(err: Callable[[str], SessionError], key: str, entry: object, n_lamps: int) -> None:
    """One [captures.lamp_XXX] entry: canonical key and file, sha256 hex, captured time string."""
    m = _CAPTURE_KEY.fullmatch(key)
    if m is None or capture_key(int(m.group(1))) != key or int(m.group(1)) >= n_lamps:
        raise err(f"captures.{key} is not a lamp key lamp_000..{capture_key(n_lamps - 1)}")
    if not isinstance(entry, dict):
        raise err(f"captures.{key} must be a table")
    lamp = int(m.group(1))
    if entry.get("file") != capture_file(lamp):
        raise err(f"captures.{key}.file = {entry.get('file')!r} is invalid; expected {capture_file(lamp)!r}")
    if not isinstance(entry.get("sha256"), str) or not _SHA256.fullmatch(entry["sha256"]):
        raise err(f"captures.{key}.sha256 = {entry.get('sha256')!r} is invalid; expected 64 lowercase hex digits")
    if not isinstance(entry.get("captured"), str):
        raise err(f"captures.{key}.captured = {entry.get('captured')!r} is invalid; expected an ISO 8601 string")


def _check_meta(err: Callable[[str], SessionError], name: str, meta: dict) -> dict:
    """Capture metadata: scalar values under names that are not reserved."""
    for key, value in meta.items():
        if key in CAPTURE_KEYS:
            raise err(f"{name}: metadata key {key!r} is reserved")
        if isinstance(value, np.generic):
            meta[key] = value = value.item()
        if not isinstance(value, (str, int, float, bool)):
            raise err(f"{name}: metadata {key} = {value!r} is not a string, number or boolean")
        if isinstance(value, float) and not math.isfinite(value):
            raise err(f"{name}: metadata {key} = {value!r} is not finite")
    return dict(meta)


def _group_params(ch: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Stack k.R/k.G/k.B channels into k [H, W, 3]; other channels stay [H, W]."""
    out: dict[str, np.ndarray] = {}
    done: set[str] = set()
    for name in ch:
        base, dot, comp = name.rpartition(".")
        if dot and comp in RGB and all(f"{base}.{c}" in ch for c in RGB):
            if base not in out:
                out[base] = np.stack([ch[f"{base}.{c}"] for c in RGB], axis=-1)
            done.add(name)
    out.update({k: v for k, v in ch.items() if k not in done})
    return out
