"""Regression tests of the hostile-input probe: every failure is a NightdayError that names the input."""

from __future__ import annotations

import json
import pickle
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nightday.errors import (
    CheckpointError,
    DatasetError,
    ImageReadError,
    NightdayError,
    OutputError,
    PCAError,
    PoseFileError,
    ShapeError,
)


def run_cli(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "nightday.cli", *args], capture_output=True, text=True)


def test_decompression_bomb_is_an_image_error_and_skipped(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from nightday.io import read_rgb
    from nightday.vlad import DenseVLAD

    bomb = tmp_path / "bomb.png"
    Image.new("RGB", (120, 120)).save(bomb)
    good = tmp_path / "good.png"
    Image.new("RGB", (40, 40)).save(good)
    monkeypatch.setattr(Image, "MAX_IMAGE_PIXELS", 3000)  # 14400 px > 2x the limit: PIL's DecompressionBombError
    with pytest.raises(ImageReadError, match="bomb.png.*MAX_IMAGE_PIXELS"):
        read_rgb(bomb)
    failures: list = []
    out = DenseVLAD().encode_many([bomb, good], workers=1, on_error="skip", failures=failures, progress=False)
    assert [f.index for f in failures] == [0] and np.isfinite(out[1]).all()


def test_outputs_are_checked_before_the_work(tmp_path: Path, gardens_point: Path,
                                            monkeypatch: pytest.MonkeyPatch) -> None:
    image = gardens_point / "night_right" / "Image000.jpg"
    (tmp_path / "X.npy").mkdir()
    result = run_cli("vlad", str(image), "--out", str(tmp_path / "X.npy"), "--no-progress")
    assert result.returncode == 1 and "is a directory" in result.stderr
    assert not (tmp_path / "X.npy.parts").exists()  # nothing was encoded
    (tmp_path / "file").write_text("")
    blocked = run_cli("index", str(image), "--out", str(tmp_path / "file" / "idx"))
    assert blocked.returncode == 1 and "cannot create the output folder" in blocked.stderr
    from nightday.io import check_output

    with pytest.raises(OutputError, match="not a directory|cannot create"):
        check_output(tmp_path / "file" / "v.npy")
    # a translation folder and a training run folder that are files (a FileExistsError traceback each)
    from nightday.translate import TRAIN_PRESETS, ComboGenerator, GeneratorConfig, Trainer, Translator

    with pytest.raises(OutputError, match="file: exists and is not a directory"):
        Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1))).translate_directory(image.parent, tmp_path / "file")
    with pytest.raises(OutputError, match="file: exists and is not a directory"):
        Trainer(TRAIN_PRESETS["tiny"], [gardens_point / "day_right"], [image.parent], tmp_path / "file", device="cpu")
    # the demo's report folder, before its minutes of work (it failed at the end, a FileExistsError)
    import nightday.demo

    def no_demo() -> None:
        raise AssertionError("the demo ran before its --out was checked")

    monkeypatch.setattr(nightday.demo, "demo_data_dir", no_demo)
    with pytest.raises(OutputError, match="file: exists and is not a directory"):
        nightday.demo.run_demo(tmp_path / "file", quick=True)


def test_damaged_pca_and_checkpoint_files(tmp_path: Path, todaygan_fixture: Path) -> None:
    from nightday.translate import ComboGenerator, GeneratorConfig, Translator, load_generator, save_generator
    from nightday.vlad import PCAWhitening

    # what a user tries first: an original .pth file, a shipped name without pretrained()
    with pytest.raises(CheckpointError, match=r"150_net_G0.pth: not a safetensors file .*loads with its folder"):
        Translator.from_checkpoint(todaygan_fixture / "150_net_G0.pth")
    with pytest.raises(CheckpointError, match=r"use Translator.pretrained\('gardens-point'\)"):
        Translator.from_checkpoint("gardens-point")

    pca = PCAWhitening(dim=2).fit(np.random.default_rng(0).standard_normal((5, 4)).astype(np.float32))
    path = pca.save(tmp_path / "pca.npz")
    (tmp_path / "truncated.npz").write_bytes(path.read_bytes()[:200])
    with pytest.raises(PCAError, match="truncated.npz"):
        PCAWhitening.load(tmp_path / "truncated.npz")
    np.savez(tmp_path / "other.npz", components=np.zeros((2, 4)))
    with pytest.raises(PCAError, match="other.npz"):
        PCAWhitening.load(tmp_path / "other.npz")

    from safetensors.torch import save_file

    g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
    tensors = {k: v.contiguous() for k, v in g.state_dict().items()}
    save_file(tensors, str(tmp_path / "bad_json.safetensors"), metadata={"nightday": "{not json"})
    with pytest.raises(CheckpointError, match="not valid JSON"):
        load_generator(tmp_path / "bad_json.safetensors")
    save_file(tensors, str(tmp_path / "no_config.safetensors"),
              metadata={"nightday": json.dumps({"format": "nightday.ComboGenerator/1"})})
    with pytest.raises(CheckpointError, match="no generator config"):
        load_generator(tmp_path / "no_config.safetensors")
    assert load_generator(save_generator(g, tmp_path / "ok.safetensors")).config == g.config


