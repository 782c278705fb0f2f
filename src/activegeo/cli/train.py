"""``activegeo train encoder|localizer|track-head|oracle|sft|grpo``: one flag per field of the trainer's settings
dataclass (:mod:`activegeo.cli.flags`), over the ``--preset``'s values."""

from __future__ import annotations

import argparse
import dataclasses
import importlib
from collections.abc import Callable
from pathlib import Path

from activegeo.cli.flags import add_config_flags, given_settings, key_value_pairs
from activegeo.train.common import shutdown_distributed
from activegeo.utils.errors import UserError
from activegeo.utils.io import read_json


def _add_localizer(sub) -> None:
    from activegeo.train.localizer import PRESETS, LocalizerTrainConfig

    p = sub.add_parser(
        "localizer",
        help="train the single-view MoPT base or the multi-view ActiveMoPT localizer",
        description="Train a localizer. Runs as plain python or under torchrun (DDP). "
        "The demo schedules take about 5 (single) and 4 (multiview) minutes on 2 CPU cores in a quiet hour (docs/experiments.md, Time).",
    )
    _add_common(p)
    add_config_flags(p, LocalizerTrainConfig, [c for stages in PRESETS.values() for c in stages.values()],
                     metavars={"model": "NAME|KEY=VALUE"})
    p.set_defaults(func=_run_localizer)


def parse_model_settings(pairs: list[str]) -> dict:
    """``["detgeo", "d=96", "dinov2_path=/m"]`` -> ``{"architecture": "detgeo", "d": 96,
    "dinov2_path": "/m"}`` (a bare word names the architecture; JSON values where they parse)."""
    from activegeo.models.registry import architectures

    out = {}
    for pair in pairs:
        if "=" not in pair and pair in architectures():
            out["architecture"] = pair
        elif "=" not in pair:
            raise UserError(f"--model expects an architecture ({', '.join(architectures())}) or KEY=VALUE, "
                            f"got {pair!r}")
        else:
            out |= key_value_pairs([pair])
    return out


def _add_common(p) -> None:
    p.add_argument("--preset", default="demo", help="settings preset: tiny, demo, paper, large (default demo)")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")


def _run_localizer(args: argparse.Namespace) -> int:
    from activegeo.models.registry import merge_settings
    from activegeo.train.localizer import LocalizerTrainConfig, preset, train_localizer

    given = given_settings(args, LocalizerTrainConfig, {"model": parse_model_settings})
    base = preset(args.preset, given.get("stage", "single"))
    try:
        model = merge_settings(base.model, given.pop("model", {}))
    except TypeError as exc:
        raise UserError(str(exc)) from None
    cfg = dataclasses.replace(base, **given, model=model)
    return _train(lambda: train_localizer(cfg, progress=not args.no_progress),
                  lambda run: print(f"localizer run: {run}"))


def _train(run: Callable, report: Callable) -> int:
    try:
        result = run()
    finally:
        shutdown_distributed()
    report(result)
    return 0


def _add_trainer(sub, name: str, module: str, config: str, train: str, report: Callable, **texts) -> None:
    """``train NAME``: one flag per field of ``module.config`` over ``module.PRESETS``;
    runs ``module.train(cfg)`` and prints ``report(cfg, result)``."""
    mod = importlib.import_module(module)
    cls = getattr(mod, config)
    p = sub.add_parser(name, **texts)
    _add_common(p)
    add_config_flags(p, cls, mod.PRESETS.values())

    def run(args: argparse.Namespace) -> int:
        cfg = dataclasses.replace(mod.preset(args.preset), **given_settings(args, cls))
        return _train(lambda: getattr(mod, train)(cfg, progress=not args.no_progress),
                      lambda result: report(cfg, result))

    p.set_defaults(func=run)


def _report_oracle(cfg, s: dict) -> None:
    who = f"{cfg.policy} labelled by the oracle" if cfg.policy else "oracle"
    print(f"{who}: {s['episodes']} episodes, {s['decisions']} decisions; improved share "
          f"{s['improved_share']:.4f}; avg views {s['avg_views']:.3f}; mIoU {s['initial_miou']:.4f} -> "
          f"{s['final_miou']:.4f}; trajectories in {cfg.out}")


