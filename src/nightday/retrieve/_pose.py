"""6-DoF poses, pose errors and the benchmark metrics (pose thresholds, Recall@N)."""

from __future__ import annotations

import logging
import math
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from nightday.errors import ConfigError, ShapeError

logger = logging.getLogger(__name__)

__all__ = [
    "Pose",
    "rotation_to_quaternion",
    "quaternion_to_rotation",
    "pose_error",
    "DEFAULT_THRESHOLDS",
    "pose_accuracy",
    "recall_at_n",
    "positives_within_radius",
]

#: The visuallocalization.net thresholds: (metres, degrees).
DEFAULT_THRESHOLDS: tuple[tuple[float, float], ...] = ((0.25, 2.0), (0.5, 5.0), (5.0, 10.0))


def quaternion_to_rotation(q: Sequence[float] | np.ndarray) -> np.ndarray:
    """Unit quaternion ``(w, x, y, z)`` -> 3x3 rotation matrix.

    Example:
        >>> np.allclose(quaternion_to_rotation([1, 0, 0, 0]), np.eye(3))
        True
    """
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


def rotation_to_quaternion(r: np.ndarray) -> np.ndarray:
    """3x3 rotation matrix -> unit quaternion ``(w, x, y, z)`` with ``w >= 0``.

    Example:
        >>> rotation_to_quaternion(np.eye(3)).tolist()
        [1.0, 0.0, 0.0, 0.0]
    """
    r = np.asarray(r, dtype=np.float64)
    if r.shape != (3, 3):
        raise ShapeError("rotation matrix", r.shape, (3, 3))
    # Shepperd's method: pick the largest diagonal term for numerical stability.
    trace = np.trace(r)
    if trace > 0:
        s = math.sqrt(trace + 1.0) * 2
        q = [0.25 * s, (r[2, 1] - r[1, 2]) / s, (r[0, 2] - r[2, 0]) / s, (r[1, 0] - r[0, 1]) / s]
    elif r[0, 0] > r[1, 1] and r[0, 0] > r[2, 2]:
        s = math.sqrt(1.0 + r[0, 0] - r[1, 1] - r[2, 2]) * 2
        q = [(r[2, 1] - r[1, 2]) / s, 0.25 * s, (r[0, 1] + r[1, 0]) / s, (r[0, 2] + r[2, 0]) / s]
    elif r[1, 1] > r[2, 2]:
        s = math.sqrt(1.0 + r[1, 1] - r[0, 0] - r[2, 2]) * 2
        q = [(r[0, 2] - r[2, 0]) / s, (r[0, 1] + r[1, 0]) / s, 0.25 * s, (r[1, 2] + r[2, 1]) / s]
    else:
        s = math.sqrt(1.0 + r[2, 2] - r[0, 0] - r[1, 1]) * 2
        q = [(r[1, 0] - r[0, 1]) / s, (r[0, 2] + r[2, 0]) / s, (r[1, 2] + r[2, 1]) / s, 0.25 * s]
    quat = np.array(q)
    quat /= np.linalg.norm(quat)
    return quat if quat[0] >= 0 else -quat


