"""Named runs and the demo pipeline: build data, train every stage, evaluate, report.

A run folder of the demo (and of ``reproduce``) looks like::

    OUT/data/                       the dataset (SPEC §3 layout)
    OUT/runs/<name>/                training runs: base, multiview, oracle, sft, grpo-lam0.01, ...
    OUT/eval/<name>/                metrics.json + episodes.jsonl + eval_config.json
    OUT/report/index.html           the report (``activegeo report OUT``)

Every step is skipped when its result is already there, so a rerun continues where an
interrupted one stopped (trainers resume from their latest checkpoint).
"""

from __future__ import annotations

import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from activegeo.utils.io import read_json
from activegeo.utils.precision import resolve_precision


@dataclass
class StageLog:
    """One progress line per stage, with elapsed time; kept for the summary."""

    start: float = field(default_factory=time.time)
    lines: list[str] = field(default_factory=list)
    echo: Callable[[str], None] = print

    def run(self, name: str, done: bool, fn: Callable[[], object]):
        t0 = time.time()
        if done:
            line = f"[{self._clock()}] {name}: already done, skipped"
            self.lines.append(line)
            self.echo(line)
            return None
        self.echo(f"[{self._clock()}] {name}: running")
        result = fn()
        line = f"[{self._clock()}] {name}: done in {time.time() - t0:.0f} s"
        self.lines.append(line)
        self.echo(line)
        return result

    def _clock(self) -> str:
        s = int(time.time() - self.start)
        return f"{s // 60:02d}:{s % 60:02d}"


# what the view-robust encoder (ours) adds to a MoPT schedule, per stage
REID_SETTINGS = {"single": {"model": {"image_backbone": "dual"}}, "multiview": {"aux_reid": 1.0}}


def merge_reid(settings: dict, stage: str) -> dict:
    """``settings`` of ``stage`` with :data:`REID_SETTINGS` merged in."""
    extra = REID_SETTINGS.get(stage, {})
    return {**settings, **extra, "model": {**settings.get("model", {}), **extra.get("model", {})}}


def run_done(run: Path) -> bool:
    """A trainer run whose latest checkpoint is its final one."""
    pointer = Path(run) / "latest.json"
    return pointer.is_file() and bool(read_json(pointer).get("done"))


