"""Localizer: (translate) -> encode -> search -> pose of the best reference, with dual evaluation."""

from __future__ import annotations

import hashlib
import json
import logging
import os
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, Literal, Protocol, runtime_checkable

import numpy as np

from nightday._cache import cache_keys, encode_cached, vector_cache
from nightday._checks import check_workers, whole_number
from nightday._preprocess import Denoise, check_clip_highlights, check_denoise, pre_step
from nightday.errors import (
    ConfigError,
    DatasetError,
    ImageReadError,
    ImageTooSmallError,
    NightdayError,
    ShapeError,
)
from nightday.io import ImageLike, image_name, image_sequence, read_rgb, resize_max_side
from nightday.retrieve._bank import QueryBank
from nightday.retrieve._index import IndexKind, ReferenceIndex, check_k
from nightday.retrieve._pose import Pose

__all__ = ["Localizer", "LocalizationResult", "ImageEncoder", "AdaptsToReferences", "Translates",
           "equalize_histogram", "CSLS_CANDIDATES"]

logger = logging.getLogger(__name__)

Equalize = Literal["none", "night", "day", "both"]

#: References per query (each view's nearest) that ``Localizer.localize(csls_k=...)`` re-ranks.
CSLS_CANDIDATES = 100

@runtime_checkable
class ImageEncoder(Protocol):
    """What a Localizer needs from an image descriptor (DenseVLAD, NetVLAD wrappers, ...).

    Example:
        >>> from nightday.vlad import DenseVLAD
        >>> isinstance(DenseVLAD(), ImageEncoder)
        True
    """

    def encode(self, image: ImageLike) -> np.ndarray:
        """One image (a path, a PIL image or an ``(H, W, 3)`` uint8 RGB array) -> its ``(D,)`` float
        descriptor. References and queries are compared by squared L2 distance, so give unit-length
        vectors: the kapture pairsfile's score ``1 - d / 2`` is then their cosine."""
        ...

    def encode_many(self, images: Sequence[ImageLike], workers: int | None = None,
                    progress: bool | None = None) -> np.ndarray:
        """The ``(N, D)`` descriptors of ``images``, in input order, as :meth:`encode` would give them.

        ``workers`` and ``progress`` are the Localizer's own settings, passed through; an encoder
        that cannot use them may ignore them. An image that cannot be read should raise
        :class:`~nightday.errors.ImageReadError` naming it."""
        ...


@runtime_checkable
class Translates(Protocol):
    """What a Localizer needs from a night-to-day translator (:class:`~nightday.translate.Translator` is one).

    Example:
        >>> import numpy as np
        >>> class Identity:
        ...     def translate(self, image): return image
        ...     def translate_with_flip(self, image): return image, image[:, ::-1]
        >>> isinstance(Identity(), Translates)
        True
    """

    def translate(self, image: ImageLike) -> np.ndarray:
        """One night image -> its day-looking ``(H, W, 3)`` uint8 RGB array, which the Localizer encodes
        in place of the query (any pre-step, such as denoising, is the translator's own)."""
        ...

    def translate_with_flip(self, image: ImageLike) -> tuple[np.ndarray, np.ndarray]:
        """The translations of the image and of its left-right mirror, for dual evaluation: the mirror's
        is returned as translated (still mirrored), not flipped back."""
        ...


@runtime_checkable
class AdaptsToReferences(ImageEncoder, Protocol):
    """An encoder whose output is fitted to the references once they are encoded.

    DenseVLAD is one: its raw VLADs are PCA-whitened with a PCA fitted on the references.
    The Localizer asks for raw vectors (``encode_many(..., raw=True, on_error="skip")``,
    ``iter_encode`` for resumable builds), calls :meth:`fit_references` when
    :attr:`needs_reference_fit`, and :meth:`project` otherwise.

    Example:
        >>> from nightday.vlad import DenseVLAD
        >>> isinstance(DenseVLAD(), AdaptsToReferences)
        True
    """

    @property
    def needs_reference_fit(self) -> bool:
        """Whether :meth:`fit_references` still has to be called (DenseVLAD: no fitted PCA yet)."""
        ...

    def fit_references(self, raw_vectors: np.ndarray, dim: int) -> np.ndarray:
        """Fit the encoder's output stage on the references' ``(N, raw_dim)`` raw vectors, to ``dim``
        dimensions, and return them projected, ``(N, dim)``; later queries go through :meth:`project`."""
        ...

    def project(self, raw_vectors: np.ndarray) -> np.ndarray:
        """Raw ``(N, raw_dim)`` vectors -> the encoder's output, ``(N, D)`` (unchanged when nothing is
        fitted)."""
        ...


class _UnreadableQuery(os.PathLike[str]):
    """Stands for the views of a query that could not be read or prepared.

    Reading it as a path raises the original error, so an encoder with
    ``on_error="skip"`` skips it under that error's message and the other queries go on.
    """

    def __init__(self, error: NightdayError, name: str) -> None:
        self.error, self.name = error, name

    def __fspath__(self) -> str:
        raise self.error

    def __str__(self) -> str:
        return self.name


