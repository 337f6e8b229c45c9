"""The `nightday` command through subprocess: help, vlad (resume), translate, index/localize/evaluate, demo."""

from __future__ import annotations

import dataclasses
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from nightday.retrieve import Pose, read_kapture_pairs, read_pairs, read_poses, write_poses


def nightday(*args: str, check: bool = True) -> subprocess.CompletedProcess[str]:
    result = subprocess.run([sys.executable, "-m", "nightday.cli", *args], capture_output=True, text=True,
                            timeout=600)
    if check and result.returncode != 0:
        raise AssertionError(f"nightday {' '.join(args)} failed ({result.returncode}):\n{result.stderr[-3000:]}")
    return result


def test_help_lists_every_command() -> None:
    out = nightday("--help").stdout
    for command in ("vlad", "translate", "train", "index", "localize", "evaluate", "demo"):
        assert command in out
        assert "usage: nightday " + command in nightday(command, "--help").stdout


def test_train_presets_listed_in_cli_exist() -> None:
    from nightday.cli._train import GENERATOR_NAMES, PRESET_NAMES
    from nightday.translate import GENERATOR_PRESETS, TRAIN_PRESETS

    assert sorted(PRESET_NAMES) == sorted(TRAIN_PRESETS)
    assert sorted(GENERATOR_NAMES) == sorted(GENERATOR_PRESETS)


def test_train_flags_set_the_config_fields() -> None:
    from nightday.cli import build_parser
    from nightday.cli._train import _config
    from nightday.errors import ConfigError
    from nightday.translate import GENERATOR_PRESETS

    def config(*flags: str) -> Any:
        return _config(build_parser().parse_args(["train", "--day", "d", "--night", "n", "--out", "o", *flags]))

    shortened = config("--preset", "gardens-point", "--epochs", "5", "--retrieval-sides", "320,240",
                       "--temperature", "0.02", "--soft-assignment", "100", "--per-database")
    assert (shortened.epochs, shortened.decay_start) == (5, None)
    assert shortened.retrieval_sides == (320, 240) and shortened.retrieval_temperature == 0.02
    assert shortened.vlad_soft_assignment == 100 and shortened.retrieval_per_database
    assert shortened.synthetic.denoise == "nlm"  # the preset's pre-step
    plain = config("--generator", "residual-small", "--denoise", "gaussian", "--lambda-gan", "0")
    assert plain.generator == GENERATOR_PRESETS["residual-small"] and plain.lambda_gan == 0
    dropped = config("--generator", "residual-small", "--dropout", "0.2")
    assert dropped.generator == dataclasses.replace(GENERATOR_PRESETS["residual-small"], dropout=0.2)
    with pytest.raises(ConfigError, match="--dropout"):
        config("--init", "gardens-point", "--dropout", "0.2")
    assert plain.synthetic.denoise == "gaussian"
    with pytest.raises(ConfigError, match="give --denoise nlm or gaussian"):
        config("--denoise-strength", "3")


def test_train_term_flags_and_set_reach_the_config() -> None:
    from nightday.cli import build_parser
    from nightday.cli._train import _config
    from nightday.errors import ConfigError
    from nightday.translate import TRAIN_PRESETS

    def config(*flags: str) -> Any:
        return _config(build_parser().parse_args(["train", "--day", "d", "--night", "n", "--out", "o", *flags]))

    terms = config("--lambda-structure", "2", "--lambda-vlad-identity", "0.5", "--lambda-self-denoise", "1",
                   "--self-denoise-gamma", "0.3", "--lambda-tone", "1", "--tone-cell", "32", "--photometric", "0.3")
    assert (terms.lambda_structure, terms.lambda_vlad_identity, terms.lambda_self_denoise) == (2, 0.5, 1)
    assert (terms.self_denoise_gamma, terms.lambda_tone, terms.tone_cell) == (0.3, 1, 32)
    assert terms.retrieval_photometric == 0.3
    assert config("--preset", "gardens-point") == TRAIN_PRESETS["gardens-point"]  # nothing given, nothing changed
    tuned = config("--preset", "gardens-point", "--ngf", "8", "--set", "pool_size=0", "--set", "lr_d=1",
                   "--set", "synthetic.gamma=[0.5,0.9]", "--set", "generator.n_blocks=4",
                   "--set", "retrieval_sides=[320]", "--set", "decay_start=null", "--set", "gan_loss=lsgan")
    assert (tuned.pool_size, tuned.lr_d, tuned.synthetic.gamma) == (0, 1.0, (0.5, 0.9))
    assert (tuned.generator.n_blocks, tuned.generator.ngf) == (4, 8)  # --set applies after the other flags
    assert (tuned.retrieval_sides, tuned.decay_start, tuned.gan_loss) == ((320,), None, "lsgan")
    assert tuned.synthetic.denoise == "nlm" and tuned.lambda_retrieval == 1  # the rest is the preset's
    for bad, message in [("pool_size", "give KEY=VALUE"), ("nope=1", "no field 'nope' in TrainConfig; fields: amp"),
                         ("synthetic.nope=1", "no field 'nope' in synthetic"),
                         ("seed.x=1", "'seed' is not a nested config"), ("pool_size=1.5", "expected a value like 50"),
                         ("flip=1", "like true (bool)"), ("lambda_gan=abc", "like 1.0 (float)"),
                         ("generator=1", "a nested config: set its fields, e.g. --set generator.ngf="),
                         ("retrieval_sides=640", "like [640] (tuple)"), ("gan_loss=foo", "gan_loss must be")]:
        with pytest.raises(ConfigError, match=re.escape(message)):
            config("--set", bad)


