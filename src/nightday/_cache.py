"""The one resumable per-item vector store of nightday, and the encoding loop that fills it.

``nightday vlad``, ``nightday index``, ``nightday localize`` and ``Localizer.build`` / ``localize``
(``cache_dir=...``) all encode through
:func:`encode_cached`: each vector is written (atomically) as soon as it is finished, under a
sub-folder named by the encoder's configuration, so an interrupted job keeps what it did and a
job with another configuration never reuses those vectors.
"""

from __future__ import annotations

import hashlib
import logging
import os
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import numpy as np

from nightday._checks import check_workers
from nightday._distributed import Shard, broadcast, gather
from nightday.errors import OutputError
from nightday.io import atomic_write

__all__ = ["VectorCache", "encode_cached", "cache_key", "cache_keys", "item_fingerprint", "vector_cache"]

logger = logging.getLogger(__name__)


class VectorCache:
    """One ``.npy`` file per named item in a folder, written atomically: a job resumes from it.

    Args:
        folder: the cache folder.
        key: the encoder configuration (see :func:`cache_key`); vectors live in
            ``folder/key/``, so another configuration has its own.

    Raises:
        OutputError: the folder cannot be created or written.

    Example:
        >>> import tempfile
        >>> cache = VectorCache(tempfile.mkdtemp(), key="demo")
        >>> cache.put("a.jpg", np.ones(3))
        >>> cache.has("a.jpg"), cache.get("a.jpg").tolist()
        (True, [1.0, 1.0, 1.0])
    """

    def __init__(self, folder: str | os.PathLike[str], key: str = "") -> None:
        self.folder = Path(folder) / key if key else Path(folder)
        try:
            self.folder.mkdir(parents=True, exist_ok=True)
        except OSError as exc:
            raise OutputError(f"{self.folder}: cannot create the vector cache ({exc.strerror or exc}); "
                              "choose a writable output location") from exc
        if not os.access(self.folder, os.W_OK):
            raise OutputError(f"{self.folder}: the vector cache is not writable; choose a writable output location")

    def _path(self, name: str) -> Path:
        digest = hashlib.sha1(name.encode()).hexdigest()[:16]
        return self.folder / f"{digest}.npy"

    def has(self, name: str) -> bool:
        """Whether ``name``'s vector is stored."""
        return self._path(name).is_file()

    def get(self, name: str) -> np.ndarray:
        """``name``'s vector."""
        return np.load(self._path(name), allow_pickle=False)

    def put(self, name: str, vector: np.ndarray) -> None:
        """Store ``name``'s vector (atomically)."""
        with atomic_write(self._path(name)) as handle:
            np.save(handle, np.asarray(vector, dtype=np.float32))


def cache_key(encoder: Any) -> str:
    """A short name for the encoder's configuration: its ``cache_key()`` if it has one, else its type.

    Example:
        >>> cache_key(object())
        'object'
    """
    method = getattr(encoder, "cache_key", None)
    return str(method()) if callable(method) else type(encoder).__qualname__


def item_fingerprint(image: Any) -> str:
    """What tells one version of an input from another, for the cache's keys: a file's size and
    modification time, an array's (or PIL image's) bytes; ``""`` for anything else (a file that
    cannot be read keeps ``""`` too, and fails where it is encoded).

    Example:
        >>> item_fingerprint(np.zeros((2, 2), np.uint8)) != item_fingerprint(np.ones((2, 2), np.uint8))
        True
    """
    if isinstance(image, np.ndarray):
        data = np.ascontiguousarray(image)
        return hashlib.sha1(f"{data.shape}{data.dtype}".encode() + data.tobytes()).hexdigest()[:16]
    if hasattr(image, "tobytes") and hasattr(image, "mode") and hasattr(image, "size"):  # a PIL image
        return hashlib.sha1(f"{image.mode}{image.size}".encode() + image.tobytes()).hexdigest()[:16]
    if isinstance(image, (str, os.PathLike)):
        try:
            stat = os.stat(image)
        except (OSError, TypeError, ValueError):  # missing, or a stand-in for an unreadable query
            return ""
        return f"{stat.st_size}:{stat.st_mtime_ns}"
    return ""


def cache_keys(names: Sequence[str], sources: Sequence[Any]) -> list[str]:
    """The cache's key of each item: its name and its source's :func:`item_fingerprint`, so an
    image re-exported under the same name (or another image given that name) is encoded again
    instead of taking the stored vector.

    Example:
        >>> cache_keys(["a"], [np.zeros(3)]) == cache_keys(["a"], [np.zeros(3)]) != cache_keys(["a"], [np.ones(3)])
        True
    """
    if len(names) != len(sources):
        raise ValueError(f"{len(names)} names for {len(sources)} items")
    return [f"{name}\x00{item_fingerprint(source)}" for name, source in zip(names, sources)]


def vector_cache(encoder: Any, folder: str | os.PathLike[str], variant: str = "") -> VectorCache:
    """The cache :func:`encode_cached` fills for ``encoder`` (and ``variant``) in ``folder``, to read it back.

    Example:
        >>> import tempfile
        >>> vector_cache(object(), tempfile.mkdtemp(), "flipped").folder.name
        'object-flipped'
    """
    return VectorCache(folder, key=cache_key(encoder) + (f"-{variant}" if variant else ""))


