"""``nightday train``: train a translator on day and night folders (ToDayGAN, optionally retrieval-aware)."""

from __future__ import annotations

import argparse
import dataclasses
from pathlib import Path
from typing import Any

# Kept literal so `nightday --help` does not import torch; a test checks them against the library's.
PRESET_NAMES = ["cyclegan", "gardens-point", "tiny", "todaygan", "todaygan-best"]
GENERATOR_NAMES = ["residual-small", "small", "tiny", "todaygan"]


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "train",
        help="train a ToDayGAN translator",
        description="Train ToDayGAN on unpaired images, optionally with the retrieval-aware terms "
                    "(--retrieval: a RetrievalTargets JSON file). OUT/translator.safetensors is the "
                    "finished translator, pre-step included. For several GPUs launch with "
                    "`torchrun --nproc-per-node N -m nightday.cli train ...`.",
    )
    p.add_argument("--day", action="append", required=True, help="folder of day images (repeatable)")
    p.add_argument("--night", action="append", required=True, help="folder of night images (repeatable)")
    p.add_argument("--out", required=True, help="run directory (logs, samples, checkpoints)")
    p.add_argument("--preset", choices=PRESET_NAMES, default="todaygan", help="base settings")
    p.add_argument("--resume", action="store_true", help="continue from OUT/checkpoints/state.pt")
    p.add_argument("--epochs", type=int, help="total epochs")
    p.add_argument("--decay-start", type=int, help="epoch where the learning rates start to decay to 0")
    p.add_argument("--batch-size", type=int, help="images per domain per step (per process)")
    p.add_argument("--load-size", type=int, help="resize the shorter side to this")
    p.add_argument("--fine-size", type=int, help="random crop size")
    p.add_argument("--lr", type=float, help="generator learning rate")
    p.add_argument("--generator", choices=GENERATOR_NAMES, help="a named generator instead of the preset's")
    p.add_argument("--init", help="fine-tune: start from this generator instead of a fresh one (a .safetensors "
                                  "generator or translator file, a run folder, or a shipped translator's name such "
                                  "as gardens-point); its architecture replaces the preset's, and a translator's "
                                  "pre-step is kept unless --denoise or --clip-highlights is given")
    p.add_argument("--ngf", type=int, help="generator width")
    p.add_argument("--dropout", type=float, help="dropout inside the generator's residual blocks, in training "
                                                 "(e.g. 0.5; 0: none)")
    p.add_argument("--ndf", type=int, help="discriminator width")
    p.add_argument("--views", help="discriminator views, e.g. C,L,G or C+L+G; letters C (blurred colour), "
                   "L (gray), G (gradients), M (magnitude/orientation), S (dense RootSIFT)")
    p.add_argument("--lambda-gan", type=float, help="weight of the adversarial terms (0: no discriminators)")
    p.add_argument("--lambda-cycle", type=float, help="weight of the cycle loss")
    p.add_argument("--lambda-forward", type=float, help="weight of the forward (downsampled L1) loss")
    p.add_argument("--lambda-identity", type=float, help="weight of the identity loss")
    p.add_argument("--ema-decay", type=float, help="write the moving average of the generator's weights with this "
                                                   "decay (e.g. 0.99; 0: off)")
    p.add_argument("--weight-decay", type=float, help="decoupled (AdamW) weight decay of the generator (e.g. 10 at "
                                                      "--lr 1e-4; 0: off, plain Adam)")
    r = p.add_argument_group("retrieval-aware terms (see docs/demo.md for the shipped recipe)")
    r.add_argument("--retrieval", help="RetrievalTargets JSON (RetrievalTargets.save): night images with their "
                                       "positive and negative day images")
    r.add_argument("--lambda-retrieval", type=float, help="weight of the retrieval term")
    r.add_argument("--retrieval-loss", choices=["triplet", "softmax"], help="form of the retrieval term")
    r.add_argument("--temperature", type=float, help="softmax form: temperature on squared distances")
    r.add_argument("--margin", type=float, help="triplet form: margin on squared distances")
    r.add_argument("--retrieval-sides", help="longer image side(s) the retrieval term sees, comma-separated "
                                             "(e.g. 640,480)")
    r.add_argument("--soft-assignment", type=float, help="DenseVLAD's gradient through a soft assignment of this "
                                                         "sharpness (0: hard)")
    r.add_argument("--per-database", action="store_true", help="the retrieval term inside each database of the "
                                                               "targets file, averaged")
    r.add_argument("--retrieval-queries", type=int, help="queries per step of each retrieval term, their losses "
                                                         "averaged (default 1)")
    r.add_argument("--lambda-synthetic", type=float, help="weight of the L1 on day images degraded to look like night")
    r.add_argument("--lambda-synthetic-vlad", type=float, help="weight of the same on their DenseVLADs")
    r.add_argument("--lambda-synthetic-retrieval", type=float,
                   help="weight of whole day images degraded to look like night retrieving the same place in the "
                        "other databases of the targets file")
    r.add_argument("--exposure-median", type=float, nargs=2, metavar=("LO", "HI"),
                   help="the synthetic night camera's auto-exposure: input medians drawn from LO-HI, in (0, 1)")
    r.add_argument("--denoise", choices=["none", "nlm", "gaussian"],
                   help="the translator's classical pre-step, applied to the night training images (copies in "
                        "OUT/denoised_night) and to the synthetic ones (default: the preset's)")
    r.add_argument("--denoise-strength", type=float, help="its strength (NLM h, Gaussian sigma)")
    r.add_argument("--clip-highlights", type=int, help="the pre-step's second part: clip values above this level")
    r.add_argument("--photometric", type=float, help="each retrieval query under a random gamma and gain of this "
                                                     "strength, in [0, 1] (0: off)")
    r.add_argument("--lambda-tone", type=float, help="weight of the paired tone term: the pooled gray tone of a "
                                                     "translated night image pulled to its nearest positive's")
    r.add_argument("--tone-cell", type=int, help="the tone term's pooling cell in pixels (default 16)")
    u = p.add_argument_group("unpaired terms (no positions needed; see docs/reproducing.md)")
    u.add_argument("--lambda-structure", type=float, help="weight of the dense-SIFT structure term: the dense "
                                                          "RootSIFT of each night crop's translation kept at its "
                                                          "input's")
    u.add_argument("--lambda-vlad-identity", type=float, help="weight of the descriptor identity term: a day crop "
                                                              "through the night-to-day path keeps its DenseVLAD")
    u.add_argument("--lambda-self-denoise", type=float, help="weight of the self-supervised (Neighbor2Neighbor) "
                                                             "denoising term on the night crops")
    u.add_argument("--self-denoise-gamma", type=float, help="weight of that term's regulariser (default 1)")
    p.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", dest="overrides",
                   help="any other TrainConfig field, e.g. --set pool_size=0, --set 'synthetic.gamma=[0.5,0.9]' or "
                        "--set generator.n_blocks=4 (JSON values; repeatable; applied after every other flag)")
    p.add_argument("--amp", action="store_true", help="mixed precision")
    p.add_argument("--workers", type=int, help="data loader workers")
    p.add_argument("--seed", type=int, help="random seed")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, on_interrupt="the state is saved in OUT/checkpoints/state.pt; rerun with --resume to continue")