class Workspace:
    """Paths and idempotent steps of one demo / reproduce folder."""

    def __init__(self, out: str | Path, preset: str, seed: int = 0, workers: int = 2,
                 log: StageLog | None = None, progress: bool = True, data: str | Path | None = None,
                 reid: bool = True):
        """``data``: the dataset folder when it is not ``OUT/data`` (the seeds table trains
        every seed on the first seed's data).  ``reid``: MoPT localizers use the view-robust
        encoder (ours: ``image_backbone=dual`` with this workspace's encoder run, and the
        re-identification auxiliary in stage multiview); False = the paper's plain encoder."""
        self.out, self.preset, self.seed, self.workers = Path(out), preset, seed, workers
        self.reid = reid
        self._data = Path(data) if data is not None else self.out / "data"
        self.log = log or StageLog()
        self.progress = progress
        # evaluations of one workspace share loaded localizers, opened splits and feature
        # caches: base and multiview share frozen encoders, so one cache per (encoders, split)
        self._localizers: dict[str, tuple] = {}
        self._datasets: dict[str, object] = {}
        self._caches: dict[tuple[str, str], object] = {}

    # --- paths -------------------------------------------------------------------------
    @property
    def data(self) -> Path:
        return self._data

    def run_path(self, name: str) -> Path:
        return self.out / "runs" / name

    def eval_path(self, name: str) -> Path:
        return self.out / "eval" / name

    # --- steps -------------------------------------------------------------------------
    def build_data(self) -> Path:
        from activegeo.data.build import build_dataset

        self.log.run(f"data ({self.preset})", (self.data / "manifest.json").is_file(),
                     lambda: build_dataset(self.preset, self.data, workers=self.workers, seed=self.seed,
                                           progress=self.progress))
        return self.data

    def encoder(self, name: str = "encoder", **overrides) -> Path:
        """Train (or reuse) the view-robust encoder run ``name`` (ours, SPEC §5)."""
        from activegeo.train.encoder import EncoderTrainConfig, schedule, train_encoder

        run = self.run_path(name)
        cfg = EncoderTrainConfig(data=str(self.data), out=str(run), seed=self.seed, resume=True,
                                 **(schedule(self.preset) | overrides))
        self.log.run(f"encoder {name}", run_done(run), lambda: train_encoder(cfg, progress=self.progress))
        return run

    def localizer(self, name: str, stage: str, init: str | None = None, schedule_key: str | None = None,
                  **overrides) -> Path:
        """Train (or reuse) a localizer run; its schedule is the preset's ``schedule_key``
        (default: ``stage``) under ``overrides``."""
        from activegeo.models.registry import merge_settings
        from activegeo.train.localizer import LocalizerTrainConfig, schedule, train_localizer

        run = self.run_path(name)
        preset_settings = schedule(self.preset, schedule_key or stage)
        if self.reid and (schedule_key or stage) != "baseline":
            preset_settings = merge_reid(preset_settings, stage)
        settings = preset_settings | overrides
        settings["model"] = merge_settings(preset_settings.get("model", {}), overrides.get("model", {}))
        if settings["model"].get("image_backbone") == "dual" and not settings["model"].get("reid_encoder"):
            settings["model"]["reid_encoder"] = str(self.encoder())
        cfg = LocalizerTrainConfig(data=str(self.data), out=str(run), stage=stage,
                                   init=str(self.run_path(init)) if init else None, seed=self.seed,
                                   resume=True, **settings)
        self.log.run(f"localizer {name} ({stage})", run_done(run),
                     lambda: train_localizer(cfg, progress=self.progress))
        return run

    def baseline(self, architecture: str) -> Path:
        """Train (or reuse) the passive baseline ``architecture`` as run ``baseline-<architecture>``."""
        return self.localizer(f"baseline-{architecture}", "single", schedule_key="baseline",
                              model={"architecture": architecture})

    def oracle(self, name: str, localizer: str, **overrides) -> Path:
        from activegeo.train.oracle import META_FILE, OracleConfig, run_oracle, schedule

        run = self.run_path(name)
        cfg = OracleConfig(localizer=str(self.run_path(localizer)), data=str(self.data), out=str(run),
                           seed=self.seed, **(schedule(self.preset) | overrides))
        self.log.run(f"oracle {name}", (run / META_FILE).is_file(),
                     lambda: run_oracle(cfg, progress=self.progress))
        return run

    def sft(self, name: str, oracle: str, localizer: str, **overrides) -> Path:
        from activegeo.train.sft import SFTConfig, schedule, train_sft

        run = self.run_path(name)
        cfg = SFTConfig(oracle=str(self.run_path(oracle)), localizer=str(self.run_path(localizer)),
                        data=str(self.data), out=str(run), seed=self.seed, resume=True,
                        **(schedule(self.preset) | overrides))
        self.log.run(f"sft {name}", run_done(run), lambda: train_sft(cfg, progress=self.progress))
        return run

    def grpo(self, name: str, sft: str, localizer: str, **overrides) -> Path:
        from activegeo.train.grpo import GRPOConfig, schedule, train_grpo

        run = self.run_path(name)
        cfg = GRPOConfig(sft=str(self.run_path(sft)), localizer=str(self.run_path(localizer)),
                         data=str(self.data), out=str(run), seed=self.seed, resume=True,
                         **(schedule(self.preset) | overrides))
        self.log.run(f"grpo {name}", run_done(run), lambda: train_grpo(cfg, progress=self.progress))
        return run

    def evaluate(self, name: str, localizer: str, policy: str, split: str, prompt: str,
                 k: str | int = 2, label: str | None = None, extra: dict | None = None,
                 max_episodes: int | None = None) -> dict:
        """Evaluate (or reuse) ``policy`` -> its metrics.json contents plus ``name``.

        ``policy`` is a built-in name or the name of a policy run of this workspace.
        """
        from activegeo.data.dataset import GeoDataset
        from activegeo.eval.policies import BUILTIN, make_policy
        from activegeo.eval.run import evaluate, write_results
        from activegeo.models.checkpoint import load_trained_localizer
        from activegeo.models.feature_cache import FeatureCache

        out = self.eval_path(name)
        if (out / "metrics.json").is_file():
            self.log.run(f"eval {name}", True, lambda: None)
            return {**read_json(out / "metrics.json"), "name": name}

        def go():
            if localizer not in self._localizers:  # hashed once: the cache key of its encoders
                loc, tok, _ = load_trained_localizer(self.run_path(localizer))
                self._localizers[localizer] = (loc, tok, loc.encoder_hash())
            loc, tok, encoders = self._localizers[localizer]
            if split not in self._datasets:
                self._datasets[split] = GeoDataset(self.data, split)
            ds = self._datasets[split]
            key = (encoders, split)
            device = next(loc.parameters()).device
            precision = resolve_precision("auto", device)
            if key not in self._caches:
                self._caches[key] = FeatureCache(loc, ds, device, precision=precision)
            pol = policy if policy in BUILTIN else str(self.run_path(policy))
            engine_policy, desc = make_policy(pol, loc, tok, self.data, k, self.seed, prompt)
            t0 = time.time()
            limit = max_episodes or EVAL_EPISODES.get(self.preset, {}).get(split)
            metrics, records = evaluate(loc, tok, ds, engine_policy, prompt, cache=self._caches[key],
                                        max_episodes=limit, precision=precision)
            config = {"split": split, "prompt": prompt, "localizer": str(self.run_path(localizer)),
                      "data": str(self.data), "seed": self.seed, "max_episodes": limit,
                      "precision_resolved": precision, **desc}
            metrics = {"split": split, "prompt": prompt, **desc, "label": label or name, **(extra or {}),
                       **metrics, "seconds": round(time.time() - t0, 2)}
            write_results(out, metrics, records, config)
            return {**metrics, "name": name}

        return self.log.run(f"eval {name}", False, go)


