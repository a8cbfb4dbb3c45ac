"""A built-in scene (sim/scenes.py) as a Mitsuba 3 scene: the geometry refscan's tracer intersects, the scene's
material at every point through `refscan_rig` BSDFs, and one point lamp.

Geometry: the analytic sphere is Mitsuba's `sphere`; each exact ellipsoid (the duck) is an `instance` of a unit
`sphere` under the affine map c + R diag(axes) u (a `sphere`'s own to_world refuses a non-uniform scale), so both
are intersected exactly as refscan does; every other scene is its triangle mesh, with the scene's welded vertex
normals where it shades smoothly. One difference: refscan moves hits on the faceted meshes of the bodies of
revolution (vase, grooves) onto their exact surface r(z) and shades them with its normal; Mitsuba intersects
the facets and shades them flat (the vase's are up to 2e-5 m off in range); `as_intersected` gives refscan's
tracer the facets too, for the cross-check.

Material (evaluated through the scene's own material function, never re-derived):
- constant per face (sphere, duck, vfold, vfold-glossy, vgroove, facets): the faces are split into one mesh (or
  shape) per distinct material, each with constant `rho_d`, `rho_s`, `sigma` textures;
- a UV-textured mesh (spot, spot-smooth): the material is sampled at the centres of the texels of the mesh's
  texture image and given as bilinear `bitmap` textures; texture coordinates are mapped affinely so that
  Mitsuba's texel centres ((k + 0.5)/w) fall where refscan's bilinear lookup has them (u = k/(w - 1),
  v = 1 - k/(h - 1));
- piecewise constant on a body of revolution in sectors of phi and bands of z (the vase's bands; the grooves'
  16 sectors x 7 bands): the sweeps of `material_edges` find the angles and heights where the material changes
  (bisected to float64), the mesh is cut exactly along those planes (`cut_by_plane`: every piece lies in its
  face's plane), every piece gets the material at its centroid, checked at its corners (moved 1e-3 of the way to
  the centroid), and the pieces are grouped as for constant-per-face materials. Each piece is shaded with its
  parent face's normal (flat) or the parent's interpolated vertex normals (smooth), so the cuts change nothing
  but where the material changes. A texture in (phi, z) could not be exact: interpolated texture coordinates run
  linearly along a facet's chord, the angle does not, and the cap fans meet at the pole.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from types import ModuleType

import numpy as np

from sim.mitsuba.bsdf import PLUGIN
from sim.scenes import Scene

# Samples per sweep and sweeps per direction when looking for the angles and heights where a body of
# revolution's material changes: steps of 7.7e-4 rad and 1/8192 of the height (32 um on the vase) between
# samples; two edges closer than a step could be taken for one (the pieces' corner check catches that where
# the missed edge passes near a piece's corner or centroid, not always).
EDGE_SAMPLES = 8192
EDGE_SWEEPS = 32
# Bisection steps from a sample step down to float64's resolution (2^-60 of it).
EDGE_BISECTIONS = 60
# Edges found by different sweeps this close (rad or m) are one edge.
EDGE_MERGE = 1e-9
# A vertex this close (m) to a cutting plane is on it: no sliver is cut off.
CUT_SNAP = 1e-12
# The corner check's points: each piece's corners moved this fraction of the way to its centroid.
CORNER_INSET = 1e-3
LAMP = "lamp"
# Watertight ray-triangle tests, as refscan's Embree scene (robust=True): the rig's pixel rays run exactly along
# mesh edges (column angles are multiples of the vase's meridians; y = 0 is a vfold grid line), and non-robust
# tests let some of them through the cracks.
Material = tuple[np.ndarray, np.ndarray, np.ndarray]


class SceneNotSupported(ValueError):
    """A scene whose material this module cannot hand to Mitsuba exactly."""


@dataclass(frozen=True)
class MitsubaScene:
    """The loaded Mitsuba scene and how it was made (kind: 'analytic', 'faces', 'uv' or 'cut')."""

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
        phi_edges, z_edges = material_edges(scene)
        planes = [(np.array([-np.sin(a), np.cos(a), 0.0]), 0.0) for a in _planes_through_axis(phi_edges)]
        planes += [(np.array([0.0, 0.0, 1.0]), float(z)) for z in z_edges]
        vertices, pieces, parent = np.asarray(mesh.vertices, np.float64), faces, np.arange(len(faces))
        for normal, offset in planes:
            vertices, pieces, parent = cut_by_plane(vertices, pieces, parent, normal, offset)
        labels, table = _piece_materials(scene, vertices, pieces, parent)
        corner_n = _piece_normals(scene, vertices, pieces, parent)
        return [_mesh(mi, f"cut{k}", vertices[pieces[labels == k]].reshape(-1, 3),
                      np.arange(3 * int((labels == k).sum())).reshape(-1, 3), corner_n[labels == k].reshape(-1, 3),
                      None, _constant_bsdf(tuple(t[k:k + 1] for t in table), 0)) for k in range(len(table[0]))], "cut"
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


def _revolution_material(scene: Scene, phi: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The material [n, 7] on a body of revolution's exact surface at angles phi and heights z (its profile)."""
    r = scene.revolution[0](z)
    pts = np.column_stack([r * np.cos(phi), r * np.sin(phi), z])
    n = len(pts)
    return _stack(tuple(np.asarray(a, np.float64).reshape(n, -1)
                        for a in scene.material(np.zeros(n, np.int64), np.zeros((n, 2)), pts)))