def _config(args: argparse.Namespace) -> Any:
    """The preset with the flags given on the command line applied."""
    from nightday.errors import ConfigError
    from nightday.translate import GENERATOR_PRESETS, TRAIN_PRESETS

    config = TRAIN_PRESETS[args.preset]
    simple = {"epochs": args.epochs, "decay_start": args.decay_start, "batch_size": args.batch_size,
              "load_size": args.load_size, "fine_size": args.fine_size, "lr_g": args.lr,
              "lambda_gan": args.lambda_gan, "lambda_cycle": args.lambda_cycle, "lambda_forward": args.lambda_forward,
              "lambda_identity": args.lambda_identity, "lambda_retrieval": args.lambda_retrieval,
              "retrieval_loss": args.retrieval_loss, "retrieval_temperature": args.temperature,
              "retrieval_margin": args.margin, "vlad_soft_assignment": args.soft_assignment,
              "retrieval_queries": args.retrieval_queries, "ema_decay": args.ema_decay,
              "weight_decay_g": args.weight_decay,
              "lambda_synthetic": args.lambda_synthetic, "lambda_synthetic_vlad": args.lambda_synthetic_vlad,
              "lambda_synthetic_retrieval": args.lambda_synthetic_retrieval, "workers": args.workers, "seed": args.seed,
              "retrieval_photometric": args.photometric, "lambda_tone": args.lambda_tone, "tone_cell": args.tone_cell,
              "lambda_structure": args.lambda_structure, "lambda_vlad_identity": args.lambda_vlad_identity,
              "lambda_self_denoise": args.lambda_self_denoise, "self_denoise_gamma": args.self_denoise_gamma}
    config = dataclasses.replace(config, **{k: v for k, v in simple.items() if v is not None})
    if args.epochs is not None and args.decay_start is None and config.decay_start is not None \
            and config.decay_start > args.epochs:
        config = dataclasses.replace(config, decay_start=None)  # the preset's decay epoch is past the new end
    if args.retrieval_sides:
        try:
            sides = tuple(int(v) for v in args.retrieval_sides.split(","))
        except ValueError:
            raise ConfigError(f"--retrieval-sides {args.retrieval_sides!r}: give integers, e.g. 640,480") from None
        config = dataclasses.replace(config, retrieval_sides=sides)
    if args.amp:
        config = dataclasses.replace(config, amp=True)
    if args.per_database:
        config = dataclasses.replace(config, retrieval_per_database=True)
    if args.init:
        if args.generator or args.ngf or args.dropout is not None:
            raise ConfigError("--init fixes the generator's architecture (the file's own): "
                              "drop --generator / --ngf / --dropout")
        config = _init(config, args)
    if args.generator:
        config = dataclasses.replace(config, generator=GENERATOR_PRESETS[args.generator])
    if args.ngf:
        config = dataclasses.replace(config, generator=dataclasses.replace(config.generator, ngf=args.ngf))
    if args.dropout is not None:
        config = dataclasses.replace(config, generator=dataclasses.replace(config.generator, dropout=args.dropout))
    if args.ndf or args.views:
        disc = dataclasses.replace(config.discriminator, **{k: v for k, v in
                                                            {"ndf": args.ndf, "views": args.views}.items() if v})
        config = dataclasses.replace(config, discriminator=disc)
    if args.denoise is not None or args.denoise_strength is not None:
        method = args.denoise or config.synthetic.denoise
        if method == "none" and args.denoise_strength is not None:
            raise ConfigError("--denoise-strength sets the pre-step's strength: give --denoise nlm or gaussian too")
        synthetic = dataclasses.replace(config.synthetic, denoise=method, denoise_strength=args.denoise_strength)
        config = dataclasses.replace(config, synthetic=synthetic)
    if args.clip_highlights is not None:
        config = dataclasses.replace(config, synthetic=dataclasses.replace(config.synthetic,
                                                                           clip_highlights=args.clip_highlights))
    if args.exposure_median is not None:
        config = dataclasses.replace(config, synthetic=dataclasses.replace(
            config.synthetic, exposure_median=tuple(args.exposure_median)))
    return _overridden(config, args.overrides) if args.overrides else config


