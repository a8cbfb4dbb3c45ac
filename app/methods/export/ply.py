"""Binary little-endian PLY of the exported surface, with the parameters as vertex properties.

Property names follow Mitsuba 3's `ply` loader (src/shapes/ply.h, find_other_fields), which turns properties
`{prefix}_{r|g|b}` into the mesh attribute `vertex_{prefix}_color`, `{prefix}_{0}` into `vertex_{prefix}` and
`red green blue` into `vertex_color`, so a `mesh_attribute` texture reads them by those names. trimesh and MeshLab
read x y z, nx ny nz, u v and red green blue as position, normal, texture coordinate and vertex colour.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from app.methods.export.surface import ExportSurface
from app.methods.export.textures import srgb_encode, to_bytes
from app.session.atomic import write_bytes

# (PLY property, numpy type, Mitsuba mesh attribute it becomes)
VERTEX_PROPERTIES = (
    ("x", "<f4", "position"), ("y", "<f4", "position"), ("z", "<f4", "position"),
    ("nx", "<f4", "normal"), ("ny", "<f4", "normal"), ("nz", "<f4", "normal"),
    ("u", "<f4", "uv"), ("v", "<f4", "uv"),
    ("red", "u1", "vertex_color"), ("green", "u1", "vertex_color"), ("blue", "u1", "vertex_color"),
    ("rho_d_r", "<f4", "vertex_rho_d_color"), ("rho_d_g", "<f4", "vertex_rho_d_color"),
    ("rho_d_b", "<f4", "vertex_rho_d_color"),
    ("rho_s_r", "<f4", "vertex_rho_s_color"), ("rho_s_g", "<f4", "vertex_rho_s_color"),
    ("rho_s_b", "<f4", "vertex_rho_s_color"),
    ("sigma_0", "<f4", "vertex_sigma"),
    ("flags_0", "<f4", "vertex_flags"),
)
PLY_TYPES = {"<f4": "float", "u1": "uchar", "<i4": "int"}
# float32 holds every integer below 2**24 exactly; the flag words use bits 0..20 (estimation/core/states.py).
FLOAT_EXACT_INT = 2 ** 24


def vertex_records(s: ExportSurface) -> np.ndarray:
    """The vertex element as a structured array in VERTEX_PROPERTIES order."""
    if s.flags.size and int(s.flags.max()) >= FLOAT_EXACT_INT:
        raise ValueError(f"flag word {int(s.flags.max()):#x} does not fit the PLY's float flags_0 exactly")
    rec = np.zeros(len(s.vertices), dtype=[(name, t) for name, t, _ in VERTEX_PROPERTIES])
    columns = {"x": s.vertices[:, 0], "y": s.vertices[:, 1], "z": s.vertices[:, 2],
               "nx": s.normals[:, 0], "ny": s.normals[:, 1], "nz": s.normals[:, 2], "u": s.uv[:, 0], "v": s.uv[:, 1],
               "sigma_0": s.sigma, "flags_0": s.flags}
    colour = to_bytes(srgb_encode(s.rho_d))
    for k, c in enumerate("rgb"):
        columns[("red", "green", "blue")[k]] = colour[:, k]
        columns[f"rho_d_{c}"] = s.rho_d[:, k]
        columns[f"rho_s_{c}"] = s.rho_s[:, k]
    for name, _, _ in VERTEX_PROPERTIES:
        rec[name] = columns[name]
    return rec


def ply_header(n_vertices: int, n_faces: int, comments: list[str]) -> bytes:
    """The PLY header (binary_little_endian 1.0) for the vertex and face elements."""
    lines = ["ply", "format binary_little_endian 1.0", *(f"comment {c}" for c in comments),
             f"element vertex {n_vertices}",
             *(f"property {PLY_TYPES[t]} {name}" for name, t, _ in VERTEX_PROPERTIES),
             f"element face {n_faces}", "property list uchar int vertex_indices", "end_header"]
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path: Path, s: ExportSurface, comments: list[str]) -> None:
    """Write the surface as a binary little-endian PLY, atomically."""
    faces = np.zeros(len(s.faces), dtype=[("n", "u1"), ("i", "<i4", (3,))])
    faces["n"] = 3
    faces["i"] = s.faces
    body = vertex_records(s).tobytes() + faces.tobytes()
    write_bytes(path, ply_header(len(s.vertices), len(s.faces), comments) + body)
