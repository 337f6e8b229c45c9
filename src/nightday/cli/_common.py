"""Helpers shared by the subcommands: collecting images, naming checkpoints."""

from __future__ import annotations

import argparse
import functools
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from nightday.errors import DatasetError
from nightday.io import IMAGE_SUFFIXES, list_images

if TYPE_CHECKING:
    from nightday._distributed import Shard


def collect_images(inputs: list[str],
                   records: dict[str, tuple[int, str]] | None = None) -> tuple[list[Path], list[str]]:
    """Expand files, directories and kapture datasets into image paths and their stable names.

    A directory's images are named relative to it; a file by its own name; the images of a
    kapture dataset (a folder with ``sensors/records_camera.txt``) by their path in it,
    relative to ``sensors/records_data/``, as kapture names them. ``records``, when given, is
    filled with those images' ``name -> (timestamp, device_id)`` from the same read of
    ``records_camera.txt`` (``localize --kapture-out`` writes them back).

    Raises:
        DatasetError: an input does not exist, nothing was found, or two images would get the same
            name (the message names both).
    """
    from nightday.retrieve._kapture import is_kapture, read_kapture_records

    paths: list[Path] = []
    names: list[str] = []
    for item in inputs:
        path = Path(item)
        if path.is_dir() and is_kapture(path):
            recorded = read_kapture_records(path)
            for name in recorded:
                paths.append(path / "sensors" / "records_data" / name)
                names.append(name)
            if records is not None:
                records.update(recorded)
        elif path.is_dir():
            for image in list_images(path):
                paths.append(image)
                names.append(image.relative_to(path).as_posix())
        elif path.is_file():
            paths.append(path)
            names.append(path.name)
        else:
            raise DatasetError(f"{path}: no such file or directory")
    if not paths:
        raise DatasetError(f"no images found in {', '.join(inputs)} (looked for {', '.join(IMAGE_SUFFIXES)})")
    first: dict[str, Path] = {}
    for path, name in zip(paths, names):
        if name in first:
            again = "is given twice" if first[name] == path else f"and {path} have the same name {name!r}"
            raise DatasetError(f"{first[name]} {again}, and outputs are keyed by image name; give each image "
                               "once, or pass the images' common parent directory (names are then relative to it)")
        first[name] = path
    return paths, names


def checkpoint_path(spec: str, option: str = "--checkpoint") -> Path:
    """A ``--checkpoint`` / ``--init`` argument as a path: the file or folder it names, or, when no
    such path exists, the file of the shipped translator of that name (``gardens-point``...).

    Raises:
        ConfigError: neither a path nor a shipped name (the message lists the names).

    Example:
        >>> checkpoint_path("gardens-point").name
        'translator.safetensors'
    """
    from nightday.errors import ConfigError
    from nightday.translate import PRETRAINED

    path = Path(spec)
    if path.exists():
        return path
    if spec in PRETRAINED:
        return PRETRAINED[spec].path
    raise ConfigError(f"{option} {spec}: no such file or folder, and no shipped translator of that name "
                      f"(shipped: {', '.join(sorted(PRETRAINED))})")


def unfit_name(names: list[str], comma: bool = False) -> str | None:
    """Why the first name that an output file cannot hold is refused, or None: hloc's pairs and pose
    files are space separated, kapture's files (``comma=True``) comma separated.

    Example:
        >>> unfit_name(["a.jpg", "b c.jpg"])
        "image name 'b c.jpg' contains white space, which hloc's pairs and pose files cannot hold"
    """
    for name in names:
        if any(c.isspace() for c in name):
            return f"image name {name!r} contains white space, which hloc's pairs and pose files cannot hold"
        if comma and "," in name:
            return f"image name {name!r} contains a comma, which a kapture pairsfile (--kapture-pairs) cannot hold"
    return None


def kapture_inputs(inputs: list[str]) -> list[Path]:
    """The inputs that are kapture datasets.

    Example:
        >>> import tempfile
        >>> kapture_inputs([tempfile.mkdtemp()])
        []
    """
    from nightday.retrieve._kapture import is_kapture

    return [Path(item) for item in inputs if Path(item).is_dir() and is_kapture(item)]


def report_failures(failed: Sequence[tuple[str, str | None]], kept: str) -> int:
    """Name each image a batch command could not use and return its exit code: 1 if any, else 0.

    The batch commands (``vlad``, ``translate``, ``index``, ``localize``) save what they finished
    first, so a script sees the failure (``set -e``) while a rerun only redoes what is missing.

    Args:
        failed: ``(name, error)`` per image (``error`` ``None``: only logged above).
        kept: what was saved in spite of them, e.g. ``"the others are saved"``.

    Example:
        >>> report_failures([], "the others are saved")
        0
    """
    for name, error in failed:
        print(f"failed: {name}" + (f": {error}" if error else ""))
    if not failed:
        return 0
    print(f"{len(failed)} image(s) failed; {kept}. Fix or remove them and rerun.")
    return 1


def add_sharded_encoding(p: argparse.ArgumentParser, body: Callable[[argparse.Namespace, Shard], int],
                         device_help: str) -> None:
    """The tail shared by the encoding commands that run unchanged under torchrun (``vlad``, ``index``):
    ``--device``, ``--no-progress``, and an entry point that runs ``body(args, shard)`` inside the
    process group (one process: a single shard of everything).

    Example:
        >>> p = argparse.ArgumentParser()
        >>> add_sharded_encoding(p, lambda args, shard: shard.world, "torch device")
        >>> args = p.parse_args([])
        >>> args.func(args), args.on_interrupt
        (1, 'finished vectors are kept; rerun to resume')
    """
    p.add_argument("--device", default=None, help=device_help)
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=functools.partial(_run_sharded, body), on_interrupt="finished vectors are kept; rerun to resume")


def _run_sharded(body: Callable[[argparse.Namespace, Shard], int], args: argparse.Namespace) -> int:
    from nightday._distributed import process_group

    with process_group(args.device) as shard:
        return body(args, shard)


__all__ = ["add_sharded_encoding", "checkpoint_path", "collect_images", "kapture_inputs", "report_failures",
           "unfit_name"]
