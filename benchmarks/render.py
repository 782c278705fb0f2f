"""Seconds per SynthGeo scene on one core: satellite + 54 UAV views with id buffers.

    PYTHONPATH=src python benchmarks/render.py [--scenes 20] [--px 128]

Scene generation is timed apart from rendering; the last line is the figure to quote
(render seconds per scene, alone on the line).
"""

from __future__ import annotations

import argparse
import os
import time

os.environ.setdefault("OMP_NUM_THREADS", "1")

from activegeo.synth.render import render_scene  # noqa: E402
from activegeo.synth.scene import generate_scene  # noqa: E402


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenes", type=int, default=20)
    parser.add_argument("--px", type=int, default=128, help="UAV and satellite image side")
    args = parser.parse_args()
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {min(os.sched_getaffinity(0))})  # one core
    t0 = time.perf_counter()
    scenes = [generate_scene(1000 + i) for i in range(args.scenes)]
    t1 = time.perf_counter()
    for scene in scenes:
        render_scene(scene, uav_px=args.px, sat_px=args.px)
    t2 = time.perf_counter()
    print(f"scenes: {args.scenes}, image px: {args.px}")
    print(f"generate: {(t1 - t0) / args.scenes:.4f} s/scene")
    print("render (satellite + 54 views + id buffers), s/scene:")
    print(f"{(t2 - t1) / args.scenes:.4f}")


if __name__ == "__main__":
    main()
