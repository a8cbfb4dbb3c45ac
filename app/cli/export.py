"""`refscan export`: its argument parser and command."""

from __future__ import annotations

import argparse

from app.methods.export import FORMATS, export_session
from app.session.store import Session


def add_parser(sub: argparse._SubParsersAction) -> None:
    """Add the export sub-command to the refscan parser."""
    p = sub.add_parser("export", help="write a method's estimate on the scanned surface as PLY, OBJ, glTF or a "
                                      "Mitsuba 3 scene (docs/export.md)")
    p.add_argument("session")
    p.add_argument("--method", required=True, help="whose results: local (I), radiosity (II), photon (III), or a "
                                                   "results/ folder name")
    p.add_argument("--format", required=True, help=f"one of {', '.join(FORMATS)}: ply, obj (+ mtl), gltf (+ bin) "
                                                    "or a mitsuba scene")
    p.add_argument("--out", required=True, help="new folder for the files (must not exist; nothing is overwritten)")
    p.add_argument("--lamp", type=int, help="mitsuba: the rig lamp of the scene (default: the first captured lamp "
                                            "used for estimation)")
    p.add_argument("--column", type=int, default=0, help="mitsuba: the column of the scene's camera and lamp "
                                                         "(default 0)")
    p.add_argument("--upright", action="store_true", help="also write the textures flipped (top row first) for "
                                                          "image viewers, in textures/upright/")


def cmd_export(a: argparse.Namespace) -> int:
    """refscan export."""
    result = export_session(Session.open(a.session), a.method, a.format, a.out, lamp=a.lamp, column=a.column,
                            upright=a.upright)
    print(f"wrote {a.format} export of {result.method} to {result.out}: {result.vertices} vertices, "
          f"{result.faces} faces, {len(result.files)} files")
    if result.gltf_error is not None:
        e = result.gltf_error
        print(f"glTF material against eq. 1: mean relative difference {100 * e.rig.mean:.1f}% at the rig's "
              f"directions, {100 * e.hemisphere.mean:.1f}% over the hemisphere")
    return 0


COMMANDS = {"export": cmd_export}
