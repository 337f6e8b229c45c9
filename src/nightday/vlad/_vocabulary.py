"""Visual vocabularies: the shipped Torii et al. K=128 RootSIFT centres, faiss k-means."""

from __future__ import annotations

import logging
import os
from importlib import resources
from pathlib import Path

import numpy as np

from nightday.errors import ShapeError, VocabularyError

__all__ = ["Vocabulary", "TORII15_FILENAME"]

logger = logging.getLogger(__name__)

TORII15_FILENAME = "torii15_dnscnt_RDSIFT_K128_centers.npy"


class Vocabulary:
    """A set of K cluster centres in descriptor space, with exact hard assignment.

    Assignment is the nearest centre by squared L2 computed as
    ``||c||^2 - 2 x.c`` in float32 (the ``||x||^2`` term does not change the
    argmin), which is how the DenseVLAD reference assigns; in particular an all-zero
    descriptor goes to the centre of smallest float32 squared norm.

    Args:
        centers: ``(K, D)`` float array.
        name: a label kept for logging and saved files.

    Raises:
        VocabularyError: ``centers`` is not a finite 2-D array with K >= 1.

    Example:
        >>> voc = Vocabulary.torii15()
        >>> voc.centers.shape
        (128, 128)
        >>> import numpy as np
        >>> voc.assign(voc.centers[[5, 7]]).tolist()
        [5, 7]
    """

    def __init__(self, centers: np.ndarray, name: str = "custom") -> None:
        centers = np.asarray(centers)
        if centers.ndim != 2 or centers.shape[0] < 1 or centers.shape[1] < 1:
            raise VocabularyError(
                f"vocabulary {name!r}: centres must be a (K, D) array, got shape {centers.shape}"
            )
        if not np.isfinite(centers).all():
            raise VocabularyError(f"vocabulary {name!r}: centres contain NaN or inf")
        self.centers = np.ascontiguousarray(centers, dtype=np.float32)
        self.name = name
        # Summed like numpy (pairwise), as the reference did: this decides ties such as
        # where all-zero descriptors (low contrast) go.
        self._sq_norms = np.square(self.centers).sum(axis=1)
        self._centers_t = np.ascontiguousarray(self.centers.T)

    @property
    def num_centers(self) -> int:
        """K, the number of centres.

        Example:
            >>> Vocabulary.torii15().num_centers
            128
        """
        return int(self.centers.shape[0])

    @property
    def dim(self) -> int:
        """D, the descriptor dimension.

        Example:
            >>> import numpy as np
            >>> Vocabulary(np.zeros((2, 5), np.float32)).dim
            5
        """
        return int(self.centers.shape[1])

    @classmethod
    def torii15(cls) -> Vocabulary:
        """The DenseVLAD vocabulary of Torii et al. (CVPR 2015) shipped with nightday.

        128 L2-normalised centres in 128-D RootSIFT space, from the authors'
        ``dnscnt_RDSIFT_K128.mat`` (247code, MIT-style licence, Copyright (c) 2015
        Akihiko Torii; see ``NOTICE`` beside the file).

        Example:
            >>> Vocabulary.torii15()
            Vocabulary(name='torii15', num_centers=128, dim=128)
        """
        ref = resources.files("nightday.vlad").joinpath("data").joinpath(TORII15_FILENAME)
        with resources.as_file(ref) as path:
            return cls(np.load(path), name="torii15")

    @classmethod
    def fit(
        cls,
        descriptors: np.ndarray,
        num_centers: int = 128,
        *,
        niter: int = 25,
        max_samples: int | None = 1_000_000,
        normalize: bool = True,
        seed: int = 0,
    ) -> Vocabulary:
        """Train a vocabulary with faiss k-means on (sampled) descriptors.

        Args:
            descriptors: ``(N, D)`` descriptors (e.g. RootSIFT of many images).
            num_centers: K.
            niter: k-means iterations.
            max_samples: subsample at most this many rows (``None``: all).
            normalize: L2-normalise the centres, like Torii's vocabulary.
            seed: random seed for sampling and k-means initialisation.

        Returns:
            The trained :class:`Vocabulary`.

        Raises:
            VocabularyError: fewer descriptors (or ``max_samples``) than centres.

        Example:
            >>> import numpy as np
            >>> x = np.random.default_rng(0).random((500, 8), dtype=np.float32)
            >>> Vocabulary.fit(x, 4, niter=5).centers.shape
            (4, 8)
        """
        import faiss

        x = np.ascontiguousarray(descriptors, dtype=np.float32)
        if x.ndim != 2:
            raise ShapeError("Vocabulary.fit descriptors", x.shape, "(N, D)")
        if x.shape[0] < num_centers:
            raise VocabularyError(
                f"cannot fit {num_centers} centres on {x.shape[0]} descriptors; give more descriptors"
            )
        if max_samples is not None and max_samples < num_centers:
            raise VocabularyError(f"max_samples={max_samples} keeps fewer descriptors than the {num_centers} centres; "
                                  "raise it (or pass None to use all)")
        rng = np.random.default_rng(seed)
        if max_samples is not None and x.shape[0] > max_samples:
            x = x[np.sort(rng.choice(x.shape[0], max_samples, replace=False))]
        kmeans = faiss.Kmeans(x.shape[1], num_centers, niter=niter, seed=seed, verbose=False,
                              max_points_per_centroid=max(1, x.shape[0] // num_centers + 1))
        kmeans.train(x)
        assert kmeans.centroids is not None
        centers = kmeans.centroids.copy()
        if normalize:
            norms = np.linalg.norm(centers, axis=1, keepdims=True)
            centers = centers / np.maximum(norms, 1e-12)
        logger.info("fitted a %d-centre vocabulary on %d descriptors", num_centers, x.shape[0])
        return cls(centers, name=f"kmeans{num_centers}")

    def assign(self, x: np.ndarray) -> np.ndarray:
        """Index of the nearest centre (squared L2) of each row of ``x``.

        Args:
            x: ``(N, D)`` float32 descriptors.

        Returns:
            ``(N,)`` int64 indices.

        Raises:
            ShapeError: ``x`` has another dimension than the vocabulary.

        Example:
            >>> import numpy as np
            >>> vocabulary = Vocabulary.torii15()
            >>> vocabulary.assign(vocabulary.centers[[5, 7]]).tolist()  # each centre is its own nearest
            [5, 7]
        """
        if x.ndim != 2 or x.shape[1] != self.dim:
            raise ShapeError("descriptors to assign", x.shape, f"(N, {self.dim})",
                             f"vocabulary {self.name!r} has {self.dim}-D centres")
        scores = x @ self._centers_t
        scores *= np.float32(-2.0)
        scores += self._sq_norms
        return scores.argmin(axis=1)

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Save the centres as a ``.npy`` file (``(K, D)`` float32).

        Example:
            >>> import tempfile
            >>> path = Vocabulary.torii15().save(tempfile.mkdtemp() + "/vocabulary.npy")
            >>> Vocabulary.load(path, expected_shape=(128, 128)).centers.shape
            (128, 128)
        """
        path = Path(path)
        from nightday.io import atomic_write

        with atomic_write(path) as handle:
            np.save(handle, self.centers)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str], expected_shape: tuple[int, int] | None = None) -> Vocabulary:
        """Load centres saved by :meth:`save` (or any ``(K, D)`` ``.npy`` file).

        Raises:
            VocabularyError: missing file, unreadable, or of the wrong shape.

        Example:
            >>> import numpy as np, tempfile
            >>> path = tempfile.mkdtemp() + "/route.npy"
            >>> np.save(path, np.eye(4, 128, dtype=np.float32))
            >>> Vocabulary.load(path)
            Vocabulary(name='route', num_centers=4, dim=128)
        """
        path = Path(path)
        if not path.is_file():
            raise VocabularyError(f"{path}: no such vocabulary file")
        try:
            centers = np.load(path, allow_pickle=False)
        except (OSError, ValueError) as exc:
            raise VocabularyError(f"{path}: not a .npy array file ({exc})") from exc
        if expected_shape is not None and tuple(centers.shape) != tuple(expected_shape):
            raise VocabularyError(f"{path}: expected a vocabulary of shape {expected_shape}, got {centers.shape}")
        return cls(centers, name=path.stem)

    def __repr__(self) -> str:
        return f"Vocabulary(name={self.name!r}, num_centers={self.num_centers}, dim={self.dim})"