def test_train_init_takes_the_files_architecture_and_pre_step(tmp_path: Path) -> None:
    from nightday.cli import build_parser
    from nightday.cli._train import _config
    from nightday.errors import ConfigError
    from nightday.translate import Translator, save_generator

    def config(*flags: str) -> Any:
        return _config(build_parser().parse_args(["train", "--day", "d", "--night", "n", "--out", "o", *flags]))

    shipped = Translator.pretrained("gardens-point", device="cpu")
    tuned = config("--preset", "tiny", "--init", "gardens-point")
    assert tuned.generator == shipped.generator.config and tuned.init_generator.endswith("translator.safetensors")
    assert (tuned.synthetic.denoise, tuned.synthetic.clip_highlights) == (shipped.denoise, shipped.clip_highlights)
    assert config("--init", "gardens-point", "--denoise", "none").synthetic.denoise == "none"
    bare = save_generator(shipped.generator, tmp_path / "bare.safetensors")  # no translator options saved
    assert config("--preset", "gardens-point", "--init", str(bare)).synthetic.denoise == "nlm"  # the preset's
    assert config("--preset", "tiny", "--init", str(bare)).synthetic.denoise == "none"
    with pytest.raises(ConfigError, match="--init no/such.safetensors: no such file or folder.*gardens-point"):
        config("--init", "no/such.safetensors")
    run = tmp_path / "run"
    (run / "checkpoints").mkdir(parents=True)
    save_generator(shipped.generator, run / "checkpoints" / "latest_generator.safetensors")
    assert config("--init", str(run)).init_generator == str(run / "checkpoints" / "latest_generator.safetensors")
    with pytest.raises(ConfigError, match="convert an original ToDayGAN folder first"):
        config("--init", str(tmp_path))  # a folder without checkpoints/
    with pytest.raises(ConfigError, match="drop --generator"):
        config("--init", "gardens-point", "--generator", "tiny")
    with pytest.raises(ConfigError, match="--retrieval-sides"):
        config("--retrieval-sides", "big")


def test_an_interrupt_says_what_a_rerun_picks_up(monkeypatch: pytest.MonkeyPatch,
                                                  capsys: pytest.CaptureFixture[str]) -> None:
    import nightday.cli._demo
    import nightday.cli._localize
    from nightday.cli import main

    def interrupted(args: object) -> int:
        raise KeyboardInterrupt

    monkeypatch.setattr(nightday.cli._demo, "run", interrupted)
    monkeypatch.setattr(nightday.cli._localize, "run", interrupted)
    assert main(["demo"]) == 130
    assert capsys.readouterr().err == "nightday demo: interrupted\n"  # nothing of a demo is kept
    assert main(["localize", "q.jpg", "--index", "idx"]) == 130
    assert "query vectors encoded so far are kept (unless --no-cache); rerun to resume" in capsys.readouterr().err


