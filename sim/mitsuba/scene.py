"""A built-in scene (sim/scenes.py) as a Mitsuba 3 scene: the geometry refscan's tracer intersects, the scene's
material at every point through `refscan_rig` BSDFs, and one point lamp.

Geometry: the analytic sphere is Mitsuba's `sphere`; each exact ellipsoid (the duck) is an `instance` of a unit
`sphere` under the affine map c + R diag(axes) u (a `sphere`'s own to_world refuses a non-uniform scale), so both
are intersected exactly as refscan does; every other scene is its triangle mesh, with the scene's welded vertex
normals where it shades smoothly. One difference: refscan moves hits on the vase's faceted mesh onto the exact
surface of revolution r(z); Mitsuba intersects the facets (up to 2e-5 m off in range, normals interpolated).

Material (evaluated through the scene's own material function, never re-derived):
- constant per face (sphere, duck, vfold, vfold-glossy, vgroove): the faces are split into one mesh (or shape) per
  distinct material, each with constant `rho_d`, `rho_s`, `sigma` textures;
- a UV-textured mesh (spot): the material is sampled at the centres of the texels of the mesh's texture image and
  given as bilinear `bitmap` textures; texture coordinates are mapped affinely so that Mitsuba's texel centres
  ((k + 0.5)/w) fall where refscan's bilinear lookup has them (u = k/(w - 1), v = 1 - k/(h - 1));
- varying with height only (the vase, whose mesh carries an exact surface of revolution): a one-column `bitmap`
  in v = (z - z_lo)/(z_hi - z_lo) with nearest lookup, HEIGHT_TEXEL tall texels; a band edge on a texel edge is
  exact (the vase's are), any other within one texel.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from sim.mitsuba.bsdf import PLUGIN
from sim.scenes import Scene

# Texel height of the vase's height texture: 0.25 mm puts its band edges (multiples of 52 mm above z = 0.02 m)
# exactly on texel edges.
HEIGHT_TEXEL = 0.25e-3
LAMP = "lamp"
# Watertight ray-triangle tests, as refscan's Embree scene (robust=True): the rig's pixel rays run exactly along
# mesh edges (column angles are multiples of the vase's meridians; y = 0 is a vfold grid line), and non-robust
# tests let some of them through the cracks.
Material = tuple[np.ndarray, np.ndarray, np.ndarray]


class SceneNotSupported(ValueError):
    """A scene whose material this module cannot hand to Mitsuba exactly."""


@dataclass(frozen=True)
class MitsubaScene:
    """The loaded Mitsuba scene and how it was made (kind: 'analytic', 'faces', 'uv' or 'height')."""

    scene: object
    material_kind: str
    shapes: int


def build_scene(mi: ModuleType, scene: Scene) -> MitsubaScene:
    """The Mitsuba scene of a built-in scene with one point lamp named LAMP (moved per column by the renderer)."""
    shapes, kind = _shapes(mi, scene)
    named: dict = {}
    for k, s in enumerate(shapes):
        named.update(s if isinstance(s, dict) and "type" not in s else {f"shape_{k}": s})
    d = {"type": "scene", "embree_use_robust_intersections": True, **named,
         LAMP: {"type": "point", "position": [0.0, 0.0, 0.0], "intensity": {"type": "uniform", "value": 1.0}}}
    return MitsubaScene(mi.load_dict(d), kind, len(shapes))


def _shapes(mi: ModuleType, scene: Scene) -> tuple[list, str]:
    if scene.sphere is not None:
        (c, r), mat = scene.sphere, _at_faces(scene, np.array([0]))
        return [{"type": "sphere", "center": list(map(float, c)), "radius": float(r),
                 "bsdf": _constant_bsdf(mat, 0)}], "analytic"
    if scene.ellipsoids:
        mats = _stack(_at_faces(scene, np.array([e.first_face for e in scene.ellipsoids])))
        table, which = np.unique(mats, axis=0, return_inverse=True)
        # One BSDF per distinct material, shared by reference: every BSDF instance is traced on every render call.
        shared = {f"material{k}": _constant_bsdf((table[:, 0:3], table[:, 3:6], table[:, 6]), k)
                  for k in range(len(table))}
        return [shared, *(_ellipsoid(mi, e, f"material{m}", k)
                          for k, (e, m) in enumerate(zip(scene.ellipsoids, which.ravel(), strict=True)))], "analytic"
    mesh = scene.mesh
    normals = scene.vertex_normals() if scene.smooth_normals else None
    faces = np.asarray(mesh.faces)
    per_face = _face_constant(scene)
    if per_face is not None:
        labels, table = per_face
        return [_mesh(mi, f"part{k}", mesh.vertices, faces[labels == k], normals, None,
                      _constant_bsdf(tuple(t[k:k + 1] for t in table), 0)) for k in range(len(table[0]))], "faces"
    uv = getattr(mesh.visual, "uv", None)
    if uv is not None:
        image = mesh.visual.material.image
        w, h = image.size
        tex_uv = np.column_stack([(uv[:, 0] * (w - 1) + 0.5) / w, ((1 - uv[:, 1]) * (h - 1) + 0.5) / h])
        bsdf = _texture_bsdf(mi, _bake_uv(scene, np.asarray(uv, np.float64), w, h), "bilinear", "repeat")
        return [_mesh(mi, "uv", mesh.vertices, faces, normals, tex_uv, bsdf)], "uv"
    if scene.revolution is not None:
        z_lo, z_hi = (float(b) for b in mesh.bounds[:, 2])
        n = max(1, round((z_hi - z_lo) / HEIGHT_TEXEL))
        v = (np.asarray(mesh.vertices)[:, 2] - z_lo) / (z_hi - z_lo)
        bsdf = _texture_bsdf(mi, _bake_height(scene, z_lo, z_hi, n), "nearest", "clamp")
        return [_mesh(mi, "height", mesh.vertices, faces, normals, np.column_stack([np.full_like(v, 0.5), v]),
                      bsdf)], "height"
    raise SceneNotSupported(f"scene {scene.name!r}: its material varies within faces and it has neither UVs nor a "
                            "surface of revolution; the Mitsuba renderer cannot give it exactly")


def _at_faces(scene: Scene, faces: np.ndarray, bary: np.ndarray | None = None) -> Material:
    """The scene's material at barycentric points of faces (the centroid by default)."""
    bary = np.full((len(faces), 2), 1.0 / 3.0) if bary is None else bary
    tri = np.asarray(scene.mesh.vertices)[np.asarray(scene.mesh.faces)[faces]]
    pts = (1 - bary.sum(1))[:, None] * tri[:, 0] + bary[:, :1] * tri[:, 1] + bary[:, 1:] * tri[:, 2]
    rd, rs, sg = scene.material(faces, bary, pts)
    return np.asarray(rd, np.float64), np.asarray(rs, np.float64), np.asarray(sg, np.float64)


