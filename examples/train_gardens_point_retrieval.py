"""Retrieval-aware fine-tuning of the Gardens Point translator, and its validation.

Split (fixed, so no recipe is chosen on the frames it is reported on):

- training: night_right frames 000-049, with their positives (day_right and day_left frames
  within 2) and negatives (frames more than 5 away) among day frames 000-049;
- validation (choosing the recipe): night_right 050-069 queried against all 100 day_right and
  all 100 day_left frames;
- the demo's queries: night_right 070-099, which neither training nor selection used.

``--fold 1`` and ``--fold 2`` move the 20 validation frames to 000-019 and 020-039 and train
on the rest of 000-069 (a gap of 2 frames on each side of the validation block, so no training
query's positives are validation places); they measure how a recipe's gain over the classical
pre-steps varies with the places it is scored on. Fold 0 is the split above; the shipped
translator and every recipe choice use it. No fold touches the demo's frames.

Usage (the shipped "gardens-point" translator):

    python examples/train_gardens_point_retrieval.py train --gardens-point ../shared/datasets/gardens_point \
        --out runs/gan_ret --generator residual-small --denoise nlm --lambda-forward 1 \
        --lambda-synthetic 1 --lambda-synthetic-vlad 1 --batch-size 4 --load-size 360 --lr 1e-4 \
        --lambda-retrieval 1 --loss softmax --temperature 0.05 --validate-every 40 \
        --lambda-gan 0.1 --lambda-cycle 1 --views L,G --minutes 55 --threads 1
    python examples/train_gardens_point_retrieval.py export --run runs/gan_ret --denoise nlm \
        --out src/nightday/demo/data/translator.safetensors
    python benchmarks/bench_gardens_point.py --queries validation --translator runs/gan_ret/translator.safetensors

The benchmark prints R@1 / R@5 on the validation queries for raw DenseVLAD, the classical
denoisers, the shipped translators and every translator given, with and without dual evaluation.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import logging
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from nightday.discriminators import DiscriminatorConfig
from nightday.retrieve import DENOISE_DEFAULT_STRENGTH, recall_at_n
from nightday.translate import (
    GENERATOR_PRESETS,
    TRAIN_PRESETS,
    GeneratorConfig,
    NightCamera,
    RetrievalTargets,
    Trainer,
    Translator,
    load_generator,
)
from nightday.vlad import DenseVLAD

TRAIN_FRAMES = range(0, 50)
VALIDATION_FRAMES = range(50, 70)
DEMO_FRAMES = range(70, 100)

#: Cross-validation splits of frames 000-069: fold -> (training frames, validation frames).
#: Fold 0 is the split every recipe is chosen on (its frame 049 touches 050, as it always has).
FOLDS: dict[int, tuple[list[int], list[int]]] = {
    0: (list(TRAIN_FRAMES), list(VALIDATION_FRAMES)),
    1: (list(range(22, 70)), list(range(0, 20))),
    2: (list(range(0, 18)) + list(range(42, 70)), list(range(20, 40))),
}


def _frame_span(frames: list[int]) -> str:
    """``[0, 1, 2, 5, 6]`` -> ``"000-002, 005-006"`` (how records and logs name frame sets)."""
    spans: list[list[int]] = []
    for i in frames:
        if spans and i == spans[-1][1] + 1:
            spans[-1][1] = i
        else:
            spans.append([i, i])
    return ", ".join(f"{a:03d}-{b:03d}" for a, b in spans)

#: The defaults of the flags: fine-tuning of the GAN translator with the retrieval triplet at
#: DenseVLAD's two resolutions (640 for full frames, 480 for the demo's), the forward term keeping
#: the image anchored. The shipped translator's command (above) replaces most of them: a fresh
#: residual generator, the softmax form, the synthetic-night anchors and a light GAN.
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


def targets(gp: Path, negative_radius: int = 5, frames: list[int] = FOLDS[0][0],
            day_frames: list[int] | None = None) -> RetrievalTargets:
    """The training night frames' positives (day frames within 2) and negatives (beyond
    ``negative_radius``) among ``day_frames`` of both day sides (default: the same frames)."""
    day_frames = frames if day_frames is None else day_frames
    night = [gp / "night_right" / f"Image{i:03d}.jpg" for i in frames]
    day = [gp / side / f"Image{i:03d}.jpg" for side in ("day_right", "day_left") for i in day_frames]
    indices = [i for _ in ("day_right", "day_left") for i in day_frames]
    sides = [side for side in ("day_right", "day_left") for _ in day_frames]
    return RetrievalTargets.from_frame_indices(night, list(frames), day, indices, 2,
                                               negative_radius).with_databases(sides)


def train(args: argparse.Namespace) -> None:
    if not args.generator and (args.ngf or args.downsampling or args.dropout):
        # --init fixes the architecture: the file's own width and depth are what it loads.
        raise SystemExit("--ngf, --downsampling and --dropout shape a fresh generator: give --generator NAME with them "
                         "(with --init, the checkpoint's architecture is used)")
    gp = args.gardens_point
    args.out.mkdir(parents=True, exist_ok=True)
    if args.threads:
        torch.set_num_threads(args.threads)
    overrides = dict(lambda_forward=args.lambda_forward, lambda_vlad_identity=args.lambda_vlad_identity,
                     lambda_structure=args.lambda_structure,
                     lr_g=args.lr, retrieval_margin=args.margin, retrieval_loss=args.loss,
                     retrieval_temperature=args.temperature, retrieval_jitter=args.jitter, retrieval_pull=args.pull,
                     retrieval_photometric=args.photometric,
                     vlad_soft_assignment=args.soft_assignment,
                     lambda_retrieval=args.lambda_retrieval, lambda_self_denoise=args.lambda_self_denoise,
                     retrieval_sides=tuple(args.retrieval_sides),
                     retrieval_crop=args.crop, retrieval_negatives=args.negatives,
                     retrieval_per_database=args.per_side, retrieval_queries=args.retrieval_queries,
                     lambda_synthetic=args.lambda_synthetic, lambda_synthetic_vlad=args.lambda_synthetic_vlad,
                     lambda_synthetic_retrieval=args.lambda_synthetic_retrieval,
                     lambda_tone=args.lambda_tone, tone_cell=args.tone_cell,
                     batch_size=args.batch_size, load_size=args.load_size, fine_size=args.fine_size,
                     lambda_gan=args.lambda_gan, lambda_cycle=args.lambda_cycle, seed=args.seed,
                     ema_decay=args.ema, weight_decay_g=args.weight_decay,
                     epochs=args.epochs, decay_start=args.decay_start if args.decay_start is not None else args.epochs,
                     discriminator=dataclasses.replace(RECIPE.discriminator, views=args.views),
                     # the synthetic night images go through the same pre-step as the real ones
                     synthetic=NightCamera(**_pre_step(args), exposure_median=(
                         tuple(args.exposure_median) if args.exposure_median else None)))
    if args.generator:
        # A fresh generator of a named architecture (e.g. "residual-small": the identity at step 0).
        generator = GENERATOR_PRESETS[args.generator]
        if args.ngf:
            generator = dataclasses.replace(generator, ngf=args.ngf)
        if args.downsampling:
            generator = dataclasses.replace(generator, n_downsampling=args.downsampling)
        if args.dropout:
            generator = dataclasses.replace(generator, dropout=args.dropout)
        config = dataclasses.replace(RECIPE, generator=generator, **overrides)
    else:
        init = args.init or Path(__file__).resolve().parents[1] / "src" / "nightday" / "demo" / "data" / \
            "gan_translator.safetensors"
        config = dataclasses.replace(RECIPE, init_generator=str(init), **overrides)
        start_generator = load_generator(init)  # float16 when shipped; the trainer loads it as float32
        if start_generator.config != config.generator:
            config = dataclasses.replace(config, generator=start_generator.config)
    train_frames, validation_frames = FOLDS[args.fold]
    # The map's day frames: the fold's training frames, or all 100 (a localizer's map is known
    # when its translator trains; its night queries are not, and none of theirs is used here).
    day_frames = list(range(100)) if args.map_days == "all" else train_frames
    day = [gp / side / f"Image{i:03d}.jpg" for side in ("day_right", "day_left") for i in day_frames]
    night = [gp / "night_right" / f"Image{i:03d}.jpg" for i in train_frames]
    retrieval = targets(gp, args.negative_radius, train_frames, day_frames)
    # the Trainer passes the night images through the pre-step once (args.out / "denoised_night")
    trainer = Trainer(config, day, night, args.out, device=args.device, retrieval=retrieval)
    if (args.out / "checkpoints" / "state.pt").is_file():
        trainer.load_state()
    validation = Validation(gp, args.out / "validation_references.npz",
                            _pre_step(args), validation_frames) if args.validate_every else None
    curve_path = args.out / "validation.json"
    curve = json.loads(curve_path.read_text()) if curve_path.is_file() else []
    if validation is not None and not curve:
        # The starting point, recorded and never chosen (the identity of a residual generator is
        # just the pre-step; a GAN init is the GAN translator).
        curve.append({"step": trainer.global_step, "train_seconds": 0.0, "start": True,
                      **validation.score(trainer.inference_generator)})
        logging.info("validation at the start: %s", curve[0])
    start = time.perf_counter()
    seconds_before = sum(c.get("train_seconds", 0.0) for c in curve[-1:])
    # train_seconds is the run's wall time (steps and validations); validation_seconds, the part
    # spent scoring the validation frames, so the training alone is their difference.
    validation_seconds = sum(c.get("validation_seconds", 0.0) for c in curve[-1:])
    deadline = start + 60 * args.minutes
    step = args.validate_every or config.log_every
    # A chunk (its steps and validation) starts only if one as long as the longest so far still
    # ends before the deadline, so a run stays inside --minutes instead of overshooting by a chunk.
    longest_chunk = 0.0
    while time.perf_counter() + longest_chunk < deadline and trainer.epoch < config.epochs:
        chunk_start = time.perf_counter()
        trainer.fit(max_steps=trainer.global_step + step)
        if validation is not None:
            scoring_start = time.perf_counter()
            scores = validation.score(trainer.inference_generator)
            validation_seconds += time.perf_counter() - scoring_start
            train_seconds = seconds_before + time.perf_counter() - start
            curve.append({"step": trainer.global_step, "train_seconds": round(train_seconds, 1),
                          "validation_seconds": round(validation_seconds, 1), **scores})
            best = max(_candidates(curve), key=_rank)
            logging.info("validation at step %d: %s (best so far: step %d)", trainer.global_step, scores, best["step"])
            if best is curve[-1]:
                # with the run's pre-step, so Translator.from_checkpoint of this file is the whole pipeline
                trainer.translator().save(args.out / "best_generator.safetensors")
            curve_path.write_text(json.dumps(curve, indent=1))
        longest_chunk = max(longest_chunk, time.perf_counter() - chunk_start)
    trainer.save_state()
    seconds = seconds_before + time.perf_counter() - start
    chosen = args.out / "checkpoints" / "latest_generator.safetensors"
    best_step, chosen_seconds, chosen_validation = trainer.global_step, seconds, validation_seconds
    if _candidates(curve):
        best = max(_candidates(curve), key=_rank)
        chosen, best_step = args.out / "best_generator.safetensors", best["step"]
        chosen_seconds, chosen_validation = best["train_seconds"], best.get("validation_seconds")
    record = {
        "command": _command_line(args),
        # the training time of the step shipped (as `export` records it); the whole run's beside it
        "seconds": round(chosen_seconds, 1),
        "run_seconds": round(seconds, 1),
        # of "seconds", the part spent scoring the validation frames (None: a run from before the field)
        "validation_seconds": None if chosen_validation is None else round(chosen_validation, 1),
        "steps": trainer.global_step,
        "chosen_step": best_step,
        "selection": "best mean Recall@1 over day_right and day_left on the validation frames, then Recall@5"
                     if _candidates(curve) else "last step",
        "machine": f"{platform.processor() or platform.machine()}, {torch.get_num_threads()} torch threads",
        "torch": torch.__version__,
        "denoise": args.denoise,
        "clip_highlights": args.clip_highlights,
        "fold": args.fold,
        "train_night_frames": f"night_right {_frame_span(train_frames)}",
        "train_day_frames": f"day_right and day_left {_frame_span(day_frames)}",
        "validation_frames": f"night_right {_frame_span(validation_frames)}",
    }
    record.update(_init_provenance(args.init, chosen_seconds))
    (args.out / "training_record.json").write_text(json.dumps(record, indent=2))
    Translator(load_generator(chosen), device="cpu", **_pre_step(args)).save(
        args.out / "translator.safetensors", extra={"training_record": record, "train_config": config.to_dict()})
    print(json.dumps(record, indent=2))


def _candidates(curve: list[dict[str, float]]) -> list[dict[str, float]]:
    return [c for c in curve if not c.get("start")]


def _rank(c: dict[str, float]) -> tuple[float, float]:
    """The selection key: mean Recall@1, then mean Recall@5, rounded so that equal means tie
    ((0.7 + 0.6) / 2 is 0.6499999999999999 in floats, (0.65 + 0.65) / 2 is 0.65)."""
    return round(c["r1_mean"], 6), round(c["r5_mean"], 6)


class Validation:
    """Recall@1/@5 of the night_right validation frames (050-069, or a fold's) against all day_right and day_left frames.

    The references' DenseVLADs (640 px, no PCA: as ``bench_gardens_point.py --queries
    validation`` scores them) are computed once and kept in ``cache``.
    """

    def __init__(self, gp: Path, cache: Path, pre_step: dict[str, Any],
                 frames: list[int] = FOLDS[0][1]) -> None:
        self.frames = frames
        self.queries = [gp / "night_right" / f"Image{i:03d}.jpg" for i in frames]
        self.pre_step = pre_step
        self.encoder = DenseVLAD()
        if cache.is_file():
            self.references = dict(np.load(cache))
        else:
            self.references = {side: np.asarray(self.encoder.encode_many(
                [gp / side / f"Image{i:03d}.jpg" for i in range(100)], progress=False))
                for side in ("day_right", "day_left")}
            np.savez(cache, **self.references)  # type: ignore[arg-type]

    def score(self, generator: torch.nn.Module) -> dict[str, float]:
        translator = Translator(copy.deepcopy(generator).float(), device="cpu", **self.pre_step)
        vectors = np.stack([self.encoder.encode(image) for image in translator.translate_many(self.queries)])
        generator.train()
        out: dict[str, float] = {}
        for side, refs in self.references.items():
            ranked = np.argsort(((vectors[:, None] - refs[None]) ** 2).sum(-1), axis=1)[:, :5]
            positives = [[j for j in range(100) if abs(j - q) <= 2] for q in self.frames]
            recall = recall_at_n(ranked, positives, ns=(1, 5))
            out[f"{side}_r1"], out[f"{side}_r5"] = recall[1], recall[5]
        out["r1_mean"] = (out["day_right_r1"] + out["day_left_r1"]) / 2
        out["r5_mean"] = (out["day_right_r5"] + out["day_left_r5"]) / 2
        return out


def export(args: argparse.Namespace) -> None:
    """Ship a run's chosen step: its best validation generator, float16, with the pre-step and the record."""
    run = args.run
    curve = json.loads((run / "validation.json").read_text())
    best = max(_candidates(curve), key=_rank)
    config = json.loads((run / "config.json").read_text())
    record_path = run / "training_record.json"
    record = json.loads(record_path.read_text()) if record_path.is_file() else {}
    record.update(chosen_step=best["step"], seconds=best["train_seconds"],
                  validation_seconds=best.get("validation_seconds"), validation=best,
                  selection="best mean Recall@1 over day_right and day_left on "
                            f"{record.get('validation_frames', 'night_right 050-069')}, then Recall@5")
    if "init_training_record" in record:
        record["total_seconds"] = _total_seconds(best["train_seconds"], record["init_training_record"])
    generator = load_generator(run / "best_generator.safetensors").half()
    Translator(generator, device="cpu", **_run_pre_step(args, config)).save(
        args.out, extra={"training_record": record, "train_config": config})
    print(f"exported step {best['step']} of {run} ({best['train_seconds'] / 60:.1f} min): {best}")


