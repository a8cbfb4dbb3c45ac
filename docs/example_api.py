"""A worked example of refscan's Python API: simulate a scan, plan, estimate with methods I and II, read the maps.

    python docs/example_api.py OUT_DIR

It runs in the test suite (tests/refscan/test_api.py), which checks that it gives exactly the maps of
`refscan simulate ... && refscan estimate ...` with the same options.
"""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np

import refscan

LAMPS = [5, 17, 29, 41, 53, 18, 30, 26]        # spread over the 5 x 12 lamp grid
SIZE = 48


def main(out: Path) -> dict[str, refscan.MethodResult]:
    """Simulate the duck, show the planner's choice, estimate with methods I and II, print what came out."""
    session = refscan.simulate(out / "duck", "duck", LAMPS, rows=SIZE, cols=SIZE, spp=4, bounces=1, seed=3,
                               operator="example")
    planned = refscan.plan(session)                        # the planner's lamps for this range scan (not recorded)
    print(f"planner would pick {len(planned.report['selected'])} lamps: {planned.report['selected']}")
    results = refscan.estimate(session, ["local", "radiosity"])
    truth = session.read_truth()[0]
    for name, r in results.items():
        estimated = refscan.diffuse_state(r.flags) == refscan.ESTIMATED     # from this pixel's own observations
        err = np.abs(r.params["rho_d"] - truth).sum(-1) / truth.sum(-1)
        print(f"{name:<10} {r.report.wall_s['total']:6.2f} s  rho_d estimated at {estimated.mean():.0%} of pixels,"
              f" mean relative error there {np.nanmean(err[estimated]):.1%}")
    return results


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else Path("example-session"))