def _stack(mat: Material) -> np.ndarray:
    return np.column_stack([mat[0], mat[1], mat[2]])


def _face_constant(scene: Scene) -> tuple[np.ndarray, Material] | None:
    """(label per face, material table) when the material is the same at every corner and the centroid of every
    face; None otherwise."""
    faces = np.arange(len(scene.mesh.faces))
    centre = _stack(_at_faces(scene, faces))
    for corner in ((0.0, 0.0), (1.0, 0.0), (0.0, 1.0)):
        if not np.array_equal(_stack(_at_faces(scene, faces, np.tile(corner, (len(faces), 1)))), centre):
            return None
    table, labels = np.unique(centre, axis=0, return_inverse=True)
    return labels.ravel(), (table[:, 0:3], table[:, 3:6], table[:, 6])


def _bake_uv(scene: Scene, uv: np.ndarray, w: int, h: int) -> Material:
    """The material at the centre of every texel (y from the image's top) of a UV-mapped mesh, [h, w, ...].

    Any face's barycentric coordinates reach any UV by affine extension; the face with the largest UV area is used.
    """
    faces = np.asarray(scene.mesh.faces)
    c = uv[faces]
    e1, e2 = c[:, 1] - c[:, 0], c[:, 2] - c[:, 0]
    area = np.abs(e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0])
    f = int(np.argmax(area))
    y, x = np.mgrid[0:h, 0:w]
    target = np.column_stack([x.ravel() / (w - 1), 1.0 - y.ravel() / (h - 1)])
    basis = np.column_stack([c[f, 1] - c[f, 0], c[f, 2] - c[f, 0]])
    bary = np.linalg.solve(basis, (target - c[f, 0]).T).T
    rd, rs, sg = _at_faces(scene, np.full(len(bary), f), bary)
    return rd.reshape(h, w, 3), rs.reshape(h, w, 3), sg.reshape(h, w)


