"""Retrieval-aware training terms: which day images a night image should retrieve, and the losses.

A night training image with a position (RobotCar Seasons' training poses, or frame order
on a route such as Gardens Point) has *positives*, day images of the same place, and
*negatives*, day images of other places. The retrieval term pulls the DenseVLAD of the
translated night image towards its nearest positive and pushes it from its nearest
negative (a triplet loss on squared distances of unit vectors).
"""

from __future__ import annotations

import dataclasses
import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor

from nightday.errors import ConfigError, DatasetError

__all__ = ["RetrievalTargets", "softmax_retrieval_loss", "triplet_retrieval_loss"]


@dataclass(frozen=True)
class RetrievalTargets:
    """Night training images with the indices of their positive and negative day images.

    Attributes:
        night: night image paths.
        day: day image paths (positives and negatives index into it).
        positives: per night image, the day indices of the same place (at least one).
        negatives: per night image, the day indices of other places (at least one).
        databases: optional, one label per day image: the reference database it belongs to
            (e.g. ``"day_right"`` / ``"day_left"``, or one per traversal or camera). A
            localizer searches one database at a time, so with
            ``TrainConfig(retrieval_per_database=True)`` the retrieval term is computed inside
            each database and averaged, instead of over all day images at once. ``None``: one
            database.

    Example:
        >>> t = RetrievalTargets.from_frame_indices(["n0", "n9"], [0, 9], ["d0", "d1", "d9"], [0, 1, 9])
        >>> t.positives, t.negatives
        ([[0, 1], [2]], [[2], [0, 1]])
        >>> t.groups(0)
        [([0, 1], [2])]
    """

    night: list[str]
    day: list[str]
    positives: list[list[int]]
    negatives: list[list[int]]
    databases: list[str] | None = None

    def __post_init__(self) -> None:
        if not self.night:
            raise DatasetError("retrieval targets: no night images")
        if not (len(self.night) == len(self.positives) == len(self.negatives)):
            raise DatasetError(f"retrieval targets: {len(self.night)} night images but {len(self.positives)} "
                               f"positive and {len(self.negatives)} negative lists")
        for name, lists in (("positive", self.positives), ("negative", self.negatives)):
            for night, ids in zip(self.night, lists):
                if not ids:
                    raise DatasetError(f"retrieval targets: {night} has no {name} day image; widen the thresholds")
                bad = [i for i in ids if not 0 <= i < len(self.day)]
                if bad:
                    raise DatasetError(f"retrieval targets: {night} names day index {bad[0]}, outside 0-{len(self.day) - 1} "
                                       f"({len(self.day)} day images); fix its {name} list")
        if self.databases is not None:
            if len(self.databases) != len(self.day):
                raise DatasetError(f"retrieval targets: {len(self.databases)} database labels for "
                                   f"{len(self.day)} day images; give one label per day image")
            for index, night in enumerate(self.night):
                if not self.groups(index):
                    raise DatasetError(f"retrieval targets: {night} has no database holding both a positive and "
                                       "a negative day image; widen the thresholds or merge the databases")

    def with_databases(self, databases: Sequence[str]) -> RetrievalTargets:
        """The same targets with a database label per day image (see ``databases``).

        Example:
            >>> t = RetrievalTargets(["n"], ["r0", "r9", "l0", "l9"], [[0, 2]], [[1, 3]])
            >>> t.with_databases(["right", "right", "left", "left"]).groups(0)
            [([0], [1]), ([2], [3])]
        """
        return dataclasses.replace(self, databases=[str(d) for d in databases])

    def groups(self, index: int) -> list[tuple[list[int], list[int]]]:
        """Night image ``index``'s ``(positives, negatives)`` per database, in order of first positive.

        Databases without a positive or without a negative of this image are left out; without
        ``databases`` it is the one pair ``(positives[index], negatives[index])``.

        Example:
            >>> t = RetrievalTargets(["n"], ["r0", "r9"], [[0]], [[1]])
            >>> t.groups(0)  # without databases: the image's one (positives, negatives) pair
            [([0], [1])]
        """
        positives, negatives = self.positives[index], self.negatives[index]
        if self.databases is None:
            return [(positives, negatives)]
        labels = self.databases
        out = []
        for name in dict.fromkeys(labels[i] for i in positives):
            negative = [i for i in negatives if labels[i] == name]
            if negative:
                out.append(([i for i in positives if labels[i] == name], negative))
        return out

    def day_queries(self) -> RetrievalTargets:
        """The day images as queries of each other, from the night images' targets.

        Day image ``j`` is a query when some night image has it among its positives. Its
        positives are the day images that are positives of *every* such night image, and its
        negatives those that are negatives of every one of them; with ``databases``, both are
        taken from the other databases only (a day_right frame against day_left), so the
        term asks for retrieval across the change of viewpoint between them. Without
        ``databases`` ``j`` itself is left out of its positives. ``night`` holds the query
        day paths, which index :attr:`day` as ``day.index(path)``. This is what
        ``TrainConfig.lambda_synthetic_retrieval`` trains on: synthetic night of a day image
        retrieving the same place in another database.

        Raises:
            DatasetError: no day image has a positive and a negative.

        Example:
            >>> t = RetrievalTargets(["n0", "n9"], ["r0", "r9", "l0", "l9"], [[0, 2], [1, 3]], [[1, 3], [0, 2]],
            ...                      databases=["right", "right", "left", "left"])
            >>> q = t.day_queries()
            >>> q.night, q.positives, q.negatives
            (['r0', 'r9', 'l0', 'l9'], [[2], [3], [0], [1]], [[3], [2], [1], [0]])
        """
        queries: list[str] = []
        positives: list[list[int]] = []
        negatives: list[list[int]] = []
        nights_of: list[list[int]] = [[] for _ in self.day]  # the night images each day image is a positive of
        for n, ids in enumerate(self.positives):
            for i in ids:
                nights_of[i].append(n)
        for j, (path, nights) in enumerate(zip(self.day, nights_of)):
            if not nights:
                continue
            pos = set.intersection(*(set(self.positives[n]) for n in nights)) - {j}
            neg = set.intersection(*(set(self.negatives[n]) for n in nights))
            if self.databases is not None:
                own = self.databases[j]
                pos = {i for i in pos if self.databases[i] != own}
                neg = {i for i in neg if self.databases[i] != own}
                if not {self.databases[i] for i in pos} & {self.databases[i] for i in neg}:
                    continue
            if pos and neg:
                queries.append(path)
                positives.append(sorted(pos))
                negatives.append(sorted(neg))
        if not queries:
            raise DatasetError("retrieval targets: no day image has both a positive and a negative among the other "
                               "day images (with databases: in another database); widen the thresholds")
        return RetrievalTargets(queries, list(self.day), positives, negatives, self.databases)

    @classmethod
    def from_frame_indices(cls, night: Sequence[str | os.PathLike[str]], night_frames: Sequence[int],
                           day: Sequence[str | os.PathLike[str]], day_frames: Sequence[int],
                           positive_within: int = 2, negative_beyond: int = 5) -> RetrievalTargets:
        """Targets from positions along a route: frames within ``positive_within`` are the same place.

        Raises:
            DatasetError: a night frame without positive or negative.

        Example:
            >>> t = RetrievalTargets.from_frame_indices(["n10"], [10], ["d8", "d11", "d14", "d16"], [8, 11, 14, 16])
            >>> t.positives, t.negatives  # d14 is 4 frames away: neither
            ([[0, 1]], [[3]])
        """
        nf, df = np.asarray(night_frames), np.asarray(day_frames)
        gap = np.abs(nf[:, None] - df[None, :])
        return cls([str(p) for p in night], [str(p) for p in day],
                   [np.flatnonzero(row <= positive_within).tolist() for row in gap],
                   [np.flatnonzero(row > negative_beyond).tolist() for row in gap])

    @classmethod
    def from_positions(cls, night: Sequence[str | os.PathLike[str]], night_xyz: np.ndarray,
                       day: Sequence[str | os.PathLike[str]], day_xyz: np.ndarray,
                       positive_radius: float = 5.0, negative_radius: float = 25.0) -> RetrievalTargets:
        """Targets from camera centres (e.g. ``Pose.center`` of RobotCar Seasons' training poses).

        Args:
            night_xyz, day_xyz: ``(N, 3)`` and ``(M, 3)`` camera centres in metres.
            positive_radius: day images closer than this are positives.
            negative_radius: day images farther than this are negatives.

        Example:
            >>> import numpy as np
            >>> t = RetrievalTargets.from_positions(["n"], np.zeros((1, 3)), ["a", "b"], np.array([[1., 0, 0], [90, 0, 0]]))
            >>> t.positives, t.negatives
            ([[0]], [[1]])
        """
        if positive_radius > negative_radius:
            raise ConfigError(f"positive_radius {positive_radius} must not exceed negative_radius {negative_radius}")
        dist = np.linalg.norm(np.asarray(night_xyz, float)[:, None] - np.asarray(day_xyz, float)[None], axis=-1)
        return cls([str(p) for p in night], [str(p) for p in day],
                   [np.flatnonzero(row <= positive_radius).tolist() for row in dist],
                   [np.flatnonzero(row > negative_radius).tolist() for row in dist])

    def save(self, path: str | os.PathLike[str]) -> Path:
        """Write the targets as JSON (``night``, ``day``, ``positives``, ``negatives``, ``databases``).

        Example:
            >>> import tempfile
            >>> targets = RetrievalTargets.from_frame_indices(["n0"], [0], ["d0", "d9"], [0, 9])
            >>> again = RetrievalTargets.load(targets.save(tempfile.mkdtemp() + "/targets.json"))
            >>> again.positives, again.negatives
            ([[0]], [[1]])
        """
        from nightday.io import atomic_write

        path = Path(path)
        with atomic_write(path, "w") as handle:
            json.dump({"night": self.night, "day": self.day, "positives": self.positives,
                       "negatives": self.negatives, "databases": self.databases}, handle)
        return path

    @classmethod
    def load(cls, path: str | os.PathLike[str]) -> RetrievalTargets:
        """Read a file written by :meth:`save`.

        Raises:
            DatasetError: missing or malformed file.

        Example:
            >>> import tempfile, pathlib
            >>> path = pathlib.Path(tempfile.mkdtemp()) / "targets.json"
            >>> _ = path.write_text('{"night": ["n0"]}')
            >>> RetrievalTargets.load(path)  # doctest: +ELLIPSIS
            Traceback (most recent call last):
              ...
            nightday.errors.DatasetError: ...targets.json: not a retrieval targets file ('day'); write one with ...
        """
        path = Path(path)
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            databases = data.get("databases")
            return cls(list(data["night"]), list(data["day"]), [list(map(int, p)) for p in data["positives"]],
                       [list(map(int, n)) for n in data["negatives"]],
                       None if databases is None else [str(d) for d in databases])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            raise DatasetError(f"{path}: not a retrieval targets file ({exc}); "
                               "write one with RetrievalTargets.save") from exc


