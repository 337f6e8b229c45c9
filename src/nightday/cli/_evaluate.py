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
    p.add_argument("--predictions", required=True,
                   help="estimated poses (name qw qx qy qz tx ty tz), or a kapture dataset folder with them in "
                        "sensors/trajectories.txt (nightday localize --kapture-out)")
    p.add_argument("--ground-truth", required=True,
                   help="ground-truth poses: same format, an .nvm file, robotcar_v2_train.txt, or a kapture "
                        "dataset folder")
    p.add_argument("--threshold", action="append", default=None, metavar="M,DEG",
                   help="a (metres, degrees) threshold, repeatable (default: the benchmark's three)")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    from nightday.errors import ConfigError
    from nightday.retrieve import DEFAULT_THRESHOLDS, pose_accuracy, read_pose_file

    thresholds = DEFAULT_THRESHOLDS
    if args.threshold:  # checked before any file is read
        parsed = []
        for text in args.threshold:
            try:
                values = tuple(float(v) for v in text.split(","))
            except ValueError:
                values = ()
            if len(values) != 2 or min(values) <= 0:
                raise ConfigError(f"--threshold {text!r}: give two positive numbers 'metres,degrees', e.g. 0.25,2")
            parsed.append(values)
        thresholds = tuple(parsed)
    predictions = read_pose_file(args.predictions)
    truth = read_pose_file(args.ground_truth)
    if not truth:
        raise ConfigError(f"--ground-truth {args.ground_truth}: holds no poses to evaluate against")
    if not predictions:
        print(f"warning: --predictions {args.predictions} holds no poses: every query counts as a failure")
    accuracy = pose_accuracy(predictions, truth, thresholds)
    found = sum(1 for name in truth if name in predictions)
    strays = [name for name in predictions if name not in truth]
    print(f"{len(truth)} ground-truth queries, {found} with an estimate"
          + (f"; {len(strays)} estimates name no ground-truth query (e.g. {strays[0]}) and are ignored" if strays else ""))
    for (metres, degrees), fraction in accuracy.items():
        print(f"  ({metres:g} m, {degrees:g} deg): {100 * fraction:.1f} %")
    return 0
