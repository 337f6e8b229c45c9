"""kapture files: records, trajectories with rigs, pairsfiles, global features; against hand-written files."""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest

from nightday.errors import PoseFileError
from nightday.retrieve import (
    Pose,
    read_kapture_global_features,
    read_kapture_pairs,
    read_kapture_poses,
    read_kapture_records,
    read_pose_file,
    write_kapture_global_features,
    write_kapture_pairs,
    write_kapture_records,
    write_kapture_trajectories,
)

HEADER = "# kapture format: 1.1\n"


def _kapture(root: Path, records: str, trajectories: str | None = None, rigs: str | None = None) -> Path:
    (root / "sensors").mkdir(parents=True)
    (root / "sensors" / "records_camera.txt").write_text(HEADER + "# timestamp, device_id, image_path\n" + records)
    if trajectories is not None:
        (root / "sensors" / "trajectories.txt").write_text(
            HEADER + "# timestamp, device_id, qw, qx, qy, qz, tx, ty, tz\n" + trajectories)
    if rigs is not None:
        (root / "sensors" / "rigs.txt").write_text(HEADER + "# rig_device_id, sensor_device_id, qw, ...\n" + rigs)
    return root


def test_camera_poses_come_from_trajectories_and_through_rigs(tmp_path: Path) -> None:
    c, s = math.cos(math.pi / 4), math.sin(math.pi / 4)  # a rig turned 90 degrees about z: q = (cos 45, 0, 0, sin 45)
    root = _kapture(
        tmp_path / "map",
        "0, cam_a, map/a.jpg\n1, left, map/b_left.jpg\n1, right, map/b_right.jpg\n2, left, map/c.jpg\n",
        # cam_a directly; the rig at timestamp 1 only, its centre at (-10, 0, 0)
        f"0, cam_a, 1, 0, 0, 0, 0.5, 0, 0\n1, rig, {c}, 0, 0, {s}, 0, 10, 0\n",
        # each camera 1 m either side of the rig along the rig's x axis, same orientation
        "rig, left, 1, 0, 0, 0, 1, 0, 0\nrig, right, 1, 0, 0, 0, -1, 0, 0\n")
    poses = read_kapture_poses(root)
    assert sorted(poses) == ["map/a.jpg", "map/b_left.jpg", "map/b_right.jpg"]  # c.jpg: no pose at timestamp 2
    assert poses["map/a.jpg"].tvec == (0.5, 0.0, 0.0)
    rig = Pose((c, 0.0, 0.0, s), (0.0, 10.0, 0.0))
    np.testing.assert_allclose(rig.center, [-10, 0, 0], atol=1e-12)
    # a camera centre in the rig frame (-R_cr^T t_cr = -t_cr here), carried to the world by the rig's pose
    for image, offset in (("map/b_left.jpg", [-1, 0, 0]), ("map/b_right.jpg", [1, 0, 0])):
        expected = rig.center + rig.rotation.T @ np.array(offset, float)
        np.testing.assert_allclose(poses[image].center, expected, atol=1e-12)
        np.testing.assert_allclose(poses[image].rotation, rig.rotation, atol=1e-12)
    assert read_pose_file(root) == poses  # a kapture folder is a pose file for `nightday index --poses`


def test_malformed_files_name_file_and_line(tmp_path: Path) -> None:
    root = _kapture(tmp_path / "a", "0, cam, a.jpg\nx, cam, b.jpg\n")
    with pytest.raises(PoseFileError, match=r"records_camera.txt:4: timestamp 'x' is not an integer"):
        read_kapture_records(root)
    root = _kapture(tmp_path / "b", "0, cam, a.jpg\n0, cam, a.jpg\n")
    with pytest.raises(PoseFileError, match=r"records_camera.txt:4: 'a.jpg' is recorded twice"):
        read_kapture_records(root)
    root = _kapture(tmp_path / "c", "0, cam, a.jpg\n", "0, cam, 1, 0, 0, 0, 0, 0\n")
    with pytest.raises(PoseFileError, match=r"trajectories.txt:3: expected 'timestamp, device_id, qw"):
        read_kapture_poses(root)
    root = _kapture(tmp_path / "d", "0, cam, a.jpg\n")
    with pytest.raises(PoseFileError, match="no such file.*not a kapture dataset with trajectories.txt"):
        read_kapture_poses(root)
    with pytest.raises(PoseFileError, match="not a pose file nor a kapture dataset"):
        read_pose_file(tmp_path)


def test_trajectories_round_trip_through_the_query_records(tmp_path: Path) -> None:
    records = {"query/2.jpg": (20, "cam1"), "query/1.jpg": (10, "cam0")}
    poses = {"query/2.jpg": Pose((0.5, 0.5, 0.5, 0.5), (1.25, -2.0, 3.0)),
             "query/1.jpg": Pose((1.0, 0.0, 0.0, 0.0), (0.1, 0.2, 0.3))}
    root = tmp_path / "q"
    write_kapture_records(root / "sensors" / "records_camera.txt", records)
    assert (root / "sensors" / "records_camera.txt").read_text().splitlines()[2] == "10, cam0, query/1.jpg"
    assert read_kapture_records(root) == records
    out = write_kapture_trajectories(root / "sensors" / "trajectories.txt", poses, records)
    lines = out.read_text().splitlines()
    assert lines[0] == HEADER.strip() and lines[2].startswith("10, cam0, ")  # ordered by timestamp
    back = read_kapture_poses(root)
    for name, pose in poses.items():
        np.testing.assert_allclose(back[name].qvec, pose.qvec, atol=1e-15)
        np.testing.assert_allclose(back[name].tvec, pose.tvec, atol=1e-15)
    with pytest.raises(PoseFileError, match="'query/3.jpg' has a pose but no camera record"):
        write_kapture_trajectories(tmp_path / "t.txt", {"query/3.jpg": poses["query/1.jpg"]}, records)