@dataclass(frozen=True)
class Pose:
    """A camera pose as world-to-camera rotation ``q = (qw, qx, qy, qz)`` and translation ``t``.

    A world point ``X`` maps to camera coordinates ``R X + t``; the camera centre is
    ``c = -R^T t``. This is the convention of hloc, COLMAP and the
    visuallocalization.net submission files.

    Raises:
        ConfigError: non-finite values, or a quaternion far from unit length (norm
            outside [0.9, 1.1]); near-unit quaternions are normalised.

    Example:
        >>> p = Pose.from_matrix(np.eye(4))
        >>> p.center.tolist()
        [0.0, 0.0, 0.0]
    """

    qvec: tuple[float, float, float, float]
    tvec: tuple[float, float, float]

    def __post_init__(self) -> None:
        q = np.asarray(self.qvec, dtype=np.float64)
        t = np.asarray(self.tvec, dtype=np.float64)
        if q.shape != (4,) or t.shape != (3,):
            raise ShapeError("Pose", (q.shape, t.shape), ((4,), (3,)))
        if not (np.isfinite(q).all() and np.isfinite(t).all()):
            raise ConfigError(f"pose has non-finite values: q={q.tolist()}, t={t.tolist()}")
        norm = float(np.linalg.norm(q))
        if not 0.9 <= norm <= 1.1:
            raise ConfigError(f"quaternion {q.tolist()} has norm {norm:.4f}, not a rotation (expected ~1)")
        object.__setattr__(self, "qvec", tuple(float(v) for v in q / norm))
        object.__setattr__(self, "tvec", tuple(float(v) for v in t))

    @property
    def rotation(self) -> np.ndarray:
        """World-to-camera rotation matrix R.

        Example:
            >>> Pose((1, 0, 0, 0), (0, 0, 0)).rotation.tolist()  # the identity quaternion (w, x, y, z)
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
        """
        return quaternion_to_rotation(self.qvec)

    @property
    def center(self) -> np.ndarray:
        """Camera centre in world coordinates, ``-R^T t``.

        Example:
            >>> import numpy as np
            >>> half = np.sqrt(0.5)  # 90 degrees about z
            >>> np.round(Pose((half, 0, 0, half), (1, 2, 3)).center, 6).tolist()
            [-2.0, 1.0, -3.0]
        """
        return -self.rotation.T @ np.asarray(self.tvec)

    def to_matrix(self) -> np.ndarray:
        """4x4 world-to-camera matrix.

        Example:
            >>> pose = Pose((1, 0, 0, 0), (1, 2, 3))
            >>> pose.to_matrix()[:3, 3].tolist(), Pose.from_matrix(pose.to_matrix()) == pose
            ([1.0, 2.0, 3.0], True)
        """
        m = np.eye(4)
        m[:3, :3] = self.rotation
        m[:3, 3] = self.tvec
        return m

    def to_cam_to_world(self) -> np.ndarray:
        """4x4 camera-to-world matrix (the inverse).

        Example:
            >>> Pose((1, 0, 0, 0), (1, 2, 3)).to_cam_to_world()[:3, 3].tolist()  # the camera centre, -R^T t
            [-1.0, -2.0, -3.0]
        """
        m = np.eye(4)
        m[:3, :3] = self.rotation.T
        m[:3, 3] = self.center
        return m

    @classmethod
    def from_matrix(cls, matrix: np.ndarray) -> Pose:
        """From a 4x4 (or 3x4) world-to-camera matrix.

        Example:
            >>> import numpy as np
            >>> Pose.from_matrix(np.hstack([np.eye(3), [[1], [2], [3]]])).tvec
            (1.0, 2.0, 3.0)
        """
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape not in ((4, 4), (3, 4)):
            raise ShapeError("pose matrix", m.shape, "(4, 4) or (3, 4)")
        return cls(tuple(rotation_to_quaternion(m[:3, :3])), tuple(m[:3, 3]))

    @classmethod
    def from_cam_to_world(cls, matrix: np.ndarray) -> Pose:
        """From a 4x4 (or 3x4) camera-to-world matrix.

        Example:
            >>> import numpy as np
            >>> pose = Pose.from_cam_to_world(np.hstack([np.eye(3), [[1], [2], [3]]]))  # camera centre (1, 2, 3)
            >>> pose.tvec, tuple(float(c) for c in pose.center)
            ((-1.0, -2.0, -3.0), (1.0, 2.0, 3.0))
        """
        m = np.asarray(matrix, dtype=np.float64)
        if m.shape not in ((4, 4), (3, 4)):
            raise ShapeError("pose matrix", m.shape, "(4, 4) or (3, 4)")
        r = m[:3, :3].T
        return cls(tuple(rotation_to_quaternion(r)), tuple(-r @ m[:3, 3]))

    @classmethod
    def from_center(cls, qvec: Sequence[float], center: Sequence[float]) -> Pose:
        """From a world-to-camera quaternion and the camera centre (NVM's convention).

        Example:
            >>> Pose.from_center((1, 0, 0, 0), (1, 2, 3)) == Pose((1, 0, 0, 0), (-1, -2, -3))
            True
        """
        r = quaternion_to_rotation(np.asarray(qvec, dtype=np.float64) / np.linalg.norm(qvec))
        return cls(tuple(qvec), tuple(-r @ np.asarray(center, dtype=np.float64)))  # type: ignore[arg-type]


