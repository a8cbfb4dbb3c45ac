"""A thin, batched wrapper over Embree (embreex) for first-hit and occlusion queries."""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numpy as np
from embreex import rtcore_scene
from embreex.mesh_construction import TriangleMesh

# Rays per embreex call: large enough to amortise Python overhead, small enough to bound memory.
CHUNK = 1 << 17


@dataclass(frozen=True)
class Hits:
    """First hits of a batch of rays; t is inf and prim is -1 where a ray missed."""

    t: np.ndarray       # [N] float64 distance along the (unit) direction
    prim: np.ndarray    # [N] int64 triangle index
    u: np.ndarray       # [N] float64 barycentric (point = (1-u-v)A + uB + vC)
    v: np.ndarray       # [N] float64
    ng: np.ndarray      # [N, 3] float64 unit geometric normal (as wound), zeros on a miss

    @property
    def hit(self) -> np.ndarray:
        """Boolean mask of rays that hit."""
        return self.prim >= 0


def usable_cores() -> int:
    """The CPU cores this process may run on (its affinity mask; all of the machine's where there is none)."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:                      # not Linux: no affinity mask to read
        return os.cpu_count() or 1


class RayCaster:
    """Embree scene over one triangle mesh; queries run in chunks on `threads` threads (default: every core this
    process may use)."""

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, threads: int | None = None) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if len(self.faces) == 0:
            raise ValueError("RayCaster: the mesh has no faces")
        self._scene = rtcore_scene.EmbreeScene()
        TriangleMesh(self._scene, self.vertices.astype(np.float32), self.faces.astype(np.int32))
        self._threads = max(1, int(threads if threads is not None else usable_cores()))
        tri = self.vertices[self.faces]
        n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
        self.face_normals = n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-300)
        # Commit the BVH now (the is_committed check inside run() is not thread-safe).
        self._scene.run(np.zeros((1, 3), np.float32), np.array([[0, 0, 1]], np.float32))

    @property
    def threads(self) -> int:
        """How many threads a query runs on."""
        return self._threads

    def _chunks(self, n: int) -> list[slice]:
        return [slice(s, min(s + CHUNK, n)) for s in range(0, n, CHUNK)]

    def _map(self, fn, n: int) -> None:
        chunks = self._chunks(n)
        if self._threads == 1 or len(chunks) == 1:
            for c in chunks:
                fn(c)
            return
        with ThreadPoolExecutor(self._threads) as pool:
            list(pool.map(fn, chunks))

    def first_hit(self, origins: np.ndarray, dirs: np.ndarray) -> Hits:
        """Nearest hit of each ray (origins, unit dirs [N,3]); t refined in float64 on the hit triangle's plane."""
        o32 = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d32 = np.ascontiguousarray(dirs, dtype=np.float32).reshape(-1, 3)
        n = len(o32)
        prim = np.full(n, -1, np.int64)
        u = np.zeros(n, np.float64)
        v = np.zeros(n, np.float64)

        def run(c: slice) -> None:
            r = self._scene.run(o32[c], d32[c], output=1)
            prim[c] = r["primID"]
            u[c] = r["u"]
            v[c] = r["v"]

        self._map(run, n)
        hit = prim >= 0
        t = np.full(n, np.inf)
        ng = np.zeros((n, 3))
        if hit.any():
            o = np.asarray(origins, np.float64).reshape(-1, 3)[hit]
            d = np.asarray(dirs, np.float64).reshape(-1, 3)[hit]
            fn = self.face_normals[prim[hit]]
            a = self.vertices[self.faces[prim[hit], 0]]
            denom = np.einsum("ij,ij->i", d, fn)
            safe = np.abs(denom) > 1e-12
            t_plane = np.einsum("ij,ij->i", a - o, fn) / np.where(safe, denom, 1.0)
            tri = self.vertices[self.faces[prim[hit]]]
            p_bary = (1 - u[hit] - v[hit])[:, None] * tri[:, 0] + u[hit, None] * tri[:, 1] + v[hit, None] * tri[:, 2]
            t_bary = np.einsum("ij,ij->i", p_bary - o, d)
            t[hit] = np.where(safe, t_plane, t_bary)
            ng[hit] = fn
        return Hits(t=t, prim=prim, u=u, v=v, ng=ng)

    def first_prim(self, origins: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Triangle index of each ray's nearest hit, -1 on a miss [N] int64 (no distances: about 2x faster)."""
        o32 = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d32 = np.ascontiguousarray(dirs, dtype=np.float32).reshape(-1, 3)
        prim = np.full(len(o32), -1, np.int64)

        def run(c: slice) -> None:
            prim[c] = self._scene.run(o32[c], d32[c])

        self._map(run, len(o32))
        return prim

    def occluded(self, origins: np.ndarray, dirs: np.ndarray, tmax: np.ndarray | float) -> np.ndarray:
        """True where something lies on the ray before distance tmax (dirs unit) [N] bool."""
        o32 = np.ascontiguousarray(origins, dtype=np.float32).reshape(-1, 3)
        d32 = np.ascontiguousarray(dirs, dtype=np.float32).reshape(-1, 3)
        n = len(o32)
        tm = np.ascontiguousarray(np.broadcast_to(np.asarray(tmax, np.float32), (n,)))
        out = np.zeros(n, bool)

        def run(c: slice) -> None:
            # OCCLUDED must be called without output= (returns garbage otherwise): 0 = occluded, -1 = free.
            res = self._scene.run(o32[c], d32[c], dists=tm[c].copy(), query="OCCLUDED")
            out[c] = np.asarray(res) == 0

        self._map(run, n)
        return out


def surface_offset(scale: float) -> float:
    """Distance to move a ray origin off the surface it starts on (Embree's tnear is fixed at 0)."""
    return 1e-5 * scale


def offset_origins(points: np.ndarray, normals: np.ndarray, dirs: np.ndarray, eps: float) -> np.ndarray:
    """Move points by eps along the normal, towards the side the rays leave on."""
    side = np.sign(np.einsum("...k,...k->...", normals, dirs))
    side = np.where(side == 0, 1.0, side)
    return points + eps * side[..., None] * normals
