"""DenseVLAD: the whole image -> vector pipeline, single images and parallel batches."""

from __future__ import annotations

import contextlib
import copy
import logging
import multiprocessing
import os
import warnings
from collections.abc import Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, ThreadPoolExecutor
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from nightday._checks import check_workers
from nightday._pool import bounded_map
from nightday._progress import progress_bar
from nightday.errors import ConfigError, NightdayError, ShapeError
from nightday.io import ImageLike, image_name, image_sequence, read_rgb, resize_max_side, rgb_to_gray_matlab
from nightday.vlad._dsift import BACKENDS, Backend, DenseSiftConfig, check_footprint, dense_sift, resolve_device
from nightday.vlad._pca import PCAWhitening
from nightday.vlad._vlad import rootsift_vlad_by_bin
from nightday.vlad._vocabulary import Vocabulary

__all__ = ["DenseVLADConfig", "DenseVLAD", "EncodeFailure"]

logger = logging.getLogger(__name__)

OnError = Literal["raise", "skip"]
Parallel = Literal["thread", "process"]
#: Images encoded together by the torch backend (same size, consecutive in the input).
TORCH_BATCH = 8


@dataclass(frozen=True)
class DenseVLADConfig:
    """Configuration of :class:`DenseVLAD`. The defaults are the reference pipeline.

    Args:
        sift: dense SIFT grid and thresholds (``vl_phow`` sizes 4, 6, 8, 10, step 2).
        max_side: images whose longer side exceeds this are shrunk (PIL bicubic)
            before gray conversion; ``None`` keeps the input size.
        backend: ``"torch"`` (default: the whole pipeline as torch operations, batched,
            on any device, the fastest here), ``"opencv"`` (VLFeat's algorithm with
            OpenCV/numpy) or ``"opencv-sift"`` (``cv2.SIFT.compute``, slow reference).
            ``"torch"`` and ``"opencv"`` both match VLFeat to +-1 in about 0.02 % of
            descriptor entries.

    Example:
        >>> import dataclasses
        >>> dataclasses.replace(DenseVLADConfig(), max_side=320).max_side
        320
    """

    sift: DenseSiftConfig = field(default_factory=DenseSiftConfig)
    max_side: int | None = 640
    backend: Backend = "torch"

    def __post_init__(self) -> None:
        if self.max_side is not None and self.max_side < 1:
            raise ConfigError(f"max_side must be positive or None, got {self.max_side}")
        if self.backend not in BACKENDS:
            raise ConfigError(f"unknown backend {self.backend!r}; use one of {', '.join(map(repr, BACKENDS))}")


@dataclass(frozen=True)
class EncodeFailure:
    """One item that :meth:`DenseVLAD.encode_many` skipped."""

    index: int
    name: str
    error: str


