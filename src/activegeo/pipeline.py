"""Named runs and the demo pipeline: build data, train every stage, evaluate, report.

A run folder of the demo (and of ``reproduce``) looks like::

    OUT/data/                       the dataset (SPEC §3 layout)
    OUT/runs/<name>/                training runs: encoder, base, multiview, track-head, oracle, sft-oracle, sft-visited, sft, grpo-lam0.01, ...
    OUT/eval/<name>/                metrics.json + episodes.jsonl + eval_config.json
    OUT/report/index.html           the report (``activegeo report OUT``)

Every step is skipped when its result is already there *and was made with the same
settings*: each run and evaluation folder holds ``run.json``, the key of its resolved
settings with every input (dataset, upstream run) replaced by a hash of its content.  A
folder whose key differs (or that predates keys) is moved to ``OUT/stale/`` with one line
naming the first differing setting, and made again.  A rerun continues where an interrupted
one stopped (trainers resume from their latest checkpoint).
"""

from __future__ import annotations

import dataclasses
import multiprocessing
import shutil
import time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

from activegeo.geometry.pose_prior import VIEW_TRACKS_WEIGHT
from activegeo.utils.config import describe_difference, settings_key, without_unset
from activegeo.utils.errors import UserError
from activegeo.utils.io import atomic_write_json, read_json
from activegeo.utils.precision import resolve_precision

RUN_FILE = "run.json"  # the key of a run or evaluation folder (train.common writes it for runs)
TRACK_HEAD_RUN = "track-head"  # stage 1's localizer with its track head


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

    def note(self, text: str) -> None:
        """One more line (with the clock) for the screen and the summary."""
        line = f"[{self._clock()}] {text}"
        self.lines.append(line)
        self.echo(line)

    def _clock(self) -> str:
        s = int(time.time() - self.start)
        return f"{s // 60:02d}:{s % 60:02d}"


# what the view-robust encoder (ours) adds to a MoPT schedule, per stage
REID_SETTINGS = {"single": {"model": {"image_backbone": "dual"}}, "multiview": {"aux_reid": 1.0}}


def merge_reid(cfg, stage: str):
    """Localizer settings ``cfg`` of ``stage`` with :data:`REID_SETTINGS` merged in."""
    extra = REID_SETTINGS.get(stage, {})
    return dataclasses.replace(cfg, **{**extra, "model": {**cfg.model, **extra.get("model", {})}})


def run_in_fresh_process(fn: Callable, *args, **kwargs):
    """``fn(*args, **kwargs)`` in a fresh (spawned) Python process: its result, or its exception
    raised here (a :class:`UserError` keeps its one-line message).  ``fn`` and its arguments
    must pickle (module-level functions, config dataclasses).

    The workspace trains every run this way.  Measured on the demo (2 threads, this 2-core
    machine): a stage-1 step took 0.20-0.22 s in the process that had just trained the
    encoder and the base, 0.15-0.16 s in a fresh one, and the evaluations after them ran ~12%
    slower; not from garbage collection, memory held, a fragmented heap or the progress bars
    (each measured, docs/experiments.md, "Time").  A fresh process costs a second or two to start and
    reads its own images (from the dataset's pixel store where it has one): its counts join
    this process's (``DECODED.misses`` / ``from_disk`` / ``hits``, what the demo's
    ``summary.json`` reports)."""
    from activegeo.data.image_cache import DECODED

    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn")) as pool:
        result, misses, from_disk, hits = pool.submit(_counting_reads, fn, args, kwargs).result()
    DECODED.misses += misses
    DECODED.from_disk += from_disk
    DECODED.hits += hits
    return result


def _counting_reads(fn: Callable, args: tuple, kwargs: dict):
    """In the fresh process: (``fn(*args, **kwargs)``, images not in memory, of those read from
    a pixel store, images read from memory)."""
    from activegeo.data.image_cache import DECODED

    return fn(*args, **kwargs), DECODED.misses, DECODED.from_disk, DECODED.hits


def run_done(run: Path) -> bool:
    """A trainer run whose latest checkpoint is its final one."""
    pointer = Path(run) / "latest.json"
    return pointer.is_file() and bool(read_json(pointer).get("done"))


