"""A faiss index over reference descriptors, with names and poses kept beside the vectors."""

from __future__ import annotations

import json
import logging
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from nightday._checks import whole_number
from nightday.errors import ConfigError, DatasetError, ShapeError
from nightday.io import atomic_write
from nightday.retrieve._pose import Pose

__all__ = ["ReferenceIndex", "SearchResult"]

logger = logging.getLogger(__name__)

IndexKind = Literal["flat", "ivf", "hnsw", "factory"]
_FORMAT = "nightday.ReferenceIndex/1"


@dataclass
class SearchResult:
    """Nearest references of each query, best first.

    Attributes:
        distances: ``(Q, k)`` float32 squared L2 distances (``inf`` where missing).
        indices: ``(Q, k)`` int64 reference indices (-1 where missing).
        names: per query, the ``k`` reference names (``""`` where missing).

    Example:
        >>> import numpy as np
        >>> index = ReferenceIndex(2)
        >>> index.add(np.eye(2, dtype=np.float32), ["a", "b"])
        >>> result = index.search(np.array([[1, 0]], np.float32), k=2)
        >>> result.names, result.indices.tolist()
        ([['a', 'b']], [[0, 1]])
    """

    distances: np.ndarray
    indices: np.ndarray
    names: list[list[str]]


def check_k(k: object) -> int:
    """``k``, the number of references a search returns, once checked to be a whole number >= 1."""
    return whole_number(k, "k", 1, "the references returned per query")


