"""The Embree wrapper: batched first hits and occlusion."""

import numpy as np
import trimesh

from estimation.core.raycast import RayCaster, offset_origins


def caster():
    m = trimesh.creation.icosphere(subdivisions=4, radius=1.0)
    return RayCaster(m.vertices, m.faces)


def test_first_hit_distance_and_normal_on_a_sphere():
    rc = caster()
    rng = np.random.default_rng(0)
    d = rng.normal(size=(50000, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = -3 * d
    h = rc.first_hit(o, d)
    assert h.hit.all()
    np.testing.assert_allclose(h.t, 2.0, atol=3e-3)  # faceted sphere: chord sag of subdivision 4
    assert np.all(np.einsum("ij,ij->i", h.ng, d) < 0)


def test_misses_are_flagged():
    rc = caster()
    h = rc.first_hit(np.array([[0, 0, 5.0], [0, 0, 5.0]]), np.array([[0, 0, 1.0], [0, 0, -1.0]]))
    assert h.hit.tolist() == [False, True]
    assert np.isinf(h.t[0]) and h.prim[0] == -1


def test_occlusion_respects_tmax():
    rc = caster()
    o = np.array([[0, 0, -3.0]] * 2)
    d = np.array([[0, 0, 1.0]] * 2)
    assert rc.occluded(o, d, np.array([1.5, 2.5])).tolist() == [False, True]


def test_offset_origins_move_off_the_surface_towards_the_ray():
    rc = caster()
    d = np.array([[1.0, 0, 0]])
    h = rc.first_hit(np.array([[-3.0, 0, 0]]), d)
    p = np.array([[-3.0, 0, 0]]) + h.t[:, None] * d
    out = h.ng  # leaving the surface outwards
    o = offset_origins(p, h.ng, out, 1e-5)
    assert not rc.occluded(o, out, 10.0)[0]


def test_queries_use_every_core_the_process_may_run_on_unless_told(monkeypatch):
    import os

    m = trimesh.creation.icosphere(subdivisions=1)
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(16)))     # a 16-core lab PC
    assert RayCaster(m.vertices, m.faces).threads == 16
    assert RayCaster(m.vertices, m.faces, threads=1).threads == 1
