"""``nightday localize``: localize query images against a reference index."""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Any


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "localize",
        help="localize (night) queries against an index built by `nightday index`",
        description="Optionally translate each query to day, encode it with DenseVLAD (the index's PCA), "
                    "retrieve the nearest references and give the query the best reference's pose. Writes hloc "
                    "retrieval pairs and a pose file (name qw qx qy qz tx ty tz). Query vectors are kept in "
                    "INDEX/query_cache, so an interrupted run resumes.",
    )
    p.add_argument("queries", nargs="+",
                   help="query image files or directories, or kapture datasets (their camera records, named by image "
                        "path)")
    p.add_argument("--index", required=True, help="index directory from `nightday index`")
    p.add_argument("--checkpoint", default=None,
                   help="translator: a .safetensors file, a run folder, an original ToDayGAN folder, or a shipped "
                        "translator's name such as gardens-point (default: no translation)")
    p.add_argument("--dual", action="store_true",
                   help="dual evaluation: also match the flipped query (off unless given; in Python, "
                        "Localizer.localize's dual=True is the default)")
    p.add_argument("-k", type=int, default=20, help="references per query in the pairs file (default 20)")
    p.add_argument("--csls", type=int, default=0, metavar="K",
                   help="hubness reduction over the queries given together: re-rank each query's first 100 "
                        "references by cross-domain similarity local scaling with each reference's K nearest "
                        "queries (e.g. 3; default 0: off), so that a reference many queries find close does not "
                        "take them all")
    p.add_argument("--csls-bank", default=None, metavar="FILE",
                   help="with --csls: measure hubness over the queries of earlier runs too (read from FILE, a .npz "
                        "written by a previous run; a new bank of up to 1000 queries if FILE does not exist) and "
                        "add this run's queries to FILE, so that queries localized a few at a time get the "
                        "hubness reduction; a query localized twice is banked twice")
    p.add_argument("--equalize", action="store_true", help="histogram-equalise the queries")
    p.add_argument("--denoise", choices=["none", "nlm", "gaussian"], default="none",
                   help="classical denoising of the queries: OpenCV non-local means or a Gaussian blur")
    p.add_argument("--denoise-strength", type=float, default=None,
                   help="NLM filter strength h (default 5) or Gaussian sigma in pixels (default 1)")
    p.add_argument("--clip-highlights", type=int, default=None,
                   help="after denoising, clip query values above this level (e.g. 200; default: off)")
    p.add_argument("--max-side", type=int, default=None,
                   help="DenseVLAD resize cap (default: the one the index's references were encoded with, "
                        "recorded in INDEX/index.json; 640 for an index without it)")
    p.add_argument("--pairs", default=None, help="output pairs file (default: INDEX/pairs.txt)")
    p.add_argument("--poses-out", default=None, help="output pose file (default: INDEX/poses_estimated.txt)")
    p.add_argument("--submission", default=None, help="also write a visuallocalization.net submission (rear camera)")
    p.add_argument("--kapture-pairs", default=None,
                   help="also write a kapture pairsfile (query_image, map_image, score: the cosine similarity; with "
                        "--csls, 1 - the CSLS distance / 2, so that sorting by score keeps the ranking), for "
                        "kapture-localization's --pairsfile-path")
    p.add_argument("--kapture-out", default=None,
                   help="also write the estimates as a kapture dataset folder: sensors/trajectories.txt with the "
                        "localized queries' records_camera.txt and the queries' sensors.txt (the queries must be "
                        "given as kapture datasets; their images are not copied), for kapture_evaluate.py or "
                        "nightday evaluate --predictions")
    p.add_argument("--cache", default=None,
                   help="keep each query's vector here as soon as it is encoded, so an interrupted run resumes "
                        "and a rerun with another -k or --dual only encodes what is missing; one sub-folder per "
                        "query preparation (translator, pre-step) (default: INDEX/query_cache)")
    p.add_argument("--no-cache", action="store_true", help="encode the queries without keeping their vectors")
    p.add_argument("--device", default="auto", help="translator device")
    p.add_argument("--workers", type=int, default=None, help="encoding threads")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    p.set_defaults(func=run, on_interrupt="the query vectors encoded so far are kept (unless --no-cache); rerun to resume")