def test_checkpoint_arguments_take_shipped_names(tmp_path: Path, gardens_point: Path,
                                                monkeypatch: pytest.MonkeyPatch) -> None:
    from nightday.cli._common import checkpoint_path
    from nightday.errors import ConfigError
    from nightday.translate import PRETRAINED

    assert checkpoint_path("gardens-point") == PRETRAINED["gardens-point"].path
    monkeypatch.chdir(tmp_path)
    (tmp_path / "gardens-point").mkdir()  # a path of that name wins over the shipped file
    assert checkpoint_path("gardens-point") == Path("gardens-point")
    with pytest.raises(ConfigError, match="--checkpoint nope: no such file.*gardens-point, gardens-point-gan"):
        checkpoint_path("nope")
    night = tmp_path / "night"
    night.mkdir()
    shutil.copy(gardens_point / "night_right" / "Image050.jpg", night / "Image050.jpg")
    nightday("translate", str(night), str(tmp_path / "day"), "--checkpoint", "gardens-point-gan", "--device", "cpu",
             "--size", "64", "--no-progress")
    assert [p.name for p in (tmp_path / "day").glob("*.png")] == ["Image050.png"]
    bad = nightday("translate", str(night), str(tmp_path / "x"), "--checkpoint", "gardens-pont", check=False)
    assert bad.returncode == 1 and "shipped: gardens-point, gardens-point-gan" in bad.stderr
    folder = nightday("translate", str(night), str(tmp_path / "x"), "--checkpoint", str(night), check=False)
    assert folder.returncode == 1 and "a folder with neither checkpoints/latest_generator.safetensors" in folder.stderr


def test_vlad_resumes_and_reports_bad_items(tmp_path: Path, gardens_point: Path) -> None:
    images = tmp_path / "imgs"
    images.mkdir()
    for i in range(3):
        shutil.copy(gardens_point / "night_right" / f"Image{i:03d}.jpg", images / f"n{i}.jpg")
    (images / "broken.jpg").write_bytes(b"broken")
    first = nightday("vlad", str(images), "--out", str(tmp_path / "v.npy"), "--no-progress", check=False)
    assert first.returncode == 1 and "failed: broken.jpg" in first.stdout
    assert np.load(tmp_path / "v.npy").shape == (3, 16384)
    assert (tmp_path / "v.names.txt").read_text().split() == ["n0.jpg", "n1.jpg", "n2.jpg"]
    (images / "broken.jpg").unlink()
    again = nightday("vlad", str(images), "--out", str(tmp_path / "v.npy"), "--no-progress")
    assert "3 already encoded, 0 to encode" in again.stdout


def test_bad_inputs_exit_nonzero_with_one_line(tmp_path: Path) -> None:
    missing = nightday("vlad", str(tmp_path / "nope"), "--out", str(tmp_path / "x.npy"), check=False)
    assert missing.returncode == 1 and "no such file or directory" in missing.stderr
    assert len(missing.stderr.strip().splitlines()) == 1
    empty = tmp_path / "empty"
    empty.mkdir()
    assert "no images found" in nightday("index", str(empty), "--out", str(tmp_path / "i"), check=False).stderr
    bad = tmp_path / "gt.txt"
    bad.write_text("a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0\n")
    res = nightday("evaluate", "--predictions", str(bad), "--ground-truth", str(bad), check=False)
    assert res.returncode == 1 and "gt.txt:2" in res.stderr
    truth, estimates = tmp_path / "truth.txt", tmp_path / "estimates.txt"
    truth.write_text("a.jpg 1 0 0 0 0 0 0\nb.jpg 1 0 0 0 0 0 0\n")
    estimates.write_text("a.jpg 1 0 0 0 0 0 0\nnight/b.jpg 1 0 0 0 0 0 0\n")
    scored = nightday("evaluate", "--predictions", str(estimates), "--ground-truth", str(truth)).stdout
    assert ("2 ground-truth queries, 1 with an estimate; 1 estimates name no ground-truth query (e.g. night/b.jpg) "
            "and are ignored") in scored
    (tmp_path / "none.txt").write_text("")
    empty = nightday("evaluate", "--predictions", str(tmp_path / "none.txt"), "--ground-truth", str(truth)).stdout
    assert "none.txt holds no poses: every query counts as a failure" in empty and "0.0 %" in empty
    refused = nightday("evaluate", "--predictions", str(estimates), "--ground-truth", str(tmp_path / "none.txt"),
                       check=False)
    assert refused.returncode == 1 and "--ground-truth" in refused.stderr and "none.txt: holds no poses" in refused.stderr