def pose_error(estimate: Pose, truth: Pose) -> tuple[float, float]:
    """Position error in metres and rotation error in degrees.

    ``||c_est - c_gt||`` and ``arccos((trace(R_gt^T R_est) - 1) / 2)``, clamped.

    Example:
        >>> pose_error(Pose((1, 0, 0, 0), (0, 0, 0)), Pose((1, 0, 0, 0), (3, 4, 0)))
        (5.0, 0.0)
    """
    dt = float(np.linalg.norm(estimate.center - truth.center))
    cos = (np.trace(truth.rotation.T @ estimate.rotation) - 1.0) / 2.0
    dr = float(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    return dt, dr


def pose_accuracy(
    predictions: Mapping[str, Pose],
    ground_truth: Mapping[str, Pose],
    thresholds: Iterable[tuple[float, float]] = DEFAULT_THRESHOLDS,
) -> dict[tuple[float, float], float]:
    """Fraction of ground-truth queries localized within each (metres, degrees) threshold.

    Queries without a prediction count as failures; predictions for unknown queries
    are ignored (with a warning when none of them names a ground-truth query).

    Example:
        >>> gt = {"a": Pose((1, 0, 0, 0), (0, 0, 0)), "b": Pose((1, 0, 0, 0), (0, 0, 0))}
        >>> pose_accuracy({"a": Pose((1, 0, 0, 0), (0.1, 0, 0))}, gt, [(0.25, 2.0)])
        {(0.25, 2.0): 0.5}
    """
    thresholds = list(thresholds)
    if not ground_truth:
        raise ConfigError("no ground-truth poses to evaluate against")
    if predictions and not any(name in ground_truth for name in predictions):
        logger.warning("none of the %d estimates names a ground-truth query (an estimate for %r, ground truth for %r): "
                       "names must match exactly (same folders, same extension), so every query counts as a failure",
                       len(predictions), next(iter(predictions)), next(iter(ground_truth)))
    counts = dict.fromkeys(thresholds, 0)
    for name, truth in ground_truth.items():
        estimate = predictions.get(name)
        if estimate is None:
            continue
        dt, dr = pose_error(estimate, truth)
        for t in thresholds:
            if dt <= t[0] and dr <= t[1]:
                counts[t] += 1
    return {t: counts[t] / len(ground_truth) for t in thresholds}


def recall_at_n(ranked: np.ndarray, positives: Sequence[Iterable[int]], ns: Iterable[int] = (1, 5, 10)) -> dict[int, float]:
    """Place-recognition Recall@N: a query counts if any of its top N is a positive.

    Args:
        ranked: ``(Q, K)`` reference indices, best first (-1 for none).
        positives: per query, the indices of the correct references.
        ns: the N values (each <= K).

    Example:
        >>> recall_at_n(np.array([[3, 1], [0, 2]]), [{1}, {5}], ns=(1, 2))
        {1: 0.0, 2: 0.5}
    """
    ranked = np.asarray(ranked)
    if ranked.ndim != 2 or len(ranked) != len(positives):
        raise ShapeError("ranked indices", ranked.shape, f"({len(positives)}, K)")
    out = {}
    sets = [set(int(i) for i in p) for p in positives]
    for n in ns:
        if n > ranked.shape[1]:
            raise ConfigError(f"Recall@{n} needs at least {n} retrieved references, got {ranked.shape[1]}")
        hits = sum(1 for row, pos in zip(ranked[:, :n], sets) if pos.intersection(int(i) for i in row))
        out[int(n)] = hits / len(sets) if sets else 0.0
    return out


def positives_within_radius(query_positions: np.ndarray, reference_positions: np.ndarray, radius: float) -> list[list[int]]:
    """Indices of references within ``radius`` of each query (e.g. 25 m for Tokyo 24/7).

    Example:
        >>> positives_within_radius(np.zeros((1, 2)), np.array([[3.0, 4.0], [30.0, 0.0]]), 10.0)
        [[0]]
    """
    q = np.asarray(query_positions, dtype=np.float64)
    r = np.asarray(reference_positions, dtype=np.float64)
    d = np.linalg.norm(q[:, None, :] - r[None, :, :], axis=-1)
    return [np.flatnonzero(row <= radius).tolist() for row in d]
