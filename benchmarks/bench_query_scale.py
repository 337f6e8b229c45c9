"""Queries larger than the encoder's max_side: prepared and translated at their own size, or shrunk first.

    python benchmarks/bench_query_scale.py [--scale 2.0] [--translator gardens-point]

Gardens Point validation queries (night_right 050-069) upscaled by ``--scale`` stand in for a
higher-resolution camera; references day_right / day_left 000-099 as shipped (640x360); DenseVLAD
at its default max_side 640, no PCA; Recall@1 within 2 frames, no dual evaluation. "as is" feeds the
upscaled queries to the translator directly (what ``Localizer`` did before 0.2.0); "shrunk first"
is ``Localizer`` now, which shrinks them to max_side before the pre-step and the translator. The
time column is the 20 queries' localize call; the ratio is against the queries as shipped, in the
same run.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED, machine, table  # noqa: E402

from nightday.retrieve import Localizer  # noqa: E402
from nightday.translate import Translator  # noqa: E402
from nightday.vlad import DenseVLAD  # noqa: E402

GP = SHARED / "datasets" / "gardens_point"
FRAMES = range(50, 70)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--scale", type=float, default=2.0)
    parser.add_argument("--translator", default="gardens-point", help="a shipped translator's name")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    translator = Translator.pretrained(args.translator)
    native = [np.asarray(Image.open(GP / "night_right" / f"Image{i:03d}.jpg").convert("RGB")) for i in FRAMES]
    size = (round(native[0].shape[1] * args.scale), round(native[0].shape[0] * args.scale))
    big = [np.asarray(Image.fromarray(x).resize(size, Image.Resampling.BICUBIC)) for x in native]
    rows = []
    for side in ("day_right", "day_left"):
        references = [GP / side / f"Image{i:03d}.jpg" for i in range(100)]
        base: float | None = None
        localizer = Localizer(DenseVLAD(), translator=translator, pca_dim=None, progress=False)
        localizer.build(references, names=[str(i) for i in range(100)])
        plain = Localizer(DenseVLAD(), pca_dim=None, progress=False)
        plain.index = localizer.index
        for label, queries, as_is in ((f"as shipped, {native[0].shape[1]}x{native[0].shape[0]}", native, False),
                                      (f"x{args.scale:g} ({size[0]}x{size[1]}), translated as is", big, True),
                                      (f"x{args.scale:g}, shrunk to max_side first (Localizer)", big, False)):
            start = time.perf_counter()
            if as_is:  # the order before 0.2.0: translate at the query's size, the encoder shrinks the result
                found = plain.localize([translator.translate(q) for q in queries], k=1, dual=False)
            else:
                found = localizer.localize(queries, k=1, dual=False)
            seconds = time.perf_counter() - start
            base = seconds if base is None else base
            r1 = np.mean([abs(int(r.references[0]) - i) <= 2 for r, i in zip(found, FRAMES)])
            rows.append([side, label, f"{r1:.2f}", f"{seconds:.1f}", f"{seconds / base:.2f}"])
            print("  " + " | ".join(rows[-1]), flush=True)
    print(table(rows, ["references", "queries", "R@1", "seconds", "x as shipped"]))


if __name__ == "__main__":
    main()
