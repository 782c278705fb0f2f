"""Seconds per SynthGeo scene on one core: satellite + 54 UAV views with id buffers and
per-target visibility, boxes and points.

    PYTHONPATH=src python benchmarks/render.py [--scenes 20] [--px 128] [--baseline OLD.py]

The process pins itself to one core.  Scene generation is timed apart from rendering; one
warm-up render and a garbage collection come before each timed pass, and the best of
``--repeats`` passes is kept.  On a shared machine wall time also counts the time spent
waiting for the core, so both are printed with the load average, and the figure to quote
(the last line, alone) is the CPU time: what one core spends per scene.  ``--baseline``
times another copy of ``render.py`` (e.g. the previous version, saved with ``git show``)
on the same scenes, passes interleaved with the current one, and prints the ratio.
"""

from __future__ import annotations

import argparse
import gc
import importlib.util
import os
import sys
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from activegeo.synth import render  # noqa: E402
from activegeo.synth.scene import generate_scene  # noqa: E402


def _load(path: str):
    spec = importlib.util.spec_from_file_location("baseline_render", path)
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module  # dataclasses look their module up here
    spec.loader.exec_module(module)
    return module


def _time_pass(render_scene, scenes, px: int) -> tuple[float, float]:
    """(wall, cpu) seconds per scene of one pass over ``scenes``."""
    gc.collect()
    wall, cpu = time.perf_counter(), time.process_time()
    for scene in scenes:
        render_scene(scene, uav_px=px, sat_px=px)
    n = len(scenes)
    return (time.perf_counter() - wall) / n, (time.process_time() - cpu) / n


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--px", type=int, default=128, help="UAV and satellite image side")
    parser.add_argument("--repeats", type=int, default=2, help="timed passes, best kept")
    parser.add_argument("--baseline", help="another render.py to time on the same scenes")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    t0 = time.perf_counter()
    scenes = [generate_scene(1000 + i) for i in range(args.scenes)]
    t1 = time.perf_counter()
    modules = {"current": render.render_scene}
    if args.baseline:
        modules = {"baseline": _load(args.baseline).render_scene, **modules}
    for fn in modules.values():
        fn(scenes[0], uav_px=args.px, sat_px=args.px)
    best = {name: (float("inf"), float("inf")) for name in modules}
    for _ in range(args.repeats):
        for name, fn in modules.items():
            wall, cpu = _time_pass(fn, scenes, args.px)
            best[name] = (min(best[name][0], wall), min(best[name][1], cpu))
    load = ", ".join(f"{x:.2f}" for x in os.getloadavg())
    print(f"scenes: {args.scenes}, image px: {args.px}, load average: {load}, "
          f"cores: {os.cpu_count()}")
    print(f"generate: {(t1 - t0) / args.scenes:.4f} s/scene (wall)")
    for name, (wall, cpu) in best.items():
        print(f"{name}: render wall {wall:.4f} s/scene, cpu {cpu:.4f} s/scene")
    if args.baseline:
        print(f"speed-up (baseline / current cpu): {best['baseline'][1] / best['current'][1]:.2f}x")
    print("render (satellite + 54 views + id buffers), cpu s/scene on one core:")
    print(f"{best['current'][1]:.4f}")


if __name__ == "__main__":
    main()