def _overridden(config: Any, overrides: list[str]) -> Any:
    """``config`` with each ``--set KEY=VALUE`` applied (dotted keys reach the nested configs)."""
    from nightday.errors import ConfigError
    from nightday.translate import TrainConfig

    data = config.to_dict()
    for item in overrides:
        key, sep, text = item.partition("=")
        if not sep or not key:
            raise ConfigError(f"--set {item!r}: give KEY=VALUE, e.g. --set pool_size=0")
        *parents, name = key.split(".")
        node = data
        for part in parents:
            if not isinstance(node.get(part), dict):
                raise ConfigError(f"--set {item!r}: {part!r} is not a nested config; nested ones are "
                                  f"{', '.join(k for k, v in data.items() if isinstance(v, dict))}")
            node = node[part]
        if name not in node:
            raise ConfigError(f"--set {item!r}: no field {name!r} in {'.'.join(parents) or 'TrainConfig'}; "
                              f"fields: {', '.join(sorted(node))}")
        if isinstance(node[name], dict):
            raise ConfigError(f"--set {item!r}: {key} is a nested config: set its fields, e.g. "
                              f"--set {key}.{next(iter(node[name]))}=...")
        node[name] = _value(item, text, node[name])
    return TrainConfig.from_dict(data)


def _value(item: str, text: str, current: Any) -> Any:
    """``text`` read as JSON (a bare word as a string) and checked against the field's current value."""
    import json

    from nightday.errors import ConfigError

    try:
        value = json.loads(text)
    except json.JSONDecodeError:
        value = text
    if current is None or value is None:
        return value  # an optional field: any value, or back to none
    if isinstance(current, bool) or isinstance(value, bool):
        ok = isinstance(current, bool) and isinstance(value, bool)
    elif isinstance(current, float):
        ok = isinstance(value, (int, float))
        value = float(value) if ok else value
    else:
        ok = isinstance(value, type(current)) or (isinstance(current, (list, tuple)) and isinstance(value, list))
    if not ok:
        raise ConfigError(f"--set {item!r}: expected a value like {json.dumps(current)} "
                          f"({type(current).__name__}), got {text!r}")
    return value


