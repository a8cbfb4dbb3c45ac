"""`refscan export`: a session's range-derived surface with one method's estimated parameters, as PLY, OBJ,
glTF 2.0 or a Mitsuba 3 scene (docs/export.md)."""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

from app.methods.export.gltf import decode_material, encode_material, surface_material, write_gltf
from app.methods.export.gltf_brdf import ALPHA_PER_SIGMA
from app.methods.export.gltf_error import MappingError, mapping_error
from app.methods.export.mitsuba_scene import write_mitsuba_scene
from app.methods.export.obj import write_obj
from app.methods.export.ply import VERTEX_PROPERTIES, write_ply
from app.methods.export.surface import ExportSurface, export_surface
from app.methods.export.textures import write_parameter_textures
from app.methods.pipeline import METHOD_ALIASES
from app.session.atomic import atomic_dir, write_text
from app.session.store import Session, software_version

FORMATS = ("ply", "obj", "gltf", "mitsuba")
MANIFEST = "export.json"
STEM = "mesh"          # mesh.ply, mesh.obj + mesh.mtl, mesh.gltf + mesh.bin
TEXTURES = "textures"  # the folder of the parameter textures, beside the mesh


class ExportError(ValueError):
    """The export cannot be made as asked; the one-line message says why."""


@dataclass(frozen=True)
class ExportResult:
    """What an export wrote: the folder, its files (relative to it) and the figures the format carries."""

    out: Path
    format: str
    method: str
    files: tuple[str, ...]
    vertices: int
    faces: int
    lamp: int | None = None                   # mitsuba: the rig lamp of the scene
    column: int | None = None                 # mitsuba: the column its camera and lamp stand at
    gltf_error: MappingError | None = None    # gltf: the material's measured difference from eq. 1
    notes: dict = field(default_factory=dict)

    def to_json(self) -> dict:
        """The result as the JSON object written to export.json."""
        out = {"format": self.format, "method": self.method, "files": list(self.files), "vertices": self.vertices,
               "faces": self.faces, **self.notes}
        if self.lamp is not None:
            out["lamp"], out["column"] = self.lamp, self.column
        if self.gltf_error is not None:
            out["gltf_error"] = self.gltf_error.to_json()
        return out


def resolve_method(session: Session, method: str) -> str:
    """The results/<method> folder name for a method name or alias (I, II, III); ExportError when it has none."""
    have = session.results_methods()
    name = method if method in have else METHOD_ALIASES.get(method.lower(), method)
    if name not in have:
        raise ExportError(f"session {session.path} has no results for method {method!r} (it has: "
                          f"{', '.join(have) or 'none; run refscan estimate first'})")
    return name


def _default_lamp(session: Session) -> int:
    """The first captured lamp that was used for estimation (else the first captured, else lamp 0)."""
    captured = session.captured_lamps()
    used = [p for p in captured if p not in set(session.held_out)]
    return (used or captured or [0])[0]


def _comments(session: Session, method: str) -> list[str]:
    return [f"refscan {software_version()} export of session {session.path.name}, method {method}",
            "uv = ((column + 0.5) / n_cols, (row + 0.5) / n_rows), row 0 = the bottom (z_min), first scanline of "
            "the textures"]


def export_session(session: Session, method: str, fmt: str, out: str | Path, *, lamp: int | None = None,
                   column: int = 0, upright: bool = False) -> ExportResult:
    """Write the surface with results/<method>/params.exr as `fmt` into the new folder `out` (never overwritten:
    it must not exist, or be empty). The folder is built beside `out` and renamed when complete.

    lamp and column choose the Mitsuba scene's rig lamp (default: the first captured lamp used for estimation)
    and the column its camera and lamp stand at; upright adds copies of the textures flipped for image viewers.
    """
    if fmt not in FORMATS:
        raise ExportError(f"unknown format {fmt!r}; choose one of: {', '.join(FORMATS)}")
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ExportError(f"{out} already exists; choose a new --out folder (nothing is overwritten)")
    method = resolve_method(session, method)
    rig = session.rig
    lamp = _default_lamp(session) if lamp is None else lamp
    if fmt == "mitsuba":
        if not 0 <= lamp < rig.n_lamps:
            raise ExportError(f"--lamp {lamp} is invalid; expected 0..{rig.n_lamps - 1}")
        if not 0 <= column < rig.n_cols:
            raise ExportError(f"--column {column} is invalid; expected 0..{rig.n_cols - 1}")
    surface = export_surface(session, method)
    comments = _comments(session, method)
    with atomic_dir(out) as tmp:
        textures = write_parameter_textures(tmp / TEXTURES, surface.maps, upright=upright)
        files = [f"{TEXTURES}/{f}" for f in textures.files]
        notes = {"session": str(session.path), "uv": comments[1],
                 "rho_s_png_scale": textures.rho_s_png_scale, "sigma_png_scale": textures.sigma_png_scale}
        result = _write_format(tmp, fmt, surface, session, method, lamp, column, comments, notes)
        result = ExportResult(out, fmt, method, (*result.files, *files, MANIFEST), result.vertices, result.faces,
                              result.lamp, result.column, result.gltf_error, result.notes)
        write_text(tmp / MANIFEST, json.dumps(result.to_json(), indent=2) + "\n")
    return result


def _write_format(folder: Path, fmt: str, s: ExportSurface, session: Session, method: str, lamp: int, column: int,
                  comments: list[str], notes: dict) -> ExportResult:
    """The format's own files in folder."""
    base = {"format": fmt, "method": method, "vertices": len(s.vertices), "faces": len(s.faces)}
    if fmt in ("ply", "mitsuba"):
        write_ply(folder / f"{STEM}.ply", s, comments)
        notes = {**notes, "ply_properties": [name for name, _, _ in VERTEX_PROPERTIES],
                 "mitsuba_attributes": list(dict.fromkeys(a for _, _, a in VERTEX_PROPERTIES
                                                          if a.startswith("vertex_")))}
        files: tuple[str, ...] = (f"{STEM}.ply",)
        if fmt == "ply":
            return ExportResult(folder, files=files, notes=notes, **base)
        files += write_mitsuba_scene(folder, session.rig, lamp, column, f"{STEM}.ply", TEXTURES)
        return ExportResult(folder, files=files, lamp=lamp, column=column, notes=notes, **base)
    if fmt == "obj":
        return ExportResult(folder, files=write_obj(folder, STEM, s, TEXTURES, comments), notes=notes, **base)
    encoded = encode_material(surface_material(s))
    error = mapping_error(s, decode_material(encoded), session.rig, session.captured_lamps())
    extras = {"refscan": {"method": method, "alpha_per_sigma": ALPHA_PER_SIGMA, "mapping": "docs/export.md",
                          "error": error.to_json()}}
    files = write_gltf(folder, STEM, s, TEXTURES, encoded, extras)
    return ExportResult(folder, files=files, gltf_error=error, notes=notes, **base)
