"""Range image to surface: the cylindrical grid mesh (one vertex per valid pixel) and its normals.

The normals are the crease-aware estimate of estimation/core/normals.py (docs/geometry.md), the one source of
normals for every method, the planner and re-lighting.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from estimation.core.normals import NormalConfig, crease_normals, depth_edge_pixels
from estimation.core.rig import RigConfig, pixel_to_xyz, view_vectors


@dataclass(frozen=True)
class GridMesh:
    """A triangle mesh over the range grid, with the pixel <-> vertex correspondence."""

    vertices: np.ndarray       # [V, 3] float64
    faces: np.ndarray          # [F, 3] int64, wound so normals face the camera side (outward)
    normals: np.ndarray        # [V, 3] unit crease-aware normals (normals.py), NaN for a vertex with no face
    pixel_vertex: np.ndarray   # [R, C] int64 vertex of each pixel, -1 where the range is missing
    vertex_pixel: np.ndarray   # [V] int64 flat pixel index (i*C + j) of each vertex
    confidence: np.ndarray     # [V] normal confidence in [0, 1] (normals.py), 0 where no normal

    @property
    def shape(self) -> tuple[int, int]:
        """(n_rows, n_cols) of the range grid."""
        return self.pixel_vertex.shape

    def pixel_normals(self) -> np.ndarray:
        """Vertex normals laid out on the grid [R, C, 3], NaN where a pixel has no vertex or no face."""
        out = np.full(self.shape + (3,), np.nan)
        out.reshape(-1, 3)[self.vertex_pixel] = self.normals
        return out

    def pixel_confidence(self) -> np.ndarray:
        """Normal confidence laid out on the grid [R, C], 0 where a pixel has no vertex or no normal."""
        out = np.zeros(self.shape)
        out.reshape(-1)[self.vertex_pixel] = self.confidence
        return out

    def pixel_points(self) -> np.ndarray:
        """Vertex positions on the grid [R, C, 3], NaN where missing."""
        out = np.full(self.shape + (3,), np.nan)
        out.reshape(-1, 3)[self.vertex_pixel] = self.vertices
        return out


def valid_range(range_image: np.ndarray, rig: RigConfig) -> np.ndarray:
    """Pixels whose range is a usable surface distance: finite and inside the rig's object cylinder.

    Range is signed along e_r (negative for a point beyond the axis), so |r| is the distance from the axis.
    """
    r = np.asarray(range_image, np.float64)
    with np.errstate(invalid="ignore"):
        return np.isfinite(r) & (np.abs(r) <= rig.object_radius * 1.05)


def grid_triangles(valid: np.ndarray, r: np.ndarray, depth_jump: float,
                   continued: tuple[np.ndarray, np.ndarray] | None = None,
                   points: np.ndarray | None = None) -> np.ndarray:
    """Two triangles per quad of 4-neighbours (wrapping in phi), dropping any with a range step > depth_jump.

    continued: per-pixel masks (along the row to j+1, along the column to i+1) of grid edges that may step further
    (straight_edges); a triangle whose row and column edges are each short or continued is kept too.
    points [R, C, 3]: drop the quads that fold over themselves (where a row crosses the axis its points run the
    other way, and the two triangles of a quad then overlap, covering the surface twice).
    Returns flat pixel-index triples [F, 3].
    """
    n_rows, n_cols = valid.shape
    i, j = np.meshgrid(np.arange(n_rows - 1), np.arange(n_cols), indexing="ij")
    jn = (j + 1) % n_cols
    a, b, c, d = i * n_cols + j, i * n_cols + jn, (i + 1) * n_cols + jn, (i + 1) * n_cols + j
    tris = np.concatenate([np.stack([a, b, c], -1).reshape(-1, 3), np.stack([a, c, d], -1).reshape(-1, 3)])
    ok = valid.reshape(-1)[tris].all(axis=1)
    rf = np.where(valid, r, 0.0).reshape(-1)
    rr = rf[tris]
    short = (rr.max(axis=1) - rr.min(axis=1)) <= depth_jump
    if continued is not None:
        along_row, along_col = (m.reshape(-1) for m in continued)

        def edge_ok(p: np.ndarray, q: np.ndarray, cont: np.ndarray) -> np.ndarray:
            return (np.abs(rf[p] - rf[q]) <= depth_jump) | cont

        # triangle abc: row edge a-b, column edge b-c; triangle acd: column edge a-d, row edge d-c
        abc = edge_ok(a, b, along_row[a]) & edge_ok(b, c, along_col[b])
        acd = edge_ok(a, d, along_col[a]) & edge_ok(d, c, along_row[d])
        short |= np.concatenate([abc.reshape(-1), acd.reshape(-1)])
    if points is not None:
        n = face_cross(points.reshape(-1, 3), tris)   # the quads' abc triangles, then their acd triangles
        half = len(tris) // 2
        with np.errstate(invalid="ignore"):
            folded = np.einsum("ij,ij->i", n[:half], n[half:]) < 0
        ok &= ~np.concatenate([folded, folded])
    return tris[ok & short]


def straight_edges(points: np.ndarray, valid: np.ndarray, max_jump: float, max_turn_deg: float
                   ) -> tuple[np.ndarray, np.ndarray]:
    """Grid edges (to j+1, to i+1) across which the surface runs on straight: a steep face sampled sparsely, not
    an occlusion boundary.

    An edge P-Q of length <= max_jump qualifies when it continues the line of the surface on one side: the point one
    step before P (or one step after Q) along the same grid direction exists and the polyline turns by at most
    max_turn_deg at P (or at Q). A plane cuts every grid row and column in a straight line; at an occlusion edge
    the far surface does not lie on the near one's line, nor the near one on the far one's.
    points [R, C, 3] (NaN where invalid). Returns two [R, C] boolean masks.
    """
    cos_max = np.cos(np.radians(max_turn_deg))
    p = np.where(valid[..., None], points, np.nan)

    def along(axis: int, wrap: bool) -> np.ndarray:
        def step(k: int) -> np.ndarray:
            out = np.roll(p, -k, axis=axis)
            if not wrap:
                idx = [slice(None)] * 3
                idx[axis] = slice(-k, None) if k > 0 else slice(None, -k)
                out[tuple(idx)] = np.nan
            return out

        x0, x1, x2, x3 = step(-1), p, step(1), step(2)
        seg = [x1 - x0, x2 - x1, x3 - x2]
        unit = [s / np.linalg.norm(s, axis=-1, keepdims=True) for s in seg]
        with np.errstate(invalid="ignore"):
            ok = (((np.einsum("...k,...k", unit[0], unit[1]) >= cos_max)
                   | (np.einsum("...k,...k", unit[1], unit[2]) >= cos_max))
                  & (np.linalg.norm(seg[1], axis=-1) <= max_jump))
        return ok

    return along(1, True), along(0, False)


def face_cross(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """[F, 3] (b - a) x (c - a) of every triangle (a, b, c): along its normal, twice its area long."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def face_the_camera(vertices: np.ndarray, faces: np.ndarray, view: np.ndarray) -> np.ndarray:
    """Re-wind faces whose normal points away from the camera rays that saw them (view [F, 3], summed V).

    The grid's winding faces outward where r > 0; beyond the axis (r < 0) it is mirrored.
    """
    back = np.einsum("ij,ij->i", face_cross(vertices, faces), view) < 0
    out = faces.copy()
    out[back] = faces[back][:, [0, 2, 1]]
    return out


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals [V, 3]; NaN for vertices that belong to no face."""
    fn = face_cross(vertices, faces)
    acc = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(acc, faces[:, k], fn)
    norm = np.linalg.norm(acc, axis=1, keepdims=True)
    return np.where(norm > 0, acc / np.where(norm > 0, norm, 1.0), np.nan)


def range_to_mesh(range_image: np.ndarray, rig: RigConfig, depth_jump: float | None = None,
                  straight: tuple[float, float] | None = None, *,
                  normals: NormalConfig | None = None) -> GridMesh:
    """Grid mesh of a range image (RIG.md layout); depth_jump defaults to the rig's mesh.depth_jump.

    straight = (max_jump, max_turn_deg) also keeps the faces across range steps that straight_edges passes, and
    drops quads that fold over themselves. Every vertex on a face gets the crease-aware normal of its pixel
    (normals.py; the area-weighted vertex normal, at confidence 0, where no candidate fit exists).
    """
    r = np.asarray(range_image, np.float64)
    if r.shape != (rig.n_rows, rig.n_cols):
        raise ValueError(f"range image has shape {r.shape}; the rig expects {(rig.n_rows, rig.n_cols)}")
    valid = valid_range(r, rig)
    xyz = pixel_to_xyz(rig, r)
    continued = None if straight is None else straight_edges(xyz, valid, *straight)
    jump = rig.depth_jump if depth_jump is None else depth_jump
    tris = grid_triangles(valid, r, jump, continued, None if straight is None else xyz)
    vertex_pixel = np.nonzero(valid.reshape(-1))[0]
    pixel_vertex = np.full(r.size, -1, np.int64)
    pixel_vertex[vertex_pixel] = np.arange(len(vertex_pixel))
    vertices = xyz.reshape(-1, 3)[vertex_pixel]
    faces = face_the_camera(vertices, pixel_vertex[tris], view_vectors(rig).reshape(-1, 3)[tris].sum(axis=1))
    ring = vertex_normals(vertices, faces)
    ring_grid = np.full(xyz.shape, np.nan)
    ring_grid.reshape(-1, 3)[vertex_pixel] = ring
    est = crease_normals(xyz, view_vectors(rig), depth_edge_pixels(r, valid, jump),
                         config=normals or NormalConfig(), fallback=ring_grid)
    fitted = est.normals.reshape(-1, 3)[vertex_pixel]
    use = np.isfinite(ring).all(axis=1) & np.isfinite(fitted).all(axis=1)
    return GridMesh(vertices=vertices, faces=faces, normals=np.where(use[:, None], fitted, ring),
                    pixel_vertex=pixel_vertex.reshape(r.shape), vertex_pixel=vertex_pixel,
                    confidence=np.where(use, est.confidence.reshape(-1)[vertex_pixel], 0.0))
