"""Readers and writers of hloc, NVM, RobotCar Seasons and submission files, on files written here."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from nightday.errors import PoseFileError
from nightday.retrieve import (
    Pose,
    pose_error,
    read_nvm,
    read_pairs,
    read_poses,
    read_query_list,
    read_robotcar_v2_train,
    write_pairs,
    write_poses,
    write_submission,
)

Q90 = (math.cos(math.pi / 4), 0.0, math.sin(math.pi / 4), 0.0)


def test_pairs_round_trip_and_errors(tmp_path: Path) -> None:
    pairs = [("night/rear/1.jpg", "overcast/rear/5.jpg"), ("night/rear/1.jpg", "overcast/rear/6.jpg")]
    assert read_pairs(write_pairs(tmp_path / "pairs.txt", pairs)) == pairs
    (tmp_path / "bad.txt").write_text("# comment\nq.jpg\n")
    with pytest.raises(PoseFileError, match="bad.txt:2: expected 'query_name reference_name'"):
        read_pairs(tmp_path / "bad.txt")


def test_poses_round_trip_full_precision(tmp_path: Path) -> None:
    poses = {"a.jpg": Pose(Q90, (0.1234567890123, -2.0, 3.5)), "b.jpg": Pose((1, 0, 0, 0), (0, 0, 0))}
    back = read_poses(write_poses(tmp_path / "poses.txt", poses))
    assert back == poses
    (tmp_path / "bad.txt").write_text("a.jpg 1 0 0 0 1 2 x\n")
    with pytest.raises(PoseFileError, match="bad.txt:1: pose: cannot parse"):
        read_poses(tmp_path / "bad.txt")
    (tmp_path / "bad2.txt").write_text("a.jpg 5 0 0 0 1 2 3\n")
    with pytest.raises(PoseFileError, match="bad2.txt:1: quaternion"):
        read_poses(tmp_path / "bad2.txt")


def test_nvm_reader(tmp_path: Path) -> None:
    center = np.array([10.0, -5.0, 2.0])
    text = ("NVM_V3\n\n2\n"
            f"overcast-reference/rear/100.png 400.0 {Q90[0]} {Q90[1]} {Q90[2]} {Q90[3]} "
            f"{center[0]} {center[1]} {center[2]} -0.1 0\n"
            "overcast-reference/rear/200.png 400.0 1 0 0 0 0 0 0 0 0\n"
            "3\n1 2 3 255 255 255 1 0 1 2 3\n")
    (tmp_path / "ref.nvm").write_text(text)
    poses = read_nvm(tmp_path / "ref.nvm", image_suffix=".jpg")
    assert list(poses) == ["overcast-reference/rear/100.jpg", "overcast-reference/rear/200.jpg"]
    np.testing.assert_allclose(poses["overcast-reference/rear/100.jpg"].center, center, atol=1e-9)
    (tmp_path / "short.nvm").write_text("NVM_V3\n\n3\nimg.png 1 1 0 0 0 0 0 0 0 0\n")
    with pytest.raises(PoseFileError, match="ends after 1 of 3 cameras"):
        read_nvm(tmp_path / "short.nvm")


def test_robotcar_v2_train_reader(tmp_path: Path) -> None:
    truth = Pose(Q90, (1.0, 2.0, 3.0))
    c2w = truth.to_cam_to_world()
    line = "night/rear/1418235223450115.jpg " + " ".join(repr(float(v)) for v in c2w.ravel())
    (tmp_path / "robotcar_v2_train.txt").write_text(line + "\n")
    poses = read_robotcar_v2_train(tmp_path / "robotcar_v2_train.txt")
    assert pose_error(poses["night/rear/1418235223450115.jpg"], truth) == pytest.approx((0.0, 0.0), abs=1e-6)
    (tmp_path / "bad.txt").write_text("x.jpg " + " ".join(["2"] * 16) + "\n")
    with pytest.raises(PoseFileError, match="not a rotation"):
        read_robotcar_v2_train(tmp_path / "bad.txt")


def test_query_list_and_submission(tmp_path: Path) -> None:
    (tmp_path / "night_queries_with_intrinsics.txt").write_text(
        "night/rear/1.jpg SIMPLE_RADIAL 1024 1024 400 512 512 0\nnight/left/1.jpg SIMPLE_RADIAL 1024 1024 400 512 512 0\n")
    names = read_query_list(tmp_path / "night_queries_with_intrinsics.txt")
    assert names == ["night/rear/1.jpg", "night/left/1.jpg"]
    poses = {n: Pose((1, 0, 0, 0), (0, 0, 1)) for n in names}
    path = write_submission(tmp_path / "submission.txt", poses)
    assert path.read_text().splitlines() == ["rear/1.jpg 1.0 0.0 0.0 0.0 0.0 0.0 1.0"]
    with pytest.raises(PoseFileError, match="no pose of the 'rear' camera"):
        write_submission(tmp_path / "s2.txt", {"night/left/1.jpg": poses["night/left/1.jpg"]})


@pytest.mark.parametrize("name, text, reader, match", [
    ("p.txt", "a.jpg 1 0 0 0 0 0\n", read_poses, r"p.txt:1: expected 'name qw qx qy qz tx ty tz', got 7 fields"),
    ("p.txt", "a.jpg 1 0 0 0 0 0 0\n\na.jpg 1 0 0 0 1 0 0\n", read_poses, r"p.txt:3: duplicate pose for 'a.jpg'"),
    ("m.nvm", "", read_nvm, r"m.nvm: empty NVM file"),
    ("m.nvm", "NVM_V2\n1\n", read_nvm, r"m.nvm:1: expected the NVM_V3 header, got 'NVM_V2'"),
    ("m.nvm", "NVM_V3\n\nthree\n", read_nvm, r"m.nvm: missing or bad camera count"),
    ("m.nvm", "NVM_V3\n1\nimg.png 400 1 0 0\n", read_nvm, r"m.nvm:3: expected 'name f qw qx qy qz cx cy cz r 0', got 5"),
    ("t.txt", "a.jpg 1 0 0 0 0 1 0 0 0 0 1\n", read_robotcar_v2_train,
     r"t.txt:1: expected a name and 12 or 16 matrix entries, got 11"),
    ("t.txt", "a.jpg 2 0 0 0 0 1 0 0 0 0 1 0\n", read_robotcar_v2_train, r"t.txt:1: the 3x3 block is not a rotation"),
])
def test_malformed_pose_files_name_the_file_and_line(tmp_path: Path, name: str, text: str, reader: object,
                                                     match: str) -> None:
    (tmp_path / name).write_text(text)
    with pytest.raises(PoseFileError, match=match):
        reader(tmp_path / name)  # type: ignore[operator]


def test_read_pose_file_tells_the_formats_apart(tmp_path: Path) -> None:
    from nightday.retrieve import read_pose_file

    (tmp_path / "model.nvm").write_text("NVM_V3\n\n1\nrear/1.png 400 1 0 0 0 2 0 0 0 0\n")
    assert list(read_pose_file(tmp_path / "model.nvm", nvm_suffix=".jpg")) == ["rear/1.jpg"]
    assert list(read_pose_file(tmp_path / "model.nvm")) == ["rear/1.png"]
    (tmp_path / "train.txt").write_text("night/1.jpg 1 0 0 3 0 1 0 0 0 0 1 0\n")  # 3x4 camera-to-world
    np.testing.assert_allclose(read_pose_file(tmp_path / "train.txt")["night/1.jpg"].center, [3, 0, 0])
    (tmp_path / "hloc.txt").write_text("q.jpg 1 0 0 0 1 2 3\n")
    assert read_pose_file(tmp_path / "hloc.txt")["q.jpg"].tvec == (1, 2, 3)
    with pytest.raises(PoseFileError, match="is a directory, not a pose file nor a kapture dataset"):
        read_pose_file(tmp_path)
    with pytest.raises(PoseFileError, match="gone.txt: no such file"):
        read_pose_file(tmp_path / "gone.txt")
