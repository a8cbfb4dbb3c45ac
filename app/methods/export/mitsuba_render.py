"""render.py of a scene exported by `refscan export --format mitsuba`: render it with Mitsuba 3.

    python render.py                      # the scene's camera (orthographic, rig column j) -> camera.exr
    python render.py --rig                # the rig's own pixel-centre rays, lamp moved per column -> rig.exr

--rig renders exactly what the rig captures (RIG.md): pixel (i, j) is the ray from R_cam e_r(phi_j) + z_i e_z
along -e_r(phi_j), z_i = z_min + (i + 0.5)(z_max - z_min)/n_rows, phi_j = 2 pi j/n_cols, lit by the lamp at its
position for column j (rig.json). Its image is stored as refscan stores captures (row 0, the bottom, first), so
it compares pixel for pixel with captures/lamp_XXX.exr. Needs Mitsuba 3 (`pip install mitsuba`; the CPU variant
needs libLLVM, see refscan's docs/export.md) and refscan's RIG BSDF plugin (sim/mitsuba/bsdf.py, register()).
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
# Mitsuba variant used unless --variant says otherwise: the vectorised CPU one.
DEFAULT_VARIANT = "llvm_ad_rgb"
# Every pixel-centre ray passes exactly through its own mesh vertex (the mesh is made from the range image), and
# Mitsuba's ray-triangle test is not watertight there: on a 128x128 vase 16 % of those rays fell through between
# the six triangles meeting at the vertex. --rig therefore moves each ray by these fractions of a pixel along
# +e_t (towards column j+1) and +z (towards row i+1), unequal so it lands inside one triangle, not on a diagonal.
# Measured on 32x32 and 128x128 ducks and a 128x128 vase (docs/export.md): 1e-6 still falls through (13 % of the
# vase's rays), 1e-3 and 1e-4 move hits on the duck's grazing faces far enough to change their shading; 1e-5
# does neither.
NUDGE_COLUMN, NUDGE_ROW = 1e-5, 2e-5


def rig_rays(layout: dict, nudge: tuple[float, float] = (0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """The rig's pixel-centre rays: origins and unit directions [n_rows, n_cols, 3] (RIG.md, Frame and rotation).

    nudge = (column, row) fractions of a pixel: the origins move by that much along +e_t (at the radius of the
    object cylinder, 1/n_cols of a turn being a pixel) and +z.
    """
    rows, cols = int(layout["n_rows"]), int(layout["n_cols"])
    phi = 2.0 * np.pi * np.arange(cols) / cols
    e_r = np.stack([np.cos(phi), np.sin(phi), np.zeros(cols)], axis=-1)
    e_t = np.stack([-np.sin(phi), np.cos(phi), np.zeros(cols)], axis=-1)
    pitch_z = (layout["z_max"] - layout["z_min"]) / rows
    pitch_t = 2.0 * np.pi * layout["object_radius"] / cols
    z = layout["z_min"] + (np.arange(rows) + 0.5 + nudge[1]) * pitch_z
    origins = (layout["r_cam"] * e_r + nudge[0] * pitch_t * e_t)[None, :, :] + z[:, None, None] * np.array([0, 0, 1.0])
    return origins, np.broadcast_to(-e_r[None, :, :], origins.shape).copy()


def column_radiance(values: np.ndarray, n: int) -> np.ndarray:
    """Mitsuba's per-lane RGB as [n, 3], whichever way round the array came back."""
    a = np.asarray(values, np.float64)
    return a.T if a.shape == (3, n) else a.reshape(n, 3)


def render_rig(mi: object, scene: object, layout: dict, spp: int, seed: int) -> np.ndarray:
    """Radiance [n_rows, n_cols, 3] along the rig's rays, spp paths each, the lamp at its column's position."""
    import drjit as dr  # lazy: Mitsuba's array library, present only where Mitsuba is installed

    origins, dirs = rig_rays(layout, (NUDGE_COLUMN, NUDGE_ROW))
    rows, cols = origins.shape[:2]
    params = mi.traverse(scene)
    integrator = scene.integrator()
    sampler = mi.load_dict({"type": "independent"})
    image = np.zeros((rows, cols, 3))
    for j in range(cols):
        params["lamp.position"] = dr.opaque(mi.Point3f, layout["lamp_positions"][j])
        params.update()
        o = np.repeat(origins[:, j], spp, axis=0).astype(np.float32)
        d = np.repeat(dirs[:, j], spp, axis=0).astype(np.float32)
        sampler.seed(seed + j, len(o))
        ray = mi.Ray3f(mi.Point3f(o[:, 0], o[:, 1], o[:, 2]), mi.Vector3f(d[:, 0], d[:, 1], d[:, 2]))
        spec, _, _ = integrator.sample(scene, sampler, ray)
        image[:, j] = column_radiance(spec, len(o)).reshape(rows, spp, 3).mean(axis=1)
    return image


def main(argv: list[str] | None = None) -> int:
    """Render the scene's camera, or with --rig the rig's own rays; writes an EXR."""
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--rig", action="store_true", help="the rig's cylindrical pixel-centre rays (rig.json)")
    ap.add_argument("--spp", type=int, default=64, help="paths per pixel (default 64)")
    ap.add_argument("--max-depth", type=int, default=8, help="Mitsuba path depth (2 = direct light only)")
    ap.add_argument("--variant", default=DEFAULT_VARIANT, help=f"Mitsuba variant (default {DEFAULT_VARIANT})")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", help="output EXR (default camera.exr or rig.exr here)")
    a = ap.parse_args(argv)
    try:
        import mitsuba as mi  # lazy: optional; this file is also imported by refscan, where Mitsuba may be absent
    except ImportError:
        print("render.py: error: Mitsuba 3 is not installed (pip install mitsuba)", file=sys.stderr)
        return 2
    mi.set_variant(a.variant)
    from sim.mitsuba.bsdf import register  # lazy: refscan's RIG BSDF plugin, registered before the scene loads

    register()
    scene = mi.load_file(str(HERE / "scene.xml"), spp=str(a.spp), max_depth=str(a.max_depth))
    if a.rig:
        layout = json.loads((HERE / "rig.json").read_text())
        image = render_rig(mi, scene, layout, a.spp, a.seed)
        out = a.out or str(HERE / "rig.exr")
        mi.Bitmap(image.astype(np.float32)).write(out)
    else:
        out = a.out or str(HERE / "camera.exr")
        mi.util.write_bitmap(out, mi.render(scene, spp=a.spp, seed=a.seed))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