class DenseVLAD:
    """DenseVLAD image descriptor: dense RootSIFT, K=128 VLAD, optional PCA-whitening.

    Args:
        config: pipeline configuration (defaults: the VLFeat reference pipeline).
        vocabulary: the visual vocabulary (default: the shipped Torii K=128 one).
        pca: an optional fitted :class:`PCAWhitening`; without it vectors are
            ``K * 128``-D (16384 for the default vocabulary).
        device: torch device of the ``"torch"`` backend (``"cpu"``, ``"cuda"``,
            ``"cuda:1"``, ``"mps"``; default CPU). Inputs and outputs stay numpy.

    Example:
        >>> import numpy as np
        >>> encoder = DenseVLAD()
        >>> v = encoder.encode(np.random.default_rng(0).integers(0, 255, (64, 80, 3), dtype=np.uint8))
        >>> v.shape, round(float(np.linalg.norm(v)), 4)
        ((16384,), 1.0)
    """

    def __init__(
        self,
        config: DenseVLADConfig | None = None,
        vocabulary: Vocabulary | None = None,
        pca: PCAWhitening | None = None,
        device: str | None = None,
    ) -> None:
        self.config = config if config is not None else DenseVLADConfig()
        self.device = resolve_device(device)
        self.vocabulary = vocabulary if vocabulary is not None else Vocabulary.torii15()
        if self.vocabulary.dim != 128:
            from nightday.errors import VocabularyError

            raise VocabularyError(
                f"DenseVLAD needs a vocabulary of 128-D RootSIFT centres, got shape {self.vocabulary.centers.shape}"
            )
        self.pca = pca
        if pca is not None and pca.fitted and pca.input_dim != self.vlad_dim:
            from nightday.errors import PCAError

            raise PCAError(
                f"PCA was fitted for {pca.input_dim}-D vectors but this vocabulary gives {self.vlad_dim}-D VLADs"
            )

    @property
    def vlad_dim(self) -> int:
        """Dimension before PCA: ``K * 128``.

        Example:
            >>> DenseVLAD().vlad_dim  # 128 centres x 128-D RootSIFT
            16384
        """
        return self.vocabulary.num_centers * self.vocabulary.dim

    @property
    def dim(self) -> int:
        """Dimension of :meth:`encode`'s output.

        Example:
            >>> import numpy as np
            >>> from nightday.vlad import PCAWhitening
            >>> encoder = DenseVLAD()
            >>> encoder.dim  # no PCA: the VLAD itself
            16384
            >>> vlads = np.random.default_rng(0).standard_normal((9, 16384)).astype(np.float32)
            >>> encoder.pca = PCAWhitening(dim=4).fit(vlads)
            >>> encoder.dim
            4
        """
        return self.pca.output_dim if self.pca is not None and self.pca.fitted else self.vlad_dim

    def gray(self, image: ImageLike) -> np.ndarray:
        """The float32 [0, 1] gray image the dense SIFT sees (resize, MATLAB gray weights).

        A 2-D array is taken as gray already.

        Example:
            >>> import numpy as np
            >>> g = DenseVLAD(DenseVLADConfig(max_side=320)).gray(np.full((480, 640, 3), 255, np.uint8))
            >>> g.shape, g.dtype, float(g.max())
            ((240, 320), dtype('float32'), 1.0)
        """
        return self._gray_of(image)[0]

    def _gray_of(self, image: ImageLike) -> tuple[np.ndarray, tuple[int, int]]:
        """:meth:`gray` and the ``(H, W)`` of the image before the resize."""
        if isinstance(image, np.ndarray) and image.ndim == 2 and image.dtype == np.uint8:
            gray8, source = image, image.shape[:2]
            if self.config.max_side is not None and max(image.shape) > self.config.max_side:
                gray8 = resize_max_side(np.repeat(image[:, :, None], 3, axis=2), self.config.max_side)[:, :, 0]
        else:
            rgb = read_rgb(image)
            source = rgb.shape[:2]
            gray8 = rgb_to_gray_matlab(resize_max_side(rgb, self.config.max_side))
        return gray8.astype(np.float32) / np.float32(255.0), (int(source[0]), int(source[1]))

    def _checked_gray(self, image: ImageLike) -> np.ndarray:
        """:meth:`gray`, checked against the dense SIFT footprint; an error on an image the resize
        made too small (an extreme aspect ratio) says so, with the ``max_side`` to raise."""
        gray, (height, width) = self._gray_of(image)
        what, hint = "image", None
        if gray.shape != (height, width):
            what = f"image of {width}x{height} pixels resized by max_side={self.config.max_side}: the result"
            hint = "use a larger max_side (DenseVLADConfig(max_side=...), or None to keep the size), or crop the image"
        check_footprint(gray.shape[0], gray.shape[1], self.config.sift, what, hint)
        return gray

    def encode_raw(self, image: ImageLike) -> np.ndarray:
        """The intra-normalised VLAD vector before PCA (``vlad_dim``-D, unit L2).

        Example:
            >>> import numpy as np
            >>> image = np.random.default_rng(1).integers(0, 255, (48, 64, 3), dtype=np.uint8)
            >>> DenseVLAD().encode_raw(image).shape  # K x 128, before any PCA
            (16384,)
        """
        try:
            gray = self._checked_gray(image)
            if self.config.backend == "torch":
                return self.encode_gray_batch(gray[None])[0]
            features = dense_sift(gray, self.config.sift, self.config.backend)
        except NightdayError as exc:
            if isinstance(image, (str, os.PathLike)) and str(image) not in str(exc):
                raise _with_input_name(exc, image) from exc
            raise
        return rootsift_vlad_by_bin(features.descriptors_by_bin, self.vocabulary)

    def encode_gray_batch(self, grays: np.ndarray) -> np.ndarray:
        """Raw VLADs of a ``(B, H, W)`` float32 gray batch in [0, 1] (the ``"torch"`` backend's batched step).

        Example:
            >>> import numpy as np
            >>> DenseVLAD().encode_gray_batch(np.zeros((2, 40, 40), np.float32)).shape
            (2, 16384)
        """
        import torch

        from nightday.vlad._torch import dense_vlad_torch

        if not isinstance(grays, np.ndarray):
            shapes = {np.shape(g) for g in grays}
            if len(shapes) > 1:
                raise ShapeError("gray batch", sorted(shapes), "one (H, W) for all images",
                                 "a batch needs same-size images; encode_many groups images by size")
        centers, sq_norms = self._torch_vocabulary()
        with torch.no_grad():
            batch = torch.from_numpy(np.ascontiguousarray(grays, dtype=np.float32)).to(self.device)
            vlad = dense_vlad_torch(batch, centers, sq_norms, self.config.sift)
        return vlad.cpu().numpy()

    def _torch_vocabulary(self) -> tuple[Any, Any]:
        import torch

        cached = self.__dict__.get("_torch_voc")
        if cached is None or cached[0] is not self.vocabulary:
            tensors = (torch.from_numpy(self.vocabulary.centers).to(self.device),
                       torch.from_numpy(self.vocabulary._sq_norms).to(self.device))
            cached = (self.vocabulary, tensors)
            self.__dict__["_torch_voc"] = cached
        return cached[1]

    def encode(self, image: ImageLike) -> np.ndarray:
        """Encode one image.

        Args:
            image: a path, a PIL image, an RGB ``(H, W, 3)`` or gray ``(H, W)`` uint8 array.

        Returns:
            The L2-normalised float32 vector (``vlad_dim`` before PCA, the PCA
            dimension after).

        Raises:
            ImageReadError: the image cannot be read.
            ImageTooSmallError: the image is smaller than one descriptor footprint.

        Example:
            >>> import numpy as np
            >>> image = np.random.default_rng(1).integers(0, 255, (60, 90, 3), dtype=np.uint8)
            >>> encoder = DenseVLAD()
            >>> v = encoder.encode(image)
            >>> v.shape == (encoder.dim,), bool(np.allclose(v, encoder.encode(image)))
            (True, True)
        """
        vector = self.encode_raw(image)
        if self.pca is not None and self.pca.fitted:
            return self.pca.transform(vector)
        return vector

    def encode_many(
        self,
        images: Sequence[ImageLike],
        workers: int | None = None,
        progress: bool | None = None,
        on_error: OnError = "raise",
        failures: list[EncodeFailure] | None = None,
        raw: bool = False,
        parallel: Parallel = "thread",
        **deprecated: Any,
    ) -> np.ndarray:
        """Encode many images, in input order.

        With the ``"torch"`` backend, ``workers`` threads decode the images while
        consecutive images of the same size are encoded as one batch (up to
        ``TORCH_BATCH``) with torch's own threads (or on the GPU): sort the inputs by size
        when sizes are mixed. The other backends encode one image per worker.

        Args:
            images: paths, PIL images or arrays.
            workers: decoding threads (torch backend) or encoding workers (default: all
                cores; 1 runs in this thread).
            progress: show a progress bar (default: only on a terminal).
            on_error: ``"raise"`` stops at the first bad image; ``"skip"`` logs it,
                fills its row with NaN and goes on.
            failures: if given, skipped items are appended to it.
            raw: return the pre-PCA VLAD vectors even if a PCA is set.
            parallel: for the OpenCV backends, ``"thread"`` (default: OpenCV, BLAS and
                numpy release the GIL) or ``"process"`` (spawned processes, one BLAS thread
                each; needs the ``if __name__ == "__main__":`` idiom in scripts). Before
                0.2.0 this argument was called ``backend`` (still accepted, deprecated).

        Returns:
            ``(N, dim)`` float32 array; PCA, if set, is applied once to the whole matrix.

        Raises:
            NightdayError: the first failure, when ``on_error="raise"``.

        Example:
            >>> import numpy as np
            >>> imgs = [np.zeros((40, 40), np.uint8), np.zeros((10, 10), np.uint8)]
            >>> skipped = []
            >>> out = DenseVLAD().encode_many(imgs, workers=1, on_error="skip", failures=skipped)
            >>> out.shape, [f.index for f in skipped]
            ((2, 16384), [1])
        """
        parallel = _parallel_argument(parallel, deprecated)
        if on_error not in ("raise", "skip"):
            raise ConfigError(f"on_error must be 'raise' or 'skip', got {on_error!r}")
        n = len(image_sequence(images))
        result = np.full((n, self.vlad_dim), np.nan, dtype=np.float32)
        skipped: list[EncodeFailure] = []
        for index, vector, error in self._iter_encoded(images, workers, progress, on_error, parallel):
            if error is not None:
                failure = EncodeFailure(index, image_name(images[index], index=index), error)
                logger.warning("skipped image %d (%s): %s", index, failure.name, error)
                skipped.append(failure)
                continue
            assert vector is not None
            result[index] = vector
        if failures is not None:
            failures.extend(skipped)
        if skipped:
            logger.warning("%d of %d images could not be encoded", len(skipped), n)
        if raw or self.pca is None or not self.pca.fitted:
            return result
        ok = np.isfinite(result).all(axis=1)
        projected = np.full((n, self.dim), np.nan, dtype=np.float32)
        if ok.any():
            projected[ok] = self.pca.transform(result[ok])
        return projected

    def iter_encode(
        self,
        images: Sequence[ImageLike],
        workers: int | None = None,
        progress: bool | None = None,
        on_error: OnError = "raise",
        parallel: Parallel = "thread",
    ) -> Iterator[tuple[int, np.ndarray | None, str | None]]:
        """Yield ``(index, raw_vlad_or_None, error_or_None)`` as images finish, in input order.

        The building block of resumable jobs: write each vector as it arrives.

        Example:
            >>> import numpy as np
            >>> [(i, v.shape, e) for i, v, e in DenseVLAD().iter_encode([np.zeros((40, 40), np.uint8)], workers=1)]
            [(0, (16384,), None)]
        """
        yield from self._iter_encoded(image_sequence(images), workers, progress, on_error, parallel)

    def _iter_encoded(
        self, images: Sequence[ImageLike], workers: int | None, progress: bool | None, on_error: OnError,
        parallel: Parallel = "thread",
    ) -> Iterator[tuple[int, np.ndarray | None, str | None]]:
        if parallel not in ("thread", "process"):
            raise ConfigError(f"parallel must be 'thread' or 'process', got {parallel!r}")
        asked = check_workers(workers)  # 0 or -1 used to be taken as 1 without a word
        n = len(images)
        workers = min((os.cpu_count() or 1) if asked is None else asked, n or 1)  # both >= 1
        bar = progress_bar(n, "DenseVLAD", "img", progress)
        try:
            if self.config.backend == "torch":
                for item in self._iter_torch_batches(images, workers, on_error):
                    yield item
                    bar.update(1)
                return
            if workers == 1:
                for index, image in enumerate(images):
                    yield _encode_one(self, index, image, on_error)
                    bar.update(1)
                return
            if parallel == "thread":
                with ThreadPoolExecutor(max_workers=workers) as threads:
                    jobs = bounded_map(threads, _encode_one, ((self, i, im, on_error) for i, im in enumerate(images)),
                                       window=4 * workers)
                    for item in jobs:  # re-raises the first failure's own exception
                        yield item
                        bar.update(1)
                return
            with _single_threaded_env(), ProcessPoolExecutor(
                max_workers=workers, mp_context=multiprocessing.get_context("spawn"),
                initializer=_worker_init, initargs=(self,),
            ) as pool:
                for index, vector, error in bounded_map(pool, _encode_in_worker, enumerate(images),
                                                        window=4 * workers):
                    if error is not None and on_error == "raise":
                        raise error  # the worker's own error type (NightdayError pickles as itself)
                    yield index, vector, None if error is None else str(error)
                    bar.update(1)
        finally:
            bar.close()

    def _iter_torch_batches(
        self, images: Sequence[ImageLike], workers: int, on_error: OnError
    ) -> Iterator[tuple[int, np.ndarray | None, str | None]]:
        """Decode on threads, encode runs of same-size images as batches, yield in input order."""
        pending: list[tuple[int, np.ndarray]] = []

        def flush() -> Iterator[tuple[int, np.ndarray | None, str | None]]:
            batch = np.stack([gray for _, gray in pending])
            vectors = self.encode_gray_batch(batch)
            for (index, _), vector in zip(pending, vectors):
                yield index, vector, None
            pending.clear()

        with ThreadPoolExecutor(max_workers=workers) as threads:
            decoded = bounded_map(threads, _decode_checked, ((self, i, im, on_error) for i, im in enumerate(images)),
                                  window=max(TORCH_BATCH, 2 * workers))
            for index, gray, error in decoded:
                if pending and (gray is None or gray.shape != pending[0][1].shape or len(pending) == TORCH_BATCH):
                    yield from flush()
                if gray is None:
                    yield index, None, error
                else:
                    pending.append((index, gray))
            if pending:
                yield from flush()

    def cache_key(self) -> str:
        """A short hash of everything that decides :meth:`encode_raw`'s output (config and vocabulary).

        Resumable jobs keep vectors under it, so a run with another ``max_side``, backend or
        vocabulary never reuses them.

        Example:
            >>> DenseVLAD().cache_key() != DenseVLAD(DenseVLADConfig(max_side=320)).cache_key()
            True
        """
        import dataclasses

        return f"densevlad-{self._digest(dataclasses.asdict(self.config))}"

    def _digest(self, fields: dict[str, Any]) -> str:
        """A short hash of ``fields`` (JSON) and the vocabulary: :meth:`cache_key`'s and :meth:`describe`'s."""
        import hashlib
        import json

        digest = hashlib.sha1(json.dumps(fields, sort_keys=True).encode())
        digest.update(self.vocabulary.centers.tobytes())
        return digest.hexdigest()[:12]

    def describe(self) -> dict[str, Any]:
        """What makes two encoders' raw vectors comparable, for an index to record: ``max_side``,
        the backend (for information), and ``key``, a short hash of the dense SIFT grid,
        ``max_side`` and the vocabulary. The backend is not in the key: ``"torch"`` and
        ``"opencv"`` agree with VLFeat to its rounding, so references of one and queries of
        the other are fine. The PCA-whitening is recorded apart, as ``pca``: a short hash of the
        fitted projection, or None without one (a refit of the same dimension on other
        references gives other vectors of the same length, which only this tells apart).

        Example:
            >>> DenseVLAD().describe()["key"] == DenseVLAD(DenseVLADConfig(backend="opencv")).describe()["key"]
            True
            >>> DenseVLAD().describe()["key"] == DenseVLAD(DenseVLADConfig(max_side=320)).describe()["key"]
            False
        """
        import dataclasses

        grid = {"sift": dataclasses.asdict(self.config.sift), "max_side": self.config.max_side}
        pca = self.pca._fingerprint() if self.pca is not None and self.pca.fitted else None
        return {"type": "DenseVLAD", "max_side": self.config.max_side, "backend": self.config.backend,
                "key": self._digest(grid), "pca": pca}

    @property
    def needs_reference_fit(self) -> bool:
        """Whether :meth:`fit_references` has work to do: no fitted PCA-whitening yet.

        Example:
            >>> DenseVLAD().needs_reference_fit  # no PCA yet: Localizer.build fits it on the references
            True
        """
        return self.pca is None or not self.pca.fitted

    def fit_references(self, raw_vectors: np.ndarray, dim: int) -> np.ndarray:
        """Fit PCA-whitening on the references' raw VLADs and return them projected (the Localizer's hook).

        Example:
            >>> import numpy as np
            >>> raw = np.random.default_rng(0).standard_normal((12, 16384)).astype(np.float32)
            >>> encoder = DenseVLAD()
            >>> encoder.fit_references(raw, dim=8).shape, encoder.dim  # dim is capped at N - 1
            ((12, 8), 8)
        """
        self.fit_pca(raw_vectors, dim=dim)
        return self.project(raw_vectors)

    def project(self, raw_vectors: np.ndarray) -> np.ndarray:
        """Raw VLADs -> this encoder's output (PCA-whitened if a PCA is fitted).

        Example:
            >>> import numpy as np
            >>> DenseVLAD().project(np.ones((1, 16384), np.float32)).shape  # no PCA fitted: unchanged
            (1, 16384)
        """
        if self.pca is None or not self.pca.fitted:
            return raw_vectors
        return self.pca.transform(raw_vectors)

    def fit_pca(self, images_or_vectors: Sequence[ImageLike] | np.ndarray, dim: int = 4096,
                center: bool = False, **encode_kwargs: object) -> PCAWhitening:
        """Fit PCA-whitening on reference images (or their raw VLAD vectors) and use it.

        Args:
            images_or_vectors: images, or an ``(N, vlad_dim)`` array of raw VLADs.
            dim: output dimension (capped at N - 1).
            center: subtract the mean at projection time (247code does not).
            **encode_kwargs: passed to :meth:`encode_many` when images are given.

        Returns:
            The fitted :class:`PCAWhitening`, also stored as ``self.pca``. With the
            ``"torch"`` backend on a GPU (``device="cuda"``), the fit runs there too
            (:meth:`PCAWhitening.fit`'s ``device``); on the CPU it is numpy's.

        Example:
            >>> import numpy as np
            >>> rng = np.random.default_rng(2)
            >>> encoder = DenseVLAD()
            >>> raw = np.stack([encoder.encode_raw(rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)) for _ in range(4)])
            >>> encoder.fit_pca(raw, dim=2).dim, encoder.project(raw).shape, encoder.dim
            (2, (4, 2), 2)
        """
        if isinstance(images_or_vectors, np.ndarray) and images_or_vectors.ndim == 2:
            vectors = images_or_vectors
            if vectors.shape[1] != self.vlad_dim:
                raise ShapeError("fit_pca vectors", vectors.shape, f"(N, {self.vlad_dim})",
                                 "pass raw VLADs (encode_many(..., raw=True)), not PCA-projected ones, or the images")
        else:
            vectors = self.encode_many(images_or_vectors, raw=True, **encode_kwargs)  # type: ignore[arg-type]
        vectors = vectors[np.isfinite(vectors).all(axis=1)]
        on_gpu = self.config.backend == "torch" and self.device != "cpu"
        self.pca = PCAWhitening(dim=dim, center=center).fit(vectors, device=self.device if on_gpu else None)
        return self.pca

    def __repr__(self) -> str:
        return f"DenseVLAD(vocabulary={self.vocabulary!r}, pca={self.pca!r}, config={self.config!r})"


