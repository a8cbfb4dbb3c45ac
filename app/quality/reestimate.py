"""`refscan reestimate`: re-estimate recorded sessions, in a local process pool or on a Dask cluster.

One task per session. A task gets only plain data (the session's path, the method names, the parsed
estimation config as a dict, the variant) and writes its results back into the session itself
(app/session/publish.py: atomically per method), so every worker must see the sessions at the same paths (a
shared filesystem; docs/reestimate.md). A task never raises: a failed session comes back as a summary with
its error, and the others go on.

On a Dask cluster the task answers with JSON text (reestimate_task) that the client reads as msgpack data only
(app/quality/data_client.py), checks against its schema and against the session on disk
(app/quality/reestimate_check.py) before it reports "ok"; it connects only as app/quality/cluster_access.py allows
(mutual TLS, or a scheduler on loopback).
"""

from __future__ import annotations

import json
import multiprocessing
import time
import uuid
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from app.methods.pipeline import estimate_session, estimation_config_from_dict, with_variant
from app.quality.cluster_access import cluster_access
from app.quality.cluster_config import ClusterConfig
from app.quality.reestimate_check import (
    Fingerprint,
    SummaryError,
    fingerprint,
    parse_summary,
    report_path,
    snapshot,
    written_by_batch,
)
from app.session.store import Session


class ClusterTaskError(RuntimeError):
    """A cluster task erred, was cancelled or was lost: no summary came back."""


def reestimate_one(session: str, methods: Sequence[str], config: dict, variant: str | None = None,
                   prune: bool = True) -> dict:
    """Re-estimate one session and write its results; a plain summary (with the error on failure)."""
    t0 = time.perf_counter()
    try:
        cfg = with_variant(estimation_config_from_dict(config), variant)
        reports = estimate_session(Session.open(session), list(methods), cfg, prune=prune, savings=False)
        return {"session": session, "ok": True, "seconds": round(time.perf_counter() - t0, 3),
                "methods": {m: {"wall_s": r.wall_s["total"],
                                "relative_rmse": r.image_error.relative_rmse if r.image_error else None,
                                "image_mean": r.image_error.mean if r.image_error else None}
                            for m, r in reports.items()}}
    except Exception as e:  # a failed session is reported, never raised into the pool or the cluster
        text = " ".join(str(e).split()) or type(e).__name__
        return {"session": session, "ok": False, "seconds": round(time.perf_counter() - t0, 3),
                "error": f"{type(e).__name__}: {text}"}


def failed(session: str, error: BaseException) -> dict:
    """The summary of a task that died outside reestimate_one (a worker lost, a cancelled future)."""
    text = " ".join(str(error).split()) or type(error).__name__
    return {"session": session, "ok": False, "seconds": None, "error": f"{type(error).__name__}: {text}"}


def run_pool(sessions: Sequence[str], methods: Sequence[str], config: dict, variant: str | None = None,
             workers: int = 2, prune: bool = True, progress: Callable[[dict], None] | None = None) -> list[dict]:
    """Re-estimate the sessions in a process pool (spawn context); summaries in the order of `sessions`."""
    done: dict[str, dict] = {}
    ctx = multiprocessing.get_context("spawn")
    with ProcessPoolExecutor(max_workers=max(1, workers), mp_context=ctx) as pool:
        futures = {pool.submit(reestimate_one, s, list(methods), config, variant, prune): s for s in sessions}
        for fut in as_completed(futures):
            try:
                res = fut.result()
            except Exception as e:  # the worker process died
                res = failed(futures[fut], e)
            done[futures[fut]] = res
            if progress:
                progress(res)
    return [done[s] for s in sessions]


def reestimate_task(session: str, methods: Sequence[str], config: dict, variant: str | None, prune: bool,
                    batch: str) -> str:
    """The cluster task: reestimate_one's summary as JSON text, with the batch and each written report's sha256."""
    res = {"batch": batch, **reestimate_one(session, methods, config, variant, prune)}
    if res["ok"]:
        for m, entry in res["methods"].items():
            now = fingerprint(report_path(session, m))
            entry["report_sha256"] = now.sha256 if now else ""
    return json.dumps(res)