class Workspace:
    """Paths and idempotent steps of one demo / reproduce folder."""

    def __init__(self, out: str | Path, preset: str, seed: int = 0, workers: int = 2,
                 log: StageLog | None = None, progress: bool = True, data: str | Path | None = None,
                 reid: bool = True, pose_prior: bool = True, epipolar: bool = True,
                 view_tracks: float = VIEW_TRACKS_WEIGHT, track_head: bool = True):
        """``data``: the dataset folder when it is not ``OUT/data`` (the seeds table trains
        every seed on the first seed's data).  ``reid``: MoPT localizers use the view-robust
        encoder (ours: ``image_backbone=dual`` with this workspace's encoder run, and the
        re-identification auxiliary in stage multiview); False = the paper's plain encoder.
        ``pose_prior``: the episodes of the oracle, SFT's and GRPO's selection, GRPO's rollouts
        and the evaluations add each prompt's pose prior to the satellite map (ours,
        :mod:`activegeo.geometry.pose_prior`); False = the paper's localizer alone.
        ``epipolar`` (with the pose prior): every later view's re-id match adds the prompt's
        epipolar band there (ours, ``PosePrior.view_log_prior``).  Stage multiview trains
        with both, as its evaluations use them.  ``view_tracks`` (with the pose prior): the
        weight at which every later view's re-id match joins the satellite prior as ground
        tracks in the policy stages and evaluations (ours, ``PosePrior.view_tracks``; 0 = off);
        stage multiview trains without them.  ``track_head`` (with the view tracks and ``reid``):
        the policy stages and the active evaluations use run ``track-head``, the multi-view
        localizer with its track head (ours, :mod:`activegeo.train.track_head`), instead of
        ``multiview`` itself (:attr:`agent_localizer`)."""
        self.out, self.preset, self.seed, self.workers = Path(out), preset, seed, workers
        self.reid, self.pose_prior, self.epipolar = reid, pose_prior, pose_prior and epipolar
        self.view_tracks = view_tracks if pose_prior else 0.0
        self.track_head = bool(track_head and reid and self.view_tracks)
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

    @property
    def agent_localizer(self) -> str:
        """The localizer run of the oracle, the policies and the active evaluations: ``track-head``
        (made by :meth:`agent_localizer_run`) with the track head, else ``multiview``."""
        return TRACK_HEAD_RUN if self.track_head else "multiview"

    # --- keys --------------------------------------------------------------------------
    def _matches(self, what: str, folder: Path, key: dict) -> bool:
        """Whether ``folder`` was made with exactly ``key``.  A folder made with other settings
        (or before folders were keyed) is moved to ``OUT/stale/`` first, with one line why."""
        if not folder.is_dir() or not any(folder.iterdir()):
            return False
        stored = read_json(folder / RUN_FILE) if (folder / RUN_FILE).is_file() else None
        if stored is not None and stored.get("key") == key["key"]:
            return True
        tag = stored["key"][:12] if stored is not None else "unkeyed"
        dest = self.out / "stale" / folder.parent.name / f"{folder.name}-{tag}"
        shutil.rmtree(dest, ignore_errors=True)
        dest.parent.mkdir(parents=True, exist_ok=True)
        folder.rename(dest)
        why = describe_difference(stored.get("settings") if stored else None, key["settings"])
        self.log.note(f"{what}: settings changed ({why}); the old folder is now {dest}")
        return False

    def _train(self, what: str, cfg, train: Callable) -> Path:
        from activegeo.train.common import run_key

        run = Path(cfg.out)
        done = self._matches(what, run, run_key(cfg)) and run_done(run)
        self.log.run(what, done, lambda: run_in_fresh_process(train, cfg, progress=self.progress))
        return run

    # --- steps -------------------------------------------------------------------------
    def build_data(self) -> Path:
        from activegeo.data.build import build_dataset

        manifest = self.data / "manifest.json"
        if manifest.is_file():
            made = read_json(manifest).get("generator", {})
            if (made.get("preset"), made.get("seed")) != (self.preset, self.seed):
                raise UserError(f"holds the dataset of --preset {made.get('preset')} --seed {made.get('seed')}, "
                                f"not of --preset {self.preset} --seed {self.seed}; pick another --out", self.data)
        self.log.run(f"data ({self.preset})", manifest.is_file(),
                     lambda: build_dataset(self.preset, self.data, workers=self.workers, seed=self.seed,
                                           progress=self.progress))
        return self.data

    def encoder(self, name: str = "encoder", **overrides) -> Path:
        """Train (or reuse) the view-robust encoder run ``name`` (ours, SPEC §5)."""
        from activegeo.train.encoder import preset, train_encoder

        cfg = dataclasses.replace(preset(self.preset), data=str(self.data), out=str(self.run_path(name)),
                                  seed=self.seed, resume=True, **overrides)
        return self._train(f"encoder {name}", cfg, train_encoder)

    def localizer(self, name: str, stage: str, init: str | None = None, preset_key: str | None = None,
                  **overrides) -> Path:
        """Train (or reuse) a localizer run: the preset's ``preset_key`` (default: ``stage``)
        settings under ``overrides`` (``model`` settings merge into the preset's)."""
        from activegeo.models.registry import merge_settings
        from activegeo.train.localizer import preset, train_localizer

        base = preset(self.preset, preset_key or stage)
        if self.reid and (preset_key or stage) != "baseline":
            base = merge_reid(base, stage)
        if stage == "multiview":  # stage 1 trains with what its evaluations add
            overrides = {"pose_prior": self.pose_prior, "epipolar": self.epipolar, **overrides}
        model = merge_settings(base.model, overrides.pop("model", {}))
        if model.get("image_backbone") == "dual" and not model.get("reid_encoder"):
            model["reid_encoder"] = str(self.encoder())
        cfg = dataclasses.replace(base, data=str(self.data), out=str(self.run_path(name)), stage=stage,
                                  init=str(self.run_path(init)) if init else None, seed=self.seed,
                                  resume=True, model=model, **overrides)
        return self._train(f"localizer {name} ({stage})", cfg, train_localizer)

    def track_head_run(self, **overrides) -> Path:
        """Train (or reuse) the track head of run ``multiview`` as run :data:`TRACK_HEAD_RUN` (ours)."""
        from activegeo.train.track_head import preset, train_track_head

        cfg = dataclasses.replace(preset(self.preset), localizer=str(self.run_path("multiview")), data=str(self.data),
                                  out=str(self.run_path(TRACK_HEAD_RUN)), seed=self.seed, resume=True, **overrides)
        return self._train(f"track head {TRACK_HEAD_RUN}", cfg, train_track_head)

    def agent_localizer_run(self) -> str:
        """Stage 1 (and its track head when this workspace uses one); the name of :attr:`agent_localizer`."""
        self.localizer("multiview", "multiview", init="base")
        if self.track_head:
            self.track_head_run()
        return self.agent_localizer

    def baseline(self, architecture: str) -> Path:
        """Train (or reuse) the passive baseline ``architecture`` as run ``baseline-<architecture>``."""
        return self.localizer(f"baseline-{architecture}", "single", preset_key="baseline",
                              model={"architecture": architecture})

    def _policy_stage(self, overrides: dict) -> dict:
        """An oracle / SFT / GRPO config's overrides, with this workspace's pose prior, epipolar
        band and view tracks unless given."""
        return {"pose_prior": self.pose_prior, "epipolar": self.epipolar, "view_tracks": self.view_tracks,
                **overrides}

    def oracle(self, name: str, localizer: str, **overrides) -> Path:
        from activegeo.train.common import run_key
        from activegeo.train.oracle import META_FILE, preset, run_oracle

        cfg = dataclasses.replace(preset(self.preset), localizer=str(self.run_path(localizer)),
                                  data=str(self.data), out=str(self.run_path(name)), seed=self.seed,
                                  **self._policy_stage(overrides))
        run = Path(cfg.out)
        done = self._matches(f"oracle {name}", run, run_key(cfg)) and (run / META_FILE).is_file()
        self.log.run(f"oracle {name}", done, lambda: run_oracle(cfg, progress=self.progress))
        return run

    def sft(self, name: str, oracle: str, localizer: str, **overrides) -> Path:
        from activegeo.train.sft import preset, train_sft

        cfg = dataclasses.replace(preset(self.preset), oracle=str(self.run_path(oracle)),
                                  localizer=str(self.run_path(localizer)), data=str(self.data),
                                  out=str(self.run_path(name)), seed=self.seed, resume=True,
                                  **self._policy_stage(overrides))
        return self._train(f"sft {name}", cfg, train_sft)

    def sft_on_visited(self, name: str, localizer: str, **overrides) -> Path:
        """SFT with one DAgger round (ours) where the preset's heads learn the gains (tiny, demo):
        ``<name>-oracle`` on the oracle's trajectories, the oracle's gains on the states it visits
        on the oracle's episodes (``<name>-visited``), then ``<name>`` on both.  Other presets
        (the paper's oracle labels): ``<name>`` on the oracle's trajectories."""
        from activegeo.train.sft import preset

        if preset(self.preset).stop_target != "gain":
            return self.sft(name, "oracle", localizer, **overrides)
        first = self.sft(f"{name}-oracle", "oracle", localizer, **overrides)
        visited = self.oracle(f"{name}-visited", localizer, policy=str(first))
        return self.sft(name, "oracle", localizer, visited=str(visited), **overrides)

    def grpo(self, name: str, sft: str, localizer: str, **overrides) -> Path:
        from activegeo.train.grpo import preset, train_grpo

        cfg = dataclasses.replace(preset(self.preset), sft=str(self.run_path(sft)),
                                  localizer=str(self.run_path(localizer)), data=str(self.data),
                                  out=str(self.run_path(name)), seed=self.seed, resume=True,
                                  **self._policy_stage(overrides))
        return self._train(f"grpo {name}", cfg, train_grpo)

    def evaluate(self, name: str, localizer: str, policy: str, split: str, prompt: str,
                 k: str | int = 2, label: str | None = None, extra: dict | None = None,
                 max_episodes: int | None = None, pose_prior: bool | None = None) -> dict:
        """Evaluate (or reuse) ``policy`` -> its metrics.json contents plus ``name``.

        ``policy`` is a built-in name or the name of a policy run of this workspace;
        ``pose_prior`` None = the workspace's (with its epipolar band and view tracks); False = none.
        """
        from activegeo.data.dataset import GeoDataset
        from activegeo.eval.policies import BUILTIN, make_policy
        from activegeo.eval.run import evaluate, write_results
        from activegeo.models.checkpoint import load_trained_localizer
        from activegeo.models.feature_cache import FeatureCache
        from activegeo.train.common import input_identity

        out = self.eval_path(name)
        limit = max_episodes or EVAL_EPISODES.get(self.preset, {}).get(split)
        prior = self.pose_prior if pose_prior is None else pose_prior
        band = self.epipolar and prior
        tracks = self.view_tracks if prior else 0.0
        # what the numbers depend on (the label and extra columns are presentation)
        key = settings_key(without_unset({
            "split": split, "prompt": prompt, "seed": self.seed, "max_episodes": limit,
            "data": input_identity(self.data), "localizer": input_identity(self.run_path(localizer)),
            "policy": policy if policy in BUILTIN else input_identity(self.run_path(policy)),
            "k": str(k) if policy == "fixed-k" else None,
            "precision": resolve_precision("auto", "cpu"),  # evaluations load on the CPU
            "pose_prior": prior, "epipolar": band, "view_tracks": tracks,
            # best-order's train episodes once ran without the priors: those results are stale
            **({"order_chosen_with_priors": True} if policy == "best-order" else {})}))
        if self._matches(f"eval {name}", out, key) and (out / "metrics.json").is_file():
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
            cache_key = (encoders, split)
            device = next(loc.parameters()).device
            precision = resolve_precision("auto", device)
            if cache_key not in self._caches:
                self._caches[cache_key] = FeatureCache(loc, ds, device, precision=precision)
            pol = policy if policy in BUILTIN else str(self.run_path(policy))
            engine_policy, desc = make_policy(pol, loc, tok, self.data, k, self.seed, prompt, pose_prior=prior,
                                              epipolar=band, view_tracks=tracks, precision=precision)
            t0 = time.time()
            metrics, records = evaluate(loc, tok, ds, engine_policy, prompt, cache=self._caches[cache_key],
                                        max_episodes=limit, precision=precision, pose_prior=prior,
                                        epipolar=band, view_tracks=tracks)
            config = without_unset({"split": split, "prompt": prompt, "localizer": str(self.run_path(localizer)),
                                    "data": str(self.data), "seed": self.seed, "max_episodes": limit,
                                    "precision_resolved": precision, "pose_prior": prior,
                                    "epipolar": band, "view_tracks": tracks, **desc})
            metrics = {"split": split, "prompt": prompt, **desc, "label": label or name, **(extra or {}),
                       **metrics, "seconds": round(time.time() - t0, 2)}
            write_results(out, metrics, records, config)
            atomic_write_json(out / RUN_FILE, key)
            return {**metrics, "name": name}

        return self.log.run(f"eval {name}", False, go)