def _with_input_name(exc: NightdayError, image: ImageLike) -> NightdayError:
    """The same error (same type, attributes kept) with the input's name in front of its message."""
    renamed = copy.copy(exc)
    renamed.args = (f"{image}: {exc}",)
    return renamed


def _parallel_argument(parallel: Parallel, deprecated: dict[str, Any]) -> Parallel:
    """``encode_many(backend=...)`` (before 0.2.0) is ``parallel=...`` now."""
    if "backend" in deprecated:
        warnings.warn("encode_many(backend=...) is deprecated and will be removed in nightday 0.3.0; use parallel=...",
                      DeprecationWarning, stacklevel=3)
        parallel = deprecated.pop("backend")
    if deprecated:
        raise TypeError(f"encode_many() got unexpected keyword arguments {sorted(deprecated)}")
    return parallel


def _decode_checked(
    encoder: DenseVLAD, index: int, image: ImageLike, on_error: OnError
) -> tuple[int, np.ndarray | None, str | None]:
    """Gray image of one input, checked against the dense SIFT footprint; errors named by the input."""
    try:
        return index, encoder._checked_gray(image), None
    except NightdayError as exc:
        if isinstance(image, (str, os.PathLike)) and str(image) not in str(exc):
            exc = _with_input_name(exc, image)
        if on_error == "raise":
            raise exc from None
        return index, None, str(exc)
    except Exception as exc:  # noqa: BLE001 - with on_error="skip" one bad item never ends the batch
        if on_error == "raise":
            raise
        return index, None, f"{image_name(image, index=index)}: {type(exc).__name__}: {exc}"