def _init_provenance(init: Path | None, seconds: float) -> dict[str, Any]:
    """Where a fine-tune's starting generator came from (``--init``): the training record of the
    run that wrote it, when one lies beside it, and the two stages' training time together, so a
    two-stage recipe's record names both commands and its whole cost."""
    if init is None:
        return {}
    record_path = init.parent / "training_record.json"
    if not record_path.is_file():
        return {"init": str(init)}
    init_record = json.loads(record_path.read_text())
    return {"init": str(init), "init_training_record": init_record,
            "total_seconds": _total_seconds(seconds, init_record)}


def _total_seconds(seconds: float, init_record: dict[str, Any]) -> float:
    """A fine-tune's time to its chosen step plus its start's (the first stage's chosen step)."""
    return round(seconds + init_record["seconds"], 1)


def _command_line(args: argparse.Namespace) -> str:
    """The train command that ``args`` came from, flags in full (lists as their values, as typed)."""
    words = []
    for key, value in vars(args).items():
        if key in ("func", "command") or value is None or value is False:
            continue
        words.append(f"--{key.replace('_', '-')}")
        if value is not True:
            words.extend(str(v) for v in (value if isinstance(value, (list, tuple)) else [value]))
    return "python examples/train_gardens_point_retrieval.py train " + " ".join(words)