class _QueryViews(Sequence[np.ndarray]):
    """The views (query, flipped query) of every query, made when first read, in order."""

    def __init__(self, localizer: Localizer, queries: Sequence[ImageLike], dual: bool) -> None:
        self.localizer, self.queries, self.dual = localizer, queries, dual
        self.views = 2 if dual else 1
        self._last: tuple[int, list[np.ndarray]] | None = None

    def __len__(self) -> int:
        return len(self.queries) * self.views

    def __getitem__(self, j: Any) -> Any:
        if isinstance(j, slice):
            return [self[i] for i in range(*j.indices(len(self)))]
        q = int(j) // self.views
        if self._last is None or self._last[0] != q:
            self._last = (q, self.localizer._views_or_unreadable(self.queries[q], self.dual, q))
        return self._last[1][int(j) % self.views]


def equalize_histogram(rgb: np.ndarray) -> np.ndarray:
    """Histogram-equalise the luma (YCrCb Y) of an RGB uint8 image, keeping its colours.

    Example:
        >>> import numpy as np
        >>> img = np.tile(np.arange(50, 60, dtype=np.uint8)[None, :, None], (4, 1, 3))
        >>> int(equalize_histogram(img).max()) > 200
        True
    """
    import cv2

    ycc = cv2.cvtColor(rgb, cv2.COLOR_RGB2YCrCb)
    ycc[:, :, 0] = cv2.equalizeHist(np.ascontiguousarray(ycc[:, :, 0]))
    return cv2.cvtColor(ycc, cv2.COLOR_YCrCb2RGB)


def _some(names: Sequence[str], shown: int = 5) -> str:
    """The first few names, for a warning about many."""
    return ", ".join(names[:shown]) + (", ..." if len(names) > shown else "")


@dataclass
class LocalizationResult:
    """One localized query.

    Attributes:
        query: the query's name.
        references: the ranked reference names, best first.
        distances: their squared L2 distances (with ``localize(csls_k=...)``, the CSLS
            distances they are ranked by).
        pose: the pose of the best reference (``None`` if the index has no poses).
        from_flipped: per rank, whether the distance came from the flipped query (dual evaluation).
        pose_reference: the reference whose pose the query took (``None``: no pose).
        error: why a query without references could not be read or encoded (``None``
            when it was, or when its encoder returned a non-finite vector without a reason).

    Example:
        >>> import numpy as np
        >>> r = LocalizationResult("q.jpg", ["db1.jpg"], np.array([0.5], np.float32), None, [False])
        >>> r.references[0]
        'db1.jpg'
    """

    query: str
    references: list[str]
    distances: np.ndarray
    pose: Pose | None
    from_flipped: list[bool] = field(default_factory=list)
    pose_reference: str | None = None
    error: str | None = None


