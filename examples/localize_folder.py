"""Localize a folder of night queries against day references with known poses.

    python examples/localize_folder.py --references day/ --poses day_poses.txt --queries night/ \
        --checkpoint gardens-point --out results/

Writes results/pairs.txt (hloc retrieval pairs, top 20) and results/poses.txt
(name qw qx qy qz tx ty tz, the pose of each query's best reference).
"""

from __future__ import annotations

import argparse
from pathlib import Path

from nightday.io import list_images
from nightday.retrieve import Localizer, read_poses, write_pairs, write_poses
from nightday.translate import PRETRAINED, Translator
from nightday.vlad import DenseVLAD


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--references", required=True, type=Path)
    parser.add_argument("--poses", required=True, type=Path, help="name qw qx qy qz tx ty tz per reference")
    parser.add_argument("--queries", required=True, type=Path)
    parser.add_argument("--checkpoint", default=None,
                        help="translator: a shipped name (gardens-point) or a checkpoint file or folder "
                             "(omit: no translation)")
    parser.add_argument("--out", required=True, type=Path)
    parser.add_argument("--no-dual", action="store_true")
    parser.add_argument("--csls", type=int, default=0, metavar="K",
                        help="hubness reduction over the queries (Localizer.localize(csls_k=K); e.g. 3, 0: off)")
    args = parser.parse_args()
    refs = list_images(args.references)
    queries = list_images(args.queries)
    if args.checkpoint in PRETRAINED:
        translator: Translator | None = Translator.pretrained(args.checkpoint)
    else:
        translator = Translator.from_checkpoint(args.checkpoint) if args.checkpoint else None
    localizer = Localizer(DenseVLAD(), translator=translator)
    localizer.build(refs, read_poses(args.poses), names=[p.relative_to(args.references).as_posix() for p in refs],
                    cache_dir=args.out / "reference_cache")
    # query vectors are kept as they are encoded: a rerun after an interruption picks up there
    results = localizer.localize(queries, k=20, dual=not args.no_dual,
                                 names=[p.relative_to(args.queries).as_posix() for p in queries],
                                 cache_dir=args.out / "query_cache", csls_k=args.csls)
    write_pairs(args.out / "pairs.txt", [(r.query, ref) for r in results for ref in r.references])
    write_poses(args.out / "poses.txt", {r.query: r.pose for r in results if r.pose is not None})
    print(f"{len(results)} queries localized; results in {args.out}")


if __name__ == "__main__":
    main()
