"""The exported surface: the range-derived grid mesh with one method's estimated parameters at its vertices."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.session.store import Session
from estimation.core.surface import range_to_mesh


@dataclass(frozen=True)
class ExportSurface:
    """The mesh the methods estimate on (vertices that belong to a face), with UVs and per-vertex parameters.

    uv = ((j + 0.5) / n_cols, (i + 0.5) / n_rows) of a vertex's pixel (row i, column j): texel centres measured
    from the first scanline of the parameter images (row 0, the bottom of the object, as every refscan image).
    The faces that close the ring (between columns n_cols - 1 and 0) use copies of their column-0 vertices with
    u + 1, so a texture lookup inside them stays between those two texels (the textures wrap in u) instead of
    sweeping back across the whole image; those copies come after the grid's own vertices.
    """

    vertices: np.ndarray   # [V, 3] float64 metres, refscan's world frame (z up, the rotation axis)
    faces: np.ndarray      # [F, 3] int64, wound outwards
    normals: np.ndarray    # [V, 3] float64 unit vertex normals (the methods' own, estimation.core.surface)
    uv: np.ndarray         # [V, 2] float64
    pixels: np.ndarray     # [V] int64 flat pixel index i * n_cols + j
    rho_d: np.ndarray      # [V, 3] float32, as in params.exr
    rho_s: np.ndarray      # [V, 3] float32
    sigma: np.ndarray      # [V] float32
    flags: np.ndarray      # [V] uint32
    maps: dict[str, np.ndarray]   # params.exr: rho_d, rho_s [R, C, 3], sigma [R, C] float32; flags [R, C] uint32

    @property
    def shape(self) -> tuple[int, int]:
        """(n_rows, n_cols) of the parameter images."""
        return self.maps["sigma"].shape


def pixel_uv(pixels: np.ndarray, shape: tuple[int, int]) -> np.ndarray:
    """Flat pixel indices -> texel-centre UVs ((j + 0.5) / C, (i + 0.5) / R), [V, 2]."""
    rows, cols = shape
    i, j = np.divmod(np.asarray(pixels, np.int64), cols)
    return np.stack([(j + 0.5) / cols, (i + 0.5) / rows], axis=1)


def split_seam(faces: np.ndarray, pixels: np.ndarray, n_cols: int) -> tuple[np.ndarray, np.ndarray]:
    """Faces with their column-0 corners moved to new vertices where they also touch column n_cols - 1, and the
    vertex each new one copies ([V'] indices into the old vertices, the old ones first)."""
    col = pixels % n_cols
    c = col[faces]
    seam = (c == n_cols - 1).any(axis=1) & (c == 0).any(axis=1)
    corners = seam[:, None] & (c == 0)
    copied = np.unique(faces[corners])
    remap = np.full(len(pixels), -1, np.int64)
    remap[copied] = len(pixels) + np.arange(len(copied))
    out = faces.copy()
    out[corners] = remap[faces[corners]]
    return out, np.concatenate([np.arange(len(pixels)), copied])


def export_surface(session: Session, method: str) -> ExportSurface:
    """The session's grid mesh (built as the methods build it) with results/<method>/params.exr at its vertices.

    Vertices that belong to no face (isolated pixels, which have no normal) are left out and the faces re-indexed;
    the seam's copies are added (split_seam).
    """
    results = session.read_results(method)
    return surface_from_maps(session, {**results.params, "flags": results.flags})


def surface_from_maps(session: Session, maps: dict[str, np.ndarray]) -> ExportSurface:
    """The session's grid mesh with the given parameter maps (rho_d, rho_s [R, C, 3], sigma [R, C], flags [R, C])
    at its vertices, as export_surface builds it (e.g. truth.exr's maps with flags 0)."""
    mesh = range_to_mesh(session.read_range(), session.rig)
    used = np.zeros(len(mesh.vertices), bool)
    used[mesh.faces.reshape(-1)] = True
    used &= np.isfinite(mesh.normals).all(axis=1)
    new_index = np.cumsum(used) - 1
    faces = new_index[mesh.faces[used[mesh.faces].all(axis=1)]]
    grid_pixels = mesh.vertex_pixel[used]
    faces, source = split_seam(faces, grid_pixels, session.rig.n_cols)
    pixels = grid_pixels[source]
    maps = {"rho_d": maps["rho_d"].astype(np.float32), "rho_s": maps["rho_s"].astype(np.float32),
            "sigma": maps["sigma"].astype(np.float32), "flags": maps["flags"].astype(np.uint32)}
    shape = maps["sigma"].shape
    uv = pixel_uv(pixels, shape)
    uv[len(grid_pixels):, 0] += 1.0          # the seam's copies of column 0
    return ExportSurface(
        vertices=mesh.vertices[used][source], faces=faces.astype(np.int64), normals=mesh.normals[used][source],
        uv=uv, pixels=pixels,
        rho_d=maps["rho_d"].reshape(-1, 3)[pixels], rho_s=maps["rho_s"].reshape(-1, 3)[pixels],
        sigma=maps["sigma"].reshape(-1)[pixels], flags=maps["flags"].reshape(-1)[pixels], maps=maps)