def _print_selection(name: str, run) -> None:
    """The selected checkpoint of an SFT or GRPO run (GRPO's beside its SFT policy's val figures)."""
    m = read_json(Path(run) / "metrics.json")
    start = m.get("sft_val")
    against = f" (the SFT policy: {start['miou']:.4f}, {start['avg_views']:.3f})" if start else ""
    print(f"{name} run: {run}; selected step {m['selected_step']}: val mIoU {m['miou']:.4f}, "
          f"avg views {m['avg_views']:.3f}{against} (policy in {Path(run) / 'best'})")


def _report_track_head(cfg, run) -> None:
    m = read_json(Path(run) / "metrics.json")
    print(f"track head: {m['pairs']} later views of {m['episodes']} train episodes; held-out top-1 cell "
          f"{m['heldout_top1_match']:.3f} (match) -> {m['heldout_top1_head']:.3f} (head, step {m['kept_step']}); "
          f"localizer with its head in {run}; it answers with "
          + (f"the mean of the decodes on the same object (IoU >= {cfg.answer_overlap})" if cfg.answer_overlap
             else "the latest decode"))


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a localizer or the action policy")
    sub = p.add_subparsers(dest="train_command", required=True)
    _add_trainer(
        sub, "encoder", "activegeo.train.encoder", "EncoderTrainConfig", "train_encoder",
        lambda cfg, run: print(f"encoder run: {run}"),
        help="train the view-robust image encoder (ours; frozen in the localizer)",
        description="Symmetric cell InfoNCE on SynthGeo's exact correspondences: the target's cell in "
        "two drone views and on the satellite are positives, every other cell of the batch a negative. "
        "Use the run with: train localizer --model image_backbone=dual --model reid_encoder=RUN.")
    _add_localizer(sub)
    _add_trainer(
        sub, "track-head", "activegeo.train.track_head", "TrackHeadConfig", "train_track_head", _report_track_head,
        help="train the track head of a multi-view localizer (ours; which cell of a later view holds the target)",
        description="Frozen localizer; a few convolutions over a later view's grid of the re-id match and the "
        "prompt's epipolar band, trained by cross-entropy against the cell holding the target's point on "
        "training episodes, early-stopped on a held-out share. The run is the localizer with its head: "
        "pass it as --localizer to the oracle, SFT, GRPO and eval; the view tracks read later views through it.")
    _add_trainer(
        sub, "oracle", "activegeo.train.oracle", "OracleConfig", "run_oracle", _report_oracle,
        help="greedy-oracle trajectories (SFT data) with a frozen localizer",
        description="Run the greedy oracle (SPEC §7) over the episodes of a split and save its decisions. "
        "Resumable: a rerun continues at the first unfinished chunk; a finished folder is a no-op.")
    _add_trainer(
        sub, "sft", "activegeo.train.sft", "SFTConfig", "train_sft", lambda cfg, run: _print_selection("sft", run),
        help="supervised policy training on oracle decisions",
        description="L_SFT = BCE(stop) + masked CE(view); keeps the epoch with the best closed-loop "
        "val mIoU (ties: fewer views) in OUT/best.")
    _add_trainer(
        sub, "grpo", "activegeo.train.grpo", "GRPOConfig", "train_grpo", lambda cfg, run: _print_selection("grpo", run),
        help="cost-aware GRPO refinement of an SFT policy",
        description="Groups of sampled trajectories per initial episode, gain-cost rewards, group-centred "
        "returns scaled by each group's std (SPEC §9) or one scale per rollout batch (--advantage-scale), "
        "clipped surrogate + k3 KL to the SFT policy. OUT/best holds the best val return mIoU - lam * "
        "(views - 1) among checkpoints with no more val views than the SFT policy; with --keep-sft the "
        "SFT policy itself competes as step 0.")