def _run_pre_step(args: argparse.Namespace, config: dict[str, Any]) -> dict[str, Any]:
    """The pre-step the run trained behind (its ``config.json``), which ``export`` ships; a flag that
    names another is refused rather than shipping a translator behind a pre-step it never saw."""
    camera = config.get("synthetic", {})
    recorded = {"denoise": camera.get("denoise", "none"), "denoise_strength": camera.get("denoise_strength"),
                "clip_highlights": camera.get("clip_highlights")}
    default = DENOISE_DEFAULT_STRENGTH.get(recorded["denoise"])
    for key, given in _pre_step(args).items():
        same = given == recorded[key] or (key == "denoise_strength" and recorded[key] is None and given == default)
        if given is not None and not same:
            raise SystemExit(f"export --{key.replace('_', '-')} {given}: the run {args.run} trained behind "
                             f"{key}={recorded[key]!r} (its config.json); leave the flag out to ship that pre-step")
    return recorded


def _pre_step(args: argparse.Namespace) -> dict[str, Any]:
    """The translator's classical pre-step, as Translator and NightCamera take it."""
    return {"denoise": args.denoise, "denoise_strength": args.denoise_strength,
            "clip_highlights": args.clip_highlights}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = parser.add_subparsers(dest="command", required=True)
    t = sub.add_parser("train")
    t.add_argument("--gardens-point", required=True, type=Path)
    t.add_argument("--out", required=True, type=Path)
    t.add_argument("--init", type=Path, default=None, help="generator to start from (default: the GAN translator)")
    t.add_argument("--denoise", default="none", choices=["none", "nlm", "gaussian"])
    t.add_argument("--denoise-strength", type=float, default=None,
                   help="the pre-step's h (nlm) or sigma (gaussian); default: the method's")
    t.add_argument("--clip-highlights", type=int, default=None,
                   help="then clip values above this level (the pre-step's second part; default: off)")
    t.add_argument("--exposure-median", type=float, nargs=2, default=None, metavar=("LO", "HI"),
                   help="the synthetic night camera's auto-exposure: input medians drawn from LO-HI (default: off)")
    t.add_argument("--minutes", type=float, default=25.0)
    t.add_argument("--lr", type=float, default=RECIPE.lr_g)
    t.add_argument("--lambda-forward", type=float, default=RECIPE.lambda_forward)
    t.add_argument("--margin", type=float, default=RECIPE.retrieval_margin)
    t.add_argument("--lambda-vlad-identity", type=float, default=0.0)
    t.add_argument("--lambda-structure", type=float, default=0.0,
                   help="unpaired: each night crop's translation keeps its input's dense RootSIFT")
    t.add_argument("--generator", choices=sorted(GENERATOR_PRESETS), default=None,
                   help="start from a fresh generator of this architecture instead of --init")
    t.add_argument("--ngf", type=int, default=0, help="with --generator: its width instead of the preset's")
    t.add_argument("--downsampling", type=int, default=0,
                   help="with --generator: stride-2 steps in the encoder instead of the preset's 2 (3: twice the context)")
    t.add_argument("--dropout", type=float, default=0.0,
                   help="with --generator: dropout between the convolutions of every residual block, e.g. 0.5 "
                        "(CycleGAN's; 0: none)")
    t.add_argument("--loss", choices=["triplet", "softmax"], default=RECIPE.retrieval_loss)
    t.add_argument("--temperature", type=float, default=RECIPE.retrieval_temperature)
    t.add_argument("--photometric", type=float, default=RECIPE.retrieval_photometric,
                   help="retrieval_photometric: random gamma and gain of the retrieval term's night images, "
                        "e.g. 0.3 (0: off)")
    t.add_argument("--pull", type=float, default=RECIPE.retrieval_pull,
                   help="retrieval_pull: also pull the translation's DenseVLAD onto its positives' (0: off)")
    t.add_argument("--soft-assignment", type=float, default=RECIPE.vlad_soft_assignment,
                   help="vlad_soft_assignment: gradient through DenseVLAD's assignment (0: off; e.g. 100)")
    t.add_argument("--jitter", type=float, default=RECIPE.retrieval_jitter,
                   help="random shrink (and shift) of the translation before the retrieval term's DenseVLAD")
    t.add_argument("--crop", type=float, default=0.0,
                   help="consistent crops: the retrieval term compares the same random window of night and day images")
    t.add_argument("--negatives", type=int, default=0, help="negatives drawn per step (0: all)")
    t.add_argument("--negative-radius", type=int, default=5,
                   help="day frames more than this many frames away are negatives (positives: within 2)")
    t.add_argument("--per-side", action="store_true",
                   help="the retrieval term inside day_right and inside day_left, averaged (the validation searches "
                        "each side alone), instead of over both sides' day frames at once")
    t.add_argument("--map-days", choices=["train", "all"], default="train",
                   help="day frames trained on (GAN and synthetic crops, retrieval references): the fold's "
                        "training frames, or all 100 of each side (the map; no night query of theirs is used)")
    t.add_argument("--retrieval-queries", type=int, default=RECIPE.retrieval_queries,
                   help="night images per step of the retrieval term, losses averaged (default 1)")
    t.add_argument("--lambda-retrieval", type=float, default=RECIPE.lambda_retrieval)
    t.add_argument("--retrieval-sides", type=int, nargs="+", default=list(RECIPE.retrieval_sides),
                   help="longer side(s) the retrieval term sees the whole night frame at, one drawn a step "
                        "(default: 640 480, the benchmark's and the demo's DenseVLAD)")
    t.add_argument("--lambda-self-denoise", type=float, default=0.0,
                   help="Neighbor2Neighbor self-supervised denoising of the night crops")
    t.add_argument("--lambda-synthetic", type=float, default=0.0,
                   help="denoising of day crops degraded by the synthetic night camera (L1 to the clean crop)")
    t.add_argument("--lambda-synthetic-vlad", type=float, default=0.0,
                   help="the same pairs' DenseVLAD distance (restored vs clean crop)")
    t.add_argument("--lambda-synthetic-retrieval", type=float, default=0.0,
                   help="weight of synthetic night of each day frame retrieving the other side's frame")
    t.add_argument("--lambda-tone", type=float, default=0.0,
                   help="weight of the paired low-frequency tone term (translated night vs its nearest positive day frame)")
    t.add_argument("--tone-cell", type=int, default=16, help="the tone term's pooling cell in pixels")
    t.add_argument("--epochs", type=int, default=RECIPE.epochs,
                   help="epochs (of len(day images) / batch steps); the run also ends at --minutes")
    t.add_argument("--decay-start", type=int, default=None,
                   help="epoch from which the learning rate decays linearly to 0 at --epochs (default: no decay)")
    t.add_argument("--lambda-gan", type=float, default=RECIPE.lambda_gan,
                   help="adversarial terms together with the others (0: no discriminators)")
    t.add_argument("--lambda-cycle", type=float, default=RECIPE.lambda_cycle, help="cycle-consistency weight")
    t.add_argument("--views", default=RECIPE.discriminator.views,
                   help="discriminator views with --lambda-gan, e.g. L,G (what DenseVLAD reads: gray and gradients)")
    t.add_argument("--batch-size", type=int, default=RECIPE.batch_size)
    t.add_argument("--load-size", type=int, default=RECIPE.load_size,
                   help="shorter side the training crops are cut from (360: Gardens Point's own scale)")
    t.add_argument("--fine-size", type=int, default=RECIPE.fine_size,
                   help="side of the square training crops of the GAN, cycle and synthetic terms (a multiple of 4; "
                        "the retrieval term sees whole frames)")
    t.add_argument("--validate-every", type=int, default=0,
                   help="score the validation frames every N steps and ship the best step (0: the last step)")
    t.add_argument("--weight-decay", type=float, default=0.0,
                   help="weight_decay_g: decoupled (AdamW) weight decay of the generator, e.g. 10 at lr 1e-4 "
                        "(0: off, plain Adam)")
    t.add_argument("--ema", type=float, default=0.0,
                   help="validate and ship the moving average of the generator's weights with this decay "
                        "(ema_decay; e.g. 0.99; 0: off)")
    t.add_argument("--seed", type=int, default=RECIPE.seed,
                   help="seeds weights, data order and augmentation (another seed: the recipe's spread)")
    t.add_argument("--fold", type=int, choices=sorted(FOLDS), default=0,
                   help="the train/validation split of frames 000-069 (0: train 000-049, choose on 050-069; "
                        "1 and 2: validation 000-019 or 020-039, for measuring a recipe's spread over places)")
    t.add_argument("--device", default="cpu")
    t.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    t.set_defaults(func=train)
    e = sub.add_parser("export", help="write a run's best validation step as a float16 translator file")
    e.add_argument("--run", required=True, type=Path)
    e.add_argument("--out", required=True, type=Path)
    e.add_argument("--denoise", default=None, choices=["none", "nlm", "gaussian"],
                   help="the pre-step the run trained behind (default: read from the run's config.json; "
                        "a different one is refused)")
    e.add_argument("--denoise-strength", type=float, default=None, help="its --denoise-strength (as --denoise)")
    e.add_argument("--clip-highlights", type=int, default=None, help="its --clip-highlights (as --denoise)")
    e.set_defaults(func=export)
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    args.func(args)


if __name__ == "__main__":
    main()
