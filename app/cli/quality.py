"""`refscan report`, `refscan stress` and `refscan reestimate`: their argument parsers and commands."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

from app.cli.progress import ProgressBar, event_lines
from app.methods.pipeline import (
    METHODS,
    estimation_config_data,
    load_estimation_config,
    parse_methods,
    with_variant,
)
from app.quality.cluster_access import cluster_access
from app.quality.cluster_config import ClusterConfig, load_cluster_config
from app.quality.mitsuba_rerender import RerenderSettings
from app.quality.reestimate import format_summary, run_dask, run_pool, session_paths
from app.quality.report import format_outcome, write_report
from app.quality.stress import cases, run_stress


def add_parsers(sub: argparse._SubParsersAction) -> None:
    """Add the three sub-commands to the refscan parser."""
    p = sub.add_parser("report", help="write report.md and its figures for a session's results (default "
                                      "SESSION/report/)")
    p.add_argument("session")
    p.add_argument("--out", help="report directory (default SESSION/report); never the session's own data")
    p.add_argument("--config", help="estimation TOML used by the methods' forward models (default "
                                    "configs/estimation.toml)")
    p.add_argument("--mitsuba", action="store_true", help="also re-render the held-out lamps with Mitsuba 3 (an "
                                                          "independent forward model; needs refscan[mitsuba])")
    p.add_argument("--mitsuba-spp", type=int, default=RerenderSettings.spp,
                   help=f"paths per pixel of the Mitsuba re-render (default {RerenderSettings.spp})")

    p = sub.add_parser("stress", help="run the stiff and extreme cases on small generated sessions")
    p.add_argument("--json", action="store_true", help="one JSON document")
    p.add_argument("--case", action="append", help="run only this case (repeatable; names as printed)")
    p.add_argument("--config", help="estimation TOML (default configs/estimation.toml)")

    p = sub.add_parser("reestimate", help="re-estimate recorded sessions in a process pool or on a Dask cluster")
    p.add_argument("sessions", nargs="+", metavar="DIR")
    p.add_argument("--methods", help="comma list of local (I), radiosity (II), photon (III); default: every "
                                     "registered method")
    p.add_argument("--variant", choices=("paper", "robust", "joint"), help="as for refscan estimate")
    p.add_argument("--config", help="estimation TOML (default configs/estimation.toml); sent to every worker")
    p.add_argument("--workers", type=int, default=2, help="local processes (default 2; ignored with --scheduler)")
    p.add_argument("--scheduler", metavar="tls://HOST:PORT",
                   help="a Dask distributed scheduler: tls:// with the lab's certificates, or tcp:// on this machine "
                        "only (default: the --lab file's [cluster] scheduler; docs/reestimate.md)")
    p.add_argument("--lab", help="lab TOML whose [cluster] table gives the scheduler and the TLS files")
    p.add_argument("--tls-ca", metavar="CA.pem", help="the lab's CA certificate (overrides [cluster] tls_ca_file)")
    p.add_argument("--tls-cert", metavar="CERT.pem", help="this client's certificate (overrides [cluster] tls_cert)")
    p.add_argument("--tls-key", metavar="KEY.pem", help="this client's private key (overrides [cluster] tls_key)")
    p.add_argument("--full", action="store_true", help="leave nothing out (the full path; for measuring savings)")
    p.add_argument("--json", action="store_true")


def cmd_report(a: argparse.Namespace) -> int:
    """refscan report."""
    mitsuba = RerenderSettings(spp=a.mitsuba_spp) if a.mitsuba else None
    outcome = write_report(a.session, a.out, load_estimation_config(a.config), events=event_lines("report"),
                           mitsuba=mitsuba)
    print(format_outcome(outcome))
    return 0


def cmd_stress(a: argparse.Namespace) -> int:
    """refscan stress: 0 when every case passes, 1 otherwise."""
    known = [c.name for c in cases()]
    bad = [n for n in a.case or [] if n not in known]
    if bad:
        raise ValueError(f"unknown stress case {bad[0]!r}; choose from: {'; '.join(known)}")
    results = run_stress(load_estimation_config(a.config), a.case,
                         on_result=None if a.json else lambda r: print(r.line(), flush=True))
    passed = all(r.passed for r in results)
    if a.json:
        print(json.dumps({"passed": passed, "seconds": round(sum(r.seconds for r in results), 2),
                          "cases": [{"name": r.name, "passed": r.passed, "figure": r.figure,
                                     "problems": list(r.problems), "notes": list(r.notes),
                                     "seconds": round(r.seconds, 2)} for r in results]}, indent=2))
    else:
        print(f"{sum(r.passed for r in results)} of {len(results)} cases passed in "
              f"{sum(r.seconds for r in results):.1f} s")
    return 0 if passed else 1


def cmd_reestimate(a: argparse.Namespace) -> int:
    """refscan reestimate: 0 when every session was re-estimated, 1 when some failed."""
    methods = parse_methods(a.methods) if a.methods else _registered()
    config = estimation_config_data(a.config)
    with_variant(load_estimation_config(a.config), a.variant)           # a bad config fails here, not on workers
    paths = session_paths(a.sessions)
    cluster = cluster_config(a)
    if cluster.scheduler:
        access = cluster_access(cluster.scheduler, cluster)     # refused here, before any work, unless allowed
        if not cluster.tls:
            print(f"reestimate: note: {cluster.scheduler} without TLS: every user of this machine who can reach its "
                  "port can run code on the workers and in this process (docs/reestimate.md)", file=sys.stderr)
    where = f"Dask scheduler {access.address}" if cluster.scheduler else f"{max(1, a.workers)} local processes"
    print(f"reestimate: {len(paths)} sessions, methods {','.join(methods)}, on {where}", file=sys.stderr)
    with ProgressBar(len(paths), "reestimate") as bar:
        count = [0]

        def tick(res: dict) -> None:
            count[0] += 1
            bar.update(count[0], ("ok " if res["ok"] else "FAILED ") + res["session"])

        if cluster.scheduler:
            results = run_dask(paths, methods, config, cluster.scheduler, a.variant, not a.full, tick, cluster=cluster)
        else:
            results = run_pool(paths, methods, config, a.variant, a.workers, not a.full, tick)
    print(json.dumps(results, indent=2) if a.json else format_summary(results))
    return 0 if all(r["ok"] for r in results) else 1


def cluster_config(a: argparse.Namespace) -> ClusterConfig:
    """The --lab file's [cluster] table (none: no scheduler, no TLS) with --scheduler and the --tls-* files over it."""
    base = load_cluster_config(a.lab) if a.lab else ClusterConfig()
    files = {name: str(Path(value).expanduser().resolve()) if value else None
             for name, value in (("tls_ca_file", a.tls_ca), ("tls_cert", a.tls_cert), ("tls_key", a.tls_key))}
    return base.overridden(scheduler=a.scheduler, **files)


def _registered() -> list[str]:
    """Every registered method, in the pipeline's order."""
    return list(METHODS)


COMMANDS = {"report": cmd_report, "stress": cmd_stress, "reestimate": cmd_reestimate}