# --- the demo --------------------------------------------------------------------------
DEMO_LAMBDA = 0.01
# evaluation episodes per split (a seeded subset shared by every row; None = all): demo's test
# split has 13,546 episodes, and the oracle's look-ahead over all of them alone would take ~10 minutes
EVAL_EPISODES = {"demo": {"test": 2000}}


def demo_evaluations(ws: Workspace) -> list[dict]:
    """The demo's table: passive vs active on test (P+B+L) and zero-shot (P+B)."""
    rows = []
    active = ws.agent_localizer
    for split, prompt in (("test", "P+B+L"), ("zeroshot", "P+B")):
        tag = f"{split}-{prompt.replace('+', '')}"
        rows.append(ws.evaluate(f"{tag}-passive", "base", "passive", split, prompt,
                                label="passive (MoPT, 1 view)"))
        # the track head reads later views only: at one view both runs answer alike
        rows.append(ws.evaluate(f"{tag}-multiview-fixed1", "multiview", "fixed-k", split, prompt, k=1,
                                label="multi-view localizer, 1 view"))
        rows.append(ws.evaluate(f"{tag}-fixed2", active, "fixed-k", split, prompt, k=2,
                                label="fixed 2 views"))
        rows.append(ws.evaluate(f"{tag}-random", active, "fixed-k", split, prompt, k="random",
                                label="random 1-4 views"))
        rows.append(ws.evaluate(f"{tag}-sft", active, "sft", split, prompt, label="SFT"))
        rows.append(ws.evaluate(f"{tag}-grpo-lam{DEMO_LAMBDA}", active, f"grpo-lam{DEMO_LAMBDA}", split, prompt,
                                label=f"SFT+GRPO (λ={DEMO_LAMBDA})", extra={"lam": DEMO_LAMBDA}))
        rows.append(ws.evaluate(f"{tag}-oracle", active, "oracle", split, prompt,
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


def train_demo_stages(ws: Workspace) -> str:
    """Every training stage of the demo (the encoder comes with the base when it uses one);
    returns GRPO's run name."""
    ws.localizer("base", "single")
    active = ws.agent_localizer_run()
    ws.oracle("oracle", active)
    ws.sft_on_visited("sft", active)
    name = f"grpo-lam{DEMO_LAMBDA}"
    ws.grpo(name, "sft", active, lam=DEMO_LAMBDA)
    return name


def format_table(rows: list[dict]) -> str:
    """Markdown table: split, prompt, method, mIoU, Acc@.25, Acc@.50, Avg. Views, episodes."""
    head = "| split | prompt | method | mIoU | Acc@.25 | Acc@.50 | Avg. Views | episodes |"
    lines = [head, "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['split']} | {r['prompt']} | {r.get('label', r['policy'])} | {r['miou']:.3f} | "
                     f"{r['acc25']:.3f} | {r['acc50']:.3f} | {r['avg_views']:.2f} | {r['episodes']} |")
    return "\n".join(lines)