def checked(answer: object, session: str, methods: Sequence[str], batch: str,
            before: Mapping[str, Fingerprint | None]) -> dict:
    """The summary of a task's answer once it passed the schema and the on-disk checks; else a FAILED summary."""
    try:
        res = parse_summary(answer, session, methods, batch)
    except SummaryError as e:
        return failed(session, SummaryError(f"the worker's answer is not a valid summary: {e}"))
    problem = written_by_batch(session, res, before) if res["ok"] else None
    return failed(session, SummaryError(problem)) if problem else res


def run_dask(sessions: Sequence[str], methods: Sequence[str], config: dict, scheduler: str | object,
             variant: str | None = None, prune: bool = True, progress: Callable[[dict], None] | None = None, *,
             cluster: ClusterConfig | None = None) -> list[dict]:
    """Re-estimate the sessions on a Dask distributed cluster (a scheduler address, or a LocalCluster), connecting
    only as cluster_access allows under `cluster` (default: no TLS, so a scheduler on loopback only)."""
    from app.quality.data_client import DataOnlyClient, refused_results_unlogged  # lazy: it imports Dask

    cfg = cluster or ClusterConfig()
    access = cluster_access(str(getattr(scheduler, "scheduler_address", scheduler)), cfg)
    batch = uuid.uuid4().hex
    before = {s: snapshot(s, methods) for s in sessions}
    client = DataOnlyClient(access.address, security=access.security(), timeout=f"{cfg.connect_timeout}s")
    try:
        with refused_results_unlogged():
            return collect(client, sessions, methods, config, variant=variant, prune=prune, batch=batch,
                           before=before, progress=progress)
    finally:
        client.close()


def collect(client: object, sessions: Sequence[str], methods: Sequence[str], config: dict, *, variant: str | None,
            prune: bool, batch: str, before: Mapping[str, Mapping[str, Fingerprint | None]],
            progress: Callable[[dict], None] | None) -> list[dict]:
    """Submit one task per session and gather their checked summaries, in the order of `sessions`."""
    from distributed import as_completed as dask_completed  # lazy: Dask (distributed) only when a cluster is asked for

    futures = {client.submit(reestimate_task, s, list(methods), config, variant, prune, batch, pure=False, retries=0,
                             key=f"refscan-reestimate-{batch}-{i}"): s for i, s in enumerate(sessions)}
    done: dict[str, dict] = {}
    for fut in dask_completed(list(futures)):
        session = futures[fut]
        done[session] = answer_of(fut, session, methods, batch, before[session])
        if progress:
            progress(done[session])
    return [done[s] for s in sessions]


def answer_of(fut: object, session: str, methods: Sequence[str], batch: str,
              before: Mapping[str, Fingerprint | None]) -> dict:
    """A finished future's checked summary; a task that erred, was cancelled or sent no plain data is FAILED."""
    status = getattr(fut, "status", None)
    if status != "finished":
        what = "failed on its worker" if status == "error" else f"ended {status}"
        return failed(session, ClusterTaskError(f"the task {what}; its exception is not unpickled (see the worker's "
                                                "log)"))
    try:
        answer = fut.result()
    except Exception as e:  # e.g. a result pickled on the worker, which the client refuses to deserialize
        return failed(session, SummaryError(f"the worker's answer is not plain data ({' '.join(str(e).split())})"))
    return checked(answer, session, methods, batch, before)


def session_paths(dirs: Sequence[str | Path]) -> list[str]:
    """Absolute session paths (workers on other machines need them to resolve the same way), duplicates removed."""
    return list(dict.fromkeys(str(Path(d).resolve()) for d in dirs))


def format_summary(results: Sequence[dict]) -> str:
    """One line per session and a total."""
    lines = []
    for r in results:
        if r["ok"]:
            per = ", ".join(f"{m} {v['wall_s']:.2f} s" for m, v in r["methods"].items())
            lines.append(f"ok      {r['session']}  ({per})")
        else:
            lines.append(f"FAILED  {r['session']}  {r['error']}")
    n_ok = sum(r["ok"] for r in results)
    lines.append(f"{n_ok} of {len(results)} sessions re-estimated" + ("" if n_ok == len(results) else
                                                                       f", {len(results) - n_ok} failed"))
    return "\n".join(lines)