def test_images_that_would_share_a_name_are_refused_naming_both(tmp_path: Path, gardens_point: Path) -> None:
    from nightday.cli._common import collect_images
    from nightday.errors import DatasetError

    for folder in ("a", "b"):
        (tmp_path / folder).mkdir()
        shutil.copy(gardens_point / "night_right" / "Image000.jpg", tmp_path / folder / "x.jpg")
    first, second = str(tmp_path / "a" / "x.jpg"), str(tmp_path / "b" / "x.jpg")
    with pytest.raises(DatasetError, match=f"{re.escape(first)} and {re.escape(second)} have the same name 'x.jpg'"):
        collect_images([first, second])
    with pytest.raises(DatasetError, match=f"{re.escape(first)} is given twice"):
        collect_images([first, first])
    # their common parent names them apart
    assert collect_images([str(tmp_path)])[1] == ["a/x.jpg", "b/x.jpg"]


def test_collect_images_reads_a_kapture_datasets_records_once(tmp_path: Path, gardens_point: Path,
                                                               monkeypatch: pytest.MonkeyPatch) -> None:
    from nightday.cli import _common
    from nightday.retrieve import _kapture

    root = tmp_path / "query"
    (root / "sensors" / "records_data" / "night").mkdir(parents=True)
    shutil.copy(gardens_point / "night_right" / "Image000.jpg", root / "sensors" / "records_data" / "night" / "a.jpg")
    (root / "sensors" / "records_camera.txt").write_text("# kapture format: 1.1\n7, cam0, night/a.jpg\n")
    plain = tmp_path / "plain.jpg"
    shutil.copy(gardens_point / "night_right" / "Image001.jpg", plain)
    reads: list[Path] = []
    original = _kapture.read_kapture_records
    monkeypatch.setattr(_kapture, "read_kapture_records", lambda r: reads.append(Path(r)) or original(r))
    records: dict[str, tuple[int, str]] = {}
    paths, names = _common.collect_images([str(root), str(plain)], records=records)
    assert names == ["night/a.jpg", "plain.jpg"] and paths[0] == root / "sensors" / "records_data" / "night" / "a.jpg"
    assert records == {"night/a.jpg": (7, "cam0")}  # the plain file has no record
    assert reads == [root]  # localize --kapture-out takes the records from this read, not a second one


