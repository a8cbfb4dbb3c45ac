"""`refscan bench`: speed (and, as the estimators land, error) of the project's stages on this machine."""

from __future__ import annotations

import os
import platform
import resource
import statistics
import time

from estimation.rig import RigConfig
from sim.render import Renderer, RenderSettings
from sim.scenes import get_scene

# The standard capture: the concave vfold (the case with the most interreflection), the centre lamp.
SIM_SCENE, SIM_LAMP, SIM_SPP, SIM_BOUNCES = "vfold", 29, 64, 3


def machine() -> dict:
    """What the figures were measured on."""
    return {"cpus": os.cpu_count(), "python": platform.python_version(), "platform": platform.platform(),
            "processor": platform.processor() or platform.machine()}


def peak_rss_mb() -> float:
    """Peak resident memory of this process so far, MB."""
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def bench_sim(rig: RigConfig, sizes: tuple[int, ...] = (128, 256), repeat: int = 3) -> dict:
    """Seconds per full-GI capture of the standard scene at each size (median of `repeat`), and rays/s."""
    out = {"scene": SIM_SCENE, "lamp": SIM_LAMP, "spp": SIM_SPP, "bounces": SIM_BOUNCES, "repeat": repeat,
           "sizes": {}}
    for n in sizes:
        t0 = time.perf_counter()
        renderer = Renderer(get_scene(SIM_SCENE), rig.with_size(n, n))
        setup = time.perf_counter() - t0
        times, rays = [], []
        for k in range(repeat):
            before = renderer.tracer.rays_cast
            t0 = time.perf_counter()
            renderer.capture([SIM_LAMP], RenderSettings(spp=SIM_SPP, bounces=SIM_BOUNCES, seed=k))
            times.append(time.perf_counter() - t0)
            rays.append(renderer.tracer.rays_cast - before)
        med = statistics.median(times)
        out["sizes"][f"{n}x{n}"] = {
            "setup_s": round(setup, 3), "capture_s_median": round(med, 3),
            "capture_s_all": [round(t, 3) for t in times],
            "rays_per_capture": int(statistics.median(rays)), "object_pixels": int(renderer.primary.hit.sum()),
            "rays_per_s": round(statistics.median(rays) / med),
        }
    return out


def format_sim(result: dict) -> str:
    """Human-readable lines for bench_sim's result."""
    lines = [f"simulator: {result['scene']} lamp {result['lamp']}, {result['bounces']} bounces, "
             f"{result['spp']} spp, median of {result['repeat']}"]
    for size, r in result["sizes"].items():
        lines.append(f"  {size}: {r['capture_s_median']:.2f} s/capture, {r['rays_per_s'] / 1e6:.2f} Mrays/s "
                     f"({r['rays_per_capture'] / 1e6:.1f} M rays, {r['object_pixels']} object pixels)")
    return "\n".join(lines)