class Localizer:
    """Retrieval-based localization of (night) queries against a reference set with poses.

    Args:
        encoder: image descriptor with ``encode`` / ``encode_many`` (default: a
            :class:`~nightday.vlad.DenseVLAD`). A DenseVLAD without PCA gets a
            PCA-whitening fitted on the references in :meth:`build` (``pca_dim``) when they
            outnumber ``pca_dim``; fewer keep their raw vectors (a warning says so).
        translator: optional :class:`~nightday.translate.Translator` applied to queries.
        equalize: histogram equalisation of ``"night"`` queries, ``"day"`` references,
            ``"both"`` or ``"none"`` (the paper's Table 1 rows).
        denoise: classical denoising of the queries (after equalisation, before
            translation): ``"nlm"``, ``"gaussian"`` or ``"none"``; see :func:`denoise`.
        denoise_strength: the denoiser's ``h`` or sigma (default
            :data:`DENOISE_DEFAULT_STRENGTH`).
        clip_highlights: after denoising, query values above this level are clipped to it
            (:func:`clip_highlights`; ``None``: off). A translator's own pre-step comes after.
        pose_fallthrough: when the best reference has no pose, take the pose of the best
            ranked one (within ``k``) that has one (default); ``False``: no pose then.
        pca_dim: PCA-whitening dimension (4096 in the paper; ``None``: no PCA). It is fitted
            only on more references than ``pca_dim``: a whitening fitted on fewer
            (capped at N - 1 dimensions) lowered Gardens Point Recall@1 from 0.50 to 0.30
            with 100 references (docs/scaling.md).
        index_kind: ``"flat"`` (exact) or an approximate faiss index (``"ivf"``,
            ``"hnsw"``, ``"factory"``).
        index_factory: the faiss factory string of ``index_kind="factory"`` (e.g.
            ``"OPQ64_256,IVF1024,PQ64"``); see :class:`ReferenceIndex`.
        index_rerank: re-rank an approximate index's first N candidates exactly (0: off).
        workers, progress: passed to ``encode_many``.

    Example:
        >>> import numpy as np
        >>> rng = np.random.default_rng(0)
        >>> refs = [rng.integers(0, 255, (48, 64, 3), dtype=np.uint8) for _ in range(3)]
        >>> loc = Localizer(pca_dim=None, progress=False)  # add translator=Translator.pretrained(...) at night
        >>> _ = loc.build(refs, {"r1": Pose((1, 0, 0, 0), (1, 2, 3))}, names=["r0", "r1", "r2"])
        >>> found = loc.localize([refs[1]], k=1, dual=False)[0]
        >>> found.references, found.pose == Pose((1, 0, 0, 0), (1, 2, 3))
        (['r1'], True)
    """

    def __init__(self, encoder: ImageEncoder | None = None, translator: Translates | None = None,
                 equalize: Equalize = "none",
                 pca_dim: int | None = 4096, index_kind: IndexKind = "flat", workers: int | None = None,
                 progress: bool | None = None, denoise: Denoise = "none", denoise_strength: float | None = None,
                 pose_fallthrough: bool = True, index_factory: str | None = None, index_rerank: int = 0,
                 clip_highlights: int | None = None) -> None:
        if equalize not in ("none", "night", "day", "both"):
            raise ConfigError(f"equalize must be 'none', 'night', 'day' or 'both', got {equalize!r}")
        check_denoise(denoise, denoise_strength)  # fail now, not at the first query
        self.denoise: Denoise = denoise
        self.denoise_strength = denoise_strength
        self.clip_highlights = check_clip_highlights(clip_highlights)
        self.pose_fallthrough = pose_fallthrough
        if encoder is None:
            from nightday.vlad import DenseVLAD

            encoder = DenseVLAD()
        if not isinstance(encoder, ImageEncoder):
            raise ConfigError(f"{type(encoder).__name__} has no encode/encode_many; it cannot be a Localizer encoder")
        if translator is not None and not isinstance(translator, Translates):
            raise ConfigError(f"{type(translator).__name__} has no translate/translate_with_flip; "
                              "it cannot be a Localizer translator")
        if getattr(encoder, "reads_names", False) and (translator is not None or equalize != "none"
                                                       or denoise != "none" or clip_highlights is not None):
            raise ConfigError(f"{type(encoder).__name__} reads stored descriptors by image name, so the Localizer "
                              "cannot translate, equalise, denoise or clip its images; preprocess before extracting them")
        own = getattr(translator, "denoise", "none")
        if denoise != "none" and own != "none":
            logger.warning("the translator has its own %s pre-step; denoise=%r denoises the queries a second time "
                           "before it (pass denoise='none' to let the translator's pre-step alone do it)", own, denoise)
        self.encoder: ImageEncoder = encoder
        self.translator = translator
        self.equalize: Equalize = equalize
        self.pca_dim = None if pca_dim is None else whole_number(pca_dim, "pca_dim", 1, "None: no PCA")
        self.index_kind: IndexKind = index_kind
        self.index_factory = index_factory
        self.index_rerank = index_rerank
        if (index_kind == "factory") != bool(index_factory):
            raise ConfigError("index_kind='factory' needs index_factory='<faiss factory string>' (and only it does)")
        self.workers = check_workers(workers)  # before a cache folder is made for it
        self.progress = progress
        self.index: ReferenceIndex | None = None

    # ---------------------------------------------------------------- references
    def _reference_variant(self) -> str:
        """What :meth:`_prepare_reference` does, for the cache's folder name (and the size it does it at)."""
        if self.equalize not in ("day", "both"):
            return ""
        max_side = self._max_side()
        return "equalized" if max_side is None else f"equalized{max_side}"

    def _prepare_reference(self, image: ImageLike) -> np.ndarray | ImageLike:
        """A reference as the encoder gets it: shrunk to its ``max_side`` first, then equalised,
        as queries are (:meth:`query_images`); untouched without ``equalize``."""
        if self.equalize in ("day", "both"):
            return equalize_histogram(resize_max_side(read_rgb(image), self._max_side()))
        return image

    def build(self, references: Sequence[ImageLike], poses: Mapping[str, Pose] | None = None,
              names: Sequence[str] | None = None, cache_dir: str | os.PathLike[str] | None = None) -> ReferenceIndex:
        """Encode the references and index them.

        Args:
            references: reference images (paths, arrays...).
            poses: poses by reference name (optional: retrieval only without them).
            names: reference names (default: the paths as given).
            cache_dir: keep each raw vector here; a rerun only encodes what is missing.

        Returns:
            The :class:`ReferenceIndex` (also ``self.index``).

        Raises:
            ConfigError: ``references`` is one path, one image or a dict, not a sequence of images.
            DatasetError: no references, names that do not match them, or none could be encoded
                (those that cannot be are otherwise left out with a warning).

        Example:
            >>> import tempfile
            >>> from nightday.demo import demo_data_dir
            >>> from nightday.vlad import DenseVLAD, DenseVLADConfig
            >>> days = sorted((demo_data_dir() / "day_right").glob("*.jpg"))[:3]  # real 480x270 frames
            >>> loc = Localizer(DenseVLAD(DenseVLADConfig(max_side=None)), pca_dim=None, progress=False)
            >>> cache = tempfile.mkdtemp()
            >>> index = loc.build(days, names=[p.name for p in days], cache_dir=cache)
            >>> len(index), index.dim, index.names[0]
            (3, 16384, 'Image050.jpg')
            >>> from pathlib import Path
            >>> len(list(Path(cache).rglob("*.npy")))  # one raw vector a reference: a rerun encodes none of them
            3
        """
        image_sequence(references, "references")
        names = list(names) if names is not None else [image_name(r, index=i) for i, r in enumerate(references)]
        if len(names) != len(references):
            raise DatasetError(f"{len(references)} references but {len(names)} names")
        if not references:
            raise DatasetError("no reference images given")
        encoder = self.encoder
        adapts = isinstance(encoder, AdaptsToReferences)
        vectors = self._encode_references(references, names, cache_dir, raw=adapts)
        ok = np.isfinite(vectors).all(axis=1)
        if not ok.any():
            raise DatasetError(f"none of the {len(names)} references could be encoded ({_some(names)}; the warnings "
                               "above say why): check the paths or images given")
        if not ok.all():
            logger.warning("%d references could not be encoded and are left out: %s", int((~ok).sum()),
                           _some([n for n, good in zip(names, ok) if not good]))
        vectors, kept = vectors[ok], [n for n, good in zip(names, ok) if good]
        if isinstance(encoder, AdaptsToReferences):
            dim = self.pca_dim if encoder.needs_reference_fit else None
            if dim is not None and len(vectors) > dim:
                vectors = encoder.fit_references(vectors, dim)
            else:
                if dim is not None:
                    logger.warning("%d references are too few to fit a %d-D PCA-whitening on (it needs more references "
                                   "than dimensions: fitted on fewer it whitens directions that are mostly noise, and "
                                   "Recall@1 falls, docs/scaling.md), so the index keeps the raw %d-D vectors; fit the "
                                   "PCA on a larger day set (DenseVLAD.fit_pca), or pass a pca_dim below %d to force one",
                                   len(vectors), dim, vectors.shape[1], len(vectors))
                vectors = encoder.project(vectors)
        index = ReferenceIndex(vectors.shape[1], kind=self.index_kind, factory=self.index_factory,
                               rerank=self.index_rerank)
        index.add(vectors, kept, poses)
        describe = getattr(encoder, "describe", None)
        index.encoder = describe() if callable(describe) else None
        self.index = index
        return index

    def _encode_references(self, images: Sequence[ImageLike], names: Sequence[str],
                           cache_dir: str | os.PathLike[str] | None, raw: bool) -> np.ndarray:
        """The references' vectors (raw ones from an :class:`AdaptsToReferences` encoder), resumably."""
        if cache_dir is not None:
            return encode_cached(self.encoder, images, names, cache_dir, workers=self.workers,
                                 progress=self.progress, prepare=self._prepare_reference,
                                 variant=self._reference_variant())[0]
        prepared = [self._prepare_reference(im) for im in images]
        kwargs: dict[str, Any] = {"on_error": "skip", "raw": True} if raw else {}
        return np.asarray(self.encoder.encode_many(prepared, workers=self.workers, progress=self.progress, **kwargs),
                          dtype=np.float32)

    # ---------------------------------------------------------------- queries
    def query_images(self, query: ImageLike, dual: bool) -> list[np.ndarray]:
        """The image(s) a query is encoded from: shrunk to the encoder's ``max_side``, equalised, denoised,
        clipped, translated, and the flipped version.

        The shrink comes first, as the encoder itself would shrink (PIL bicubic, so a query without
        translation or pre-step is encoded exactly as before), so that the pre-step and the
        translator work at the scale the encoder reads and they were tuned and trained at, not at
        a larger camera's: on Gardens Point validation queries upscaled 2x, translating them at
        their own size lowered Recall@1 from 0.70 / 0.60 to 0.55 / 0.50 (day_right / day_left)
        and took 4.1-4.6x longer (``benchmarks/bench_query_scale.py``, docs/densevlad.md).

        An encoder that reads stored descriptors by name (``reads_names``, e.g.
        :class:`~nightday.retrieve.HlocGlobalFeatures`) gets the query itself.

        Example:
            >>> import numpy as np
            >>> from nightday.demo import demo_data_dir
            >>> from nightday.vlad import DenseVLAD, DenseVLADConfig
            >>> night = sorted((demo_data_dir() / "night_right").glob("*.jpg"))[0]  # 480x270
            >>> loc = Localizer(DenseVLAD(DenseVLADConfig(max_side=240)), pca_dim=None, denoise="nlm")
            >>> image, flipped = loc.query_images(night, dual=True)  # shrunk to 240, then denoised
            >>> image.shape, np.array_equal(flipped, image[:, ::-1])
            ((135, 240, 3), True)
        """
        if getattr(self.encoder, "reads_names", False):
            if dual:
                raise ConfigError(f"{type(self.encoder).__name__} holds one descriptor per image, none for the "
                                  "flipped query: localize(..., dual=False)")
            return [query]  # type: ignore[list-item]
        rgb = resize_max_side(read_rgb(query), self._max_side())
        if self.equalize in ("night", "both"):
            rgb = equalize_histogram(rgb)
        rgb = pre_step(rgb, self.denoise, self.denoise_strength, self.clip_highlights)
        if self.translator is not None:
            if dual:
                return list(self.translator.translate_with_flip(rgb))
            return [self.translator.translate(rgb)]
        return [rgb, np.ascontiguousarray(rgb[:, ::-1])] if dual else [rgb]

    def _max_side(self) -> int | None:
        """The encoder's resize cap (DenseVLAD's ``config.max_side``), or None."""
        return getattr(getattr(self.encoder, "config", None), "max_side", None)

    def _views_or_unreadable(self, query: ImageLike, dual: bool, index: int) -> list[Any]:
        """:meth:`query_images`, or stand-ins that fail with its error (one bad image never ends a batch).

        Only errors of the query image itself are absorbed; a configuration error still raises.
        """
        try:
            return self.query_images(query, dual)
        except (ImageReadError, ImageTooSmallError, ShapeError) as exc:
            name = image_name(query, index=index)
            logger.warning("query %s is left without a reference: %s", name, exc)
            return [_UnreadableQuery(exc, name)] * (2 if dual else 1)

    def localize(self, queries: Sequence[ImageLike], k: int = 10, dual: bool = True,
                 names: Sequence[str] | None = None, batch: int = 32,
                 cache_dir: str | os.PathLike[str] | None = None, csls_k: int = 0,
                 csls_bank: QueryBank | None = None) -> list[LocalizationResult]:
        """Localize queries: each takes the pose of its nearest reference.

        With ``dual=True`` the left-right flipped (translated) query is matched too and
        each reference keeps the smaller of its two distances. Merging the two top-k
        lists is exact: a reference in the merged top k is in the top k of the list
        its smaller distance came from.

        Args:
            queries: query images (paths, arrays...).
            k: references per query.
            dual: also match the flipped query.
            names: query names (default: the paths as given); the cache's keys.
            batch: queries searched at a time.
            cache_dir: keep each query view's raw vector here (under a folder named by the
                encoder and by the whole query preparation: equalisation, pre-step,
                translator weights), so an interrupted run, or a rerun with another ``k``,
                only encodes what is missing. Needs an encoder with ``iter_encode``
                (DenseVLAD) and, with a translator, a translator with ``cache_key()``
                (:class:`~nightday.translate.Translator`).
            csls_k: hubness reduction over this call's queries (cross-domain similarity local
                scaling, Conneau et al., ICLR 2018; 0: off). A reference that many queries find
                close, a *hub* such as one long corridor's frame that draws the night misses, is
                demoted: each query's first :data:`CSLS_CANDIDATES` references are re-ranked by
                ``d(q, r) - h(r) / 2``, where ``d`` is the squared L2 distance (the smaller of the two
                views' with ``dual``) and ``h(r)`` the mean squared distance from ``r`` to its
                ``csls_k`` nearest queries of the call. For unit vectors this is the order of CSLS's
                ``2 cos(q, r) - h_q - h_r``. The ranking then depends on which queries are
                localized together (one query alone, without ``csls_bank``, keeps its plain
                order), and each result's ``distances`` are those of the ranking,
                ``d(q, r) - h(r) / 2`` (ascending, and possibly below 0), so tools that sort by
                them keep its order. On Gardens Point (night_right 000-069 behind non-local
                means and the clip at 200, all 100 frames a side) ``csls_k=3`` raised Recall@1
                from 0.67 / 0.60 to 0.76 / 0.63 (day_right / day_left) and Recall@5 from 0.90 /
                0.77 to 0.96 / 0.87 (docs/benchmarks.md).
            csls_bank: with ``csls_k``, measure each reference's hubness over the bank's past
                queries together with this call's, then bank this call's (unless the bank's
                ``update`` is off): the hubness reduction for queries that come one at a time
                (:class:`~nightday.retrieve.QueryBank`; default: this call's queries only).

        Returns:
            One :class:`LocalizationResult` per query, in input order; a query that cannot
            be read or encoded gets one with no reference, no pose and its ``error`` (also
            logged as a warning), and the others are localized as usual.

        Example:
            >>> import tempfile
            >>> from nightday.vlad import DenseVLAD, DenseVLADConfig
            >>> loc = Localizer(DenseVLAD(DenseVLADConfig(max_side=64)), pca_dim=None, progress=False)
            >>> images = [np.random.default_rng(i).integers(0, 255, (48, 64, 3), dtype=np.uint8) for i in range(3)]
            >>> _ = loc.build(images, names=["a", "b", "c"])
            >>> cache = tempfile.mkdtemp()
            >>> [r.references[0] for r in loc.localize(images[:2], k=1, names=["q0", "q1"], cache_dir=cache)]
            ['a', 'b']
            >>> [r.references[0] for r in loc.localize(images, k=1, dual=False, csls_k=2)]  # hubness reduction
            ['a', 'b', 'c']
            >>> from nightday.retrieve import QueryBank
            >>> bank = QueryBank(capacity=500)  # online: one query a call, hubness over the past ones
            >>> [loc.localize([im], k=1, dual=False, csls_k=2, csls_bank=bank)[0].references[0] for im in images]
            ['a', 'b', 'c']
            >>> len(bank)
            3
        """
        if self.index is None:
            raise DatasetError("no reference index: call build() first (or set .index)")
        self._check_encoder()
        image_sequence(queries, "queries")
        names = list(names) if names is not None else [image_name(q, index=i) for i, q in enumerate(queries)]
        if len(names) != len(queries):
            raise DatasetError(f"{len(queries)} queries but {len(names)} names")
        k = check_k(k)
        csls_k = whole_number(csls_k, "csls_k", 0, "0: no hubness reduction")
        batch = whole_number(batch, "batch", 1, "queries searched at a time")
        if csls_bank is not None:
            if not isinstance(csls_bank, QueryBank):
                raise ConfigError(f"csls_bank must be a nightday.retrieve.QueryBank, got {type(csls_bank).__name__}")
            if not csls_k:
                raise ConfigError("csls_bank needs csls_k > 0 (the hubness reduction it serves), e.g. csls_k=3")
            enc = self.index.encoder or {}
            csls_bank.check_space({"dim": self.index.dim, "key": enc.get("key"), "pca": enc.get("pca")})
            csls_bank.check_preparation(self._bank_preparation())
        results: list[LocalizationResult] = []
        views = 2 if dual else 1
        errors: dict[int, str] = {}  # query index -> why it could not be read or encoded, filled as they come
        chunks = (self._query_vectors(queries, dual, batch, errors) if cache_dir is None
                  else self._cached_query_vectors(queries, dual, batch, names, cache_dir, errors))
        depth = max(k, CSLS_CANDIDATES) if csls_k else k
        # kept for the re-ranking, which needs every query: (first query, views' vectors, search, failed views)
        searched: list[tuple[int, np.ndarray, Any, np.ndarray]] = []
        for start, vectors in chunks:
            failed = np.asarray(~np.isfinite(vectors).all(axis=1))  # an unencodable view retrieves nothing
            found = self.index.search(np.where(failed[:, None], 0.0, vectors), depth)
            found.indices[failed] = -1
            if csls_k:
                searched.append((start, vectors, found, failed))
            else:
                self._collect(results, names, start, len(vectors) // views, found, views, k, errors)
        if csls_k:
            call_rows, call_owner = self._searched_views(searched, views)
            penalty = self._csls_penalty(searched, call_rows, call_owner, views, csls_k, csls_bank)
            if csls_bank is not None and csls_bank.update:
                csls_bank._append(call_rows, call_owner)  # for the next calls, after this one read the past ones
            for start, vectors, found, _ in searched:
                self._collect(results, names, start, len(vectors) // views, found, views, k, errors, penalty)
        return results

    def _collect(self, results: list[LocalizationResult], names: Sequence[str], start: int, count: int, found: Any,
                 views: int, k: int, errors: Mapping[int, str], penalty: Mapping[int, float] | None = None) -> None:
        """Append the results of queries ``start .. start + count`` from their views' search rows."""
        for j, name in enumerate(names[start : start + count]):
            results.append(self._merge(name, found, range(j * views, (j + 1) * views), k, penalty))
            if not results[-1].references:
                results[-1].error = errors.get(start + j)

    def _searched_views(self, searched: Sequence[tuple[int, np.ndarray, Any, np.ndarray]],
                        views: int) -> tuple[np.ndarray, np.ndarray]:
        """The vectors of the call's views that were read, and the query index each belongs to."""
        assert self.index is not None
        rows = [v[~failed] for _, v, _, failed in searched]
        owners = [(start + np.arange(len(v)) // views)[~failed] for start, v, _, failed in searched]
        return (np.concatenate(rows) if rows else np.zeros((0, self.index.dim), np.float32),
                np.concatenate(owners) if owners else np.zeros(0, np.int64))

    def _csls_penalty(self, searched: Sequence[tuple[int, np.ndarray, Any, np.ndarray]], call_rows: np.ndarray,
                      call_owner: np.ndarray, views: int, csls_k: int,
                      bank: QueryBank | None = None) -> dict[int, float]:
        """Half of each candidate reference's mean squared distance to its ``csls_k`` nearest queries
        (this call's views ``call_rows`` of queries ``call_owner``, and the bank's past ones).

        A query's distance to a reference is the smaller of its views'. The nearest ``csls_k``
        distinct queries are among the nearest ``csls_k * max views`` views, so one search of the
        candidates against all views is exact.
        """
        import faiss

        assert self.index is not None
        # the references the call's read views found (none for a call without queries, or all failed)
        found_ids = [found.indices[found.indices >= 0] for _, _, found, _ in searched]
        candidates = np.unique(np.concatenate(found_ids)) if found_ids else np.zeros(0, np.int64)
        if not len(candidates):
            return {}
        rows, owners, most_views = [call_rows], [call_owner], views
        if bank is not None and len(bank):  # the bank's ids made negative, apart from this call's
            past_rows, past_owner, past_views = bank._rows()
            rows.append(past_rows)
            owners.append(-1 - past_owner)
            most_views = max(views, past_views)
        query_rows = np.ascontiguousarray(np.concatenate(rows), np.float32)
        owner = np.concatenate(owners)
        nearest = min(csls_k, len(np.unique(owner)))
        views_index = faiss.IndexFlatL2(query_rows.shape[1])
        views_index.add(query_rows)
        penalty: dict[int, float] = {}
        for block in range(0, len(candidates), 4096):  # a block of (memory-mapped) reference vectors at a time
            refs = candidates[block : block + 4096]
            distances, ids = views_index.search(np.ascontiguousarray(self.index.vectors[refs], np.float32),
                                                min(nearest * most_views, len(query_rows)))
            for ref, row_d, row_i in zip(refs, distances, ids):
                per_query: dict[int, float] = {}
                for dist, i in zip(row_d, row_i):
                    if i >= 0:
                        q = int(owner[i])
                        per_query[q] = min(float(dist), per_query.get(q, np.inf))
                penalty[int(ref)] = float(np.mean(sorted(per_query.values())[:nearest])) / 2
        return penalty

    def _query_vectors(self, queries: Sequence[ImageLike], dual: bool, batch: int,
                       errors: dict[int, str]) -> Iterator[tuple[int, np.ndarray]]:
        """``(first query, vectors of its batch's views)``, batch by batch; a query that fails has its
        error in ``errors`` (by query index) before its batch is yielded.

        An encoder with ``iter_encode`` and ``project`` (DenseVLAD) gets the whole query list
        as one lazy stream, so one worker pool serves it and only a few query images exist
        at a time; others get one ``encode_many`` call per batch.
        """
        views = 2 if dual else 1
        encoder = self.encoder
        iter_encode = getattr(encoder, "iter_encode", None)
        if iter_encode is not None and isinstance(encoder, AdaptsToReferences):
            stream = iter_encode(_QueryViews(self, queries, dual), workers=self.workers, progress=self.progress,
                                 on_error="skip")
            rows: list[np.ndarray | None] = []
            first = 0
            for view, vector, error in stream:
                if error is not None:
                    errors.setdefault(view // views, error)
                rows.append(vector)
                if len(rows) == batch * views:
                    yield first, self._project_rows(rows)
                    first += batch
                    rows = []
            if rows:
                yield first, self._project_rows(rows)
            return
        for start in range(0, len(queries), batch):
            views_of = [self._views_or_unreadable(q, dual, start + i) for i, q in enumerate(queries[start : start + batch])]
            readable = [v for v in views_of if not isinstance(v[0], _UnreadableQuery)]
            errors.update({start + i: str(v[0].error) for i, v in enumerate(views_of) if isinstance(v[0], _UnreadableQuery)})
            images = [im for v in readable for im in v]
            encoded: Iterator[np.ndarray] = iter(np.asarray(
                encoder.encode_many(images, workers=self.workers, progress=self.progress), dtype=np.float32)
                if images else [])
            assert self.index is not None
            lost = np.full(self.index.dim, np.nan, np.float32)
            yield start, np.stack([lost if isinstance(v[0], _UnreadableQuery) else next(encoded)
                                   for v in views_of for _ in range(views)])

    def _check_encoder(self) -> None:
        """Refuse queries encoded otherwise than the index's references (another ``max_side``,
        grid or vocabulary): their vectors have the same length, so nothing else would notice."""
        assert self.index is not None
        dim = getattr(self.encoder, "dim", None)
        if isinstance(dim, int) and dim != self.index.dim:
            raise ConfigError(f"the index holds {self.index.dim}-D vectors and this Localizer's encoder gives {dim}-D "
                              "ones: encode the queries as the references were (the same PCA-whitening, or none)")
        built = self.index.encoder
        describe = getattr(self.encoder, "describe", None)
        if not built or not callable(describe):
            return
        now = describe()
        if built.get("type") != now.get("type"):
            return
        if built.get("key") != now.get("key"):
            raise ConfigError(f"the index's references were encoded by {built}, and this Localizer's encoder is "
                              f"{now}: the queries must be encoded the same way (e.g. DenseVLAD(DenseVLADConfig("
                              f"max_side={built.get('max_side')})))")
        # indexes written before the PCA was recorded have no "pca": not checked
        if "pca" in built and built["pca"] != now.get("pca"):
            raise ConfigError(f"the index's references were projected by PCA-whitening {built['pca']}, and this "
                              f"Localizer's encoder has {now.get('pca') or 'none'}: give it the index's PCA "
                              f"(DenseVLAD(pca=PCAWhitening.load(INDEX/pca.npz)), which nightday index writes) "
                              f"or rebuild the index with this one")

    def _preparation(self, strict: bool = True) -> dict[str, Any]:
        """Everything but the views that decides a query's image: equalisation, pre-step, the resize
        and the translator's ``cache_key()`` (without one: an error when ``strict``, else its type name)."""
        parts: dict[str, Any] = {"equalize": self.equalize in ("night", "both"), "denoise": self.denoise,
                                 "clip": self.clip_highlights, "prepared_at": self._max_side()}
        if self.denoise != "none":
            parts["strength"] = check_denoise(self.denoise, self.denoise_strength)
        if self.translator is not None:
            key = getattr(self.translator, "cache_key", None)
            if callable(key):
                parts["translator"] = str(key())
            elif strict:
                raise ConfigError(f"localize(cache_dir=...) cannot tell {type(self.translator).__name__}'s outputs "
                                  "apart: give the translator a cache_key() method (nightday's Translator has one) "
                                  "or localize without cache_dir")
            else:
                parts["translator"] = type(self.translator).__name__
        return parts

    def _bank_preparation(self) -> dict[str, Any]:
        """:meth:`_preparation` for a :class:`QueryBank`'s check, kept while the translator object and
        the query options stay the same: a bank compares it on every call, and the translator's
        ``cache_key()`` hashes all its weights (4 ms for the shipped translator, 71 ms for a full-size
        ToDayGAN generator on the CPU), the cost of a whole one-query call. A translator changed in
        place between calls is not compared again; the warning is advice, and the query cache,
        where a stale key would reuse wrong vectors, still hashes every time."""
        options = (self.equalize, self.denoise, self.denoise_strength, self.clip_highlights, self._max_side())
        kept = self.__dict__.get("_kept_bank_preparation")
        if kept is None or kept[0] is not self.translator or kept[1] != options:
            kept = (self.translator, options, self._preparation(strict=False))
            self.__dict__["_kept_bank_preparation"] = kept
        return kept[2]

    def _query_variant(self, dual: bool) -> str:
        """Everything that decides a query view's image, hashed, for the query cache's folder name."""
        parts = {**self._preparation(), "views": 2 if dual else 1}
        return "queries-" + hashlib.sha1(json.dumps(parts, sort_keys=True).encode()).hexdigest()[:12]

    def _cached_query_vectors(self, queries: Sequence[ImageLike], dual: bool, batch: int, names: Sequence[str],
                              cache_dir: str | os.PathLike[str],
                              errors: dict[int, str]) -> Iterator[tuple[int, np.ndarray]]:
        """:meth:`_query_vectors` through a :class:`~nightday._cache.VectorCache`: every view's raw vector
        is written as soon as it is encoded, then the queries are read back batch by batch."""
        encoder = self.encoder
        if not (hasattr(encoder, "iter_encode") and isinstance(encoder, AdaptsToReferences)):
            raise ConfigError(f"localize(cache_dir=...) needs an encoder with iter_encode and project (DenseVLAD), "
                              f"not {type(encoder).__name__}; localize without cache_dir")
        views = 2 if dual else 1
        view_names = [f"{name}#{v}/{views}" for name in names for v in range(views)]
        # each query fingerprinted once, its views keyed by it
        keys = [f"{key}#{v}/{views}" for key in cache_keys(names, queries) for v in range(views)]
        variant = self._query_variant(dual)
        _, failures = encode_cached(encoder, _QueryViews(self, queries, dual), view_names, cache_dir,
                                    workers=self.workers, progress=self.progress, variant=variant, collect=False,
                                    keys=keys)
        lost = dict.fromkeys(name.rsplit("#", 1)[0] for name, _ in failures)
        queries_of: dict[str, list[int]] = {}  # a view name -> every query under it (names may repeat)
        for i, view in enumerate(view_names):
            queries_of.setdefault(view, []).append(i // views)
        for view, error in failures:
            for query in queries_of[view]:  # kept only on a query that ends without references
                errors.setdefault(query, error)
        if lost:
            logger.warning("%d queries could not be encoded and are left without a reference: %s", len(lost),
                           _some(list(lost)))
        cache = vector_cache(encoder, cache_dir, variant)
        for start in range(0, len(queries), batch):
            rows = [cache.get(k) if cache.has(k) else None for k in keys[start * views:(start + batch) * views]]
            yield start, self._project_rows(rows)

    def _project_rows(self, rows: list[np.ndarray | None]) -> np.ndarray:
        """Raw vectors (``None``: a view that failed) projected to the index's space, NaN rows for the failures.

        A batch in which every view failed is all NaN rows of the index's width (it once came out
        one column wide, and the search refused the whole localize call).
        """
        assert isinstance(self.encoder, AdaptsToReferences) and self.index is not None
        dim = next((r.shape[0] for r in rows if r is not None), 1)
        raw = np.stack([r if r is not None else np.full(dim, np.nan, np.float32) for r in rows])
        ok = np.isfinite(raw).all(axis=1)
        out = np.full((len(rows), self.index.dim), np.nan, np.float32)
        if ok.any():
            out[ok] = self.encoder.project(raw[ok])
        return out

    def _merge(self, name: str, found: Any, rows: range, k: int,
               penalty: Mapping[int, float] | None = None) -> LocalizationResult:
        best: dict[int, tuple[float, bool]] = {}
        for view, row in enumerate(rows):
            for dist, idx in zip(found.distances[row], found.indices[row]):
                if idx < 0:
                    continue
                if int(idx) not in best or dist < best[int(idx)][0]:
                    best[int(idx)] = (float(dist), view == 1)
        if penalty:  # CSLS: rank by, and report, d(q, r) - h(r) / 2
            best = {i: (dist - penalty.get(i, 0.0), flipped) for i, (dist, flipped) in best.items()}
        ranked = sorted(best.items(), key=lambda item: (item[1][0], item[0]))[:k]
        assert self.index is not None
        refs = [self.index.names[i] for i, _ in ranked]
        candidates = refs if self.pose_fallthrough else refs[:1]
        source = next((r for r in candidates if r in self.index.poses), None)
        pose = self.index.poses[source] if source is not None else None
        return LocalizationResult(name, refs, np.array([d for _, (d, _) in ranked], np.float32), pose,
                                  [f for _, (_, f) in ranked], source)
