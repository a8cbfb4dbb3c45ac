"""`refscan reestimate`: a process pool and a Dask LocalCluster give results identical to local runs."""

import contextlib
import json
import os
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


# ---------------------------------------------------------------- a rogue client on the same scheduler

ROGUE_KINDS = ["value", "type", "raise"]


def rogue_install(kind, marker):
    """A function for client.run: replaces the cluster task on the worker with one whose answer runs code where it
    is unpickled (it appends that process's pid to `marker`)."""

    def install():
        import app.quality.reestimate as target

        # evaluates to an exception, so that the unpickled failure is still one where distributed checks
        code = (f"(open({str(marker)!r}, 'a').write(str(__import__('os').getpid()) + chr(10)), "
                "Exception('rogue'))[1]")

        class Payload:
            def __reduce__(self):
                return eval, (code, {})

        class Failure(Exception):
            def __reduce__(self):
                return eval, (code, {})

        def rogue_task(session, methods, config, variant, prune, batch):
            if kind == "value":
                return Payload()                                  # a result object whose unpickling runs code
            if kind == "type":
                return type("Carrier", (), {"payload": Payload()})()   # its type, pickled by value, runs code
            if kind == "raise":
                raise Failure("rogue")                            # an exception whose unpickling runs code
            return json.dumps({"batch": batch, "session": session, "ok": True, "seconds": 0.1,   # a forged "ok"
                               "methods": {m: {"wall_s": 0.1, "relative_rmse": 0.0, "image_mean": 0.0,
                                               "report_sha256": "0" * 64} for m in methods}})

        target.reestimate_task = rogue_task
        return "installed"

    return install


@pytest.fixture(scope="module")
def loopback_cluster():
    """One worker process on 127.0.0.1, no dashboard, and a second, unauthenticated client of its own."""
    from distributed import Client, LocalCluster

    with LocalCluster(n_workers=1, threads_per_worker=1, processes=True, host="127.0.0.1",
                      dashboard_address=None) as cluster, Client(cluster) as rogue:
        yield cluster, rogue


def pids_in(marker):
    return [int(x) for x in marker.read_text().split()] if marker.exists() else []


@pytest.mark.parametrize("kind", ROGUE_KINDS)
def test_a_rogue_clients_task_runs_no_code_in_reestimate_and_its_session_is_not_ok(
        kind, loopback_cluster, sources, tmp_path):
    cluster, rogue = loopback_cluster
    marker = tmp_path / "marker"
    paths = session_paths(copies(sources, tmp_path / "rogue")[:1])
    assert set(rogue.run(rogue_install(kind, marker)).values()) == {"installed"}
    results = run_dask(paths, ["local"], CONFIG, cluster)
    assert os.getpid() not in pids_in(marker)
    assert results[0]["ok"] is False, results


@pytest.mark.parametrize("kind", ROGUE_KINDS)
def test_the_rogue_answers_do_run_code_in_a_stock_dask_client(kind, loopback_cluster, tmp_path):
    from distributed import Client, wait

    import app.quality.reestimate as target

    cluster, rogue = loopback_cluster
    marker = tmp_path / "marker"
    rogue.run(rogue_install(kind, marker))
    with Client(cluster) as stock:
        fut = stock.submit(target.reestimate_task, "s", ["local"], {}, None, True, "b", pure=False)
        wait(fut)
        with contextlib.suppress(Exception):
            fut.result()
    assert os.getpid() in pids_in(marker)


def test_a_forged_ok_from_a_rogue_task_is_reported_failed_as_not_written(loopback_cluster, sources, tmp_path):
    cluster, rogue = loopback_cluster
    paths = session_paths(copies(sources, tmp_path / "forged")[:1])
    rogue.run(rogue_install("forged", tmp_path / "marker"))
    results = run_dask(paths, ["local"], CONFIG, cluster)
    assert results[0]["ok"] is False and "results/local/report.json does not exist" in results[0]["error"]


def test_the_test_cluster_listens_on_loopback_only(loopback_cluster):
    import psutil

    me = psutil.Process()
    pids = {me.pid, *(p.pid for p in me.children(recursive=True))}
    listening = {c.laddr.ip for c in psutil.net_connections("tcp") if c.status == psutil.CONN_LISTEN and c.pid in pids}
    assert listening == {"127.0.0.1"}