def test_index_localize_evaluate_translate(tmp_path: Path, gardens_point: Path, todaygan_fixture: Path) -> None:
    refs = tmp_path / "refs"
    refs.mkdir()
    frames = [0, 10, 20, 30, 40, 50]
    for i in frames:
        shutil.copy(gardens_point / "day_right" / f"Image{i:03d}.jpg", refs / f"Image{i:03d}.jpg")
    poses = {f"Image{i:03d}.jpg": Pose((1, 0, 0, 0), (float(i), 0, 0)) for i in frames}
    write_poses(tmp_path / "ref_poses.txt", poses)
    nightday("index", str(refs), "--out", str(tmp_path / "index"), "--poses", str(tmp_path / "ref_poses.txt"),
             "--max-side", "320", "--no-progress")
    queries = tmp_path / "queries"
    queries.mkdir()
    for i in (10, 40):
        shutil.copy(gardens_point / "day_right" / f"Image{i:03d}.jpg", queries / f"Image{i:03d}.jpg")
    nightday("localize", str(queries), "--index", str(tmp_path / "index"), "--checkpoint", str(todaygan_fixture),
             "--dual", "-k", "3", "--max-side", "320", "--no-progress", "--device", "cpu")
    pairs = read_pairs(tmp_path / "index" / "pairs.txt")
    assert len(pairs) == 6 and pairs[0][0] == "Image010.jpg"
    # the query vectors were kept: a rerun with another -k reads them instead of translating again
    (cached,) = (tmp_path / "index" / "query_cache").iterdir()
    assert len(list(cached.glob("*.npy"))) == 4
    nightday("localize", str(queries), "--index", str(tmp_path / "index"), "--checkpoint", str(todaygan_fixture),
             "--dual", "-k", "2", "--max-side", "320", "--no-progress", "--device", "cpu", "--pairs",
             str(tmp_path / "pairs2.txt"))
    assert read_pairs(tmp_path / "pairs2.txt") == [p for i, p in enumerate(pairs) if i % 3 < 2]
    # hubness reduction re-ranks the same cached vectors: each query keeps its own frame first here
    nightday("localize", str(queries), "--index", str(tmp_path / "index"), "--checkpoint", str(todaygan_fixture),
             "--dual", "-k", "3", "--max-side", "320", "--no-progress", "--device", "cpu", "--csls", "2", "--pairs",
             str(tmp_path / "pairs3.txt"), "--kapture-pairs", str(tmp_path / "pairs3.kapture.txt"))
    scaled = read_pairs(tmp_path / "pairs3.txt")
    assert len(scaled) == 6 and [p for i, p in enumerate(scaled) if i % 3 == 0] == [pairs[0], pairs[3]]
    # the kapture scores follow the CSLS ranking, since kapture-localization sorts by them
    scored = read_kapture_pairs(tmp_path / "pairs3.kapture.txt")
    assert [(q, m) for q, m, _ in scored] == scaled
    for i in (0, 3):
        assert scored[i][2] >= scored[i + 1][2] >= scored[i + 2][2]
    assert len(list(cached.glob("*.npy"))) == 4
    # a query bank carries one run's queries into the next run's hubness reduction
    bank = tmp_path / "bank.npz"
    for run in (1, 2):
        banked = nightday("localize", str(queries), "--index", str(tmp_path / "index"), "--checkpoint",
                          str(todaygan_fixture), "--dual", "-k", "3", "--max-side", "320", "--no-progress", "--device",
                          "cpu", "--csls", "2", "--csls-bank", str(bank), "--pairs", str(tmp_path / f"banked{run}.txt"))
        assert f"({2 * run} queries)" in banked.stdout
    assert read_pairs(tmp_path / "banked1.txt") == scaled  # an empty bank: this run's queries only
    assert len(read_pairs(tmp_path / "banked2.txt")) == 6
    refused = nightday("localize", str(queries), "--index", str(tmp_path / "index"), "--csls-bank", str(bank),
                       check=False)
    assert refused.returncode == 1 and "--csls-bank needs --csls K" in refused.stderr
    # the queries are encoded as the references were (recorded in INDEX/index.json), whatever the default
    assert json.loads((tmp_path / "index" / "index.json").read_text())["encoder"]["max_side"] == 320
    mismatch = nightday("localize", str(queries), "--index", str(tmp_path / "index"), "--max-side", "640", check=False)
    assert mismatch.returncode == 1 and "encoded at --max-side 320" in mismatch.stderr
    spaced = tmp_path / "night shots"
    spaced.mkdir()
    shutil.copy(queries / "Image010.jpg", spaced / "a b.jpg")
    refused = nightday("localize", str(spaced), "--index", str(tmp_path / "index"), check=False)
    assert refused.returncode == 1 and "'a b.jpg' contains white space" in refused.stderr
    comma = tmp_path / "comma"
    comma.mkdir()
    shutil.copy(queries / "Image010.jpg", comma / "a,b.jpg")
    refused = nightday("localize", str(comma), "--index", str(tmp_path / "index"), "--kapture-pairs",
                       str(tmp_path / "kapture_pairs.txt"), "--pairs", str(tmp_path / "unwritten.txt"), check=False)
    assert refused.returncode == 1 and "'a,b.jpg' contains a comma" in refused.stderr
    assert not (tmp_path / "unwritten.txt").exists()  # refused before the work, not at the pairsfile after it
    warned = nightday("index", str(spaced), "--out", str(tmp_path / "i2"), "--max-side", "160", "--no-progress")
    assert "warning: image name 'a b.jpg' contains white space" in warned.stdout
    warned = nightday("index", str(comma), "--out", str(tmp_path / "i3"), "--max-side", "160", "--no-progress")
    assert ("warning: image name 'a,b.jpg' contains a comma, which a kapture pairsfile (--kapture-pairs) cannot "
            "hold: nightday localize --kapture-pairs will refuse this index") in warned.stdout
    estimated = read_poses(tmp_path / "index" / "poses_estimated.txt")
    assert set(estimated) == {"Image010.jpg", "Image040.jpg"}
    out = nightday("evaluate", "--predictions", str(tmp_path / "index" / "poses_estimated.txt"),
                   "--ground-truth", str(tmp_path / "ref_poses.txt")).stdout
    assert "6 ground-truth queries, 2 with an estimate" in out and "(5 m, 10 deg)" in out
    nightday("translate", str(queries), str(tmp_path / "day"), "--checkpoint", str(todaygan_fixture),
             "--device", "cpu", "--no-progress")
    # the translations, and the record of which translator wrote them (a rerun with another one is refused)
    assert sorted(p.name for p in (tmp_path / "day").iterdir()) == [".nightday-translate.json", "Image010.png",
                                                                   "Image040.png"]


