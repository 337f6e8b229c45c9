"""Train the small ToDayGAN translator shipped for `nightday demo`, on Gardens Point.

Training uses night_right frames 000-049 and day_left + day_right frames 000-049 only;
the demo and the benchmark query with night_right frames 050-099, which the translator
never saw. The recipe (why it differs from the paper's) is in docs/demo.md.

Usage (the exact command behind the shipped checkpoint):

    python examples/train_gardens_point.py --gardens-point ../shared/datasets/gardens_point \
        --out runs/gardens_point --threads 1 --export src/nightday/demo/data/translator.safetensors
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import logging
import platform
import time
from pathlib import Path

import torch

from nightday.discriminators import DiscriminatorConfig
from nightday.translate import TRAIN_PRESETS, GeneratorConfig, Trainer, load_generator, save_generator

RECIPE = dataclasses.replace(
    TRAIN_PRESETS["todaygan"],
    generator=GeneratorConfig(ngf=16, n_blocks=9),
    discriminator=DiscriminatorConfig(views="C,L,G", ndf=16, n_layers=4),
    epochs=40,
    load_size=270,  # the resolution the demo's DenseVLAD sees (480x270 frames)
    fine_size=128,
    lambda_forward=10.0,  # keep the translation anchored to the night image's structure
    lambda_identity=1.0,
    sample_every=500,
    log_every=25,
    save_every=5,
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--gardens-point", required=True, type=Path)
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--epochs", type=int, default=RECIPE.epochs)
    parser.add_argument("--views", default=RECIPE.discriminator.views, help="discriminator views, e.g. L,G")
    parser.add_argument("--lambda-forward", type=float, default=RECIPE.lambda_forward)
    parser.add_argument("--lambda-identity", type=float, default=RECIPE.lambda_identity)
    parser.add_argument("--upsample", default=RECIPE.generator.upsample, choices=["transpose", "resize"])
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--device", default="auto")
    parser.add_argument("--resume", action="store_true")
    parser.add_argument("--export", type=Path, default=None, help="also write a float16 copy for shipping")
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if args.threads:
        torch.set_num_threads(args.threads)
    gp = args.gardens_point
    frames = [f"Image{i:03d}.jpg" for i in range(50)]
    day = [gp / side / f for side in ("day_right", "day_left") for f in frames]
    night = [gp / "night_right" / f for f in frames]
    config = dataclasses.replace(
        RECIPE, epochs=args.epochs, lambda_forward=args.lambda_forward, lambda_identity=args.lambda_identity,
        generator=dataclasses.replace(RECIPE.generator, upsample=args.upsample),
        discriminator=dataclasses.replace(RECIPE.discriminator, views=args.views))
    trainer = Trainer(config, day, night, args.out, device=args.device)
    if args.resume and (args.out / "checkpoints" / "state.pt").is_file():
        trainer.load_state()
    start = time.perf_counter()
    latest = trainer.fit()
    seconds = time.perf_counter() - start
    record = {
        "command": "python examples/train_gardens_point.py " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v not in (None, False)),
        "seconds": round(seconds, 1),
        "steps": trainer.global_step,
        "device": str(trainer.device),
        "torch_threads": torch.get_num_threads(),
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} threads",
        "torch": torch.__version__,
        "train_night_frames": "night_right/Image000-049",
        "train_day_frames": "day_right/Image000-049, day_left/Image000-049",
    }
    (args.out / "training_record.json").write_text(json.dumps(record, indent=2))
    if args.export:
        generator = load_generator(latest).half()
        save_generator(generator, args.export, extra={"training_record": record,
                                                      "train_config": config.to_dict()})
    print(json.dumps(record, indent=2))


if __name__ == "__main__":
    main()
