"""``activegeo reproduce --table T``: a paper table on SynthGeo, beside the paper's numbers."""

from __future__ import annotations

import argparse

from activegeo.reproduce import TABLES


def register(subparsers) -> None:
    listing = "; ".join(f"{k}: {v[0]}" for k, v in TABLES.items())
    p = subparsers.add_parser(
        "reproduce",
        help="regenerate one of the paper's tables on SynthGeo (Markdown + JSON)",
        description="Run or reuse the runs a table needs (resumable, shared between tables) and "
        "write OUT/tables/<T>.md and .json with the paper's numbers beside ours. Each run uses "
        "the demo schedule: on 2 CPU cores the shared core runs (data, base, multiview, oracle, "
        "SFT, GRPO) take about 26-35 minutes once; then 1b/1c/2b/view-distribution take a few "
        "minutes of evaluation, 1a about 45 minutes (4 passive baselines, 7-20 minutes each), "
        "2a/3a/supervision/3b/history/delta-rho about 10-20 minutes (1-2 extra runs each), "
        "oracle-threshold about 5 minutes, aux about 20 minutes (1 extra base run), agent about "
        "10 minutes (2 extra GRPO runs and 16 evaluations), pi-weights "
        "about an hour (9 extra multi-view runs), seeds the whole demo once per extra seed "
        "(seeds 0, 1, 2, --seed first). "
        f"Tables: {listing}; seeds: the demo's rows over 3 training seeds (mean ± sd, paired intervals).",
    )
    p.add_argument("--table", required=True, choices=[*TABLES, "seeds"])
    p.add_argument("--preset", default="demo")
    p.add_argument("--out", help="workspace folder (default: runs/<preset>; the demo's folder is reused)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from activegeo.reproduce import reproduce

    out = args.out or f"runs/{args.preset}"
    path = reproduce(args.table, out, args.preset, args.seed, args.workers, progress=not args.no_progress)
    print(path.read_text(encoding="utf-8"))
    print(f"written: {path} and {path.with_suffix('.json')}")
    return 0