def test_pairsfile_round_trip_and_commas(tmp_path: Path) -> None:
    pairs = [("query/q.jpg", "map/a.jpg", 0.875), ("query/q.jpg", "map/b.jpg", -0.125)]
    path = write_kapture_pairs(tmp_path / "pairs.txt", pairs)
    assert path.read_text().splitlines()[0] == HEADER.strip()
    assert read_kapture_pairs(path) == pairs
    with pytest.raises(PoseFileError, match="must not contain a comma"):
        write_kapture_pairs(tmp_path / "bad.txt", [("a,b.jpg", "c.jpg", 1.0)])
    (tmp_path / "short.txt").write_text("q.jpg, a.jpg\n")
    with pytest.raises(PoseFileError, match="short.txt:1: expected 'query_image, mapping_image, score'"):
        read_kapture_pairs(tmp_path / "short.txt")


def test_global_features_are_raw_little_endian_float32(tmp_path: Path) -> None:
    vectors = np.random.default_rng(0).standard_normal((3, 16)).astype(np.float32)
    vectors[1] = np.nan  # a failed encoding is not written
    names = ["map/cam0/a.jpg", "map/cam0/b.jpg", "query/c.jpg"]
    folder = write_kapture_global_features(tmp_path, names, vectors)
    assert folder == tmp_path / "reconstruction" / "global_features" / "densevlad"
    assert (folder / "global_features.txt").read_text().splitlines()[-1] == "densevlad, float32, 16, L2"
    raw = (folder / "map" / "cam0" / "a.jpg.gfeat").read_bytes()
    assert raw == vectors[0].astype("<f4").tobytes() and len(raw) == 64
    assert not (folder / "map" / "cam0" / "b.jpg.gfeat").exists()
    np.testing.assert_array_equal(read_kapture_global_features(tmp_path, [names[0], names[2]]), vectors[[0, 2]])
    with pytest.raises(PoseFileError, match="no global feature for 'map/cam0/b.jpg'"):
        read_kapture_global_features(tmp_path, names)
    with pytest.raises(PoseFileError, match="plain folder name"):
        write_kapture_global_features(tmp_path, names, vectors, feature_type="a/b")


def test_global_features_header_is_written_once_for_chunks(tmp_path: Path) -> None:
    vectors = np.ones((2, 8), dtype=np.float32)
    folder = write_kapture_global_features(tmp_path, ["a.jpg"], vectors[:1])
    info = folder / "global_features.txt"
    first = info.stat().st_ino, info.stat().st_mtime_ns
    write_kapture_global_features(tmp_path, ["b.jpg"], vectors[1:])  # the next chunk of the same run
    assert (info.stat().st_ino, info.stat().st_mtime_ns) == first
    assert read_kapture_global_features(tmp_path, ["a.jpg", "b.jpg"]).shape == (2, 8)
    write_kapture_global_features(tmp_path, ["c.jpg"], np.ones((1, 4)))  # another size: a new header
    assert info.read_text().splitlines()[-1] == "densevlad, float32, 4, L2"


KAPTURE_WRITTEN = Path(__file__).resolve().parent.parent / "data" / "kapture_written"


def test_files_written_by_kapture_itself_read_as_kapture_resolves_them(tmp_path: Path) -> None:
    """The fixture was written by kapture 1.1.12 (``make.py`` beside it): its padded columns, its rig
    convention, and the camera poses ``kapture.rigs_remove`` computed from them."""
    expected = json.loads((KAPTURE_WRITTEN / "expected.json").read_text())
    root = KAPTURE_WRITTEN / "map"
    assert sorted(read_kapture_records(root)) == ["map/a.jpg", "map/b_left.jpg", "map/b_right.jpg", "map/c.jpg"]
    poses = read_kapture_poses(root)
    assert sorted(poses) == sorted(expected["poses"])  # c.jpg has no pose at its timestamp
    for name, pose in expected["poses"].items():
        np.testing.assert_allclose(poses[name].qvec, pose["qvec"], atol=1e-12, err_msg=name)
        np.testing.assert_allclose(poses[name].tvec, pose["tvec"], atol=1e-12, err_msg=name)
    names = sorted(expected["global_features"])
    vectors = np.array([expected["global_features"][n] for n in names], np.float32)
    np.testing.assert_array_equal(read_kapture_global_features(root, names), vectors)
    assert read_kapture_pairs(KAPTURE_WRITTEN / "pairs.txt") == [
        ("query/1.jpg", "map/a.jpg", 0.75), ("query/1.jpg", "map/b_left.jpg", 0.5)]
    # and what nightday writes is byte for byte what kapture wrote, where kapture's layout has no padding
    folder = write_kapture_global_features(tmp_path, names, vectors)
    for name in names:
        kapture_file = root / "reconstruction" / "global_features" / "densevlad" / f"{name}.gfeat"
        assert (folder / f"{name}.gfeat").read_bytes() == kapture_file.read_bytes()
    assert (folder / "global_features.txt").read_text() == (kapture_file.parents[1] / "global_features.txt").read_text()
    ours = write_kapture_pairs(tmp_path / "pairs.txt", read_kapture_pairs(KAPTURE_WRITTEN / "pairs.txt"))
    assert ours.read_text() == (KAPTURE_WRITTEN / "pairs.txt").read_text()