def test_batch_commands_keep_finished_work_and_exit_1_naming_what_failed(
        tmp_path: Path, gardens_point: Path, todaygan_fixture: Path) -> None:
    refs, queries = tmp_path / "refs", tmp_path / "queries"
    for folder, side, frames in ((refs, "day_right", (0, 20, 40)), (queries, "night_right", (0, 40))):
        folder.mkdir()
        for i in frames:
            shutil.copy(gardens_point / side / f"Image{i:03d}.jpg", folder / f"Image{i:03d}.jpg")
        (folder / "broken.jpg").write_bytes(b"not an image")
    index = nightday("index", str(refs), "--out", str(tmp_path / "index"), "--max-side", "160", "--no-progress",
                     check=False)
    assert index.returncode == 1 and "failed: broken.jpg" in index.stdout
    assert "1 image(s) failed; the index holds the others. Fix or remove them and rerun." in index.stdout
    assert (tmp_path / "index" / "names.txt").read_text().split() == ["Image000.jpg", "Image020.jpg", "Image040.jpg"]
    only_broken = tmp_path / "only_broken"
    only_broken.mkdir()
    shutil.copy(refs / "broken.jpg", only_broken / "broken.jpg")
    empty = nightday("index", str(only_broken), "--out", str(tmp_path / "empty"), "--no-progress", check=False)
    assert empty.returncode == 1 and "failed: broken.jpg: " in empty.stdout
    assert "none of the 1 reference images could be encoded" in empty.stderr
    assert not (tmp_path / "empty" / "index.json").exists()
    localize = nightday("localize", str(queries), "--index", str(tmp_path / "index"), "-k", "1", "--no-progress",
                        check=False)
    assert localize.returncode == 1 and "failed: broken.jpg: " in localize.stdout  # named with its error
    assert localize.stdout.startswith("localized 2 queries")
    assert [q for q, _ in read_pairs(tmp_path / "index" / "pairs.txt")] == ["Image000.jpg", "Image040.jpg"]
    translate = nightday("translate", str(queries), str(tmp_path / "day"), "--checkpoint", str(todaygan_fixture),
                         "--device", "cpu", "--no-progress", check=False)
    assert translate.returncode == 1 and "failed: broken.jpg: " in translate.stdout  # named with its error
    assert sorted(p.name for p in (tmp_path / "day").glob("*.png")) == ["Image000.png", "Image040.png"]
    for folder in (refs, queries):
        (folder / "broken.jpg").unlink()
    assert "3 references" in nightday("index", str(refs), "--out", str(tmp_path / "index"), "--max-side", "160",
                                      "--no-progress").stdout
    nightday("localize", str(queries), "--index", str(tmp_path / "index"), "-k", "1", "--no-progress")
    nightday("translate", str(queries), str(tmp_path / "day"), "--checkpoint", str(todaygan_fixture),
             "--device", "cpu", "--no-progress")


def test_index_and_localize_read_and_write_kapture(tmp_path: Path, gardens_point: Path) -> None:
    from nightday.retrieve import read_kapture_pairs, read_kapture_poses

    def kapture(root: Path, side: str, frames: list[int], with_poses: bool) -> Path:
        (root / "sensors" / "records_data" / side).mkdir(parents=True)
        records, trajectories = [], []
        for i in frames:
            shutil.copy(gardens_point / side / f"Image{i:03d}.jpg", root / "sensors" / "records_data" / side / f"{i}.jpg")
            records.append(f"{i}, cam0, {side}/{i}.jpg\n")
            trajectories.append(f"{i}, cam0, 1, 0, 0, 0, {-float(i)}, 0, 0\n")  # centre (i, 0, 0)
        (root / "sensors" / "records_camera.txt").write_text("# kapture format: 1.1\n" + "".join(records))
        if with_poses:
            (root / "sensors" / "trajectories.txt").write_text("# kapture format: 1.1\n" + "".join(trajectories))
        return root

    mapping = kapture(tmp_path / "mapping", "day_right", [0, 10, 20, 30], with_poses=True)
    query = kapture(tmp_path / "query", "day_right", [10, 30], with_poses=False)
    out = nightday("index", str(mapping), "--out", str(tmp_path / "index"), "--max-side", "320", "--no-progress").stdout
    assert "indexed 4 references (16384-D, 4 with poses)" in out  # the map's trajectories, no --poses needed
    (query / "sensors" / "sensors.txt").write_text("# kapture format: 1.1\ncam0, , camera, PINHOLE, 960, 540, "
                                                   "600, 600, 480, 270\n")
    nightday("localize", str(query), "--index", str(tmp_path / "index"), "-k", "2",  # the index's --max-side 320
             "--no-progress", "--kapture-pairs", str(tmp_path / "pairs.txt"), "--kapture-out", str(tmp_path / "est"))
    pairs = read_kapture_pairs(tmp_path / "pairs.txt")
    assert [(q, m) for q, m, _ in pairs][::2] == [("day_right/10.jpg", "day_right/10.jpg"),
                                                  ("day_right/30.jpg", "day_right/30.jpg")]
    assert abs(pairs[0][2] - 1.0) < 1e-4 and pairs[1][2] < pairs[0][2]  # cosine: the same image scores 1
    estimated = read_kapture_poses(tmp_path / "est")  # a kapture of the estimates beside the queries'
    assert {n: p.center[0] for n, p in estimated.items()} == {"day_right/10.jpg": 10.0, "day_right/30.jpg": 30.0}
    assert "cam0, , camera, PINHOLE" in (tmp_path / "est" / "sensors" / "sensors.txt").read_text()
    scored = nightday("evaluate", "--predictions", str(tmp_path / "est"), "--ground-truth", str(mapping)).stdout
    assert "4 ground-truth queries, 2 with an estimate" in scored and "(0.25 m, 2 deg): 50.0 %" in scored
    into_queries = nightday("localize", str(query), "--index", str(tmp_path / "index"), "--kapture-out", str(query),
                            check=False)
    assert into_queries.returncode == 1 and "is a query dataset" in into_queries.stderr
    # global features into the map's own kapture, for kapture-localization's pairing
    nightday("vlad", str(mapping), "--out", str(mapping), "--max-side", "320", "--no-progress")
    from nightday.retrieve import read_kapture_global_features

    names = [f"day_right/{i}.jpg" for i in (0, 10, 20, 30)]
    features = read_kapture_global_features(mapping, names)
    np.testing.assert_allclose(features, np.load(tmp_path / "index" / "vectors.npy"), atol=1e-6)
    plain = tmp_path / "plain"
    plain.mkdir()
    bad = nightday("localize", str(plain), "--index", str(tmp_path / "index"), "--kapture-out",
                   str(tmp_path / "k"), check=False)
    assert bad.returncode == 1 and "needs the queries as kapture datasets" in bad.stderr