def _encode_one(
    encoder: DenseVLAD, index: int, image: ImageLike, on_error: OnError
) -> tuple[int, np.ndarray | None, str | None]:
    try:
        return index, encoder.encode_raw(image), None
    except NightdayError as exc:
        if on_error == "raise":
            raise
        return index, None, str(exc)
    except Exception as exc:  # noqa: BLE001 - with on_error="skip" one bad item never ends the batch
        if on_error == "raise":
            raise
        return index, None, f"{image_name(image, index=index)}: {type(exc).__name__}: {exc}"


_WORKER_ENCODER: DenseVLAD | None = None


def _worker_init(encoder: DenseVLAD) -> None:
    global _WORKER_ENCODER
    import threading

    import cv2

    cv2.setNumThreads(1)
    _WORKER_ENCODER = encoder
    threading.Thread(target=_exit_with_parent, args=(os.getppid(),), daemon=True).start()


def _exit_with_parent(parent: int) -> None:
    """A worker whose parent died (killed, not shut down) is re-parented: it exits then."""
    import time

    while os.getppid() == parent:
        time.sleep(0.5)
    os._exit(1)


def _encode_in_worker(index: int, image: ImageLike) -> tuple[int, np.ndarray | None, NightdayError | None]:
    assert _WORKER_ENCODER is not None
    try:
        return index, _WORKER_ENCODER.encode_raw(image), None
    except NightdayError as exc:
        return index, None, exc
    except Exception as exc:  # noqa: BLE001 - report, never lose the rest of the batch
        return index, None, NightdayError(f"{image_name(image, index=index)}: {type(exc).__name__}: {exc}")


@contextlib.contextmanager
def _single_threaded_env() -> Iterator[None]:
    """Workers inherit one BLAS/OpenMP thread each: parallelism comes from processes."""
    names = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS")
    saved = {k: os.environ.get(k) for k in names}
    os.environ.update({k: "1" for k in names})
    try:
        yield
    finally:
        for key, value in saved.items():
            if value is None:
                os.environ.pop(key, None)
            else:
                os.environ[key] = value