def test_damaged_index_folders(tmp_path: Path) -> None:
    from nightday.retrieve import ReferenceIndex

    index = ReferenceIndex(4)
    index.add(np.eye(4, dtype=np.float32), ["a", "b", "c", "d"])
    folder = index.save(tmp_path / "idx")
    meta = json.loads((folder / "index.json").read_text())
    names = (folder / "names.txt").read_bytes()
    for damage, match in ((lambda: (folder / "names.txt").write_text("a\nb\nc\n"), "3 names, index.json says 4"),
                          (lambda: (folder / "names.txt").write_bytes(b"a\n\xff\xfe\nc\nd\n"), "names.txt: unreadable"),
                          (lambda: (folder / "index.json").write_text(json.dumps({**meta, "dim": 5})),
                           "shape \\(4, 4\\), index.json says dim 5"),
                          (lambda: (folder / "index.json").write_text(json.dumps({**meta, "format": 99})),
                           "unsupported index format 99"),
                          (lambda: (folder / "index.json").write_text(json.dumps({k: v for k, v in meta.items()
                                                                                  if k != "nprobe"})),
                           "missing field 'nprobe'"),
                          (lambda: (folder / "index.json").write_text("[1, 2]"), "not a JSON object")):
        damage()
        with pytest.raises(DatasetError, match=match):
            ReferenceIndex.load(folder)
        (folder / "index.json").write_text(json.dumps(meta))
        (folder / "names.txt").write_bytes(names)
    assert ReferenceIndex.load(folder).names == ["a", "b", "c", "d"]
    with pytest.raises(DatasetError, match=r"NaN or inf for 1 references \('x'; failed encodings\?\)"):
        ReferenceIndex(4).add(np.full((1, 4), np.nan, np.float32), ["x"])
    with pytest.raises(ShapeError, match=r"expected shape \(2, 4\)"):
        ReferenceIndex(4).add(np.eye(4, dtype=np.float32), ["x", "y"])
    (folder / "vectors.npy").write_bytes((folder / "vectors.npy").read_bytes()[:100])
    with pytest.raises(DatasetError, match="vectors.npy"):
        ReferenceIndex.load(folder)
    (folder / "vectors.npy").unlink()
    with pytest.raises(DatasetError, match="vectors.npy: missing"):
        ReferenceIndex.load(folder)
    (folder / "index.json").write_text("{broken")
    with pytest.raises(DatasetError, match="index.json"):
        ReferenceIndex.load(folder)


def test_localize_refuses_an_index_of_another_dimension_before_encoding(tmp_path: Path, gardens_point: Path) -> None:
    from nightday.retrieve import ReferenceIndex

    index = ReferenceIndex(8)
    index.add(np.eye(8, dtype=np.float32), [f"r{i}" for i in range(8)])
    index.save(tmp_path / "idx")
    result = run_cli("localize", str(gardens_point / "night_right" / "Image000.jpg"), "--index", str(tmp_path / "idx"),
                     "--no-progress")
    assert result.returncode == 1 and "8-D vectors but the queries would be 16384-D" in result.stderr


