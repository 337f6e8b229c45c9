"""hloc global-feature files: the layout hloc reads, real DenseVLAD through it, and bad files."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nightday.errors import ConfigError, DatasetError
from nightday.retrieve import (
    HlocGlobalFeatures,
    Localizer,
    read_hloc_global_features,
    write_hloc_global_features,
)

h5py = pytest.importorskip("h5py")


def hloc_names(path: Path) -> list[str]:
    """What ``hloc.utils.io.list_h5_names`` returns: the parent group of every dataset."""
    names = []
    with h5py.File(str(path), "r") as handle:
        def visit(_: str, obj: object) -> None:
            if isinstance(obj, h5py.Dataset):
                names.append(obj.parent.name.strip("/"))
        handle.visititems(visit)
    return sorted(set(names))


def hloc_descriptors(path: Path, names: list[str]) -> np.ndarray:
    """What ``hloc.pairs_from_retrieval.get_descriptors`` reads."""
    with h5py.File(str(path), "r", libver="latest") as handle:
        return np.stack([handle[n]["global_descriptor"].__array__() for n in names]).astype(np.float32)


@pytest.fixture(scope="module")
def gp_vectors(gardens_point: Path) -> tuple[list[str], np.ndarray]:
    from nightday.vlad import DenseVLAD

    names = [f"{side}/Image{i:03d}.jpg" for side in ("day_right", "night_right") for i in (10, 40)]
    vectors = DenseVLAD().encode_many([gardens_point / n for n in names], progress=False)
    return names, vectors


def test_layout_is_what_hloc_reads(tmp_path: Path, gp_vectors: tuple[list[str], np.ndarray]) -> None:
    names, vectors = gp_vectors
    path = write_hloc_global_features(tmp_path / "feats.h5", names, vectors, image_sizes=[(640, 360)] * len(names))
    assert hloc_names(path) == sorted(names)
    with h5py.File(str(path), "r") as handle:
        group = handle["day_right"]["Image010.jpg"]  # "/" in a name makes nested groups, as in hloc
        assert group["global_descriptor"].dtype == np.float16 and group["global_descriptor"].shape == (16384,)
        assert group["image_size"][()].tolist() == [640, 360]
    stored = hloc_descriptors(path, names)
    np.testing.assert_allclose(stored, vectors, atol=1e-3)  # float16 of unit-norm VLAD entries
    # hloc ranks by dot product: the night query's best day image is the same as nightday's L2 ranking.
    scores = stored[2:] @ stored[:2].T
    l2 = ((vectors[2:, None] - vectors[None, :2]) ** 2).sum(-1)
    assert scores.argmax(1).tolist() == l2.argmin(1).tolist()
    read_names, read_vectors = read_hloc_global_features(path, names)
    assert read_names == names and read_vectors.dtype == np.float32
    np.testing.assert_array_equal(read_vectors, stored)


def test_rewrite_replaces_groups_and_keeps_others(tmp_path: Path) -> None:
    path = tmp_path / "f.h5"
    write_hloc_global_features(path, ["a", "b"], np.ones((2, 3)), as_half=False)
    write_hloc_global_features(path, ["b"], np.full((1, 3), 2.0), as_half=False)
    names, vectors = read_hloc_global_features(path, ["a", "b"])
    assert vectors.tolist() == [[1.0] * 3, [2.0] * 3]
    with h5py.File(str(path), "r") as handle:
        assert handle["a"]["global_descriptor"].dtype == np.float32


def test_localizer_on_hloc_features(tmp_path: Path, gp_vectors: tuple[list[str], np.ndarray]) -> None:
    names, vectors = gp_vectors
    db, queries = tmp_path / "db.h5", tmp_path / "q.h5"
    write_hloc_global_features(db, names[:2], vectors[:2])
    write_hloc_global_features(queries, names[2:], vectors[2:])
    features = HlocGlobalFeatures(db, queries)
    localizer = Localizer(features, pca_dim=None, progress=False)
    localizer.build(names[:2])
    found = localizer.localize(names[2:], k=2, dual=False)
    expected = ((vectors[2:, None] - vectors[None, :2]) ** 2).sum(-1).argmin(1)
    assert [r.references[0] for r in found] == [names[i] for i in expected]
    with pytest.raises(ConfigError, match="dual=False"):
        localizer.localize(names[2:], dual=True)
    with pytest.raises(ConfigError, match="cannot encode pixels"):
        features.encode(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(DatasetError, match="no descriptor for"):
        features.encode("day_left/Image000.jpg")
    with pytest.raises(ConfigError, match="cannot translate"):
        Localizer(features, denoise="nlm")
    with pytest.raises(DatasetError, match="also in another"):
        HlocGlobalFeatures(db, db)


def test_wrong_layouts_are_named(tmp_path: Path) -> None:
    local = tmp_path / "local.h5"
    with h5py.File(str(local), "w") as handle:
        group = handle.create_group("a.jpg")
        group.create_dataset("keypoints", data=np.zeros((5, 2), np.float32))
        group.create_dataset("descriptors", data=np.zeros((128, 5), np.float32))
    with pytest.raises(DatasetError, match="not an hloc global-feature file"):
        read_hloc_global_features(local)
    with pytest.raises(DatasetError, match="has no 'global_descriptor'"):
        read_hloc_global_features(local, ["a.jpg"])
    text = tmp_path / "text.h5"
    text.write_text("not hdf5")
    with pytest.raises(DatasetError, match="not an HDF5 file"):
        read_hloc_global_features(text)
    with pytest.raises(DatasetError, match="no such hloc feature file"):
        read_hloc_global_features(tmp_path / "missing.h5")
    mixed = tmp_path / "mixed.h5"
    write_hloc_global_features(mixed, ["a"], np.ones((1, 3)))
    write_hloc_global_features(mixed, ["b"], np.ones((1, 4)))
    with pytest.raises(DatasetError, match="4-D descriptor"):
        read_hloc_global_features(mixed, ["a", "b"])
    with pytest.raises(DatasetError, match=r"no image named 'c' \(the file has e.g. 'a'\)"):
        read_hloc_global_features(mixed, ["c"])
    write_hloc_global_features(tmp_path / "three.h5", ["c"], np.ones((1, 3)))
    write_hloc_global_features(tmp_path / "four.h5", ["d"], np.ones((1, 4)))
    with pytest.raises(DatasetError, match=r"descriptors of different lengths \[3, 4\]"):
        HlocGlobalFeatures(tmp_path / "three.h5", tmp_path / "four.h5")
    with pytest.raises(DatasetError, match="image 'c' is also in another"):
        HlocGlobalFeatures(tmp_path / "three.h5", tmp_path / "three.h5")
    with pytest.raises(ConfigError, match="at least one .h5 file"):
        HlocGlobalFeatures()


def test_writing_refuses_mismatched_inputs(tmp_path: Path) -> None:
    from nightday.errors import ShapeError

    with pytest.raises(ShapeError, match=r"hloc global features: expected shape \(3, D\)"):
        write_hloc_global_features(tmp_path / "f.h5", ["a", "b", "c"], np.ones((2, 4)))
    with pytest.raises(DatasetError, match="names must be unique, 'a' is given twice"):
        write_hloc_global_features(tmp_path / "f.h5", ["a", "a"], np.ones((2, 4)))
    with pytest.raises(ShapeError, match="image_sizes"):
        write_hloc_global_features(tmp_path / "f.h5", ["a", "b"], np.ones((2, 4)), image_sizes=[(640, 480)])
    assert not (tmp_path / "f.h5").exists()  # refused before the file is created


def test_cli_vlad_writes_hloc_file(tmp_path: Path, gardens_point: Path) -> None:
    images = tmp_path / "imgs" / "night"
    images.mkdir(parents=True)
    for i in (3, 4):
        shutil.copy(gardens_point / "night_right" / f"Image{i:03d}.jpg", images / f"{i}.jpg")
    out = tmp_path / "feats.h5"
    result = subprocess.run([sys.executable, "-m", "nightday.cli", "vlad", str(tmp_path / "imgs"), "--out", str(out),
                             "--no-progress"], capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stderr
    names = hloc_names(out)
    assert len(names) == 2 and all(n.endswith(".jpg") for n in names)
    with h5py.File(str(out), "r") as handle:
        assert handle[names[0]]["image_size"][()].tolist() == [640, 360]
    assert np.allclose(np.linalg.norm(hloc_descriptors(out, names), axis=1), 1.0, atol=1e-2)
