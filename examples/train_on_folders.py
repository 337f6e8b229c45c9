"""Train ToDayGAN on your own day and night folders (a thin script over nightday.translate).

    python examples/train_on_folders.py --day data/day --night data/night --out runs/mine \
        [--preset todaygan] [--epochs 200] [--device cuda] [--resume]

For several GPUs: torchrun --nproc-per-node 4 examples/train_on_folders.py ...
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
from pathlib import Path

from nightday.translate import TRAIN_PRESETS, Trainer


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--day", action="append", required=True)
    parser.add_argument("--night", action="append", required=True)
    parser.add_argument("--out", required=True)
    parser.add_argument("--preset", default="todaygan", choices=sorted(TRAIN_PRESETS))
    parser.add_argument("--epochs", type=int, default=None)
    parser.add_argument("--device", default="auto")
    parser.add_argument("--resume", action="store_true")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")
    config = TRAIN_PRESETS[args.preset]
    if args.epochs:
        config = dataclasses.replace(config, epochs=args.epochs)
    trainer = Trainer(config, args.day, args.night, args.out, device=args.device)
    if args.resume:
        trainer.load_state()
    try:
        print("generator:", trainer.fit())
    finally:
        trainer.close()
    if trainer.is_main:  # the generator with the preset's pre-step, for Localizer(translator=...)
        print("translator:", trainer.translator().save(Path(args.out) / "translator.safetensors"))


if __name__ == "__main__":
    main()
