"""Wavefront OBJ + MTL of the exported surface, textured with the parameter maps.

OBJ counts a texture coordinate's v from the bottom edge of the image, and the textures are stored as
params.exr stores them (row 0 first, at the top of the file), so vt = (u, 1 - v) of the surface's UVs.
"""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np

from app.methods.export.surface import ExportSurface
from app.session.atomic import write_text

MATERIAL = "refscan"
# significant digits of the OBJ's decimal numbers: float32 positions and UVs survive the round trip
DIGITS = 9


def _rows(prefix: str, a: np.ndarray) -> str:
    """Lines 'prefix a0 a1 ...' for every row of a."""
    buf = io.StringIO()
    np.savetxt(buf, a, fmt=f"{prefix} " + " ".join([f"%.{DIGITS}g"] * a.shape[1]))
    return buf.getvalue()


def obj_text(s: ExportSurface, mtl_name: str, comments: list[str]) -> str:
    """The OBJ file: positions, texture coordinates, normals (one of each per vertex) and the faces."""
    vt = np.stack([s.uv[:, 0], 1.0 - s.uv[:, 1]], axis=1)
    f = s.faces + 1
    faces = io.StringIO()
    np.savetxt(faces, np.repeat(f, 3, axis=1), fmt="f %d/%d/%d %d/%d/%d %d/%d/%d")
    head = "".join(f"# {c}\n" for c in comments)
    return (f"{head}mtllib {mtl_name}\no refscan_surface\n" + _rows("v", s.vertices) + _rows("vt", vt)
            + _rows("vn", s.normals) + f"usemtl {MATERIAL}\n" + faces.getvalue())


def mtl_text(textures: str, comments: list[str]) -> str:
    """The MTL file: the diffuse map is the sRGB preview of rho_d; the real values are in the EXRs beside it."""
    head = "".join(f"# {c}\n" for c in comments)
    return (f"{head}# rho_d, rho_s, sigma (float, as estimated): {textures}/rho_d.exr, {textures}/rho_s.exr, "
            f"{textures}/sigma.exr; flags: {textures}/flags.exr\n"
            f"newmtl {MATERIAL}\nKa 0 0 0\nKd 1 1 1\nKs 0 0 0\nillum 1\nmap_Kd {textures}/rho_d.png\n")


def write_obj(folder: Path, stem: str, s: ExportSurface, textures: str, comments: list[str]) -> tuple[str, str]:
    """Write stem.obj and stem.mtl into folder, atomically; returns their file names."""
    obj_name, mtl_name = f"{stem}.obj", f"{stem}.mtl"
    write_text(folder / mtl_name, mtl_text(textures, comments))
    write_text(folder / obj_name, obj_text(s, mtl_name, comments))
    return obj_name, mtl_name
