"""``activegeo data build | import | stats | check | show``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

from activegeo.utils.errors import UserError


def register(subparsers) -> None:
    data = subparsers.add_parser("data", help="build, inspect and check datasets")
    sub = data.add_subparsers(dest="data_command", required=True)

    p = sub.add_parser("build", help="render a SynthGeo preset to DIR (resumes an interrupted build)")
    p.add_argument("--preset", required=True, help="tiny, demo, paper or large")
    p.add_argument("--out", required=True, type=Path, help="output dataset folder")
    p.add_argument("--workers", type=int, default=2, help="parallel render processes (default 2)")
    p.add_argument("--seed", type=int, default=0, help="base seed (default 0)")
    p.set_defaults(func=_build)

    p = sub.add_parser("import", help="convert a real dataset into the SPEC §3 layout")
    fmt = p.add_subparsers(dest="import_format", required=True)
    p = fmt.add_parser("cvogl", help="CVOGL_DroneAerial or CVOGL_SVI (DetGeo's query/, satellite/, *_{split}.pth)")
    p.add_argument("src", type=Path, help="the CVOGL_DroneAerial or CVOGL_SVI folder")
    p.add_argument("--out", required=True, type=Path, help="new dataset folder (written whole, then renamed)")
    p.add_argument("--uav-px", type=int, default=256, help="query images resized to this square (default 256)")
    p.add_argument("--sat-px", type=int, default=1024, help="satellite images resized to this square (default 1024)")
    p.add_argument("--text-from-class", action="store_true", help="use each target's class name as its text prompt")
    p.set_defaults(func=_import_cvogl)

    p = sub.add_parser("stats", help="print the SPEC §4 benchmark figures per split")
    p.add_argument("dir", type=Path)
    p.add_argument("--json", action="store_true", help="print JSON instead of a table")
    p.set_defaults(func=_stats)

    p = sub.add_parser("check", help="validate every file of a dataset (exit 2 on problems)")
    p.add_argument("dir", type=Path)
    p.set_defaults(func=_check)

    p = sub.add_parser("show", help="write a contact sheet PNG of one scene")
    p.add_argument("dir", type=Path)
    p.add_argument("--scene", required=True)
    p.add_argument("--split", default="test", help="split of the scene (default test)")
    p.add_argument("--out", required=True, type=Path, help="PNG to write")
    p.set_defaults(func=_show)


def _build(args: argparse.Namespace) -> int:
    from activegeo.data.build import build_dataset
    from activegeo.synth.presets import PRESETS

    if args.preset not in PRESETS:
        raise UserError(f"unknown preset '{args.preset}' (have: {', '.join(PRESETS)})")
    if args.workers < 1:
        raise UserError(f"--workers must be at least 1, got {args.workers}")
    out = build_dataset(args.preset, args.out, workers=args.workers, seed=args.seed, progress=True)
    print(out)
    return 0


def _import_cvogl(args: argparse.Namespace) -> int:
    from activegeo.data.import_cvogl import import_cvogl

    counts = import_cvogl(args.src, args.out, args.uav_px, args.sat_px, args.text_from_class)
    print(f"{args.out}: " + ", ".join(f"{split} {n} episodes" for split, n in counts.items()))
    return 0


def format_stats_table(stats: dict[str, dict]) -> str:
    """Per-split figures as a text table: one row per key, one column per split."""
    splits = list(stats)
    keys = list(dict.fromkeys(k for s in splits for k in stats[s]))

    def cell(v) -> str:
        if isinstance(v, float):
            return f"{v:.3f}"
        return "-" if v is None else str(v)

    rows = [["", *splits]] + [[k, *(cell(stats[s].get(k)) for s in splits)] for k in keys]
    widths = [max(len(r[i]) for r in rows) for i in range(len(rows[0]))]
    lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w) for i, (c, w) in enumerate(zip(r, widths, strict=True)))
             for r in rows]
    return "\n".join(line.rstrip() for line in lines)


def _stats(args: argparse.Namespace) -> int:
    from activegeo.data.stats import compute_stats

    stats = compute_stats(args.dir)
    print(json.dumps(stats, indent=2, sort_keys=True) if args.json else format_stats_table(stats))
    return 0


def _check(args: argparse.Namespace) -> int:
    from activegeo.data.validate import run_checks

    result = run_checks(args.dir)
    for problem in result.problems:
        print(problem)
    if result.problems:
        return 2
    print(f"ok: {result.files_checked} files checked")
    return 0


def _show(args: argparse.Namespace) -> int:
    from activegeo.data.show import contact_sheet

    print(contact_sheet(args.dir, args.split, args.scene, args.out))
    return 0