def _edges_along(material: Callable[[np.ndarray, np.ndarray], np.ndarray], lines: np.ndarray, grid: np.ndarray
                 ) -> np.ndarray:
    """Where material(line, t) changes along t, on each line: bracketed between grid samples, then bisected."""
    line, t = np.meshgrid(lines, grid, indexing="ij")
    m = material(line.ravel(), t.ravel()).reshape(len(lines), len(grid), -1)
    i, k = np.nonzero((m[:, 1:] != m[:, :-1]).any(axis=-1))
    if not len(i):
        return np.empty(0)
    at, lo, hi, before = lines[i], grid[k], grid[k + 1], m[i, k]
    for _ in range(EDGE_BISECTIONS):
        mid = 0.5 * (lo + hi)
        same = (material(at, mid) == before).all(axis=-1)
        lo, hi = np.where(same, mid, lo), np.where(same, hi, mid)
    return _merged(hi)


def _merged(values: np.ndarray) -> np.ndarray:
    """Sorted values with runs closer than EDGE_MERGE replaced by their first."""
    v = np.sort(values)
    return v[np.concatenate([[True], np.diff(v) > EDGE_MERGE])] if len(v) else v


def material_edges(scene: Scene) -> tuple[np.ndarray, np.ndarray]:
    """(angles, heights) where a body of revolution's material changes on its surface z_lo <= z <= z_hi: sweeps
    round the axis at EDGE_SWEEPS heights and along the profile at EDGE_SWEEPS angles."""
    _, z_lo, z_hi = scene.revolution
    heights = z_lo + (np.arange(EDGE_SWEEPS) + 0.5) * (z_hi - z_lo) / EDGE_SWEEPS
    angles = 2 * np.pi * (np.arange(EDGE_SWEEPS) + 0.5) / EDGE_SWEEPS
    phi = _edges_along(lambda z, a: _revolution_material(scene, a, z), heights,
                       np.linspace(0.0, 2 * np.pi, EDGE_SAMPLES + 1))
    z = _edges_along(lambda a, zz: _revolution_material(scene, a, zz), angles,
                     np.linspace(z_lo, z_hi, EDGE_SAMPLES + 1))
    return phi, z


def _planes_through_axis(angles: np.ndarray) -> np.ndarray:
    """The angles in [0, pi) of the planes through the z axis that contain the half-planes at `angles`."""
    return _merged(np.mod(angles, np.pi))


