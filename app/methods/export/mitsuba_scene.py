"""A Mitsuba 3 scene of the exported surface: the PLY mesh, the parameter textures in refscan's RIG BSDF
(plugin `refscan_rig`, sim/mitsuba/bsdf.py), an orthographic camera at one column and that column's rig lamp.

Mitsuba has no sensor for the rig's cylindrical scanner (one orthographic ray per pixel, the camera and its lamps
turning with the column). The scene's camera is the orthographic camera of one column j: it looks along -e_r of
phi_j from R_cam, up +z, with the rig's row pitch in both directions, so its middle image column is exactly the
rig's column j (rows upside down: Mitsuba's image row 0 is the top). The lamp is lamp p at its column-j
position. render.py beside the scene renders that camera, or the rig's exact pixel-centre rays column by column
with the lamp moved to its position at each column (RIG.md).
"""

from __future__ import annotations

import json
import math
import shutil
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from app.methods.export import mitsuba_render
from app.session.atomic import write_text
from estimation.core.rig import RigConfig, lamp_positions, rig_frames

SCENE_XML = "scene.xml"
RIG_JSON = "rig.json"
RENDER_PY = "render.py"
BSDF_PLUGIN = "refscan_rig"
# Scene version attribute: the Mitsuba 3 XML format.
SCENE_VERSION = "3.0.0"
# Path tracing depth of the scene's integrator (Mitsuba's `path`); render.py --max-depth overrides it.
MAX_DEPTH = 8
# Samples per pixel of the scene's sampler; render.py --spp overrides it.
SAMPLES = 64


@dataclass(frozen=True)
class ColumnCamera:
    """The orthographic camera of rig column j: position, target, the half-width it sees and its film size."""

    origin: np.ndarray
    target: np.ndarray
    half_width: float
    width: int
    height: int


def column_camera(rig: RigConfig, column: int) -> ColumnCamera:
    """The orthographic camera of column j: odd width so its middle pixel column is the rig's column j."""
    pitch = (rig.z_max - rig.z_min) / rig.n_rows
    half = math.ceil(rig.object_radius / pitch)
    width = 2 * half + 1
    e_r = rig_frames(rig)[0][column]
    z_mid = 0.5 * (rig.z_min + rig.z_max)
    return ColumnCamera(origin=rig.r_cam * e_r + np.array([0.0, 0.0, z_mid]), target=np.array([0.0, 0.0, z_mid]),
                        half_width=width * pitch / 2, width=width, height=rig.n_rows)


def _vec(v: np.ndarray) -> str:
    """'x, y, z' with full precision."""
    return ", ".join(repr(float(x)) for x in v)


def _sub(parent: ET.Element, tag: str, **attrib: str) -> ET.Element:
    return ET.SubElement(parent, tag, {k: str(v) for k, v in attrib.items()})


def _bitmap(parent: ET.Element, name: str, filename: str) -> None:
    """A bitmap texture read as stored: nearest texel (one per pixel), no colour conversion, wrapping in u."""
    t = _sub(parent, "texture", type="bitmap", name=name)
    _sub(t, "string", name="filename", value=filename)
    _sub(t, "string", name="filter_type", value="nearest")
    _sub(t, "boolean", name="raw", value="true")
    _sub(t, "string", name="wrap_mode", value="repeat")


def scene_xml(rig: RigConfig, lamp: int, column: int, mesh: str, textures: str) -> str:
    """The scene file (Mitsuba 3 XML)."""
    cam = column_camera(rig, column)
    pos = lamp_positions(rig)[lamp, column]
    scene = ET.Element("scene", version=SCENE_VERSION)
    _sub(scene, "default", name="spp", value=str(SAMPLES))
    _sub(scene, "default", name="max_depth", value=str(MAX_DEPTH))
    integ = _sub(scene, "integrator", type="path", id="integrator")
    _sub(integ, "integer", name="max_depth", value="$max_depth")
    sensor = _sub(scene, "sensor", type="orthographic", id="camera")
    tr = _sub(sensor, "transform", name="to_world")
    _sub(tr, "scale", x=repr(cam.half_width), y=repr(cam.half_width))
    _sub(tr, "lookat", origin=_vec(cam.origin), target=_vec(cam.target), up="0, 0, 1")
    sampler = _sub(sensor, "sampler", type="independent")
    _sub(sampler, "integer", name="sample_count", value="$spp")
    film = _sub(sensor, "film", type="hdrfilm")
    _sub(film, "integer", name="width", value=str(cam.width))
    _sub(film, "integer", name="height", value=str(cam.height))
    _sub(film, "rfilter", type="box")
    bsdf = _sub(scene, "bsdf", type=BSDF_PLUGIN, id="rig_bsdf")
    # One-sided: the scanned surface is seen from its front only, and where it covers a part twice (beyond the
    # axis) a ray that misses its own sheet must not be shaded by the back of the other sheet.
    _sub(bsdf, "boolean", name="two_sided", value="false")
    _bitmap(bsdf, "rho_d", f"{textures}/rho_d.exr")
    _bitmap(bsdf, "rho_s", f"{textures}/rho_s.exr")
    _bitmap(bsdf, "sigma", f"{textures}/sigma.exr")
    shape = _sub(scene, "shape", type="ply", id="surface")
    _sub(shape, "string", name="filename", value=mesh)
    _sub(shape, "boolean", name="flip_tex_coords", value="false")
    _sub(shape, "ref", id="rig_bsdf")
    emitter = _sub(scene, "emitter", type="point", id="lamp")
    _sub(emitter, "point", name="position", value=_vec(pos))
    _sub(emitter, "rgb", name="intensity", value=repr(float(rig.intensity * rig.lamp_gains[lamp])))
    ET.indent(scene)
    return '<?xml version="1.0" encoding="utf-8"?>\n' + ET.tostring(scene, encoding="unicode") + "\n"


def rig_json(rig: RigConfig, lamp: int, column: int) -> dict:
    """What render.py needs for the rig's own rays: the scan layout and the lamp's position at every column."""
    return {"n_rows": rig.n_rows, "n_cols": rig.n_cols, "z_min": rig.z_min, "z_max": rig.z_max, "r_cam": rig.r_cam,
            "object_radius": rig.object_radius,
            "lamp": lamp, "column": column, "lamp_intensity": float(rig.intensity * rig.lamp_gains[lamp]),
            "lamp_positions": lamp_positions(rig)[lamp].tolist()}


def write_mitsuba_scene(folder: Path, rig: RigConfig, lamp: int, column: int, mesh: str, textures: str
                        ) -> tuple[str, ...]:
    """Write scene.xml, rig.json and render.py into folder (the mesh and textures are written by the caller)."""
    write_text(folder / SCENE_XML, scene_xml(rig, lamp, column, mesh, textures))
    write_text(folder / RIG_JSON, json.dumps(rig_json(rig, lamp, column), indent=1) + "\n")
    shutil.copyfile(mitsuba_render.__file__, folder / RENDER_PY)
    return SCENE_XML, RIG_JSON, RENDER_PY
