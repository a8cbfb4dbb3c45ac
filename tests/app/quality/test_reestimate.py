"""`refscan reestimate`: a process pool and a Dask LocalCluster give results identical to local runs."""

import shutil

import numpy as np
import pytest

from app.acquisition.simulate import SimOptions, simulate_session
from app.cli.main import main
from app.methods.pipeline import METHODS, estimate_session, estimation_config_from_dict
from app.quality.reestimate import reestimate_one, run_dask, run_pool, session_paths
from app.session.store import Session
from estimation.core.rig import RigConfig

RIG = RigConfig(n_rows=24, n_cols=24)
# small knobs, shipped to the workers as plain data
CONFIG = {"photon": {"photons": 5000, "joint_iterations": 2}, "radiosity": {"rays_per_patch": 8},
          "local": {"variant": "robust"}}
SCENES = ["sphere", "vfold", "duck", "vase"] * 2


@pytest.fixture(scope="module")
def sources(tmp_path_factory):
    """8 small simulated sessions (4 scenes, 2 seeds each), not estimated yet."""
    root = tmp_path_factory.mktemp("reestimate") / "src"
    for i, scene in enumerate(SCENES):
        simulate_session(root / f"s{i}", scene, [5, 17, 29, 41, 30], RIG, SimOptions(spp=2, bounces=1, seed=i))
    return root


def copies(sources, dst):
    shutil.copytree(sources, dst)
    return [dst / f"s{i}" for i in range(len(SCENES))]


def results_of(path):
    s = Session.open(path)
    return {m: s.read_results(m) for m in METHODS}


def assert_identical(a_paths, b_paths):
    for a, b in zip(a_paths, b_paths, strict=True):
        ra, rb = results_of(a), results_of(b)
        for m in METHODS:
            for k in ("rho_d", "rho_s", "sigma"):
                np.testing.assert_array_equal(ra[m].params[k], rb[m].params[k], err_msg=f"{b} {m} {k}")
            np.testing.assert_array_equal(ra[m].flags, rb[m].flags, err_msg=f"{b} {m} flags")


@pytest.fixture(scope="module")
def local_runs(sources, tmp_path_factory):
    paths = copies(sources, tmp_path_factory.mktemp("local") / "s")
    cfg = estimation_config_from_dict(CONFIG)
    for p in paths:
        estimate_session(Session.open(p), list(METHODS), cfg, savings=False)
    return paths


def test_dask_local_cluster_with_2_workers_gives_results_identical_to_local_runs(sources, local_runs, tmp_path):
    from distributed import LocalCluster

    paths = copies(sources, tmp_path / "dask")
    seen = []
    with LocalCluster(n_workers=2, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster:
        results = run_dask(session_paths(paths), list(METHODS), CONFIG, cluster, progress=seen.append)
    assert all(r["ok"] for r in results), results
    assert len(seen) == 8 and [r["session"] for r in results] == session_paths(paths)
    assert_identical(local_runs, paths)


def test_process_pool_gives_identical_results_and_a_failed_session_does_not_stop_the_others(
        sources, local_runs, tmp_path):
    paths = copies(sources, tmp_path / "pool")
    (paths[3] / "range.exr").unlink()                       # a broken session among good ones
    results = run_pool(session_paths(paths), list(METHODS), CONFIG, workers=2)
    ok = [r["ok"] for r in results]
    assert ok == [True, True, True, False, True, True, True, True]
    assert "range.exr" in results[3]["error"]
    assert_identical([p for i, p in enumerate(local_runs) if i != 3], [p for i, p in enumerate(paths) if i != 3])


def test_a_task_never_raises(tmp_path):
    r = reestimate_one(str(tmp_path / "missing"), ["local"], {})
    assert r["ok"] is False and "no such directory" in r["error"]


def test_cli_reestimate_reports_each_session_and_exits_1_on_a_failure(sources, tmp_path, capsys):
    paths = copies(sources, tmp_path / "cli")[:2]
    assert main(["reestimate", *map(str, paths), "--methods", "I", "--workers", "1"]) == 0
    out = capsys.readouterr().out
    assert out.count("ok ") == 2 and "2 of 2 sessions re-estimated" in out
    assert main(["reestimate", str(paths[0]), str(tmp_path / "nope"), "--methods", "local", "--workers", "1"]) == 1
    assert "1 failed" in capsys.readouterr().out
