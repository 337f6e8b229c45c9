"""``nightday evaluate``: pose accuracy at the benchmark thresholds."""

from __future__ import annotations

import argparse


def register(sub: argparse._SubParsersAction) -> None:  # type: ignore[type-arg]
    p = sub.add_parser(
        "evaluate",
        help="fraction of queries within (0.25 m, 2 deg), (0.5 m, 5 deg), (5 m, 10 deg)",
        description="Compare estimated poses with ground truth like the visuallocalization.net benchmark: "
                    "a query missing from the estimates counts as a failure.",
    )
    p.add_argument("--predictions", required=True, help="estimated poses (name qw qx qy qz tx ty tz)")
    p.add_argument("--ground-truth", required=True,
                   help="ground-truth poses: same format, an .nvm file, or robotcar_v2_train.txt")
    p.add_argument("--threshold", action="append", default=None, metavar="M,DEG",
                   help="a (metres, degrees) threshold, repeatable (default: the benchmark's three)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nightday.cli._index import read_any_poses
    from nightday.errors import ConfigError
    from nightday.retrieve import DEFAULT_THRESHOLDS, pose_accuracy, read_poses

    predictions = read_poses(args.predictions)
    truth = read_any_poses(args.ground_truth)
    thresholds = DEFAULT_THRESHOLDS
    if args.threshold:
        try:
            thresholds = tuple(tuple(float(v) for v in t.split(",")) for t in args.threshold)  # type: ignore[misc]
        except ValueError as exc:
            raise ConfigError(f"--threshold takes 'metres,degrees', e.g. 0.25,2 ({exc})") from exc
    accuracy = pose_accuracy(predictions, truth, thresholds)  # type: ignore[arg-type]
    found = sum(1 for name in truth if name in predictions)
    print(f"{len(truth)} ground-truth queries, {found} with an estimate")
    for (metres, degrees), fraction in accuracy.items():
        print(f"  ({metres:g} m, {degrees:g} deg): {100 * fraction:.1f} %")
    return 0
