"""Sharded jobs under ``torchrun``: which part of the work this process does, and meeting the others.

``nightday vlad`` and ``nightday index`` run unchanged under ``torchrun --nproc_per_node N``:
:func:`process_group` joins torch.distributed (gloo on CPU, NCCL when the job's device is
CUDA) from the environment torchrun sets, rank 0 lists the items not yet in the shared
per-item cache and sends that list to the others (:func:`broadcast`), each rank encodes
``missing[rank::world]`` into the cache (so an interrupted run resumes with its remaining work
split evenly, and a failed rank leaves only finished, atomically written vectors behind),
:func:`gather` is the meeting point, and rank 0 alone merges and writes the outputs. Outside
torchrun every helper is the single-process identity.

Example:
    >>> with process_group() as shard:
    ...     shard.rank, shard.world, shard.part(list("abcde"))
    (0, 1, ['a', 'b', 'c', 'd', 'e'])
"""

from __future__ import annotations

import contextlib
import datetime
import logging
import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from typing import Any, TypeVar

__all__ = ["Shard", "process_group", "gather", "broadcast", "rank_device"]

logger = logging.getLogger(__name__)

T = TypeVar("T")

#: How long ranks wait for each other at the meeting point (encoding shards can be uneven).
TIMEOUT = datetime.timedelta(hours=12)


@dataclass(frozen=True)
class Shard:
    """This process's place in a job: ``rank`` of ``world`` processes.

    Example:
        >>> Shard(1, 2).part([0, 1, 2, 3, 4])
        [1, 3]
    """

    rank: int = 0
    world: int = 1

    @property
    def is_main(self) -> bool:
        """Whether this process merges and writes the outputs (rank 0)."""
        return self.rank == 0

    def part(self, items: Sequence[T]) -> list[T]:
        """This rank's items: every ``world``-th one from ``rank`` (balanced, order-independent)."""
        return list(items[self.rank :: self.world])


def _world_from_env() -> int:
    try:
        return int(os.environ.get("WORLD_SIZE", "1"))
    except ValueError:
        return 1


def rank_device(device: str | None) -> str | None:
    """The device of this rank: ``cuda`` becomes ``cuda:LOCAL_RANK`` under torchrun.

    Example:
        >>> rank_device("cpu")
        'cpu'
    """
    if device in ("cuda", "gpu") and _world_from_env() > 1:
        return f"cuda:{int(os.environ.get('LOCAL_RANK', '0'))}"
    return device


@contextlib.contextmanager
def process_group(device: str | None = None) -> Iterator[Shard]:
    """Join the torchrun job this process belongs to (if any) for the duration of the block.

    Args:
        device: the job's torch device; a CUDA device selects NCCL, anything else gloo.

    Yields:
        This process's :class:`Shard` (``Shard(0, 1)`` outside torchrun).
    """
    world = _world_from_env()
    if world <= 1:
        yield Shard()
        return
    import torch
    import torch.distributed as dist

    if dist.is_initialized():
        yield Shard(dist.get_rank(), dist.get_world_size())
        return
    cuda = device is not None and str(device).startswith("cuda") and torch.cuda.is_available()
    if cuda:
        torch.cuda.set_device(int(os.environ.get("LOCAL_RANK", "0")))
    dist.init_process_group("nccl" if cuda else "gloo", timeout=TIMEOUT)
    shard = Shard(dist.get_rank(), dist.get_world_size())
    logger.info("rank %d of %d (%s)", shard.rank, shard.world, dist.get_backend())
    try:
        yield shard
    finally:
        dist.destroy_process_group()


def gather(shard: Shard, items: list[Any]) -> list[Any]:
    """Every rank's ``items`` concatenated in rank order; also the point where ranks wait for each other.

    Example:
        >>> gather(Shard(), ["only"])
        ['only']
    """
    if shard.world <= 1:
        return list(items)
    import torch.distributed as dist

    everyone: list[list[Any] | None] = [None] * shard.world
    dist.all_gather_object(everyone, items)
    return [item for part in everyone for item in (part or [])]


def broadcast(shard: Shard, value: Any) -> Any:
    """Rank 0's ``value`` on every rank (the others' ``value`` is ignored); ranks wait for rank 0 here.

    Example:
        >>> broadcast(Shard(), [3, 5])
        [3, 5]
    """
    if shard.world <= 1:
        return value
    import torch.distributed as dist

    box = [value if shard.is_main else None]
    dist.broadcast_object_list(box, src=0)
    return box[0]
