"""Pose algebra and the benchmark metrics against hand-computed cases."""

from __future__ import annotations

import math

import numpy as np
import pytest

from nightday.errors import ConfigError
from nightday.retrieve import (
    Pose,
    pose_accuracy,
    pose_error,
    positives_within_radius,
    quaternion_to_rotation,
    recall_at_n,
    rotation_to_quaternion,
)


def _random_pose(rng: np.random.Generator) -> Pose:
    q = rng.standard_normal(4)
    return Pose(tuple(q / np.linalg.norm(q)), tuple(rng.standard_normal(3) * 10))


def test_round_trips() -> None:
    rng = np.random.default_rng(0)
    for _ in range(50):
        p = _random_pose(rng)
        for back in (Pose.from_matrix(p.to_matrix()), Pose.from_cam_to_world(p.to_cam_to_world()),
                     Pose.from_center(p.qvec, p.center)):
            # arccos near 1 turns float64 rounding (1e-16) into ~1e-6 degrees.
            assert pose_error(back, p)[0] < 1e-9 and pose_error(back, p)[1] < 1e-5
        np.testing.assert_allclose(p.to_matrix() @ p.to_cam_to_world(), np.eye(4), atol=1e-9)
        r = quaternion_to_rotation(p.qvec)
        np.testing.assert_allclose(quaternion_to_rotation(rotation_to_quaternion(r)), r, atol=1e-12)


def test_known_rotation_and_centre() -> None:
    # 90 degrees about z: q = (cos 45, 0, 0, sin 45).
    q = (math.cos(math.pi / 4), 0.0, 0.0, math.sin(math.pi / 4))
    np.testing.assert_allclose(quaternion_to_rotation(q), [[0, -1, 0], [1, 0, 0], [0, 0, 1]], atol=1e-12)
    p = Pose(q, (1.0, 0.0, 0.0))
    np.testing.assert_allclose(p.center, [0.0, 1.0, 0.0], atol=1e-12)  # c = -R^T t


def test_errors_self_zero_and_90_degrees() -> None:
    p = _random_pose(np.random.default_rng(1))
    assert pose_error(p, p) == pytest.approx((0.0, 0.0), abs=1e-6)
    a = Pose((1, 0, 0, 0), (0, 0, 0))
    b = Pose((math.cos(math.pi / 4), math.sin(math.pi / 4), 0, 0), (0, 0, 0))
    assert pose_error(a, b)[1] == pytest.approx(90.0)
    c = Pose((0, 1, 0, 0), (0, 0, 0))  # 180 degrees: arccos argument clamps at -1
    assert pose_error(a, c)[1] == pytest.approx(180.0)


def test_validation() -> None:
    with pytest.raises(ConfigError, match="norm"):
        Pose((2, 0, 0, 0), (0, 0, 0))
    with pytest.raises(ConfigError, match="non-finite"):
        Pose((1, 0, 0, 0), (float("nan"), 0, 0))
    assert Pose((1.02, 0, 0, 0), (0, 0, 0)).qvec == (1.0, 0.0, 0.0, 0.0)  # normalised


def test_threshold_metric_hand_computed() -> None:
    ident = (1.0, 0.0, 0.0, 0.0)
    deg = math.radians(3.0)
    gt = {n: Pose(ident, (0, 0, 0)) for n in "abcd"}
    pred = {
        "a": Pose(ident, (0.1, 0, 0)),  # 0.1 m, 0 deg: all thresholds
        "b": Pose((math.cos(deg / 2), 0, 0, math.sin(deg / 2)), (0, 0, 0)),  # 3 deg: not the first
        "c": Pose(ident, (4.0, 0, 0)),  # 4 m: only the last
        "x": Pose(ident, (0, 0, 0)),  # not a query: ignored; "d" missing: failure
    }
    acc = pose_accuracy(pred, gt)
    assert acc == {(0.25, 2.0): 0.25, (0.5, 5.0): 0.5, (5.0, 10.0): 0.75}


def test_estimates_named_otherwise_than_the_ground_truth_are_warned_about(caplog: pytest.LogCaptureFixture) -> None:
    ident = (1.0, 0.0, 0.0, 0.0)
    gt = {f"{n}.jpg": Pose(ident, (0, 0, 0)) for n in "ab"}
    with caplog.at_level("WARNING", logger="nightday.retrieve._pose"):
        assert pose_accuracy({"a.jpg": Pose(ident, (0, 0, 0)), "c.jpg": Pose(ident, (0, 0, 0))}, gt,
                             [(0.25, 2.0)]) == {(0.25, 2.0): 0.5}
        assert not caplog.text  # some names match: the others are ignored as documented
        # a folder prefix on every estimate: nothing matches, which a 0 % alone would not tell
        assert pose_accuracy({f"night/{n}": p for n, p in gt.items()}, gt, [(0.25, 2.0)]) == {(0.25, 2.0): 0.0}
    assert "none of the 2 estimates names a ground-truth query (an estimate for 'night/a.jpg', ground truth " \
           "for 'a.jpg')" in caplog.text


def test_recall_and_radius() -> None:
    ranked = np.array([[4, 2, 9], [1, 0, 3], [7, 8, 6]])
    positives = [[2], [5], [6, 7]]
    assert recall_at_n(ranked, positives, ns=(1, 2, 3)) == {1: pytest.approx(1 / 3), 2: pytest.approx(2 / 3),
                                                          3: pytest.approx(2 / 3)}
    with pytest.raises(ConfigError, match="Recall@5"):
        recall_at_n(ranked, positives, ns=(5,))
    assert positives_within_radius(np.array([[0.0, 0.0]]), np.array([[1.0, 1.0], [20.0, 0.0]]), 25.0) == [[0, 1]]
