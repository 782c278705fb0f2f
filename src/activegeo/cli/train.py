"""``activegeo train localizer|oracle|sft|grpo``."""

from __future__ import annotations

import argparse

from activegeo.train.common import shutdown_distributed


def _add_localizer(sub) -> None:
    p = sub.add_parser(
        "localizer",
        help="train the single-view MoPT base or the multi-view ActiveMoPT localizer",
        description="Train a localizer. Runs as plain python or under torchrun (DDP). "
        "The demo schedules take about 12 (single) and 6 (multiview) minutes on 2 CPU cores.",
    )
    p.add_argument("--data", required=True, help="dataset root (SPEC §3 layout)")
    p.add_argument("--out", required=True, help="run folder")
    p.add_argument("--stage", choices=["single", "multiview"], default="single")
    p.add_argument("--init", help="single-view run to start stage multiview from")
    p.add_argument("--preset", default="demo", help="schedule preset: tiny, demo, paper, large")
    p.add_argument("--steps", type=int)
    p.add_argument("--batch-size", type=int)
    p.add_argument("--lr", type=float)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--checkpoint-every", type=int)
    p.add_argument("--max-scenes", type=int, help="multiview: bound the training scenes")
    p.add_argument("--no-aux", action="store_true", help="switch the target-centre auxiliary off")
    p.add_argument("--no-dihedral", action="store_true", help="switch dihedral augmentation off")
    p.add_argument("--reuse-init", action="store_true", help="ablation: reuse Attn_init for later views")
    p.add_argument("--no-pi", action="store_true", help="ablation: drop the Preserve-Improve loss")
    p.add_argument("--pi-weights", type=float, nargs=3, metavar=("W_S", "W_M", "W_R"))
    p.add_argument("--tau", type=float)
    p.add_argument("--every-step", action="store_true", help="ablation: supervise every step")
    p.add_argument("--resume", action="store_true", help="continue from the run's latest checkpoint")
    p.add_argument("--no-progress", action="store_true")
    p.set_defaults(func=_run_localizer)


def _run_localizer(args: argparse.Namespace) -> int:
    from activegeo.train.localizer import LocalizerTrainConfig, schedule, train_localizer

    settings = schedule(args.preset, args.stage)
    overrides = {"steps": args.steps, "batch_size": args.batch_size, "lr": args.lr,
                 "checkpoint_every": args.checkpoint_every, "max_scenes": args.max_scenes,
                 "tau": args.tau, "pi_weights": tuple(args.pi_weights) if args.pi_weights else None}
    settings |= {k: v for k, v in overrides.items() if v is not None}
    cfg = LocalizerTrainConfig(
        data=args.data, out=args.out, stage=args.stage, init=args.init, seed=args.seed,
        aux_centre=not args.no_aux, dihedral=not args.no_dihedral, reuse_init=args.reuse_init,
        use_pi=not args.no_pi, every_step=args.every_step, resume=args.resume, **settings)
    try:
        run = train_localizer(cfg, progress=not args.no_progress)
    finally:
        shutdown_distributed()
    print(f"localizer run: {run}")
    return 0


def register(subparsers) -> None:
    p = subparsers.add_parser("train", help="train a localizer or the action policy")
    sub = p.add_subparsers(dest="train_command", required=True)
    _add_localizer(sub)
