"""Radiosity patches (seed paper 4.2): the quads of the range grid, each made of 4 neighbouring pixels.

A patch is the quad anchored at pixel (i, j) with corners (i, j), (i, j+1), (i+1, j+1), (i+1, j) (j wraps in
phi); it holds the one or two grid triangles of GridMesh that survived the depth-jump test. Its reference
column is j: radiosity, irradiance and form-factor sums of the patch are expressed for the lamp standing at
column j (RIG.md: every column has its own lighting).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from estimation.core.surface import GridMesh


@dataclass(frozen=True)
class Patches:
    """The patches of one grid mesh and their incidence with the mesh vertices."""

    face_patch: np.ndarray   # [F] int64 patch of each mesh triangle
    anchor: np.ndarray       # [U] int64 flat pixel index (i*n_cols + j) of the patch's (i, j) corner
    column: np.ndarray       # [U] int64 reference column j
    area: np.ndarray         # [U] float64 total area of the patch's triangles
    centre: np.ndarray       # [U, 3] float64 area-weighted centroid
    normal: np.ndarray       # [U, 3] float64 unit area-weighted normal (towards the camera side)
    corners: sp.csr_matrix   # [U, V] 1 where vertex v is a corner of patch u (a vertex of one of its triangles)

    @property
    def n(self) -> int:
        """Number of patches."""
        return len(self.anchor)


def face_anchors(faces_pixels: np.ndarray, n_cols: int) -> np.ndarray:
    """Anchor pixel (i*n_cols + j) of the grid quad holding each triangle, from its corner pixels [F, 3]."""
    rows, cols = faces_pixels // n_cols, faces_pixels % n_cols
    cmin, cmax = cols.min(axis=1), cols.max(axis=1)
    j = np.where(cmax - cmin > 1, cmax, cmin)          # a quad across the phi seam spans columns C-1 and 0
    return rows.min(axis=1) * n_cols + j


def triangle_area_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Cross products (B - A) x (C - A) of each triangle [F, 3]: twice the area times the unit normal."""
    tri = vertices[faces]
    return np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])


def grid_patches(mesh: GridMesh) -> Patches:
    """Group the grid mesh's triangles into quad patches (4.2) with area, centroid, normal and corners."""
    n_cols = mesh.shape[1]
    anchors = face_anchors(mesh.vertex_pixel[mesh.faces], n_cols)
    anchor, face_patch = np.unique(anchors, return_inverse=True)
    face_patch = face_patch.reshape(-1).astype(np.int64)
    n_p = len(anchor)
    an = triangle_area_normals(mesh.vertices, mesh.faces)
    tri_area = 0.5 * np.linalg.norm(an, axis=1)
    centroid = mesh.vertices[mesh.faces].mean(axis=1)
    area = np.bincount(face_patch, tri_area, minlength=n_p)
    centre = np.stack([np.bincount(face_patch, tri_area * centroid[:, k], minlength=n_p) for k in range(3)], 1)
    centre /= np.where(area > 0, area, 1.0)[:, None]
    nsum = np.stack([np.bincount(face_patch, an[:, k], minlength=n_p) for k in range(3)], 1)
    normal = nsum / np.maximum(np.linalg.norm(nsum, axis=1, keepdims=True), 1e-300)
    rows = np.repeat(face_patch, 3)
    corners = sp.csr_matrix((np.ones(len(rows)), (rows, mesh.faces.reshape(-1))), shape=(n_p, len(mesh.vertices)))
    corners.data[:] = 1.0                               # a vertex shared by both triangles counts once
    return Patches(face_patch=face_patch, anchor=anchor.astype(np.int64), column=anchor % n_cols, area=area,
                   centre=centre, normal=normal, corners=corners)


def corner_split(patches: Patches, point_pixels: np.ndarray, vertex_of_point: np.ndarray,
                 n_cols: int) -> tuple[sp.csr_matrix, sp.csr_matrix]:
    """Patch-point incidence [U, N] split by column: corners in the patch's reference column, and in the next.

    point_pixels [N] are the flat pixels of the N observed points and vertex_of_point [N] their mesh vertices.
    """
    inc = patches.corners[:, vertex_of_point].tocoo()
    same = (point_pixels[inc.col] % n_cols) == patches.column[inc.row]
    shape = (patches.n, len(point_pixels))
    a = sp.csr_matrix((inc.data[same], (inc.row[same], inc.col[same])), shape=shape)
    b = sp.csr_matrix((inc.data[~same], (inc.row[~same], inc.col[~same])), shape=shape)
    return a, b


def mean_operator(incidence: sp.spmatrix) -> sp.csr_matrix:
    """Row-normalised incidence: (M @ x)[r] is the mean of x over the columns incident to row r (0 if none)."""
    m = sp.csr_matrix(incidence, dtype=np.float64)
    count = np.asarray(m.sum(axis=1)).reshape(-1)
    return sp.diags(np.where(count > 0, 1.0 / np.where(count > 0, count, 1.0), 0.0)) @ m
