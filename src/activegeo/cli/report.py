"""``activegeo report RUN_DIR``: the HTML page and PNG figures of a run folder."""

from __future__ import annotations

import argparse
from pathlib import Path

from activegeo.utils.errors import UserError


def register(subparsers) -> None:
    p = subparsers.add_parser(
        "report",
        help="write an offline HTML report (table, figures, episode gallery) of a run folder",
        description="Reads RUN_DIR/eval/<name>/metrics.json and episodes.jsonl (and the dataset in "
        "RUN_DIR/data) and writes index.html plus PNG figures to RUN_DIR/report (or --out).",
    )
    p.add_argument("run_dir", type=Path, help="run folder (as laid out by `activegeo demo`)")
    p.add_argument("--out", type=Path, help="report folder (default RUN_DIR/report)")
    p.add_argument("--max-gallery", type=int, default=6,
                   help="episodes per gallery section (improved, failed); default 6")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from activegeo.report.html import write_report

    if args.max_gallery < 0:
        raise UserError(f"--max-gallery must be >= 0 (got {args.max_gallery})")
    index = write_report(args.run_dir, args.out, args.max_gallery)
    print(f"report: {index}")
    return 0