def triplet_retrieval_loss(anchor: Tensor, positives: Tensor, negatives: Tensor, margin: float = 0.1) -> Tensor:
    """Triplet loss on squared L2 distances: nearest positive vs nearest (hardest) negative.

    Args:
        anchor: ``(D,)`` descriptor of the translated night image (with gradients).
        positives: ``(P, D)`` descriptors of its positive day images.
        negatives: ``(M, D)`` descriptors of its negative day images.
        margin: the wanted gap between the two squared distances.

    Returns:
        ``max(0, min_p ||a - p||^2 - min_n ||a - n||^2 + margin)``.

    Example:
        >>> import torch
        >>> a = torch.tensor([1.0, 0.0])
        >>> round(float(triplet_retrieval_loss(a, torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.0]]))), 4)
        2.1
    """
    d_pos = (positives - anchor).pow(2).sum(-1).min()
    d_neg = (negatives - anchor).pow(2).sum(-1).min()
    return torch.relu(d_pos - d_neg + margin)


def softmax_retrieval_loss(anchor: Tensor, positives: Tensor, negatives: Tensor, temperature: float = 0.05) -> Tensor:
    """Contrastive retrieval loss: minus the log of the positives' share of a softmax over places.

    Every day image gets the logit ``-||a - d||^2 / temperature``; the loss is
    ``-log(sum_pos exp(logit) / sum_all exp(logit))``, so it pushes the translation from
    every wrong place in proportion to how close it is (the triplet's hardest negative
    is the limit of a small temperature).

    Args:
        anchor: ``(D,)`` descriptor of the translated night image (with gradients).
        positives: ``(P, D)`` descriptors of its positive day images.
        negatives: ``(M, D)`` descriptors of its negative day images.
        temperature: softness, on squared distances of unit vectors (0 to 4).

    Example:
        >>> import torch
        >>> a = torch.tensor([1.0, 0.0])
        >>> near = softmax_retrieval_loss(a, torch.tensor([[1.0, 0.0]]), torch.tensor([[0.0, 1.0]]))
        >>> far = softmax_retrieval_loss(a, torch.tensor([[0.0, 1.0]]), torch.tensor([[1.0, 0.0]]))
        >>> bool(near < 0.01 < far)
        True
    """
    logits_pos = -(positives - anchor).pow(2).sum(-1) / temperature
    logits_neg = -(negatives - anchor).pow(2).sum(-1) / temperature
    return torch.logsumexp(torch.cat([logits_pos, logits_neg]), 0) - torch.logsumexp(logits_pos, 0)