def run(args: argparse.Namespace) -> int:
    from nightday.cli._common import checkpoint_path, collect_images, kapture_inputs, report_failures, unfit_name
    from nightday.errors import ConfigError, DatasetError
    from nightday.io import check_output
    from nightday.retrieve import (
        Localizer,
        QueryBank,
        ReferenceIndex,
        write_kapture_pairs,
        write_kapture_records,
        write_kapture_trajectories,
        write_pairs,
        write_poses,
        write_submission,
    )
    from nightday.translate import Translator
    from nightday.vlad import DenseVLAD, DenseVLADConfig, PCAWhitening

    index_dir = Path(args.index)
    index = ReferenceIndex.load(index_dir)
    pca_path = index_dir / "pca.npz"
    pca = PCAWhitening.load(pca_path) if pca_path.is_file() else None
    encoder = DenseVLAD(DenseVLADConfig(max_side=_max_side(index, index_dir, args.max_side)), pca=pca)
    if encoder.dim != index.dim:  # before any query is encoded
        raise DatasetError(
            f"{index_dir}: the index holds {index.dim}-D vectors but the queries would be {encoder.dim}-D "
            f"({'PCA ' + str(pca_path) if pca is not None else 'no pca.npz, raw DenseVLAD'}); "
            "rebuild the index or restore its pca.npz")
    pairs_out = Path(args.pairs or index_dir / "pairs.txt")
    poses_out = Path(args.poses_out or index_dir / "poses_estimated.txt")
    extra_outputs = [Path(p) for p in (args.submission, args.kapture_pairs) if p]
    bank = None
    if args.csls_bank:
        if not args.csls:
            raise ConfigError("--csls-bank needs --csls K (the hubness reduction it serves), e.g. --csls 3")
        if Path(args.csls_bank).suffix != ".npz":
            raise ConfigError(f"--csls-bank {args.csls_bank}: a query bank is a .npz file; give a path ending in .npz")
        extra_outputs.append(Path(args.csls_bank))
        bank = QueryBank.load(args.csls_bank) if Path(args.csls_bank).is_file() else QueryBank()
    for target in (pairs_out, poses_out, *extra_outputs):
        check_output(target)
    kaptures = kapture_inputs(args.queries)
    if args.kapture_out:
        if not kaptures:
            raise ConfigError("--kapture-out needs the queries as kapture datasets (their "
                              "sensors/records_camera.txt gives each image's timestamp and camera)")
        if any(Path(args.kapture_out).resolve() == root.resolve() for root in kaptures):
            raise ConfigError(f"--kapture-out {args.kapture_out} is a query dataset: its trajectories (perhaps the "
                              "ground truth) would be overwritten; give another folder")
        check_output(Path(args.kapture_out), file=False)
    translator = (Translator.from_checkpoint(checkpoint_path(args.checkpoint), device=args.device)
                  if args.checkpoint else None)
    localizer = Localizer(encoder, translator=translator, equalize="night" if args.equalize else "none",
                          pca_dim=None, workers=args.workers, progress=not args.no_progress,
                          denoise=args.denoise, denoise_strength=args.denoise_strength,
                          clip_highlights=args.clip_highlights)
    localizer.index = index
    records: dict[str, tuple[int, str]] = {}  # the kapture queries' camera records, for --kapture-out
    paths, names = collect_images(args.queries, records=records)
    # refused before any query is encoded, not at the output files after the run
    unfit = unfit_name([*names, *index.names], comma=bool(args.kapture_pairs))
    if unfit is not None:
        raise DatasetError(f"{unfit}; rename the images (or their folders)")
    cache = None if args.no_cache else Path(args.cache or index_dir / "query_cache")
    results = localizer.localize(paths, k=args.k, dual=args.dual, names=names, cache_dir=cache, csls_k=args.csls,
                                 csls_bank=bank)
    pairs = [(r.query, ref) for r in results for ref in r.references]
    pairs_path = write_pairs(pairs_out, pairs)
    poses = {r.query: r.pose for r in results if r.pose is not None}
    poses_path = write_poses(poses_out, poses)
    # a query that could not be read or encoded has no reference; its error is printed below
    lost = [r for r in results if not r.references]
    print(f"localized {len(results) - len(lost)} queries: pairs in {pairs_path}, {len(poses)} poses in {poses_path}")
    if bank is not None:
        print(f"query bank: {bank.save(args.csls_bank)} ({len(bank)} queries)")
    if args.submission:
        print(f"submission: {write_submission(args.submission, poses)}")
    if args.kapture_pairs:
        scored = [(r.query, ref, 1.0 - float(d) / 2) for r in results for ref, d in zip(r.references, r.distances)]
        print(f"kapture pairsfile: {write_kapture_pairs(args.kapture_pairs, scored)}")
    if args.kapture_out:
        sensors = Path(args.kapture_out) / "sensors"
        recorded = {name: pose for name, pose in poses.items() if name in records}  # not the plain-folder queries
        write_kapture_records(sensors / "records_camera.txt", {name: records[name] for name in recorded})
        write_kapture_trajectories(sensors / "trajectories.txt", recorded, records)
        _copy_sensor_list(kaptures, sensors / "sensors.txt")
        left = f" ({len(poses) - len(recorded)} queries of plain folders left out)" if len(recorded) < len(poses) else ""
        print(f"kapture dataset with {len(recorded)} estimated poses: {args.kapture_out}{left}")
    return report_failures([(r.query, r.error) for r in lost], "the others are localized and written")


def _copy_sensor_list(kaptures: list[Path], target: Path) -> None:
    """The query datasets' ``sensors/sensors.txt`` lines (kapture requires the file), once each."""
    from nightday.io import atomic_write

    lines: dict[str, None] = {}
    for root in kaptures:
        source = root / "sensors" / "sensors.txt"
        if source.is_file():
            lines.update(dict.fromkeys(line for line in source.read_text(encoding="utf-8").splitlines()
                                       if line.strip() and not line.startswith("#")))
    with atomic_write(target, "w") as handle:
        handle.write("# kapture format: 1.1\n# sensor_device_id, name, sensor_type, [sensor_params]+\n")
        handle.writelines(f"{line}\n" for line in lines)


def _max_side(index: Any, index_dir: Path, asked: int | None) -> int | None:
    """The queries' DenseVLAD resize cap: the references' (recorded in the index by ``nightday index``).

    A query encoded at another cap than its references has vectors of the same length that
    describe other scales, and retrieval quietly gets worse; so a differing ``--max-side`` is refused.
    """
    from nightday.errors import ConfigError

    if not index.encoder or "max_side" not in index.encoder:  # an index of nightday 0.1
        return 640 if asked is None else asked
    built = index.encoder["max_side"]
    if asked is not None and asked != built:
        raise ConfigError(f"--max-side {asked}: the references of {index_dir} were encoded at --max-side {built}, "
                          "and queries must be encoded the same way; drop --max-side (or rebuild the index)")
    return built
