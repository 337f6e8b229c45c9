"""QueryBank: past queries' vectors, so that the hubness reduction works one query at a time."""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path
from typing import Any

import numpy as np

from nightday._checks import whole_number
from nightday.errors import ConfigError, DatasetError, ShapeError
from nightday.io import atomic_write

__all__ = ["QueryBank"]

logger = logging.getLogger(__name__)

_FORMAT = "nightday-query-bank-1"


class QueryBank:
    """The vectors of the last ``capacity`` queries, for ``Localizer.localize(csls_k=..., csls_bank=bank)``.

    The hubness reduction (CSLS) needs many queries at once: a reference's hubness is its mean
    distance to its ``csls_k`` nearest *queries*. A robot localizes one frame at a time, so with a
    bank each call measures hubness over the banked past queries together with its own, and then
    adds its own (unless ``update=False``); the oldest queries leave once more than ``capacity``
    are kept. A query's distance to a reference is the smaller of its views' (both views are kept
    with dual evaluation), as in a batch call.

    The vectors are those the index searches (after the encoder's PCA-whitening), so a bank
    belongs to one index: it records the index's encoder description and width at its first use
    and refuses another. It also records how its first queries were prepared (the translator's
    cache key, the pre-step, equalisation, the resize), and ``localize`` logs a warning when a
    call's queries are prepared otherwise: hubness is then measured against queries of another
    kind (a bank of raw queries makes other references look like hubs than a bank of
    translated ones); give each preparation its own bank. A query localized twice is banked twice.

    Which queries a bank holds matters. On Gardens Point (night_right 000-069 one at a time in
    frame order, each against a bank of the frames before it, docs/benchmarks.md) Recall@1 of
    non-local-means queries against day_right rose from 0.66 to 0.77 (0.79 for the batch), but
    against day_left the best denoised rows fell (non-local means 0.51 to 0.49, with the clip at
    200 0.60 to 0.54): a robot's last frames sit next to its right reference and make it look
    like a hub. A bank spread over the map, such as an earlier night drive of the route
    (``update=False``), is the case it is meant for, not measured there (one night sequence).

    Args:
        capacity: most queries kept (>= 1).
        update: whether ``localize`` adds its queries (``False``: a fixed bank, e.g. the queries
            of an earlier drive).

    Example:
        >>> import numpy as np
        >>> bank = QueryBank(capacity=2)
        >>> bank.add(np.eye(3, dtype=np.float32))  # three one-view queries: the oldest leaves
        >>> len(bank), bank.vectors.shape
        (2, (2, 3))
    """

    def __init__(self, capacity: int = 1000, update: bool = True) -> None:
        self.capacity = whole_number(capacity, "QueryBank capacity", 1, "queries kept")
        self.update = bool(update)
        self.space: dict[str, Any] | None = None  # the index's encoder and width, set at first use
        self.preparation: dict[str, Any] | None = None  # how the first banked queries were prepared
        self._warned: list[dict[str, Any]] = []  # preparations already warned about
        self._vectors = np.zeros((0, 0), np.float32)
        self._owners = np.zeros(0, np.int64)
        self._next = 0

    def __len__(self) -> int:
        return len(np.unique(self._owners))

    def __repr__(self) -> str:
        return f"QueryBank({len(self)} of {self.capacity} queries, {len(self._owners)} views)"

    @property
    def vectors(self) -> np.ndarray:
        """The banked views' vectors, oldest first, shape (views, dim); a copy.

        Example:
            >>> import numpy as np
            >>> bank = QueryBank()
            >>> bank.add(np.eye(2, dtype=np.float32))
            >>> bank.vectors[0, 0] = 7  # a copy: the bank is unchanged
            >>> bank.vectors.tolist()
            [[1.0, 0.0], [0.0, 1.0]]
        """
        return self._vectors.copy()

    @property
    def owners(self) -> np.ndarray:
        """Which query each row of :attr:`vectors` belongs to (increasing ids); a copy.

        Example:
            >>> import numpy as np
            >>> bank = QueryBank()
            >>> bank.add(np.ones((4, 3), np.float32), views=2)  # two queries with their flipped views
            >>> bank.add(np.ones((1, 3), np.float32))
            >>> bank.owners.tolist()
            [0, 0, 1, 1, 2]
        """
        return self._owners.copy()

    def add(self, vectors: np.ndarray, views: int = 1) -> None:
        """Bank queries: ``vectors`` holds ``views`` consecutive rows a query, in the index's space.

        Args:
            vectors: (queries * views, dim) finite vectors.
            views: rows a query (2 for a query and its flipped view).

        Example:
            >>> import numpy as np
            >>> bank = QueryBank()
            >>> bank.add(np.eye(4, dtype=np.float32), views=2)  # two queries, each with its flipped view
            >>> len(bank), bank.owners.tolist()
            (2, [0, 0, 1, 1])
            >>> bank.add(np.eye(3, 4, dtype=np.float32), views=2)
            Traceback (most recent call last):
              ...
            nightday.errors.ConfigError: QueryBank.add: views must divide the 3 rows, got 2
        """
        rows = np.asarray(vectors, np.float32)
        if rows.ndim != 2 or (self._vectors.shape[1] and rows.shape[1] != self._vectors.shape[1]):
            width = self._vectors.shape[1] or "dim"
            raise ShapeError("QueryBank.add vectors", rows.shape, f"(queries * views, {width})",
                             "give the vectors the index searches, one row a query view")
        if isinstance(views, bool) or not isinstance(views, (int, np.integer)) or views < 1 or len(rows) % views:
            raise ConfigError(f"QueryBank.add: views must divide the {len(rows)} rows, got {views!r}")
        if not np.isfinite(rows).all():
            raise ConfigError("QueryBank.add: the vectors must be finite (leave out the queries that failed)")
        self._append(rows, self._next + np.arange(len(rows)) // views)

    def _rows(self) -> tuple[np.ndarray, np.ndarray, int]:
        """The banked rows, their query ids and the most views a query has (no copies)."""
        most = int(np.unique(self._owners, return_counts=True)[1].max()) if len(self._owners) else 1
        return self._vectors, self._owners, most

    def _append(self, rows: np.ndarray, owners: np.ndarray) -> None:
        """Bank ``rows`` under fresh ids, one per distinct value of ``owners``, then drop the oldest."""
        if not len(rows):
            return
        _, fresh = np.unique(owners, return_inverse=True)
        self._vectors = rows.copy() if not self._vectors.size else np.concatenate([self._vectors, rows])
        self._owners = np.concatenate([self._owners, self._next + fresh.astype(np.int64)])
        self._next += int(fresh.max()) + 1
        ids = np.unique(self._owners)
        if len(ids) > self.capacity:  # the oldest ids leave
            keep = self._owners >= ids[-self.capacity]
            self._vectors, self._owners = self._vectors[keep], self._owners[keep]

    def check_space(self, space: dict[str, Any]) -> None:
        """Take ``space`` (the index's encoder description and width) or refuse one the bank was not filled in.

        Example:
            >>> bank = QueryBank()
            >>> bank.check_space({"encoder": "a", "dim": 4})  # the first index the bank serves
            >>> bank.check_space({"encoder": "b", "dim": 4})  # doctest: +ELLIPSIS
            Traceback (most recent call last):
              ...
            nightday.errors.ConfigError: this QueryBank holds queries of another index ({'encoder': 'a', ...}), not of ...
        """
        if self.space is None:
            self.space = dict(space)
        elif self.space != space:
            raise ConfigError(f"this QueryBank holds queries of another index ({self.space}), not of {space}: "
                              "give each index its own bank")
        if self._vectors.size and self._vectors.shape[1] != space.get("dim"):
            raise ConfigError(f"this QueryBank holds {self._vectors.shape[1]}-D vectors and the index "
                              f"{space.get('dim')}-D ones: give each index its own bank")

    def check_preparation(self, preparation: dict[str, Any]) -> bool:
        """Take ``preparation`` (how a call's queries are prepared) for an empty bank, or compare it
        with the banked queries'; a difference is logged as a warning, once per preparation.

        Returns:
            Whether the call's queries are prepared as the banked ones (True for an empty bank).

        Example:
            >>> bank = QueryBank()
            >>> bank.check_preparation({"denoise": "nlm"}), bank.preparation
            (True, {'denoise': 'nlm'})
        """
        if self.preparation is None or not len(self._owners):
            self.preparation = dict(preparation)
            return True
        if self.preparation == preparation:
            return True
        if preparation not in self._warned:
            self._warned.append(dict(preparation))
            logger.warning("this QueryBank's queries were prepared with %s and this call's with %s: their "
                           "hubness is measured against queries of another kind; give each preparation its "
                           "own bank", self.preparation, preparation)
        return False

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the bank (``.npz``); :meth:`load` reads it back.

        Example:
            >>> import tempfile, numpy as np
            >>> bank = QueryBank(capacity=5)
            >>> bank.add(np.ones((2, 3), np.float32), views=2)
            >>> path = bank.save(tempfile.mkdtemp() + "/bank.npz")
            >>> len(QueryBank.load(path))
            1
        """
        path = Path(path)
        if path.suffix != ".npz":
            raise ConfigError(f"{path}: a QueryBank is saved as .npz; give a path ending in .npz")
        meta = {"format": _FORMAT, "capacity": self.capacity, "update": self.update, "space": self.space,
                "preparation": self.preparation, "next": self._next}
        with atomic_write(path) as handle:
            np.savez(handle, vectors=self._vectors, owners=self._owners, meta=np.array(json.dumps(meta)))
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> QueryBank:
        """Read a bank written by :meth:`save`.

        Example:
            >>> import tempfile, numpy as np
            >>> bank = QueryBank(capacity=3, update=False)
            >>> bank.add(np.eye(2, dtype=np.float32))
            >>> again = QueryBank.load(bank.save(tempfile.mkdtemp() + "/bank.npz"))
            >>> again.capacity, again.update, again.owners.tolist()
            (3, False, [0, 1])
            >>> QueryBank.load(tempfile.mkdtemp() + "/missing.npz")  # doctest: +ELLIPSIS
            Traceback (most recent call last):
              ...
            nightday.errors.DatasetError: .../missing.npz: not a QueryBank written by QueryBank.save (...)
        """
        path = Path(path)
        try:
            with np.load(path, allow_pickle=False) as data:
                meta = json.loads(str(data["meta"]))
                vectors, owners = data["vectors"].astype(np.float32), data["owners"].astype(np.int64)
        except (OSError, KeyError, ValueError) as exc:
            raise DatasetError(f"{path}: not a QueryBank written by QueryBank.save ({exc})") from exc
        if meta.get("format") != _FORMAT or len(vectors) != len(owners):
            raise DatasetError(f"{path}: not a QueryBank written by QueryBank.save (format {meta.get('format')!r})")
        bank = cls(meta["capacity"], meta["update"])
        bank.space = meta["space"]
        bank.preparation = meta.get("preparation")  # None in banks saved before it was recorded
        bank._vectors, bank._owners, bank._next = vectors, owners, int(meta["next"])
        logger.info("query bank %s: %d queries", path, len(bank))
        return bank