def _init(config: Any, args: argparse.Namespace) -> Any:
    """``config`` starting from ``--init``: its generator file, architecture and (for a translator
    file, unless the pre-step flags are given) its pre-step, which the night images must go through;
    a bare generator file keeps the preset's pre-step."""
    from nightday.cli._common import checkpoint_path
    from nightday.errors import ConfigError
    from nightday.translate import PRETRAINED, GeneratorConfig
    from nightday.translate._checkpoint import read_metadata
    from nightday.translate._inference import _options_of, run_checkpoint

    path = run_checkpoint(checkpoint_path(args.init, "--init"))
    if not path.is_file():
        raise ConfigError(f"--init {args.init}: no such generator file (give a .safetensors generator or "
                          f"translator, a nightday run folder with checkpoints/, or one of "
                          f"{', '.join(sorted(PRETRAINED))}; convert an original ToDayGAN folder first with "
                          f"nightday.translate.convert_original)")
    # the header alone: the Trainer loads the weights (and checks them against this config)
    meta = read_metadata(path)
    config = dataclasses.replace(config, init_generator=str(path), generator=GeneratorConfig.from_dict(meta["config"]))
    # a bare generator file (no translator options saved) leaves the preset's pre-step as it is
    saved = _options_of(meta.get("extra", {})) or None
    if saved is not None and args.denoise is None and args.denoise_strength is None and args.clip_highlights is None:
        config = dataclasses.replace(config, synthetic=dataclasses.replace(
            config.synthetic, denoise=saved.get("denoise", "none"), denoise_strength=saved.get("denoise_strength"),
            clip_highlights=saved.get("clip_highlights")))
    return config


def run(args: argparse.Namespace) -> int:
    from nightday.errors import ConfigError
    from nightday.translate import RetrievalTargets, Trainer
    from nightday.translate._train import TARGETED_WEIGHTS

    config = _config(args)
    for weight in TARGETED_WEIGHTS:
        flag = "--" + weight.replace("_", "-")  # each has the flag of its name
        if getattr(config, weight) > 0 and not args.retrieval:
            raise ConfigError(f"a retrieval term is on ({weight} {getattr(config, weight)}, from --preset "
                              f"{args.preset} or {flag}): give --retrieval FILE (written by RetrievalTargets.save) "
                              f"or {flag} 0")
    state = Path(args.out) / "checkpoints" / "state.pt"
    if state.is_file() and not args.resume:
        raise ConfigError(f"{args.out} holds a training run already ({state}); add --resume to continue it, or give "
                          "another --out (or remove that folder) to start a new one")
    retrieval = RetrievalTargets.load(args.retrieval) if args.retrieval else None
    # the Trainer passes the night images through the translator's pre-step (out/denoised_night)
    trainer = Trainer(config, args.day, args.night, args.out, device=args.device,
                      progress=None if not args.no_progress else False, retrieval=retrieval)
    if args.resume:
        trainer.load_state()
    try:
        latest = trainer.fit()
    finally:
        trainer.close()
    if trainer.is_main:
        translator = trainer.translator()
        saved = translator.save(Path(args.out) / "translator.safetensors",
                                extra={"train_config": config.to_dict(), "steps": trainer.global_step})
        clip = f", highlights clipped at {translator.clip_highlights}" if translator.clip_highlights is not None else ""
        print(f"done: {trainer.global_step} steps; generator at {latest}; translator (pre-step {translator.denoise}"
              f"{clip}) at {saved}")
    return 0
