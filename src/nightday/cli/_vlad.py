"""``nightday vlad``: encode images with DenseVLAD, resumably."""

from __future__ import annotations

import argparse
import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from nightday._cache import cache_keys, encode_cached, vector_cache
from nightday._distributed import Shard, rank_device
from nightday.cli._common import add_sharded_encoding, collect_images, report_failures
from nightday.io import atomic_write, check_output
from nightday.vlad._dsift import BACKENDS


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "vlad",
        help="encode images into DenseVLAD vectors",
        description=(
            "Encode images with DenseVLAD (dense RootSIFT, Torii K=128 vocabulary, intra-normalised VLAD). "
            "Each vector is cached (atomically) under OUT.parts/ (or DIR/.parts/), so an interrupted or "
            "repeated run only encodes what is missing. Runs unchanged under torchrun "
            "(torchrun --nproc_per_node N -m nightday.cli vlad ...): each process encodes its share, "
            "rank 0 writes the output."
        ),
    )
    p.add_argument("images", nargs="+", help="image files and/or directories (searched recursively)")
    p.add_argument("--out", required=True,
                   help="output: a .npy file (N x D, with NAME.names.txt beside it), an hloc global-feature file "
                        "(.h5: one group per image name with 'global_descriptor', for hloc.pairs_from_retrieval, which "
                        "drops pairs of equal names: encode queries and database from a common parent folder; "
                        "needs nightday[hloc]), a kapture dataset folder (reconstruction/global_features/densevlad/, "
                        "one .gfeat per image, for kapture-localization) or a directory (one .npy per image)")
    p.add_argument("--float32", action="store_true",
                   help="hloc files: store float32 descriptors (default float16, as hloc's as_half)")
    p.add_argument("--workers", type=int, default=None,
                   help="decoding threads (torch backend) or worker processes (opencv backends); default: all cores")
    p.add_argument("--max-side", type=int, default=640, help="shrink images whose longer side exceeds this (default 640)")
    p.add_argument("--pca", default=None, help="apply a PCA-whitening saved by PCAWhitening.save")
    p.add_argument("--backend", choices=list(BACKENDS), default=BACKENDS[0], help="dense SIFT backend (default: torch)")
    add_sharded_encoding(p, _run, "torch device of the torch backend (cpu, cuda, mps; default cpu)")


def _run(args: argparse.Namespace, shard: Shard) -> int:
    from nightday._checks import check_workers
    from nightday.retrieve._kapture import is_kapture, write_kapture_global_features
    from nightday.vlad import DenseVLAD, DenseVLADConfig, PCAWhitening

    check_workers(args.workers)  # before the output check makes its folder and the parts cache
    paths, names = collect_images(args.images)
    encoder = DenseVLAD(DenseVLADConfig(max_side=args.max_side, backend=args.backend),
                        device=rank_device(args.device))
    if args.pca:
        encoder.pca = PCAWhitening.load(args.pca)
    out = Path(args.out)
    to_hloc = out.suffix in (".h5", ".hdf5")
    if to_hloc:
        from nightday.retrieve._hloc import _h5py

        _h5py()  # fail before encoding when h5py is missing
    to_file = out.suffix == ".npy" or to_hloc
    to_kapture = out.is_dir() and is_kapture(out)
    check_output(out, file=to_file)
    parts = (out.with_name(out.name + ".parts") if to_file
             else out / "reconstruction" / "global_features" / ".densevlad.parts" if to_kapture else out / ".parts")
    cached = vector_cache(encoder, parts)
    keys = cache_keys(names, paths)  # each file looked at once, here and by encode_cached
    known = sum(cached.has(k) for k in keys)
    if shard.is_main:
        ranks = f" on {shard.world} processes" if shard.world > 1 else ""
        print(f"{len(paths)} images, {known} already encoded, {len(paths) - known} to encode{ranks}")
    # Rows are assembled in a memory-mapped file beside the parts, never all in memory.
    raw_path = parts / "assembled.npy"
    vectors, failed = encode_cached(encoder, paths, names, parts, workers=args.workers,
                                    progress=not args.no_progress, shard=shard, into=raw_path, keys=keys)
    if not shard.is_main:
        return 0
    ok = np.isfinite(vectors).all(axis=1)
    done = [(i, name) for i, name in enumerate(names) if ok[i]]
    rows = np.flatnonzero(ok)

    def chunks(size: int = 1024) -> Iterator[np.ndarray]:
        for start in range(0, len(rows), size):
            block = np.asarray(vectors[rows[start : start + size]], dtype=np.float32)
            yield encoder.pca.transform(block) if encoder.pca is not None else block

    dim = encoder.pca.output_dim if encoder.pca is not None else vectors.shape[1]
    if to_hloc:
        from nightday.retrieve import write_hloc_global_features

        sizes = [_image_size(paths[i]) for i, _ in done]
        measured = [s for s in sizes if s is not None]
        offset = 0
        for block in chunks():
            write_hloc_global_features(out, [name for _, name in done[offset : offset + len(block)]], block,
                                       as_half=not args.float32, image_sizes=measured[offset : offset + len(block)]
                                       if len(measured) == len(sizes) else None)
            offset += len(block)
        print(f"wrote {len(done)} global descriptors to {out} (hloc layout: <name>/global_descriptor)")
    elif to_kapture:
        offset = 0
        for block in chunks():
            write_kapture_global_features(out, [name for _, name in done[offset : offset + len(block)]], block)
            offset += len(block)
        print(f"wrote {len(done)} global features under {out / 'reconstruction' / 'global_features' / 'densevlad'}")
    elif to_file:
        partial = out.with_name(out.name + ".partial.npy")
        target = np.lib.format.open_memmap(partial, mode="w+", dtype=np.float32, shape=(len(done), dim))
        offset = 0
        for block in chunks():
            target[offset : offset + len(block)] = block
            offset += len(block)
        target.flush()
        del target
        os.replace(partial, out)
        with atomic_write(out.with_suffix(".names.txt"), "w") as handle:
            handle.write("".join(f"{name}\n" for _, name in done))
        print(f"wrote {out} ({len(done)} x {dim}) and {out.with_suffix('.names.txt')}")
    else:
        offset = 0
        for block in chunks():
            for (_, name), vector in zip(done[offset : offset + len(block)], block):
                with atomic_write(out / f"{name}.npy") as handle:
                    np.save(handle, vector.astype(np.float32))
            offset += len(block)
        print(f"wrote {len(done)} vectors under {out}/")
    with contextlib.suppress(OSError):  # still mapped on Windows: the next run overwrites it
        raw_path.unlink(missing_ok=True)
    return report_failures(failed, "the others are saved")


def _image_size(path: object) -> tuple[int, int] | None:
    """``(width, height)`` from the image header (hloc's ``image_size``), or None."""
    from PIL import Image

    try:
        with Image.open(path) as image:  # type: ignore[arg-type]
            return image.size
    except (OSError, ValueError, TypeError):
        return None
