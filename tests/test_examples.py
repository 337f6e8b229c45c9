"""The retrieval example's splits: what the shipped recipe and its folds train and score on."""

from __future__ import annotations

import importlib.util
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def example():
    path = ROOT / "examples" / "train_gardens_point_retrieval.py"
    spec = importlib.util.spec_from_file_location("train_gardens_point_retrieval", path)
    assert spec is not None and spec.loader is not None
    module = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = module
    spec.loader.exec_module(module)
    yield module
    sys.modules.pop(spec.name, None)


def test_fold_zero_is_the_published_split(example):
    train, validation = example.FOLDS[0]
    assert train == list(range(50)) and validation == list(range(50, 70))


@pytest.mark.parametrize("fold", [1, 2])
def test_other_folds_keep_training_positives_off_their_validation_places(example, fold):
    train, validation = example.FOLDS[fold]
    assert len(validation) == 20 and not set(train) & set(validation)
    # a training query's positives are day frames within 2: none may be a validation place
    assert min(abs(t - v) for t in train for v in validation) > 2
    # no fold trains on or scores the demo's queries
    assert max(train + validation) < min(example.DEMO_FRAMES)


def test_frame_span_names_runs_of_frames(example):
    assert example._frame_span([0, 1, 2, 5, 6, 9]) == "000-002, 005-006, 009-009"
    assert example._frame_span(example.FOLDS[2][0]) == "000-017, 042-069"


def test_width_flags_without_a_fresh_generator_are_refused(example, monkeypatch, tmp_path):
    monkeypatch.setattr(sys, "argv", ["x", "train", "--gardens-point", str(tmp_path), "--out", str(tmp_path / "r"),
                                      "--downsampling", "3"])
    with pytest.raises(SystemExit, match="--generator"):
        example.main()


def test_the_recorded_command_spells_list_flags_as_typed(example):
    import argparse

    args = argparse.Namespace(command="train", gardens_point=Path("gp"), out=Path("runs/x"), init=None,
                              exposure_median=[0.45, 0.55], per_side=True, flip=False, minutes=55.0)
    assert example._command_line(args) == ("python examples/train_gardens_point_retrieval.py train --gardens-point gp "
                                           "--out runs/x --exposure-median 0.45 0.55 --per-side --minutes 55.0")


def test_the_whole_map_adds_day_frames_but_no_night_query(example):
    gp = ROOT / ".." / "shared" / "datasets" / "gardens_point"
    own = example.targets(gp, 5, example.FOLDS[0][0])
    whole = example.targets(gp, 5, example.FOLDS[0][0], list(range(100)))
    assert whole.night == own.night and len(own.day) == 100 and len(whole.day) == 200
    # frame 049's positives now include the map's 050 and 051 of both sides; its negatives reach 099
    last = own.night.index(str(gp / "night_right" / "Image049.jpg"))
    names = [Path(whole.day[j]).parent.name + "/" + Path(whole.day[j]).stem for j in whole.positives[last]]
    assert sorted(names) == sorted(f"{side}/Image{i:03d}" for side in ("day_right", "day_left")
                                   for i in range(47, 52))
    assert str(gp / "day_left" / "Image099.jpg") in {whole.day[j] for j in whole.negatives[last]}
    assert whole.databases == ["day_right"] * 100 + ["day_left"] * 100


def test_a_fine_tune_records_the_run_it_started_from(example, tmp_path):
    import json

    stage_one = tmp_path / "stage_one"
    stage_one.mkdir()
    (stage_one / "training_record.json").write_text(json.dumps({"command": "stage one", "seconds": 1734.0}))
    provenance = example._init_provenance(stage_one / "best_generator.safetensors", 1392.5)
    assert provenance["init_training_record"]["command"] == "stage one"
    assert provenance["total_seconds"] == 3126.5
    # a generator with no record beside it is named, without a total; no --init adds nothing
    assert example._init_provenance(tmp_path / "other.safetensors", 10.0) == {"init": str(tmp_path / "other.safetensors")}
    assert example._init_provenance(None, 10.0) == {}


def test_export_ships_the_pre_step_the_run_trained_behind(example):
    """export reads the pre-step from the run's config.json; a flag naming another one is refused,
    where it once shipped the generator behind whatever the flags said (default nlm, no clip)."""
    import argparse

    config = {"synthetic": {"denoise": "nlm", "denoise_strength": None, "clip_highlights": 200}}

    def args(**flags):
        return argparse.Namespace(run=Path("runs/c200"), **{"denoise": None, "denoise_strength": None,
                                                            "clip_highlights": None, **flags})

    recorded = {"denoise": "nlm", "denoise_strength": None, "clip_highlights": 200}
    assert example._run_pre_step(args(), config) == recorded
    # the same pre-step spelt out (the default strength given) is accepted
    assert example._run_pre_step(args(denoise="nlm", denoise_strength=5.0, clip_highlights=200), config) == recorded
    with pytest.raises(SystemExit, match="clip_highlights=200"):
        example._run_pre_step(args(clip_highlights=180), config)
    with pytest.raises(SystemExit, match="denoise='nlm'"):
        example._run_pre_step(args(denoise="none"), config)