class ReferenceIndex:
    """Nearest-neighbour search (squared L2) over reference vectors with faiss.

    Args:
        dim: vector dimension.
        kind: ``"flat"`` (exact ``IndexFlatL2``, default), ``"ivf"`` (``IndexIVFFlat``,
            trained on the added vectors) or ``"hnsw"`` (``IndexHNSWFlat``) for millions
            of references.
        nlist: IVF cells (default ``4 * sqrt(N)``); ``nprobe``: cells visited per query.
        hnsw_m, ef_search: HNSW graph degree and search breadth.
        factory: with ``kind="factory"``, a faiss index factory string, e.g.
            ``"OPQ64_256,IVF1024,PQ64"`` (rotation + inverted lists + 64-byte product
            codes: 1/256 of flat's 16 KiB per 4096-D reference) or ``"IVF1024,PQ64x8"``;
            trained on the added vectors. ``nprobe`` applies to its inverted lists.
            Measured recall and speed on real DenseVLAD vectors: ``benchmarks/bench_search.py``.
        rerank: re-rank each query's first ``rerank`` candidates of an approximate index by
            their exact distances to the stored float32 vectors (0: off). A compressed code
            finds the true neighbour among its first tens but often not first, among
            near-duplicate references; re-ranking restores the exact order there. The
            vectors can stay on disk: ``ReferenceIndex.load(..., mmap=True)``.

    Example:
        >>> import numpy as np
        >>> index = ReferenceIndex(4)
        >>> index.add(np.eye(4, dtype=np.float32), ["a", "b", "c", "d"])
        >>> index.search(np.array([[0, 0, 1, 0]], np.float32), k=1).names
        [['c']]
    """

    def __init__(self, dim: int, kind: IndexKind = "flat", nlist: int | None = None, nprobe: int = 16,
                 hnsw_m: int = 32, ef_search: int = 128, factory: str | None = None, rerank: int = 0) -> None:
        if kind not in ("flat", "ivf", "hnsw", "factory"):
            raise ConfigError(f"index kind must be 'flat', 'ivf', 'hnsw' or 'factory', got {kind!r}")
        if (kind == "factory") != bool(factory):
            raise ConfigError("a faiss factory string goes with kind='factory' (and only with it), "
                              f"got kind={kind!r}, factory={factory!r}")
        dim = whole_number(dim, "index dimension", 1, "the length of the reference vectors")
        nprobe = whole_number(nprobe, "nprobe", 1, "inverted lists an IVF search visits")
        if factory:
            _check_factory(factory, int(dim))
        if rerank < 0:
            raise ConfigError(f"rerank must be >= 0 candidates, got {rerank}")
        self.dim, self.kind, self.factory, self.rerank = int(dim), kind, factory, int(rerank)
        self.nlist, self.nprobe, self.hnsw_m, self.ef_search = nlist, nprobe, hnsw_m, ef_search
        self.vectors = np.zeros((0, self.dim), np.float32)
        self.names: list[str] = []
        self.poses: dict[str, Pose] = {}
        #: what encoded the references (``Localizer.build`` records the encoder's ``describe()``;
        #: saved with the index), so that queries encoded otherwise are refused; None: unknown
        self.encoder: dict[str, Any] | None = None
        self._faiss: object | None = None

    def __len__(self) -> int:
        return len(self.names)

    def add(self, vectors: np.ndarray, names: Sequence[str], poses: Mapping[str, Pose] | None = None) -> None:
        """Add references (their vectors, unique names, and optionally poses by name).

        Raises:
            ShapeError: wrong dimension or counts. DatasetError: duplicate names or NaN rows.

        Example:
            >>> import numpy as np
            >>> index = ReferenceIndex(2)
            >>> index.add(np.eye(2, dtype=np.float32), ["a", "b"], poses={"a": Pose((1, 0, 0, 0), (0, 0, 0)),
            ...                                                         "b": Pose((1, 0, 0, 0), (1, 0, 0))})
            >>> index.add(np.ones((1, 2), np.float32), ["a"])
            Traceback (most recent call last):
              ...
            nightday.errors.DatasetError: reference names must be unique: 'a' is in the index already
        """
        x = np.ascontiguousarray(vectors, dtype=np.float32)
        if x.ndim != 2 or x.shape[1] != self.dim or x.shape[0] != len(names):
            raise ShapeError("reference vectors", x.shape, f"({len(names)}, {self.dim})")
        bad = ~np.isfinite(x).all(axis=1)
        if bad.any():
            shown = [names[i] for i in np.flatnonzero(bad)[:5]]
            raise DatasetError(f"reference vectors contain NaN or inf for {int(bad.sum())} references "
                               f"({', '.join(map(repr, shown))}{', ...' if bad.sum() > 5 else ''}; failed encodings?); "
                               "drop those references")
        if len(set(names)) != len(names) or set(names) & set(self.names):
            indexed, seen = set(self.names), set()
            for name in names:
                if name in indexed or name in seen:
                    where = "is in the index already" if name in indexed else "is given twice"
                    raise DatasetError(f"reference names must be unique: {name!r} {where}")
                seen.add(name)
        self.vectors = x if not len(self.vectors) else np.concatenate([self.vectors, x])  # no copy of a memmap
        self.names.extend(names)
        if poses:
            missing = [n for n in names if n not in poses]
            if missing:
                known = set(names) | set(self.names)
                strays = [p for p in poses if p not in known]
                hint = (f", and {len(strays)} poses name no reference (e.g. {strays[0]}): poses are looked up by "
                        "reference name, so name the references as their poses are named (Localizer.build's names=; "
                        "for nightday index, the folder the poses' names are relative to)") if strays else ""
                logger.warning("%d references have no pose (e.g. %s)%s", len(missing), missing[0], hint)
            self.poses.update({n: poses[n] for n in names if n in poses})
        self._faiss = None

    def _build(self) -> object:
        import faiss

        n = len(self.names)
        index: Any
        if self.kind == "flat":
            index = faiss.IndexFlatL2(self.dim)
        elif self.kind == "hnsw":
            index = faiss.IndexHNSWFlat(self.dim, self.hnsw_m)
            index.hnsw.efSearch = self.ef_search
        elif self.kind == "factory":
            assert self.factory is not None
            index = faiss.index_factory(self.dim, self.factory)
            if not index.is_trained:
                try:
                    index.train(self.vectors)
                except RuntimeError as exc:
                    raise ConfigError(f"faiss cannot train {self.factory!r} on {n} references ({exc}); "
                                      "use fewer inverted lists or codebook bits, or more references") from exc
            ivf = faiss.try_extract_index_ivf(index)
            if ivf is not None:
                ivf.nprobe = min(self.nprobe, ivf.nlist)
            if "HNSW" in self.factory:
                faiss.ParameterSpace().set_index_parameter(index, "efSearch", self.ef_search)
        else:
            nlist = self.nlist or max(1, min(n // 39, int(4 * np.sqrt(n))))
            quantizer = faiss.IndexFlatL2(self.dim)
            index = faiss.IndexIVFFlat(quantizer, self.dim, nlist)
            index.train(self.vectors)
            index.nprobe = min(self.nprobe, nlist)
            self._quantizer = quantizer  # keep it alive alongside the index
        index.add(self.vectors)
        return index

    def search(self, queries: np.ndarray, k: int = 10) -> SearchResult:
        """The ``k`` nearest references of each query (squared L2, best first).

        Raises:
            ShapeError: wrong query dimension. DatasetError: empty index. ConfigError: ``k`` is
                not a whole number >= 1.

        Example:
            >>> import numpy as np
            >>> index = ReferenceIndex(2)
            >>> index.add(np.eye(2, dtype=np.float32), ["a", "b"])
            >>> result = index.search(np.array([0.6, 0.8], np.float32), k=3)  # k above the size: padded
            >>> result.names, result.indices.tolist()
            ([['b', 'a', '']], [[1, 0, -1]])
        """
        k = check_k(k)
        q = np.ascontiguousarray(queries, dtype=np.float32)
        if q.ndim == 1:
            q = q[None]
        if q.ndim != 2 or q.shape[1] != self.dim:
            raise ShapeError("queries", q.shape, f"(Q, {self.dim})")
        if not self.names:
            raise DatasetError("the reference index is empty; add references first")
        if self._faiss is None:
            self._faiss = self._build()
        k_eff = min(k, len(self.names))
        if self.rerank and self.kind != "flat":
            distances, indices = self._reranked(q, k_eff)
        else:
            distances, indices = self._faiss.search(q, k_eff)  # type: ignore[attr-defined]
        if k_eff < k:
            distances = np.pad(distances, ((0, 0), (0, k - k_eff)), constant_values=np.inf)
            indices = np.pad(indices, ((0, 0), (0, k - k_eff)), constant_values=-1)
        distances = np.where(indices < 0, np.inf, distances).astype(np.float32)
        names = [[self.names[i] if i >= 0 else "" for i in row] for row in indices]
        return SearchResult(distances, indices.astype(np.int64), names)

    def _reranked(self, q: np.ndarray, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The approximate index's first ``rerank`` candidates, ordered by exact squared L2."""
        depth = min(max(k, self.rerank), len(self.names))
        _, candidates = self._faiss.search(q, depth)  # type: ignore[union-attr]
        distances = np.full(candidates.shape, np.inf, np.float32)
        for row, ids in enumerate(candidates):
            valid = ids >= 0
            diff = np.asarray(self.vectors[ids[valid]]) - q[row]
            distances[row, valid] = np.einsum("ij,ij->i", diff, diff)
        order = np.argsort(distances, axis=1, kind="stable")[:, :k]
        return np.take_along_axis(distances, order, 1), np.take_along_axis(candidates, order, 1)

    def save(self, directory: str | os.PathLike[str]) -> Path:
        """Write ``vectors.npy``, ``names.txt``, ``poses.txt`` (hloc format) and ``index.json``.

        Example:
            >>> import tempfile, numpy as np
            >>> index = ReferenceIndex(3)
            >>> index.add(np.eye(3, dtype=np.float32), ["a", "b", "c"])
            >>> ReferenceIndex.load(index.save(tempfile.mkdtemp())).names
            ['a', 'b', 'c']
        """
        from nightday.retrieve._formats import write_poses

        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        with atomic_write(directory / "vectors.npy") as handle:
            np.save(handle, self.vectors)
        with atomic_write(directory / "names.txt", "w") as handle:
            handle.write("".join(f"{n}\n" for n in self.names))
        write_poses(directory / "poses.txt", self.poses)
        meta = {"format": _FORMAT, "dim": self.dim, "kind": self.kind, "nlist": self.nlist, "nprobe": self.nprobe,
                "hnsw_m": self.hnsw_m, "ef_search": self.ef_search, "factory": self.factory, "rerank": self.rerank,
                "count": len(self.names), "encoder": self.encoder}
        with atomic_write(directory / "index.json", "w") as handle:
            json.dump(meta, handle, indent=2)
        return directory

    @classmethod
    def load(cls, directory: str | os.PathLike[str], mmap: bool = False) -> ReferenceIndex:
        """Load a directory written by :meth:`save`.

        Args:
            directory: the index folder.
            mmap: memory-map ``vectors.npy`` instead of reading it (read-only): the float32
                vectors stay on disk, read when the faiss index is built and for ``rerank``.

        Raises:
            DatasetError: missing or inconsistent files.

        Example:
            >>> import numpy as np, tempfile
            >>> index = ReferenceIndex(2)
            >>> index.add(np.eye(2, dtype=np.float32), ["a", "b"])
            >>> folder = index.save(tempfile.mkdtemp() + "/index")
            >>> ReferenceIndex.load(folder, mmap=True).search(np.array([[0, 1]], np.float32), k=1).names
            [['b']]
        """
        from nightday.retrieve._formats import read_poses

        directory = Path(directory)
        meta_path = directory / "index.json"
        if not meta_path.is_file():
            raise DatasetError(f"{directory}: not a nightday reference index (no index.json)")
        try:
            meta = json.loads(meta_path.read_text(encoding="utf-8"))
            if not isinstance(meta, dict):
                raise ValueError("not a JSON object")
        except (OSError, ValueError) as exc:
            raise DatasetError(f"{meta_path}: unreadable index description ({exc}); rebuild the index") from exc
        if meta.get("format") != _FORMAT:
            raise DatasetError(f"{meta_path}: unsupported index format {meta.get('format')!r}")
        try:
            index = cls(meta["dim"], meta["kind"], meta["nlist"], meta["nprobe"], meta["hnsw_m"], meta["ef_search"],
                        meta.get("factory"), meta.get("rerank", 0))
        except KeyError as exc:
            raise DatasetError(f"{meta_path}: missing field {exc}; rebuild the index") from exc
        index.encoder = meta.get("encoder")  # absent from indexes of nightday 0.1
        for name in ("vectors.npy", "names.txt"):
            if not (directory / name).is_file():
                raise DatasetError(f"{directory / name}: missing from the index folder; rebuild the index")
        try:
            vectors = np.load(directory / "vectors.npy", allow_pickle=False, mmap_mode="r" if mmap else None)
        except (OSError, ValueError, EOFError) as exc:
            raise DatasetError(f"{directory / 'vectors.npy'}: unreadable or truncated ({exc}); rebuild the index") from exc
        try:
            names = (directory / "names.txt").read_text(encoding="utf-8").splitlines()
        except (OSError, UnicodeDecodeError) as exc:
            raise DatasetError(f"{directory / 'names.txt'}: unreadable ({exc}); rebuild the index") from exc
        if len(names) != meta["count"] or len(vectors) != len(names):
            raise DatasetError(f"{directory}: {len(vectors)} vectors, {len(names)} names, index.json says {meta['count']}")
        if vectors.ndim != 2 or vectors.shape[1] != meta["dim"]:
            raise DatasetError(f"{directory / 'vectors.npy'}: shape {vectors.shape}, index.json says dim {meta['dim']}")
        poses_path = directory / "poses.txt"
        poses = read_poses(poses_path) if poses_path.is_file() and poses_path.stat().st_size else {}
        index.add(vectors, names, poses)
        return index

    def index_bytes(self) -> int:
        """Size of the faiss index as faiss serialises it (codes, lists, graph, quantizers).

        Example:
            >>> import numpy as np
            >>> index = ReferenceIndex(8)
            >>> index.add(np.eye(8, dtype=np.float32), [str(i) for i in range(8)])
            >>> index.index_bytes() >= 8 * 8 * 4  # flat: the float32 vectors themselves
            True
        """
        import faiss

        if self._faiss is None:
            self._faiss = self._build()
        return int(faiss.serialize_index(self._faiss).nbytes)  # type: ignore[arg-type]

    def __repr__(self) -> str:
        kind = f"factory={self.factory!r}" if self.factory else f"kind={self.kind!r}"
        return f"ReferenceIndex({len(self)} x {self.dim}, {kind}, poses={len(self.poses)})"


def _check_factory(factory: str, dim: int) -> None:
    """Fail at construction, not at the first search, on a factory string faiss rejects."""
    import faiss

    try:
        faiss.index_factory(dim, factory)
    except RuntimeError as exc:
        first = str(exc).strip().splitlines()[-1] if str(exc).strip() else ""
        raise ConfigError(f"faiss index factory {factory!r} is not valid for {dim}-D vectors ({first}); "
                          "see https://github.com/facebookresearch/faiss/wiki/The-index-factory") from exc