def test_pose_files_with_bom_latin1_and_bad_paths(tmp_path: Path) -> None:
    from nightday.retrieve import read_pose_file, read_poses

    bom = tmp_path / "bom.txt"
    bom.write_bytes("\ufeffa.jpg 1 0 0 0 0 0 0\n".encode())
    assert list(read_poses(bom)) == ["a.jpg"]
    latin = tmp_path / "latin.txt"
    latin.write_bytes("caf\xe9.jpg 1 0 0 0 0 0 0\n".encode("latin-1"))
    with pytest.raises(PoseFileError, match="latin.txt.*not UTF-8"):
        read_poses(latin)
    with pytest.raises(PoseFileError, match="is a directory"):
        read_pose_file(tmp_path)
    with pytest.raises(PoseFileError, match="no such file"):
        read_pose_file(tmp_path / "nope.txt")
    ok = run_cli("evaluate", "--predictions", str(bom), "--ground-truth", str(bom))
    assert "100.0 %" in ok.stdout
    missing = run_cli("evaluate", "--predictions", str(bom), "--ground-truth", str(tmp_path / "gt"))
    assert missing.returncode == 1 and "no such file" in missing.stderr and "Traceback" not in missing.stderr
    bad = run_cli("evaluate", "--predictions", str(bom), "--ground-truth", str(bom), "--threshold", "1,2,3")
    assert bad.returncode == 1 and "two positive numbers" in bad.stderr


def test_errors_keep_their_type_across_processes_and_renames() -> None:
    from nightday.discriminators import multiview_loss
    from nightday.vlad._pipeline import _with_input_name

    error = ShapeError("thing", (1, 2), (3,), "hint")
    again = pickle.loads(pickle.dumps(error))
    assert type(again) is ShapeError and str(again) == str(error)
    renamed = _with_input_name(error, "x.jpg")
    assert type(renamed) is ShapeError and str(renamed).startswith("x.jpg: thing") and renamed.expected == (3,)
    import torch

    with pytest.raises(ShapeError, match="scales"):
        multiview_loss([[torch.zeros(1)]], [[torch.zeros(1), torch.zeros(1)]], for_discriminator=True)
    assert issubclass(OutputError, NightdayError)


def test_process_workers_raise_the_original_error_type(tmp_path: Path) -> None:
    from nightday.vlad import DenseVLAD, DenseVLADConfig

    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8 nope")
    with pytest.raises(ImageReadError, match="broken.jpg"):
        DenseVLAD(DenseVLADConfig(backend="opencv")).encode_many([bad, bad], workers=2, parallel="process",
                                                                  progress=False)


def test_one_image_or_folder_where_a_list_is_expected_is_refused(gardens_point: Path) -> None:
    from nightday.errors import ConfigError
    from nightday.io import read_rgb
    from nightday.retrieve import Localizer
    from nightday.translate import ComboGenerator, GeneratorConfig, Translator
    from nightday.vlad import DenseVLAD, DenseVLADConfig

    path = gardens_point / "night_right" / "Image000.jpg"
    image = read_rgb(path)
    vlad = DenseVLAD(DenseVLADConfig(max_side=160))
    translator = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)))
    wrong = {f"one path \\('{gardens_point}'\\)": str(gardens_point),
             r"one image of shape \(360, 640, 3\)": image,
             r"one image of shape \(360, 640\)": image[:, :, 0],
             "a mapping": {"a": image}}
    for message, value in wrong.items():
        # without the check a path is read character by character, an array row by row (one output a row)
        for call in (lambda v: vlad.encode_many(v, workers=1), lambda v: list(vlad.iter_encode(v, workers=1)),
                     lambda v: list(translator.translate_many(v))):
            with pytest.raises(ConfigError, match=message):
                call(value)
    localizer = Localizer(vlad, pca_dim=None, progress=False)
    with pytest.raises(ConfigError, match="references: got a mapping"):
        localizer.build({"a": image})
    localizer.build([image, image[::-1].copy()], names=["a", "b"])
    with pytest.raises(ConfigError, match=r"queries: got one image of shape \(360, 640, 3\)"):
        localizer.localize(image)
    assert [r.references[0] for r in localizer.localize([image], k=1, dual=False)] == ["a"]


def test_build_refuses_when_no_reference_encodes_and_names_pose_keys_that_match_none(
        tmp_path: Path, gardens_point: Path, caplog: pytest.LogCaptureFixture) -> None:
    from nightday.io import read_rgb
    from nightday.retrieve import Localizer, Pose
    from nightday.vlad import DenseVLAD, DenseVLADConfig

    localizer = Localizer(DenseVLAD(DenseVLADConfig(max_side=160)), pca_dim=None, progress=False)
    with pytest.raises(DatasetError, match=r"none of the 2 references could be encoded \(.*gone1.jpg, .*gone2.jpg"):
        localizer.build([str(tmp_path / "gone1.jpg"), str(tmp_path / "gone2.jpg")])
    assert localizer.index is None
    images = [read_rgb(gardens_point / "day_right" / f"Image{i:03d}.jpg") for i in (0, 10)]
    poses = {name: Pose(np.array([1.0, 0, 0, 0]), np.zeros(3)) for name in ("r0", "r10")}
    with caplog.at_level("WARNING", logger="nightday.retrieve._index"):
        index = localizer.build(images, poses)  # arrays are named image_000000...: no pose matches
    assert not index.poses
    assert "2 references have no pose (e.g. image_000000), and 2 poses name no reference (e.g. r0)" in caplog.text
    caplog.clear()
    with caplog.at_level("WARNING", logger="nightday.retrieve._index"):
        index = localizer.build(images, poses, names=["r0", "r10"])
    assert set(index.poses) == {"r0", "r10"} and "no pose" not in caplog.text