def _two_frame_folders(tmp_path: Path, gardens_point: Path) -> tuple[Path, Path]:
    """Day and night folders of Gardens Point frames 000-001 (day_right, night_right)."""
    day, night = tmp_path / "day", tmp_path / "night"
    day.mkdir()
    night.mkdir()
    for i in range(2):
        shutil.copy(gardens_point / "day_right" / f"Image{i:03d}.jpg", day)
        shutil.copy(gardens_point / "night_right" / f"Image{i:03d}.jpg", night)
    return day, night


@pytest.mark.slow
def test_train_command_tiny(tmp_path: Path, gardens_point: Path) -> None:
    day, night = _two_frame_folders(tmp_path, gardens_point)
    res = nightday("train", "--day", str(day), "--night", str(night), "--out", str(tmp_path / "run"), "--preset",
                   "tiny", "--epochs", "1", "--device", "cpu", "--no-progress")
    assert "done: 2 steps" in res.stdout
    assert (tmp_path / "run" / "checkpoints" / "latest_generator.safetensors").is_file()
    # the same folder again without --resume would overwrite the run: refused before any work
    again = nightday("train", "--day", str(day), "--night", str(night), "--out", str(tmp_path / "run"), "--preset",
                     "tiny", "--epochs", "1", "--device", "cpu", "--no-progress", check=False)
    assert again.returncode == 1 and "holds a training run already" in again.stderr and "--resume" in again.stderr


@pytest.mark.slow
def test_train_command_fine_tunes_a_shipped_translator(tmp_path: Path, gardens_point: Path) -> None:
    from nightday.translate import Translator

    day, night = _two_frame_folders(tmp_path, gardens_point)
    res = nightday("train", "--day", str(day), "--night", str(night), "--out", str(tmp_path / "run"), "--preset",
                   "tiny", "--init", "gardens-point", "--epochs", "1", "--lr", "1e-5", "--device", "cpu",
                   "--no-progress")
    assert "done: 2 steps" in res.stdout and "pre-step nlm" in res.stdout
    assert len(list((tmp_path / "run" / "denoised_night").glob("*.jpg"))) == 2
    shipped = Translator.pretrained("gardens-point", device="cpu").generator.float().state_dict()
    tuned = Translator.from_checkpoint(tmp_path / "run" / "translator.safetensors", device="cpu")
    assert tuned.denoise == "nlm"
    # two small steps from the shipped weights stay next to them (a fresh start would be far off)
    moved = sum(float((v.float() - shipped[k]).norm()) for k, v in tuned.generator.state_dict().items())
    scale = sum(float(v.norm()) for v in shipped.values())
    assert 0 < moved < 0.05 * scale