def encode_cached(
    encoder: Any, images: Sequence[Any], names: Sequence[str], folder: str | os.PathLike[str], *,
    workers: int | None = None, progress: bool | None = None, prepare: Callable[[Any], Any] | None = None,
    chunk: int = 32, shard: Shard | None = None, into: str | os.PathLike[str] | None = None,
    variant: str = "", collect: bool = True, keys: Sequence[str] | None = None,
) -> tuple[np.ndarray, list[tuple[str, str]]]:
    """Encode what the cache lacks, writing each vector when it is done; return all of them.

    Encoders with ``iter_encode`` (DenseVLAD: raw, pre-PCA vectors) stream one vector at a
    time; others go through ``encode_many`` in chunks of ``chunk``.

    Args:
        encoder: the image encoder.
        images, names: the inputs and their stable names (the cache's keys).
        folder: the cache folder.
        workers, progress: passed to the encoder.
        prepare: applied to each image just before it is encoded (e.g. equalisation).
        chunk: items per ``encode_many`` call for encoders without ``iter_encode``.
        shard: under torchrun (see :mod:`nightday._distributed`), this process encodes only
            its share of what is missing; the ranks then wait for each other, every rank
            gets every failure, and only rank 0 returns the vectors (the others an empty
            ``(0, D)`` array).
        variant: names what ``prepare`` does (e.g. ``"equalized"``), so vectors of prepared
            and unprepared images never share a cache folder.
        collect: ``False``: only fill the cache and return an empty ``(0, D)`` array (for a
            caller that reads the cache again itself, e.g. ``Localizer.build`` after a
            sharded encode), instead of assembling every vector.
        into: a ``.npy`` path: the result is assembled there as a memory-mapped array, one
            row at a time, instead of in memory (for reference sets larger than RAM).
        keys: each item's cache key, when the caller has them already (default:
            :func:`cache_keys` of ``names`` and ``images``), e.g. built from the query image
            behind each of its translated views.

    Returns:
        ``(vectors, failures)``: ``(N, D)`` float32 in input order (NaN rows for failures)
        and ``(name, error)`` of each item that could not be encoded.

    Example:
        >>> import tempfile
        >>> class Mean:
        ...     def encode_many(self, images, workers=None, progress=None):
        ...         return np.array([[np.mean(i)] for i in images], np.float32)
        >>> vectors, failed = encode_cached(Mean(), [np.ones(2), np.zeros(2)], ["a", "b"], tempfile.mkdtemp())
        >>> vectors.ravel().tolist(), failed
        ([1.0, 0.0], [])
    """
    workers = check_workers(workers)  # refused before the cache folder is made
    cache = vector_cache(encoder, folder, variant)
    shard = shard or Shard()
    keys = cache_keys(names, images) if keys is None else list(keys)
    todo = _shard_todo(keys, cache.has, shard)
    failures: list[tuple[str, str]] = []
    pending = _Prepared(images, todo, prepare)
    if todo and hasattr(encoder, "iter_encode"):
        for j, vector, error in encoder.iter_encode(pending, workers=workers, progress=progress, on_error="skip"):
            if error is not None:
                failures.append((names[todo[j]], error))
            else:
                cache.put(keys[todo[j]], vector)
    else:
        for start in range(0, len(todo), chunk):
            part = list(range(start, min(start + chunk, len(todo))))
            vectors = np.asarray(encoder.encode_many([pending[j] for j in part], workers=workers, progress=progress),
                                 dtype=np.float32)
            for j, vector in zip(part, vectors):
                if np.isfinite(vector).all():
                    cache.put(keys[todo[j]], vector)
                else:
                    failures.append((names[todo[j]], "could not be encoded"))
    logger.info("%d items encoded, %d failed%s", len(todo) - len(failures), len(failures),
                f" (rank {shard.rank} of {shard.world})" if shard.world > 1 else "")
    failures = [(str(n), str(e)) for n, e in gather(shard, failures)]  # the ranks meet here
    dim = next((cache.get(k).shape[0] for k in keys if cache.has(k)), 1)
    if not shard.is_main or not collect:
        return np.zeros((0, dim), np.float32), failures
    out: np.ndarray
    if into is not None:
        out = np.lib.format.open_memmap(Path(into), mode="w+", dtype=np.float32, shape=(len(names), dim))
    else:
        out = np.empty((len(names), dim), np.float32)
    for row, key in enumerate(keys):
        out[row] = cache.get(key) if cache.has(key) else np.nan
    if isinstance(out, np.memmap):
        out.flush()
    return out, failures


def _shard_todo(names: Sequence[str], has: Callable[[str], bool], shard: Shard) -> list[int]:
    """This rank's items still to encode: its share of the items rank 0 found uncached.

    Rank 0 looks at the cache once, before any rank encodes, and sends every rank the same
    list of missing items, which they split evenly. Each rank looking at the cache itself
    let a rank that started later, and saw another rank's first vectors cached, compute a
    different split, so an item fell between the ranks; splitting *all* items first and
    dropping the cached ones (the earlier fix) kept every item but left a resumed run's
    work uneven, all of it on one rank when the other's share had finished.

    Example:
        >>> _shard_todo(["a", "b", "c", "d"], lambda n: n == "a", Shard())
        [1, 2, 3]
    """
    missing = [i for i, name in enumerate(names) if not has(name)] if shard.is_main else None
    return shard.part(broadcast(shard, missing))


class _Prepared(Sequence[Any]):
    """``images[todo[j]]``, prepared on access (so cached items are never decoded)."""

    def __init__(self, images: Sequence[Any], todo: list[int], prepare: Callable[[Any], Any] | None) -> None:
        self.images, self.todo, self.prepare = images, todo, prepare

    def __len__(self) -> int:
        return len(self.todo)

    def __getitem__(self, j: Any) -> Any:
        if isinstance(j, slice):
            return [self[i] for i in range(*j.indices(len(self)))]
        image = self.images[self.todo[j]]
        return self.prepare(image) if self.prepare is not None else image
