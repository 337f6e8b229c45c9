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
    # Two new images at positions 0 and 4 of the sorted names, both in rank 0's half of a
    # split of all items: the ranks split what is missing instead, one each.
    for name in ("d0.jpg", "d3b.jpg"):
        shutil.copy(images / "d2.jpg", images / name)
    third = run("-v", "vlad", str(images), "--out", str(tmp_path / "two.npy"), "--max-side", "320", ranks=2)
    assert third.returncode == 0, third.stderr[-2000:]
    assert "6 already encoded, 2 to encode" in third.stdout
    for rank in (0, 1):
        assert f"1 items encoded, 0 failed (rank {rank} of 2)" in third.stderr
    assert (tmp_path / "two.names.txt").read_text().split()[:5] == ["d0.jpg", "d1.jpg", "d2.jpg", "d3.jpg", "d3b.jpg"]


def test_index_on_two_processes_equals_one(tmp_path: Path, images: Path) -> None:
    for ranks, name in ((2, "two"), (0, "one")):
        result = run("index", str(images), "--out", str(tmp_path / name), "--max-side", "320", "--pca-dim", "3",
                     ranks=ranks)
        assert result.returncode == 0, result.stderr[-2000:]
    two, one = ReferenceIndex.load(tmp_path / "two"), ReferenceIndex.load(tmp_path / "one")
    assert two.names == one.names and two.dim == 3
    np.testing.assert_allclose(two.vectors, one.vectors, atol=1e-5)  # PCA fitted once, on all references
    (images / "broken.jpg").write_bytes(b"not an image")
    partial = run("index", str(images), "--out", str(tmp_path / "partial"), "--max-side", "320", "--pca-dim", "3",
                  ranks=2)
    assert partial.returncode != 0 and "failed: broken.jpg: " in partial.stdout  # rank 0 names it, with its error
    assert ReferenceIndex.load(tmp_path / "partial").names == one.names  # and saves the others


def test_a_single_process_encodes_every_missing_item() -> None:
    from nightday._cache import _shard_todo

    names = [f"i{k}" for k in range(7)]
    for cached in ([], ["i0"], ["i0", "i2", "i4"], names):
        assert _shard_todo(names, cached.__contains__, Shard()) == [i for i, n in enumerate(names) if n not in cached]
