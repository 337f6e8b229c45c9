"""``nightday train``: train ToDayGAN on unpaired day and night folders."""

from __future__ import annotations

import argparse
import dataclasses

# Kept literal so `nightday --help` does not import torch; a test checks it against TRAIN_PRESETS.
PRESET_NAMES = ["cyclegan", "tiny", "todaygan", "todaygan-best"]


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "train",
        help="train a ToDayGAN translator",
        description="Train ToDayGAN on unpaired images. For several GPUs launch with "
                    "`torchrun --nproc-per-node N -m nightday.cli train ...`.",
    )
    p.add_argument("--day", action="append", required=True, help="folder of day images (repeatable)")
    p.add_argument("--night", action="append", required=True, help="folder of night images (repeatable)")
    p.add_argument("--out", required=True, help="run directory (logs, samples, checkpoints)")
    p.add_argument("--preset", choices=PRESET_NAMES, default="todaygan", help="base settings")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/state.pt")
    p.add_argument("--epochs", type=int, help="total epochs")
    p.add_argument("--batch-size", type=int, help="images per domain per step (per process)")
    p.add_argument("--load-size", type=int, help="resize the shorter side to this")
    p.add_argument("--fine-size", type=int, help="random crop size")
    p.add_argument("--ngf", type=int, help="generator width")
    p.add_argument("--ndf", type=int, help="discriminator width")
    p.add_argument("--views", help="discriminator views, e.g. C,L,G or C+L+G")
    p.add_argument("--lambda-forward", type=float, help="weight of the forward (downsampled L1) loss")
    p.add_argument("--lambda-identity", type=float, help="weight of the identity loss")
    p.add_argument("--amp", action="store_true", help="mixed precision")
    p.add_argument("--workers", type=int, help="data loader workers")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nightday.translate import TRAIN_PRESETS, Trainer

    config = TRAIN_PRESETS[args.preset]
    simple = {"epochs": args.epochs, "batch_size": args.batch_size, "load_size": args.load_size,
              "fine_size": args.fine_size, "lambda_forward": args.lambda_forward,
              "lambda_identity": args.lambda_identity, "workers": args.workers, "seed": args.seed}
    config = dataclasses.replace(config, **{k: v for k, v in simple.items() if v is not None})
    if args.amp:
        config = dataclasses.replace(config, amp=True)
    if args.ngf:
        config = dataclasses.replace(config, generator=dataclasses.replace(config.generator, ngf=args.ngf))
    if args.ndf or args.views:
        disc = dataclasses.replace(config.discriminator, **{k: v for k, v in
                                                            {"ndf": args.ndf, "views": args.views}.items() if v})
        config = dataclasses.replace(config, discriminator=disc)
    trainer = Trainer(config, args.day, args.night, args.out, device=args.device,
                      progress=None if not args.no_progress else False)
    if args.resume:
        trainer.load_state()
    try:
        latest = trainer.fit()
    finally:
        trainer.close()
    if trainer.is_main:
        print(f"done: {trainer.global_step} steps; generator at {latest}")
    return 0
