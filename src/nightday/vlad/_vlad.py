"""RootSIFT and VLAD aggregation with intra-normalisation (Arandjelovic & Zisserman 2013)."""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np

from nightday.errors import ShapeError
from nightday.vlad._vocabulary import Vocabulary

__all__ = ["rootsift", "vlad_aggregate", "rootsift_vlad_by_bin", "VLADAggregator", "intra_normalize"]

_L1_EPS = np.float32(1e-12)


def rootsift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelovic & Zisserman, CVPR 2012): ``sqrt(d / (sum(d) + 1e-12))``.

    Args:
        descriptors: ``(N, D)`` non-negative descriptors (uint8 SIFT or float).

    Returns:
        ``(N, D)`` float32; every non-zero row has unit L2 norm, zero rows stay zero.

    Example:
        >>> import numpy as np
        >>> r = rootsift(np.array([[1, 3, 0]], np.uint8))
        >>> [round(float(x), 3) for x in r[0]]
        [0.5, 0.866, 0.0]
    """
    if descriptors.ndim != 2:
        raise ShapeError("rootsift input", descriptors.shape, "(N, D)")
    return _rootsift_rows(descriptors.astype(np.float32))


def _rootsift_rows(x: np.ndarray) -> np.ndarray:
    """RootSIFT of float32 rows, in place."""
    x /= x.sum(axis=1, keepdims=True) + _L1_EPS
    np.sqrt(x, out=x)
    return x


def intra_normalize(residuals: np.ndarray) -> np.ndarray:
    """L2-normalise each centre's residual sum (zero sums stay zero), then the whole vector.

    Args:
        residuals: ``(K, D)`` residual sums.

    Returns:
        The ``K * D`` float32 VLAD vector with unit norm (all zeros if the input is).

    Example:
        >>> import numpy as np
        >>> v = intra_normalize(np.array([[3.0, 4.0], [0.0, 0.0]]))
        >>> [round(float(x), 4) for x in v]
        [0.6, 0.8, 0.0, 0.0]
    """
    r = np.asarray(residuals, dtype=np.float64)
    norms = np.linalg.norm(r, axis=1, keepdims=True)
    r = np.divide(r, norms, out=np.zeros_like(r), where=norms > 0)
    v = r.ravel()
    total = np.linalg.norm(v)
    if total > 0:
        v = v / total
    return v.astype(np.float32)


def vlad_aggregate(
    x: np.ndarray, vocabulary: Vocabulary, assignments: np.ndarray | None = None, chunk: int = 16384
) -> np.ndarray:
    """VLAD of a set of local descriptors: hard assignment, residual sums, intra-normalisation.

    Args:
        x: ``(N, D)`` float32 local descriptors (RootSIFT for DenseVLAD).
        vocabulary: the centres.
        assignments: optional precomputed nearest-centre indices.
        chunk: rows processed at a time (keeps the work in cache).

    Returns:
        ``(K * D,)`` float32 unit-norm VLAD vector, centre-major.

    Example:
        >>> import numpy as np
        >>> voc = Vocabulary(np.eye(2, dtype=np.float32))
        >>> vlad_aggregate(np.array([[2.0, 0.0]], np.float32), voc).tolist()
        [1.0, 0.0, 0.0, 0.0]
    """
    if x.ndim != 2 or x.shape[1] != vocabulary.dim:
        raise ShapeError("descriptors to aggregate", x.shape, f"(N, {vocabulary.dim})")
    blocks = (np.ascontiguousarray(x[start : start + chunk], dtype=np.float32) for start in range(0, x.shape[0], chunk))
    starts = range(0, x.shape[0], chunk)
    return _vlad_of_blocks(
        ((block, None if assignments is None else assignments[start : start + chunk])
         for start, block in zip(starts, blocks)), vocabulary)


def _vlad_of_blocks(blocks: Iterator[tuple[np.ndarray, np.ndarray | None]], vocabulary: Vocabulary) -> np.ndarray:
    """Hard-assigned residual sums over ``(descriptors, assignments or None)`` blocks, intra-normalised."""
    k = vocabulary.num_centers
    sums = np.zeros((k, vocabulary.dim), dtype=np.float64)
    counts = np.zeros(k, dtype=np.int64)
    for block, assign in blocks:
        _accumulate(sums, counts, block, vocabulary.assign(block) if assign is None else assign)
    residuals = sums - counts[:, None] * vocabulary.centers.astype(np.float64)
    return intra_normalize(residuals)


def _accumulate(sums: np.ndarray, counts: np.ndarray, block: np.ndarray, assign: np.ndarray) -> None:
    order = np.argsort(assign, kind="stable")
    sorted_assign = assign[order]
    starts = np.flatnonzero(np.r_[True, sorted_assign[1:] != sorted_assign[:-1]])
    labels = sorted_assign[starts]
    sums[labels] += np.add.reduceat(block[order], starts, axis=0)
    counts[labels] += np.diff(np.r_[starts, len(sorted_assign)])


def rootsift_vlad_by_bin(descriptors_by_bin: np.ndarray, vocabulary: Vocabulary, chunk: int = 8192) -> np.ndarray:
    """RootSIFT + VLAD of bin-major ``(D, N)`` uint8 SIFT descriptors, chunk by chunk.

    Equal to ``vlad_aggregate(rootsift(descriptors_by_bin.T), vocabulary)``; this is the
    path :class:`~nightday.vlad.DenseVLAD` takes. One fast uint8 transpose (OpenCV), then
    RootSIFT, assignment and aggregation per cache-sized chunk, so no full ``(N, D)``
    float copy exists.

    Example:
        >>> import numpy as np
        >>> d = np.random.default_rng(0).integers(0, 255, (128, 100)).astype(np.uint8)
        >>> voc = Vocabulary.torii15()
        >>> bool(np.allclose(rootsift_vlad_by_bin(d, voc), vlad_aggregate(rootsift(d.T), voc), atol=1e-6))
        True
    """
    import cv2

    if descriptors_by_bin.ndim != 2 or descriptors_by_bin.shape[0] != vocabulary.dim:
        raise ShapeError("bin-major descriptors", descriptors_by_bin.shape, f"({vocabulary.dim}, N)")
    rows = cv2.transpose(np.ascontiguousarray(descriptors_by_bin))
    return _vlad_of_blocks(((_rootsift_rows(rows[start : start + chunk].astype(np.float32)), None)
                            for start in range(0, rows.shape[0], chunk)), vocabulary)


class VLADAggregator:
    """Callable holding a vocabulary: ``aggregator(local_descriptors) -> VLAD vector``.

    Example:
        >>> import numpy as np
        >>> agg = VLADAggregator(Vocabulary.torii15())
        >>> agg(np.ones((3, 128), np.float32)).shape
        (16384,)
    """

    def __init__(self, vocabulary: Vocabulary | None = None) -> None:
        self.vocabulary = vocabulary if vocabulary is not None else Vocabulary.torii15()

    @property
    def dim(self) -> int:
        """Output dimension ``K * D``.

        Example:
            >>> import numpy as np
            >>> from nightday.vlad import Vocabulary
            >>> VLADAggregator(Vocabulary(np.eye(3, 4, dtype=np.float32))).dim
            12
        """
        return self.vocabulary.num_centers * self.vocabulary.dim

    def __call__(self, x: np.ndarray) -> np.ndarray:
        return vlad_aggregate(x, self.vocabulary)
