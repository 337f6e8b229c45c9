"""Retrieval-aware fine-tuning of the Gardens Point translator, and its validation.

Split (fixed, so no recipe is chosen on the frames it is reported on):

- training: night_right frames 000-049, with their positives (day_right and day_left frames
  within 2) and negatives (frames more than 5 away) among day frames 000-049;
- validation (choosing the recipe): night_right 050-069 queried against all 100 day_right and
  all 100 day_left frames;
- the demo's queries: night_right 070-099, which neither training nor selection used.

Usage:

    python examples/train_gardens_point_retrieval.py train --gardens-point ../shared/datasets/gardens_point \
        --out runs/retrieval_a [--denoise nlm] [--minutes 25]
    python benchmarks/bench_gardens_point.py --queries validation --translator runs/retrieval_a/translator.safetensors

The benchmark prints R@1 / R@5 on the validation queries for raw DenseVLAD, the classical
denoisers, the shipped translators and every translator given, with and without dual evaluation.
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
from nightday.translate import (
    TRAIN_PRESETS,
    GeneratorConfig,
    RetrievalTargets,
    Trainer,
    Translator,
    load_generator,
)

TRAIN_FRAMES = range(0, 50)
VALIDATION_FRAMES = range(50, 70)
DEMO_FRAMES = range(70, 100)

#: Fine-tuning of the shipped GAN translator: retrieval triplet at DenseVLAD's two resolutions
#: (640 for full frames, 480 for the demo's), the forward term keeping the image anchored.
RECIPE = dataclasses.replace(
    TRAIN_PRESETS["todaygan"],
    generator=GeneratorConfig(ngf=16, n_blocks=9),
    discriminator=DiscriminatorConfig(views="C,L,G", ndf=16, n_layers=4),
    epochs=1000,  # bounded by --minutes
    decay_start=1000,
    load_size=270,
    fine_size=128,
    lr_g=5e-5,
    lambda_gan=0.0,
    lambda_cycle=0.0,
    lambda_forward=10.0,
    lambda_retrieval=1.0,
    retrieval_margin=0.1,
    retrieval_sides=(640, 480),
    sample_every=0,
    log_every=10,
    save_every=10,
)


def targets(gp: Path) -> RetrievalTargets:
    night = [gp / "night_right" / f"Image{i:03d}.jpg" for i in TRAIN_FRAMES]
    day = [gp / side / f"Image{i:03d}.jpg" for side in ("day_right", "day_left") for i in TRAIN_FRAMES]
    day_frames = [i for _ in ("day_right", "day_left") for i in TRAIN_FRAMES]
    return RetrievalTargets.from_frame_indices(night, list(TRAIN_FRAMES), day, day_frames, 2, 5)


def train(args: argparse.Namespace) -> None:
    gp = args.gardens_point
    init = Path(__file__).resolve().parents[1] / "src" / "nightday" / "demo" / "data" / "gan_translator.safetensors"
    init = args.init or init
    config = dataclasses.replace(RECIPE, init_generator=str(init), lambda_forward=args.lambda_forward,
                                 lambda_vlad_identity=args.lambda_vlad_identity, lr_g=args.lr,
                                 retrieval_margin=args.margin)
    start_generator = load_generator(init)
    if start_generator.config != config.generator:
        config = dataclasses.replace(config, generator=start_generator.config)
    # The init file is float16 (shipped); the trainer loads it into float32 weights.
    frames = [f"Image{i:03d}.jpg" for i in TRAIN_FRAMES]
    day = [gp / side / f for side in ("day_right", "day_left") for f in frames]
    night = [gp / "night_right" / f for f in frames]
    retrieval = targets(gp)
    if args.denoise != "none":
        night, retrieval = _denoised_copies(args.out / "denoised_night", night, retrieval, args.denoise)
    trainer = Trainer(config, day, night, args.out, device=args.device, retrieval=retrieval)
    if (args.out / "checkpoints" / "state.pt").is_file():
        trainer.load_state()
    start = time.perf_counter()
    deadline = start + 60 * args.minutes
    while time.perf_counter() < deadline:
        trainer.fit(max_steps=trainer.global_step + config.log_every)
    trainer.save_state()
    seconds = time.perf_counter() - start
    record = {
        "command": "python examples/train_gardens_point_retrieval.py train " + " ".join(
            f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items()
            if k not in ("func", "command") and v not in (None, False)),
        "seconds": round(seconds, 1),
        "steps": trainer.global_step,
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
        "torch": torch.__version__,
        "denoise": args.denoise,
        "train_night_frames": "night_right/Image000-049",
        "train_day_frames": "day_right/Image000-049, day_left/Image000-049",
        "validation_frames": "night_right/Image050-069",
    }
    (args.out / "training_record.json").write_text(json.dumps(record, indent=2))
    latest = args.out / "checkpoints" / "latest_generator.safetensors"
    Translator(load_generator(latest), device="cpu", denoise=args.denoise).save(
        args.out / "translator.safetensors", extra={"training_record": record, "train_config": config.to_dict()})
    print(json.dumps(record, indent=2))


def _denoised_copies(folder: Path, night: list[Path], retrieval: RetrievalTargets,
                     method: str) -> tuple[list[Path], RetrievalTargets]:
    """The night training images denoised once (the translator's pre-step), as files."""
    from PIL import Image

    from nightday.io import read_rgb
    from nightday.retrieve import denoise

    folder.mkdir(parents=True, exist_ok=True)
    out = []
    for path in night:
        target = folder / path.name
        if not target.is_file():
            Image.fromarray(denoise(read_rgb(path), method)).save(target)  # type: ignore[arg-type]
        out.append(target)
    mapping = {str(p): str(o) for p, o in zip(night, out)}
    return out, dataclasses.replace(retrieval, night=[mapping[n] for n in retrieval.night])


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--gardens-point", required=True, type=Path)
    t.add_argument("--out", required=True, type=Path)
    t.add_argument("--init", type=Path, default=None, help="generator to start from (default: the GAN translator)")
    t.add_argument("--denoise", default="none", choices=["none", "nlm", "gaussian"])
    t.add_argument("--minutes", type=float, default=25.0)
    t.add_argument("--lr", type=float, default=RECIPE.lr_g)
    t.add_argument("--lambda-forward", type=float, default=RECIPE.lambda_forward)
    t.add_argument("--margin", type=float, default=RECIPE.retrieval_margin)
    t.add_argument("--lambda-vlad-identity", type=float, default=0.0)
    t.add_argument("--device", default="cpu")
    t.set_defaults(func=train)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    args.func(args)


if __name__ == "__main__":
    main()
