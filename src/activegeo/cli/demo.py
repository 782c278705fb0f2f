"""``activegeo demo``: the whole method on SynthGeo, end to end, resumable."""

from __future__ import annotations

import argparse
import time
from pathlib import Path


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "demo",
        help="build SynthGeo, train every stage, evaluate passive vs active, write the report",
        description="Build the data (if missing), train the single-view base, the multi-view "
        "localizer, the oracle trajectories, SFT and GRPO, evaluate on test (P+B+L) and "
        "zero-shot (P+B), write OUT/report/index.html and print the table. A rerun continues "
        "where it stopped. 32 to 36 minutes for --preset demo on 2 CPU cores, depending on the hour; seconds for tiny.",
    )
    p.add_argument("--out", default="runs/demo", help="demo folder (default: runs/demo)")
    p.add_argument("--preset", default="demo", help="tiny, demo, paper or large")
    p.add_argument("--seed", type=int, default=0, help="one seed for data, training and evaluation")
    p.add_argument("--workers", type=int, default=2, help="processes for the data build")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from activegeo.data.image_cache import DECODED
    from activegeo.pipeline import format_table, run_demo
    from activegeo.report.html import write_report
    from activegeo.utils.io import atomic_write_json, atomic_write_text
    from activegeo.utils.machine import machine_facts

    t0 = time.time()
    before = DECODED.misses, DECODED.from_disk, DECODED.hits
    out = Path(args.out)
    rows, log = run_demo(out, args.preset, args.seed, args.workers, progress=not args.no_progress)
    report = log.run("report", False, lambda: write_report(out))
    table = format_table(rows)
    elapsed = time.time() - t0
    misses, from_disk, hits = DECODED.misses - before[0], DECODED.from_disk - before[1], DECODED.hits - before[2]
    atomic_write_text(out / "table.md", table + "\n")
    atomic_write_json(out / "summary.json", {"preset": args.preset, "seed": args.seed,
                                             "seconds": round(elapsed, 1), "machine": machine_facts(),
                                             "stages": log.lines,
                                             # what the decoded-image stores saved
                                             "images": {"decoded": misses - from_disk, "from_disk": from_disk,
                                                        "from_memory": hits},
                                             "rows": [{k: r[k] for k in ("split", "prompt", "policy", "label", "episodes",
                                                                         "miou", "acc25", "acc50", "avg_views")}
                                                      for r in rows]})
    print()
    print(table)
    print(f"\nreport: {report}\ntotal: {elapsed / 60:.1f} min")
    return 0