@pytest.mark.parametrize("workers", [0, -1, 1.5])
def test_workers_below_one_are_refused_not_taken_as_one(workers: object) -> None:
    from nightday.errors import ConfigError
    from nightday.vlad import DenseVLAD

    with pytest.raises(ConfigError, match=rf"workers must be a whole number >= 1 .*got {workers!r}"):
        DenseVLAD().encode_many([np.zeros((40, 40), np.uint8)], workers=workers)  # type: ignore[arg-type]
    assert DenseVLAD().encode_many([np.zeros((40, 40), np.uint8)], workers=np.int64(2)).shape == (1, 16384)


def test_train_workers_may_be_zero_not_negative() -> None:
    from nightday.errors import ConfigError
    from nightday.translate import TrainConfig

    assert TrainConfig(workers=0).workers == 0
    with pytest.raises(ConfigError, match=r"workers must be a whole number >= 0 \(DataLoader worker processes"):
        TrainConfig(workers=-1)


def test_cli_workers_zero_is_an_error_naming_it(tmp_path: Path) -> None:
    image = tmp_path / "a.png"
    Image.new("RGB", (40, 40)).save(image)
    result = run_cli("vlad", str(image), "--out", str(tmp_path / "v.npy"), "--workers", "0", "--no-progress")
    assert result.returncode == 1
    assert "workers must be a whole number >= 1" in result.stderr
    assert not (tmp_path / "v.npy").exists()


def test_workers_are_refused_before_any_cache_folder_is_made(tmp_path: Path, gardens_point: Path) -> None:
    from nightday._cache import encode_cached
    from nightday.errors import ConfigError
    from nightday.retrieve import Localizer, ReferenceIndex
    from nightday.vlad import DenseVLAD

    with pytest.raises(ConfigError, match=r"workers must be a whole number >= 1 .*got 0"):
        Localizer(DenseVLAD(), workers=0)
    with pytest.raises(ConfigError, match=r"workers must be a whole number >= 1 .*got -2"):
        encode_cached(DenseVLAD(), [np.zeros((40, 40), np.uint8)], ["a"], tmp_path / "cache", workers=-2)
    assert not (tmp_path / "cache").exists()
    index = ReferenceIndex(16384)
    index.add(np.eye(1, 16384, dtype=np.float32), ["r0"])
    index.save(tmp_path / "idx")
    result = run_cli("localize", str(gardens_point / "night_right" / "Image000.jpg"), "--index", str(tmp_path / "idx"),
                     "--workers", "0", "--no-progress")
    assert result.returncode == 1 and "workers must be a whole number >= 1" in result.stderr
    assert not (tmp_path / "idx" / "query_cache").exists()  # it used to be made, then the run refused


def test_refusals_leave_no_output_folder(tmp_path: Path, gardens_point: Path) -> None:
    from nightday.demo import run_demo
    from nightday.errors import ConfigError

    image = str(gardens_point / "day_right" / "Image000.jpg")
    missing = run_cli("index", str(tmp_path / "no_such_folder"), "--out", str(tmp_path / "a"), "--no-progress")
    assert missing.returncode != 0 and "no_such_folder" in missing.stderr
    workers = run_cli("index", image, "--out", str(tmp_path / "b"), "--workers", "0", "--no-progress")
    assert workers.returncode == 1 and "workers must be a whole number >= 1" in workers.stderr
    vlad = run_cli("vlad", image, "--out", str(tmp_path / "c" / "v.npy"), "--workers", "0", "--no-progress")
    assert vlad.returncode == 1 and "workers must be a whole number >= 1" in vlad.stderr
    with pytest.raises(ConfigError, match="workers must be a whole number >= 1"):
        run_demo(tmp_path / "d", workers=0)
    # the output check used to make the (empty) folder, and vlad its v.npy.parts cache, before the refusal
    assert not any((tmp_path / name).exists() for name in "abcd")
