"""`nightday vlad` / `nightday index` under torchrun (2 gloo processes) equal one process, and resume."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nightday._distributed import Shard, gather, process_group
from nightday.retrieve import ReferenceIndex


def run(*args: str, ranks: int = 0) -> subprocess.CompletedProcess[str]:
    launcher = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={ranks}",
                "-m", "nightday.cli"] if ranks else [sys.executable, "-m", "nightday.cli"]
    return subprocess.run([*launcher, *args, "--no-progress"], capture_output=True, text=True, timeout=600)


@pytest.fixture()
def images(tmp_path: Path, gardens_point: Path) -> Path:
    folder = tmp_path / "imgs"
    folder.mkdir()
    for i in (1, 2, 3, 4, 5):
        shutil.copy(gardens_point / "day_right" / f"Image{i:03d}.jpg", folder / f"d{i}.jpg")
    return folder


def test_shards_partition_the_items() -> None:
    items = list(range(11))
    parts = [Shard(r, 3).part(items) for r in range(3)]
    assert sorted(x for p in parts for x in p) == items and max(map(len, parts)) - min(map(len, parts)) <= 1
    with process_group() as shard:
        assert shard == Shard(0, 1) and gather(shard, [1, 2]) == [1, 2]


def test_vlad_on_two_processes_equals_one_and_resumes(tmp_path: Path, images: Path) -> None:
    (images / "broken.jpg").write_bytes(b"not an image")
    two = run("vlad", str(images), "--out", str(tmp_path / "two.npy"), "--max-side", "320", ranks=2)
    assert two.returncode != 0 and "failed: broken.jpg" in two.stdout  # every rank's failures reach rank 0
    assert "on 2 processes" in two.stdout
    assert run("vlad", str(images), "--out", str(tmp_path / "one.npy"), "--max-side", "320").returncode == 1
    np.testing.assert_array_equal(np.load(tmp_path / "two.npy"), np.load(tmp_path / "one.npy"))
    assert (tmp_path / "two.names.txt").read_text() == (tmp_path / "one.names.txt").read_text()
    assert not (tmp_path / "two.npy.parts" / "assembled.npy").exists()
    (images / "broken.jpg").unlink()
    shutil.copy(images / "d1.jpg", images / "d6.jpg")
    again = run("vlad", str(images), "--out", str(tmp_path / "two.npy"), "--max-side", "320", ranks=2)
    assert again.returncode == 0, again.stderr[-2000:]
    assert "5 already encoded, 1 to encode" in again.stdout  # the interrupted / partial run resumes
    assert np.load(tmp_path / "two.npy").shape == (6, 16384)


def test_index_on_two_processes_equals_one(tmp_path: Path, images: Path) -> None:
    for ranks, name in ((2, "two"), (0, "one")):
        result = run("index", str(images), "--out", str(tmp_path / name), "--max-side", "320", "--pca-dim", "3",
                     ranks=ranks)
        assert result.returncode == 0, result.stderr[-2000:]
    two, one = ReferenceIndex.load(tmp_path / "two"), ReferenceIndex.load(tmp_path / "one")
    assert two.names == one.names and two.dim == 3
    np.testing.assert_allclose(two.vectors, one.vectors, atol=1e-5)  # PCA fitted once, on all references


def test_every_item_has_one_rank_whatever_is_cached_already() -> None:
    """Each rank's share is fixed before the cache is read: a rank that starts late, when
    another rank's first vectors are cached already, still takes its own items (splitting
    only the uncached items let such a rank compute another split and lose items)."""
    from nightday._cache import _shard_todo

    names = [f"i{k}" for k in range(7)]
    for cached in ([], ["i0"], ["i0", "i2", "i4"], names[:3], names):
        shares = [_shard_todo(names, cached.__contains__, Shard(rank, 2)) for rank in (0, 1)]
        done = {names.index(n) for n in cached}
        assert sorted(shares[0] + shares[1] + sorted(done)) == list(range(7))  # each item once
        assert set(shares[1]) == set(range(1, 7, 2)) - done  # rank 1's share does not move
