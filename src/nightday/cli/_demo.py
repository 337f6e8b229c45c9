"""``nightday demo``: localize the shipped night queries nine ways and report."""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "demo",
        help="run the whole pipeline on the shipped Gardens Point subset",
        description="Localize 30 night queries (frames 070-099) against 50 day references with DenseVLAD on "
                    "raw, histogram-equalised and non-local-means-denoised images, on translations by the shipped "
                    "retrieval-aware translator (with and without dual evaluation) and by the GAN-only one, and "
                    "with the hubness reduction (CSLS) over the 30 queries; print Recall@1/@5 and write an HTML "
                    "report.",
    )
    p.add_argument("--out", default=None, help="report folder (default: a new temporary folder)")
    p.add_argument("--quick", action="store_true", help="8 queries, fewer references (seconds)")
    p.add_argument("--workers", type=int, default=None, help="encoding threads (default: all cores)")
    p.add_argument("--checkpoint", default=None, help="evaluate another translator instead of the shipped one")
    p.add_argument("--no-progress", action="store_true", help="no progress bars")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nightday.demo import run_demo

    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="nightday-demo-"))
    report = run_demo(out, quick=args.quick, workers=args.workers, progress=False if args.no_progress else None,
                      checkpoint=args.checkpoint)
    print(f"{len(report.queries)} night queries vs {len(report.references)} day references "
          f"(Gardens Point, correct if within 2 frames)\n")
    print(report.table())
    print(f"\ntotal {report.seconds:.1f} s; report: {out / 'report.html'}")
    return 0