def _bake_height(scene: Scene, z_lo: float, z_hi: float, n: int) -> Material:
    """The material at the centre height of each of n texels from z_lo (row 0) to z_hi, [n, 1, ...]."""
    z = z_lo + (np.arange(n) + 0.5) * (z_hi - z_lo) / n
    rd, rs, sg = scene.material(np.zeros(n, np.int64), np.zeros((n, 2)), np.column_stack([0 * z, 0 * z, z]))
    return (np.asarray(rd, np.float64).reshape(n, 1, 3), np.asarray(rs, np.float64).reshape(n, 1, 3),
            np.asarray(sg, np.float64).reshape(n, 1))


def _constant_bsdf(mat: Material, k: int) -> dict:
    rd, rs, sg = mat
    return {"type": PLUGIN, "rho_d": {"type": "rgb", "value": rd[k].tolist()},
            "rho_s": {"type": "rgb", "value": rs[k].tolist()}, "sigma": float(sg[k])}


def _texture_bsdf(mi: ModuleType, mat: Material, filter_type: str, wrap: str):
    def bitmap(a: np.ndarray) -> dict:
        a = np.ascontiguousarray(a if a.ndim == 3 else a[..., None], np.float32)
        return {"type": "bitmap", "bitmap": mi.Bitmap(a), "raw": True, "filter_type": filter_type,
                "wrap_mode": wrap}

    return mi.load_dict({"type": PLUGIN, "rho_d": bitmap(mat[0]), "rho_s": bitmap(mat[1]), "sigma": bitmap(mat[2])})


def _ellipsoid(mi: ModuleType, e, material: str, k: int) -> dict:
    """A shapegroup (a unit sphere with the ellipsoid's BSDF) and its instance under c + R diag(axes) u."""
    axes = np.asarray(e.axes, np.float64)
    m = np.eye(4)
    m[:3, :3] = np.asarray(e.rotation) * (axes / axes.min())[None, :]
    m[:3, 3] = e.centre
    group = f"ellipsoid{k}"
    # The sphere's radius is the smallest semi-axis, so the instance only stretches (scales >= 1): Mitsuba's
    # instanced sphere test is exact to ~1e-8 m that way, but off by up to 1 % of the radius when the instance
    # shrinks it (a unit sphere scaled to centimetres, or a leg's 0.01 m axes under a 0.042 m sphere; measured).
    return {group: {"type": "shapegroup", "s": {"type": "sphere", "radius": float(axes.min()),
                                                "bsdf": {"type": "ref", "id": material}}},
            f"{group}_instance": {"type": "instance", "shapegroup": {"type": "ref", "id": group},
                                  "to_world": mi.ScalarTransform4f(m)}}


def _mesh(mi: ModuleType, name: str, vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray | None,
          uv: np.ndarray | None, bsdf) -> object:
    """A Mitsuba mesh of the faces used (vertices renumbered), with vertex normals and UVs where given."""
    import drjit as dr  # lazy: Dr.Jit comes with the optional Mitsuba extra

    used, local = np.unique(faces, return_inverse=True)
    props = mi.Properties()
    props["bsdf"] = mi.load_dict(bsdf) if isinstance(bsdf, dict) else bsdf
    mesh = mi.Mesh(name, len(used), len(faces), props, has_vertex_normals=normals is not None,
                   has_vertex_texcoords=uv is not None)
    p = mi.traverse(mesh)
    p["vertex_positions"] = dr.ravel(mi.Point3f(*np.asarray(vertices)[used].T.astype(np.float32)))
    p["faces"] = dr.ravel(mi.Vector3u(*local.reshape(-1, 3).T.astype(np.uint32)))
    if normals is not None:
        p["vertex_normals"] = dr.ravel(mi.Vector3f(*np.asarray(normals)[used].T.astype(np.float32)))
    if uv is not None:
        p["vertex_texcoords"] = dr.ravel(mi.Point2f(*np.asarray(uv)[used].T.astype(np.float32)))
    p.update()
    return mesh


def lamp_key(name: str = LAMP) -> tuple[str, str]:
    """The scene-parameter keys of the lamp's position and intensity."""
    return f"{name}.position", f"{name}.intensity.value"




def as_intersected(scene: Scene) -> Scene:
    """The scene as Mitsuba intersects it, for refscan's tracer: the vase without its exact surface of revolution
    (its faceted mesh, as Mitsuba sees it); every other built-in scene unchanged."""
    return dataclasses.replace(scene, revolution=None) if scene.revolution is not None else scene