@pytest.mark.slow
def test_train_command_with_retrieval_targets_and_a_pre_step(tmp_path: Path, gardens_point: Path) -> None:
    from nightday.translate import RetrievalTargets, Translator
    from nightday.translate._checkpoint import read_metadata

    day, night = tmp_path / "day", tmp_path / "night"
    day.mkdir()
    night.mkdir()
    frames = [0, 1, 20, 21]
    for i in frames:
        shutil.copy(gardens_point / "day_right" / f"Image{i:03d}.jpg", day)
        shutil.copy(gardens_point / "night_right" / f"Image{i:03d}.jpg", night)
    targets = RetrievalTargets.from_frame_indices([night / f"Image{i:03d}.jpg" for i in frames], frames,
                                                  [day / f"Image{i:03d}.jpg" for i in frames], frames, 1, 5)
    targets.save(tmp_path / "targets.json")
    run = tmp_path / "run"
    refused = nightday("train", "--day", str(day), "--night", str(night), "--out", str(run), "--preset",
                       "gardens-point", check=False)
    assert refused.returncode == 1 and "give --retrieval FILE" in refused.stderr
    res = nightday("train", "--day", str(day), "--night", str(night), "--out", str(run), "--preset", "tiny",
                   "--epochs", "1", "--batch-size", "2", "--retrieval", str(tmp_path / "targets.json"),
                   "--lambda-retrieval", "1", "--retrieval-loss", "softmax", "--retrieval-sides", "96",
                   "--lambda-synthetic", "1", "--denoise", "gaussian", "--denoise-strength", "1.5",
                   "--lambda-synthetic-retrieval", "0.5", "--exposure-median", "0.45", "0.55",
                   "--retrieval-queries", "2", "--ema-decay", "0.9", "--weight-decay", "5", "--lambda-tone", "0.5",
                   "--lambda-structure", "0.5", "--set", "pool_size=2", "--device", "cpu", "--no-progress")
    assert "done: 2 steps" in res.stdout and "pre-step gaussian" in res.stdout
    assert sorted(p.name for p in (run / "denoised_night").glob("*.jpg")) == sorted(p.name for p in night.iterdir())
    translator = Translator.from_checkpoint(run / "translator.safetensors", device="cpu")
    assert (translator.denoise, translator.denoise_strength) == ("gaussian", 1.5)
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    assert any("loss_retrieval" in row for row in log)
    assert any(row.get("loss_synthetic_retrieval", 0) > 0 for row in log)
    assert all(row.get("loss_tone", 0) > 0 and row.get("loss_structure", -1) >= 0 for row in log if "loss_retrieval" in row)
    # the run folder's own checkpoint carries the pre-step too, so --checkpoint RUN and --init RUN take it
    assert Translator.from_checkpoint(run, device="cpu").denoise_strength == 1.5
    again = nightday("train", "--day", str(day), "--night", str(night), "--out", str(tmp_path / "again"),
                     "--preset", "tiny", "--init", str(run), "--epochs", "1", "--device", "cpu", "--no-progress")
    assert "pre-step gaussian" in again.stdout
    assert read_metadata(run / "translator.safetensors")["extra"]["train_config"]["pool_size"] == 2  # from --set
    saved = json.loads((run / "config.json").read_text())
    assert saved["lambda_synthetic_retrieval"] == 0.5 and saved["synthetic"]["exposure_median"] == [0.45, 0.55]
    assert saved["retrieval_queries"] == 2 and saved["ema_decay"] == 0.9 and saved["weight_decay_g"] == 5


def test_demo_quick(tmp_path: Path) -> None:
    res = nightday("demo", "--quick", "--out", str(tmp_path / "demo"), "--no-progress")
    assert "(f) translated (gardens-point) + dual" in res.stdout and "non-local-means" in res.stdout
    assert "(d) DenseVLAD, NLM + highlights clipped at 200" in res.stdout
    summary = json.loads((tmp_path / "demo" / "results.json").read_text())
    assert summary["queries"] == 8 and len(summary["variants"]) == 9 and summary["translator"] == "gardens-point"
    assert "(i) translated (gardens-point) + hubness reduction (CSLS 3)" in res.stdout
    assert all(0.0 <= v["recall@1"] <= v["recall@5"] <= 1.0 for v in summary["variants"])
    assert "<img src='data:image/jpeg;base64," in (tmp_path / "demo" / "report.html").read_text()
