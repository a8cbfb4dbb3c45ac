"""`refscan reestimate`: re-estimate recorded sessions, in a local process pool or on a Dask cluster.

One task per session. A task gets only plain data (the session's path, the method names, the parsed
estimation config as a dict, the variant) and writes its results back into the session itself
(app/session/publish.py: atomically per method), so every worker must see the sessions at the same paths (a
shared filesystem; docs/reestimate.md). A task never raises: a failed session comes back as a summary with
its error, and the others go on.
"""

from __future__ import annotations

import multiprocessing
import time
import uuid
from collections.abc import Callable, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path

from app.methods.pipeline import estimate_session, estimation_config_from_dict, with_variant
from app.session.store import Session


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


def run_dask(sessions: Sequence[str], methods: Sequence[str], config: dict, scheduler: str | object,
             variant: str | None = None, prune: bool = True,
             progress: Callable[[dict], None] | None = None) -> list[dict]:
    """Re-estimate the sessions on a Dask distributed cluster (scheduler address, or a Client/LocalCluster)."""
    from distributed import Client  # lazy: Dask (distributed) only when a cluster is asked for
    from distributed import as_completed as dask_completed  # lazy: as above

    own = not isinstance(scheduler, Client)
    client = Client(scheduler, timeout="20s") if own else scheduler
    try:
        batch = uuid.uuid4().hex[:8]
        futures = {client.submit(reestimate_one, s, list(methods), config, variant, prune, pure=False, retries=0,
                                 key=f"refscan-reestimate-{batch}-{i}"): s for i, s in enumerate(sessions)}
        done: dict[str, dict] = {}
        for fut in dask_completed(list(futures)):
            try:
                res = fut.result()
            except Exception as e:  # the task died on its worker
                res = failed(futures[fut], e)
            done[futures[fut]] = res
            if progress:
                progress(res)
        return [done[s] for s in sessions]
    finally:
        if own:
            client.close()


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
