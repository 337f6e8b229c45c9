"""``nightday translate``: translate a folder of images, skipping finished ones."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "translate",
        help="translate night images into day images",
        description="Translate every image under IN_DIR into OUT_DIR with a ToDayGAN generator. Images already "
                    "in OUT_DIR are skipped, so an interrupted run resumes; OUT_DIR/.nightday-translate.json "
                    "records the translator, and a rerun with another one (or other --size, --precision or "
                    "pre-step) is refused unless --overwrite is given.",
    )
    p.add_argument("in_dir", help="folder of input images (searched recursively)")
    p.add_argument("out_dir", help="folder for the translated images (same relative paths, .png)")
    p.add_argument("--checkpoint", required=True,
                   help="a .safetensors generator or translator, a training run folder, an original ToDayGAN "
                        "folder ({epoch}_net_G*.pth), or a shipped translator's name such as gardens-point")
    p.add_argument("--epoch", default=None, help="epoch prefix for original ToDayGAN folders (default: latest)")
    p.add_argument("--src", type=int, default=1, help="source domain (default 1 = night)")
    p.add_argument("--dst", type=int, default=0, help="target domain (default 0 = day)")
    p.add_argument("--size", type=int, default=None, help="translate at this shorter side (original test: 512)")
    p.add_argument("--device", default="auto", help="auto, cpu, cuda, cuda:N or mps")
    p.add_argument("--precision", choices=["fp32", "bf16", "fp16"], default="fp32", help="autocast precision")
    p.add_argument("--overwrite", action="store_true", help="redo images that are already translated")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, on_interrupt="finished images are kept; rerun to resume")


def run(args: argparse.Namespace) -> int:
    from nightday.cli._common import checkpoint_path, report_failures
    from nightday.translate import Translator

    checkpoint = checkpoint_path(args.checkpoint)
    kwargs = dict(device=args.device, src=args.src, dst=args.dst, size=args.size, precision=args.precision)
    if args.epoch is not None:
        translator = Translator.from_todaygan(checkpoint, args.epoch, **kwargs)
    else:
        translator = Translator.from_checkpoint(checkpoint, **kwargs)
    written, skipped = translator._translate_directory(args.in_dir, args.out_dir, overwrite=args.overwrite,
                                                       progress=not args.no_progress, suffix=".png")
    print(f"{len(written)} translated images in {args.out_dir}")
    # the unreadable ones are skipped, each named with its error
    return report_failures([(path.relative_to(args.in_dir).as_posix(), error) for path, error in skipped],
                           "the others are translated")
