"""``activegeo reproduce --table seeds``: the demo's rows over several training seeds.

Seed s trains every stage again (encoder, base, multi-view, oracle, SFT, GRPO) on the same
data (the first seed's), in ``OUT`` for the first seed and ``OUT/seeds/seed<s>`` for the
others, and evaluates on the same episodes.  Per row: the mIoU per seed, their mean and sd;
per seed, paired differences of rows that share episodes (fixed 2 views vs the multi-view
model at 1 view, SFT vs passive, the policies vs random 1-4 and fixed 2 views, ...) with
scene-clustered 95% intervals, and each difference's mean over the seeds.

Output: ``OUT/tables/seeds.json`` ``{"rows": [{split, prompt, label, seeds, miou_mean,
miou_sd, avg_views_mean, ...}], "paired": [{seed, split, a, b, diff, lo, hi, ...}],
"paired_mean": [{split, a, b, diffs (one per seed), mean}]}`` and ``OUT/tables/seeds.md``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from activegeo.eval.metrics import paired_difference
from activegeo.pipeline import Workspace, demo_evaluations, train_demo_stages
from activegeo.utils.io import atomic_write_json, atomic_write_text, read_jsonl

DEFAULT_SEEDS = (0, 1, 2)
# (row a, row b): a - b on the same episodes; labels as the demo's table names them.  The
# policies against random 1-4 and fixed 2 views are the goals' "above them at fewer views".
PAIRS = (("fixed 2 views", "multi-view localizer, 1 view"),
         ("multi-view localizer, 1 view", "passive (MoPT, 1 view)"),
         ("SFT", "passive (MoPT, 1 view)"),
         ("SFT+GRPO (λ=0.01)", "SFT"),
         ("SFT", "random 1-4 views"),
         ("SFT", "fixed 2 views"),
         ("SFT+GRPO (λ=0.01)", "random 1-4 views"),
         ("SFT+GRPO (λ=0.01)", "fixed 2 views"),
         ("greedy oracle (uses GT)", "passive (MoPT, 1 view)"))


def seed_workspace(out: Path, preset: str, seed: int, first: int, workers: int, progress: bool) -> Workspace:
    if seed == first:
        return Workspace(out, preset, seed, workers, progress=progress)
    return Workspace(out / "seeds" / f"seed{seed}", preset, seed, workers, progress=progress,
                     data=out / "data")


def _final_ious(ws: Workspace, row: dict) -> dict[int, tuple[str, float]]:
    rows = read_jsonl(ws.eval_path(row["name"]) / "episodes.jsonl")
    return {r["episode"]: (r["scene"], r["final_iou"]) for r in rows}


def seeds_table(out: str | Path, preset: str = "demo", seeds=DEFAULT_SEEDS, workers: int = 2,
                progress: bool = True) -> tuple[str, dict]:
    """Train and evaluate every seed (or reuse what is done) -> (Markdown, JSON object)."""
    out = Path(out)
    per_seed: dict[int, list[dict]] = {}
    spaces = {}
    for seed in seeds:
        ws = seed_workspace(out, preset, seed, seeds[0], workers, progress)
        if seed == seeds[0]:
            ws.build_data()
        train_demo_stages(ws)
        per_seed[seed] = demo_evaluations(ws)
        spaces[seed] = ws
    keys = [(r["split"], r["prompt"], r["label"]) for r in per_seed[seeds[0]]]
    rows = []
    for i, (split, prompt, label) in enumerate(keys):
        found = [per_seed[s][i] for s in seeds]
        mious = [r["miou"] for r in found]
        rows.append({"split": split, "prompt": prompt, "label": label, "seeds": mious,
                     "miou_mean": float(np.mean(mious)),
                     "miou_sd": float(np.std(mious, ddof=1)) if len(mious) > 1 else 0.0,
                     "acc50_mean": float(np.mean([r["acc50"] for r in found])),
                     "avg_views_mean": float(np.mean([r["avg_views"] for r in found])),
                     "miou_se_scenes": [r.get("miou_se_scenes") for r in found],
                     "episodes": found[0]["episodes"]})
    paired = []
    for seed in seeds:
        by = {(r["split"], r["label"]): r for r in per_seed[seed]}
        for split in dict.fromkeys(r["split"] for r in per_seed[seed]):
            for a, b in PAIRS:
                if (split, a) not in by or (split, b) not in by:
                    continue
                ia = _final_ious(spaces[seed], by[(split, a)])
                ib = _final_ious(spaces[seed], by[(split, b)])
                common = sorted(set(ia) & set(ib))
                d = paired_difference([ia[e][1] for e in common], [ib[e][1] for e in common],
                                      [ia[e][0] for e in common])
                paired.append({"seed": seed, "split": split, "a": a, "b": b, "episodes": len(common), **d})
    means = paired_means(paired, seeds)
    return _markdown(rows, paired, means, seeds), {"seeds": list(seeds), "rows": rows, "paired": paired,
                                                   "paired_mean": means}


def paired_means(paired: list[dict], seeds) -> list[dict]:
    """Per (split, a, b) of ``paired``: each seed's a − b (None where that seed lacks the pair)
    and their mean over the seeds that have it."""
    groups: dict[tuple[str, str, str], dict[int, float]] = {}
    for p in paired:
        groups.setdefault((p["split"], p["a"], p["b"]), {})[p["seed"]] = p["diff"]
    return [{"split": split, "a": a, "b": b, "diffs": [by.get(s) for s in seeds],
             "mean": float(np.mean(list(by.values())))} for (split, a, b), by in groups.items()]


def _markdown(rows: list[dict], paired: list[dict], means: list[dict], seeds) -> str:
    head = " | ".join(f"seed {s}" for s in seeds)
    lines = [f"| split | prompt | method | mIoU mean ± sd | {head} | Acc@.50 | Avg. Views |",
             "|---|---|---|---|" + "---|" * len(seeds) + "---|---|"]
    for r in rows:
        cells = " | ".join(f"{m:.3f}" for m in r["seeds"])
        lines.append(f"| {r['split']} | {r['prompt']} | {r['label']} | {r['miou_mean']:.3f} ± {r['miou_sd']:.3f} | "
                     f"{cells} | {r['acc50_mean']:.3f} | {r['avg_views_mean']:.2f} |")
    lines += ["", "Paired differences on the same episodes (mIoU a − b, 95% interval clustered by scene):", "",
              "| seed | split | a | b | a − b | 95% interval |", "|---|---|---|---|---|---|"]
    for p in paired:
        lines.append(f"| {p['seed']} | {p['split']} | {p['a']} | {p['b']} | {p['diff']:+.3f} | "
                     f"[{p['lo']:+.3f}, {p['hi']:+.3f}] |")
    lines += ["", "The same differences, seed by seed, and their mean over the seeds:", "",
              f"| split | a | b | {head} | mean |", "|---|---|---|" + "---|" * len(seeds) + "---|"]
    for m in means:
        cells = " | ".join("—" if d is None else f"{d:+.3f}" for d in m["diffs"])
        lines.append(f"| {m['split']} | {m['a']} | {m['b']} | {cells} | {m['mean']:+.3f} |")
    return "\n".join(lines)


def write_seeds_table(out: str | Path, preset: str = "demo", seeds=DEFAULT_SEEDS, workers: int = 2,
                      progress: bool = True) -> Path:
    """Write ``OUT/tables/seeds.md`` and ``seeds.json``; returns the Markdown path."""
    markdown, obj = seeds_table(out, preset, seeds, workers, progress)
    path = Path(out) / "tables" / "seeds.md"
    atomic_write_text(path, f"## The demo over {len(obj['seeds'])} training seeds\n\nSynthGeo `{preset}`, "
                            f"one dataset (seed {obj['seeds'][0]}), seeds {obj['seeds']}.\n\n{markdown}\n")
    atomic_write_json(path.with_suffix(".json"), {"table": "seeds", "preset": preset, **obj})
    return path
