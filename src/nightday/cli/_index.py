"""``nightday index``: encode reference images and build a reference index."""

from __future__ import annotations

import argparse
from typing import TYPE_CHECKING

from nightday.cli._common import add_sharded_encoding

if TYPE_CHECKING:
    from nightday._distributed import Shard


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "index",
        help="build a reference index from day images (and their poses)",
        description="Encode reference images with DenseVLAD, fit PCA-whitening on them (unless --pca-dim 0, or they "
                    "are no more than --pca-dim: fewer keep their raw vectors), "
                    "and save a faiss index with names and poses. Raw vectors are cached under OUT/cache, so an "
                    "interrupted run resumes. Runs unchanged under torchrun (torchrun --nproc_per_node N -m "
                    "nightday.cli index ...): each process encodes its share, rank 0 fits the PCA on all "
                    "references and writes the index.",
    )
    p.add_argument("images", nargs="+",
                   help="reference image files or directories, or kapture datasets (their camera records, named by "
                        "image path, with their trajectories' poses unless --poses is given)")
    p.add_argument("--out", required=True, help="index directory")
    p.add_argument("--poses", default=None,
                   help="poses of the references: hloc/visuallocalization poses (name qw qx qy qz tx ty tz), "
                        "an .nvm reconstruction, robotcar_v2_train.txt, or a kapture dataset folder")
    p.add_argument("--nvm-suffix", default=None, help="replace NVM image extensions (RobotCar Seasons: .jpg)")
    p.add_argument("--pca-dim", type=int, default=4096,
                   help="PCA-whitening dimension, fitted when the references outnumber it (0: none; default 4096)")
    p.add_argument("--max-side", type=int, default=640, help="DenseVLAD resize cap (default 640)")
    p.add_argument("--equalize", action="store_true", help="histogram-equalise the references")
    p.add_argument("--kind", choices=["flat", "ivf", "hnsw", "factory"], default="flat", help="faiss index type")
    p.add_argument("--factory", default=None,
                   help="faiss index factory string for --kind factory, e.g. 'OPQ64_256,IVF1024,PQ64' "
                        "(compressed: 64 bytes per reference; see benchmarks/bench_search.py for its recall)")
    p.add_argument("--rerank", type=int, default=0,
                   help="re-rank an approximate index's first N candidates by exact distance (default 0: off)")
    p.add_argument("--workers", type=int, default=None, help="encoding threads (default: all cores)")
    add_sharded_encoding(p, _run, "torch device of DenseVLAD (cpu, cuda, mps; default cpu)")


def _run(args: argparse.Namespace, shard: Shard) -> int:
    from nightday._cache import encode_cached
    from nightday._distributed import rank_device
    from nightday.cli._common import collect_images, kapture_inputs, report_failures, unfit_name
    from nightday.errors import DatasetError
    from nightday.io import check_output
    from nightday.retrieve import Localizer, read_kapture_poses, read_pose_file
    from nightday.vlad import DenseVLAD, DenseVLADConfig

    paths, names = collect_images(args.images)
    unfit = unfit_name(names)
    comma = unfit_name(names, comma=True) if unfit is None else None
    if shard.is_main and (unfit or comma):
        # say so before hours of encoding, not at localize
        refusal = "nightday localize" if unfit else "nightday localize --kapture-pairs"
        print(f"warning: {unfit or comma}: {refusal} will refuse this index; rename the images (or their "
              "folders) first")
    poses = read_pose_file(args.poses, args.nvm_suffix) if args.poses else None
    if poses is None and (kaptures := kapture_inputs(args.images)):
        # kapture maps carry their poses: sensors/trajectories.txt (and rigs.txt), by image path
        poses = {name: pose for root in kaptures if (root / "sensors" / "trajectories.txt").is_file()
                 for name, pose in read_kapture_poses(root).items()} or None
    if poses is not None and shard.is_main:
        missing = sum(1 for n in names if n not in poses)
        if missing == len(names):
            print(f"warning: none of the {len(names)} image names appear in {args.poses}; "
                  f"names look like {names[0]!r}, the file has e.g. {next(iter(poses), '')!r}")
    encoder = DenseVLAD(DenseVLADConfig(max_side=args.max_side), device=rank_device(args.device))
    localizer = Localizer(encoder,
                          equalize="day" if args.equalize else "none", pca_dim=args.pca_dim or None,
                          index_kind=args.kind, index_factory=args.factory, index_rerank=args.rerank,
                          workers=args.workers,
                          progress=not args.no_progress)
    # the folder is made only once every argument has been accepted, so a refusal leaves nothing behind
    out = check_output(args.out, file=False)
    # Every rank encodes its share into the cache Localizer.build reads (one rank: all of it),
    # so the failures come back with their errors; rank 0 then builds from the cache.
    failed = encode_cached(encoder, paths, names, out / "cache", workers=args.workers,
                           progress=not args.no_progress, prepare=localizer._prepare_reference, shard=shard,
                           variant=localizer._reference_variant(), collect=False)[1]
    if not shard.is_main:
        return 0
    bad = {name for name, _ in failed}  # left out here, not decoded again by build
    kept = [i for i, name in enumerate(names) if name not in bad]
    if not kept:
        report_failures(failed, "nothing is indexed")
        raise DatasetError(f"none of the {len(names)} reference images could be encoded")
    index = localizer.build([paths[i] for i in kept], poses, names=[names[i] for i in kept], cache_dir=out / "cache")
    index.save(out)
    if encoder.pca is not None:
        encoder.pca.save(out / "pca.npz")
    print(f"indexed {len(index)} references ({index.dim}-D, {len(index.poses)} with poses) in {out}")
    return report_failures(failed, "the index holds the others")