# --- the demo --------------------------------------------------------------------------
DEMO_LAMBDA = 0.01
# evaluation episodes per split (a seeded subset shared by every row; None = all): demo's test
# split has ~5,400 episodes and the oracle's look-ahead alone would take ~10 of its 30 minutes
EVAL_EPISODES = {"demo": {"test": 2000}}


def demo_evaluations(ws: Workspace) -> list[dict]:
    """The demo's table: passive vs active on test (P+B+L) and zero-shot (P+B)."""
    rows = []
    for split, prompt in (("test", "P+B+L"), ("zeroshot", "P+B")):
        tag = f"{split}-{prompt.replace('+', '')}"
        rows.append(ws.evaluate(f"{tag}-passive", "base", "passive", split, prompt,
                                label="passive (MoPT, 1 view)"))
        rows.append(ws.evaluate(f"{tag}-multiview-fixed1", "multiview", "fixed-k", split, prompt, k=1,
                                label="multi-view localizer, 1 view"))
        rows.append(ws.evaluate(f"{tag}-fixed2", "multiview", "fixed-k", split, prompt, k=2,
                                label="fixed 2 views"))
        rows.append(ws.evaluate(f"{tag}-random", "multiview", "fixed-k", split, prompt, k="random",
                                label="random 1-4 views"))
        rows.append(ws.evaluate(f"{tag}-sft", "multiview", "sft", split, prompt, label="SFT"))
        rows.append(ws.evaluate(f"{tag}-grpo-lam{DEMO_LAMBDA}", "multiview", f"grpo-lam{DEMO_LAMBDA}", split, prompt,
                                label=f"SFT+GRPO (λ={DEMO_LAMBDA})", extra={"lam": DEMO_LAMBDA}))
        rows.append(ws.evaluate(f"{tag}-oracle", "multiview", "oracle", split, prompt,
                                label="greedy oracle (uses GT)"))
    return rows


def run_demo(out: str | Path, preset: str = "demo", seed: int = 0, workers: int = 2,
             progress: bool = True) -> tuple[list[dict], StageLog]:
    """Every stage of ActiveMoPT on SynthGeo ``preset``; returns the table rows and the log."""
    ws = Workspace(out, preset, seed, workers, progress=progress)
    ws.build_data()
    train_demo_stages(ws)
    rows = demo_evaluations(ws)
    return rows, ws.log


def train_demo_stages(ws: Workspace) -> None:
    """Every training stage of the demo (the encoder comes with the base when it uses one)."""
    ws.localizer("base", "single")
    ws.localizer("multiview", "multiview", init="base")
    ws.oracle("oracle", "multiview")
    ws.sft("sft", "oracle", "multiview")
    ws.grpo(f"grpo-lam{DEMO_LAMBDA}", "sft", "multiview", lam=DEMO_LAMBDA)


def format_table(rows: list[dict]) -> str:
    """Markdown table: split, prompt, method, mIoU, Acc@.25, Acc@.50, Avg. Views, episodes."""
    head = "| split | prompt | method | mIoU | Acc@.25 | Acc@.50 | Avg. Views | episodes |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['split']} | {r['prompt']} | {r.get('label', r['policy'])} | {r['miou']:.3f} | "
                     f"{r['acc25']:.3f} | {r['acc50']:.3f} | {r['avg_views']:.2f} | {r['episodes']} |")
    return "\n".join(lines)