def cut_by_plane(vertices: np.ndarray, faces: np.ndarray, parent: np.ndarray, normal: np.ndarray, offset: float
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The triangles cut along the plane normal . x = offset: each face crossing it becomes 2 or 3 faces in its own
    plane, wound as it was, with parent[] carried; a new vertex per crossed edge, shared by both faces of the edge."""
    s = vertices @ normal - offset
    side = np.where(np.abs(s) <= CUT_SNAP, 0, np.sign(s)).astype(np.int64)
    fs = side[faces]
    crossing = (fs.max(axis=1) > 0) & (fs.min(axis=1) < 0)
    if not crossing.any():
        return vertices, faces, parent
    f, fsc = faces[crossing], fs[crossing]
    # Rotate each crossing face (cyclically: winding kept) so that corner 0 is its odd one out: the vertex on the
    # plane (then corners 1 and 2 lie on opposite sides), or the one alone on its side.
    on = fsc == 0
    lone = (fsc != np.roll(fsc, 1, axis=1)) & (fsc != np.roll(fsc, -1, axis=1))
    first = np.where(on.any(axis=1), np.argmax(on, axis=1), np.argmax(lone, axis=1))
    f = np.take_along_axis(f, (first[:, None] + np.arange(3)) % 3, axis=1)
    a, b, c = f[:, 0], f[:, 1], f[:, 2]
    one_on = side[a] == 0
    # The crossed edges (a-b and c-a for a lone vertex, b-c when a is on the plane), one new vertex each.
    edges = np.vstack([np.column_stack([a, b])[~one_on], np.column_stack([c, a])[~one_on],
                       np.column_stack([b, c])[one_on]])
    key = np.sort(edges, axis=1)
    unique, which = np.unique(key, axis=0, return_inverse=True)
    lo, hi = unique[:, 0], unique[:, 1]
    t = s[lo] / (s[lo] - s[hi])
    new = vertices[lo] + t[:, None] * (vertices[hi] - vertices[lo])
    new_id = len(vertices) + which.ravel()
    n2 = int((~one_on).sum())
    p_ab, p_ca, p_bc = new_id[:n2], new_id[n2:2 * n2], new_id[2 * n2:]
    lone_a, on_a = ~one_on, one_on
    pieces = [np.column_stack([a[lone_a], p_ab, p_ca]), np.column_stack([p_ab, b[lone_a], c[lone_a]]),
              np.column_stack([p_ab, c[lone_a], p_ca]),
              np.column_stack([a[on_a], b[on_a], p_bc]), np.column_stack([a[on_a], p_bc, c[on_a]])]
    par = parent[crossing]
    parents = [par[lone_a]] * 3 + [par[on_a]] * 2
    return (np.vstack([vertices, new]), np.vstack([faces[~crossing], *pieces]),
            np.concatenate([parent[~crossing], *parents]))


def _bary_in_parent(scene: Scene, parent: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Barycentric (u, v) of points [n, 3] in their parent faces of the scene's mesh (points in the face's plane)."""
    tri = np.asarray(scene.mesh.vertices)[np.asarray(scene.mesh.faces)[parent]]
    e1, e2, q = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0], points - tri[:, 0]
    g = np.stack([np.stack([np.einsum("ij,ij->i", e1, e1), np.einsum("ij,ij->i", e1, e2)], -1),
                  np.stack([np.einsum("ij,ij->i", e1, e2), np.einsum("ij,ij->i", e2, e2)], -1)], -2)
    rhs = np.stack([np.einsum("ij,ij->i", q, e1), np.einsum("ij,ij->i", q, e2)], -1)
    return np.linalg.solve(g, rhs[..., None])[..., 0]


def _material_at(scene: Scene, parent: np.ndarray, points: np.ndarray) -> np.ndarray:
    rd, rs, sg = scene.material(parent, _bary_in_parent(scene, parent, points), points)
    return _stack((np.asarray(rd, np.float64), np.asarray(rs, np.float64), np.asarray(sg, np.float64)))


def _piece_materials(scene: Scene, vertices: np.ndarray, pieces: np.ndarray, parent: np.ndarray
                     ) -> tuple[np.ndarray, Material]:
    """(label per piece, material table): the material at each piece's centroid, which must also be the material
    near each of its corners (else the sweeps missed an edge, or it is not sectors x bands: SceneNotSupported)."""
    tri = vertices[pieces]
    centre = tri.mean(axis=1)
    mat = _material_at(scene, parent, centre)
    for k in range(3):
        near = tri[:, k] + CORNER_INSET * (centre - tri[:, k])
        if not np.array_equal(_material_at(scene, parent, near), mat):
            raise SceneNotSupported(f"scene {scene.name!r}: its material is not constant on the pieces of its mesh "
                                    "cut at the angles and heights where it changes; the Mitsuba renderer cannot "
                                    "give it exactly")
    table, labels = np.unique(mat, axis=0, return_inverse=True)
    return labels.ravel(), (table[:, 0:3], table[:, 3:6], table[:, 6])


def _piece_normals(scene: Scene, vertices: np.ndarray, pieces: np.ndarray, parent: np.ndarray) -> np.ndarray:
    """Shading normals [n, 3, 3] at the pieces' corners: the parent face's normal, or for a smoothly shaded scene
    its vertex normals interpolated at the corner."""
    if not scene.smooth_normals:
        return np.repeat(np.asarray(scene.mesh.face_normals)[parent][:, None, :], 3, axis=1)
    vn = scene.vertex_normals()[np.asarray(scene.mesh.faces)[parent]]            # [n, 3 parent corners, 3]
    out = np.empty((len(pieces), 3, 3))
    for k in range(3):
        uv = _bary_in_parent(scene, parent, vertices[pieces[:, k]])
        w = np.column_stack([1 - uv.sum(axis=1), uv])
        n = np.einsum("nc,nck->nk", w, vn)
        out[:, k] = n / np.linalg.norm(n, axis=1, keepdims=True)
    return out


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
    """The scene as Mitsuba intersects it, for refscan's tracer: a body of revolution (vase, grooves) without its
    exact surface (its faceted mesh, flat-shaded, as Mitsuba sees it); every other built-in scene unchanged."""
    return dataclasses.replace(scene, revolution=None) if scene.revolution is not None else scene
