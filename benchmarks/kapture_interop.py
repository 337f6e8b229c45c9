"""nightday's kapture files read by kapture and kapture-localization themselves, on real images.

    python -m venv /tmp/kapture && /tmp/kapture/bin/pip install kapture==1.1.12
    /tmp/kapture/bin/pip install --no-deps kapture-localization==1.1.10
    /tmp/kapture/bin/python benchmarks/kapture_interop.py --nightday .venv/bin/nightday [--out runs/kapture]

kapture pulls in numba, scipy and matplotlib, so it lives in its own environment and this script
drives nightday through its command line (``--nightday``), not through imports. It writes, with
kapture's own writer, a map dataset (Gardens Point day_right 000-099, frame i at x = i metres, no
rotation), a query dataset (night_right 050-069, no poses) and the queries' ground truth; then runs

    nightday index MAP --pca-dim 0
    nightday localize QUERY --kapture-pairs PAIRS --kapture-out OUT -k 5
    nightday vlad MAP --out MAP; nightday vlad QUERY --out QUERY

and reads every output back with kapture (``kapture_from_dir``) and kapture-localization: its
pairsfile reader, its image-retrieval pairing on nightday's global features (which must give the
same top 5 as nightday's pairsfile) and its pose evaluation (which must give the same shares as
``nightday evaluate``). It prints one table and exits 1 if a check fails.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import os
import re
import shutil
import subprocess
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED, machine, table  # noqa: E402

try:
    import kapture
    from kapture.io.csv import kapture_from_dir, kapture_to_dir
    from kapture.io.features import get_global_features_fullpath
    from kapture_localization.evaluation import evaluate, fill_bins
    from kapture_localization.image_retrieval.pairing import get_similarity, stack_global_features
    from kapture_localization.utils.pairsfile import get_ordered_pairs_from_file
except ImportError as error:  # pragma: no cover - a usage error
    sys.exit(f"{error}: run this script with a python that has kapture and kapture-localization "
             "(see the top of benchmarks/kapture_interop.py)")

GARDENS_POINT = SHARED / "datasets" / "gardens_point"
THRESHOLDS = ((1.0, 10.0), (3.0, 10.0))  # 1 m = one frame


def make_dataset(root: Path, side: str, frames: range, with_poses: bool) -> None:
    """A kapture dataset of Gardens Point frames, written by kapture (images linked, not copied)."""
    sensors = kapture.Sensors()
    sensors["cam"] = kapture.Camera(kapture.CameraType.SIMPLE_PINHOLE, [480, 270, 400, 240, 135])
    records = kapture.RecordsCamera()
    trajectories = kapture.Trajectories()
    (root / "sensors" / "records_data" / side).mkdir(parents=True)
    for i in frames:
        image = f"{side}/Image{i:03d}.jpg"
        os.symlink(GARDENS_POINT / image, root / "sensors" / "records_data" / image)
        records[i, "cam", image] = image
        trajectories[i, "cam"] = kapture.PoseTransform(r=[1, 0, 0, 0], t=[-float(i), 0.0, 0.0])
    kapture_to_dir(str(root), kapture.Kapture(sensors=sensors, records_camera=records,
                                              trajectories=trajectories if with_poses else None))


def stacked(data: kapture.Kapture, root: Path):  # type: ignore[no-untyped-def]
    names = sorted(data.global_features["densevlad"])
    paths = [(n, get_global_features_fullpath("densevlad", str(root), n)) for n in names]
    return stack_global_features(data.global_features["densevlad"], paths)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--nightday", default="nightday", help="the nightday command (default: on PATH)")
    parser.add_argument("--out", default="runs/kapture_interop", help="work folder (emptied first)")
    args = parser.parse_args()
    out = Path(args.out)
    shutil.rmtree(out, ignore_errors=True)
    map_root, query_root, truth_root, estimate_root = (out / n for n in ("map", "query", "query_gt", "estimate"))
    make_dataset(map_root, "day_right", range(100), True)
    make_dataset(query_root, "night_right", range(50, 70), False)
    make_dataset(truth_root, "night_right", range(50, 70), True)

    def nightday(*argv: object) -> str:
        done = subprocess.run([args.nightday, *map(str, argv)], check=True, capture_output=True, text=True)
        return done.stdout

    nightday("index", map_root, "--out", out / "index", "--pca-dim", 0, "--no-progress")
    nightday("localize", query_root, "--index", out / "index", "-k", 5, "--kapture-pairs", out / "pairs.txt",
             "--kapture-out", estimate_root, "--no-progress")
    nightday("vlad", map_root, "--out", map_root, "--no-progress")
    nightday("vlad", query_root, "--out", query_root, "--no-progress")
    printed = nightday("evaluate", "--predictions", estimate_root, "--ground-truth", truth_root,
                       *[a for m, d in THRESHOLDS for a in ("--threshold", f"{m:g},{d:g}")])

    queries, references = kapture_from_dir(str(query_root)), kapture_from_dir(str(map_root))
    estimate, truth = kapture_from_dir(str(estimate_root)), kapture_from_dir(str(truth_root))
    names = sorted(queries.records_camera.data_list())
    rows, failed = [], False

    def check(what: str, value: str, ok: bool) -> None:
        nonlocal failed
        failed |= not ok
        rows.append([what, value, "ok" if ok else "FAILED"])

    estimated = sorted(estimate.records_camera.data_list())
    check("kapture_from_dir(estimate): records, trajectories", f"{len(estimated)}, {len(estimate.trajectories)}",
          estimated == names and len(estimate.trajectories) == len(names))
    pairs = get_ordered_pairs_from_file(str(out / "pairs.txt"), queries.records_camera, references.records_camera)
    check("kapture-localization pairsfile: queries x pairs", f"{len(pairs)} x {sorted({len(v) for v in pairs.values()})}",
          sorted(pairs) == names and all(len(v) == 5 for v in pairs.values()))
    similarity = get_similarity(stacked(queries, query_root), stacked(references, map_root))
    same = sum([m for m, _ in similarity[q][:5]] == [m for m, _ in pairs[q]] for q in names)
    check("kapture-localization retrieval on nightday's global features = nightday's top 5",
          f"{same}/{len(names)}", same == len(names))
    gap = max(abs(s - dict(similarity[q])[m]) for q in names for m, s in pairs[q])
    check("largest |nightday score - kapture-localization cosine|", f"{gap:.1e}", gap < 1e-5)
    bins = fill_bins(evaluate(estimate, truth, names), list(THRESHOLDS))
    ours = [float(v) for v in re.findall(r"\):\s*([\d.]+) %", printed)]
    theirs = [100.0 * n / len(names) for _, _, n in bins]
    check("kapture-localization evaluation vs nightday evaluate, % at (1 m, 10 deg), (3 m, 10 deg)",
          f"{', '.join(f'{v:.1f}' for v in theirs)} vs {', '.join(f'{v:.1f}' for v in ours)}", ours == theirs)
    versions = ", ".join(f"{p} {importlib.metadata.version(p)}" for p in ("kapture", "kapture-localization"))
    print(f"{versions}, {args.nightday}, on {machine()}")
    print(table(rows, ["check", "measured", "result"]))
    return 1 if failed else 0


if __name__ == "__main__":
    sys.exit(main())
