"""Retrieval-aware training: targets, the triplet term through DenseVLAD, presets, shipped translators."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
import torch

from nightday.errors import CheckpointError, ConfigError, DatasetError
from nightday.translate import (
    PRETRAINED,
    TRAIN_PRESETS,
    GeneratorConfig,
    RetrievalTargets,
    TrainConfig,
    Trainer,
    Translator,
    softmax_retrieval_loss,
    triplet_retrieval_loss,
)
from nightday.translate._train import _Step


def test_targets_from_frames_positions_and_file(tmp_path: Path) -> None:
    t = RetrievalTargets.from_frame_indices(["n3"], [3], ["d0", "d2", "d5", "d9"], [0, 2, 5, 9], 2, 5)
    assert t.positives == [[1, 2]] and t.negatives == [[3]]
    again = RetrievalTargets.load(t.save(tmp_path / "targets.json"))
    assert again == t
    with pytest.raises(DatasetError, match="no positive"):
        RetrievalTargets.from_frame_indices(["n50"], [50], ["d0"], [0])
    with pytest.raises(DatasetError, match="not a retrieval targets file"):
        (tmp_path / "bad.json").write_text("{}")
        RetrievalTargets.load(tmp_path / "bad.json")
    with pytest.raises(ConfigError, match="positive_radius"):
        RetrievalTargets.from_positions(["n"], np.zeros((1, 3)), ["d"], np.zeros((1, 3)), 30.0, 10.0)
    with pytest.raises(DatasetError, match="no night images"):
        RetrievalTargets([], ["d0"], [], [])
    with pytest.raises(DatasetError, match="1 night images but 2 positive and 1 negative lists"):
        RetrievalTargets(["n"], ["d0", "d1"], [[0], [1]], [[1]])
    # the offending index is named, a negative one included (the largest was named, though in range)
    with pytest.raises(DatasetError, match="n names day index -1, outside 0-1 .* fix its positive list"):
        RetrievalTargets(["n"], ["d0", "d1"], [[-1, 1]], [[0]])
    with pytest.raises(DatasetError, match="n names day index 7, outside 0-1 .* fix its negative list"):
        RetrievalTargets(["n"], ["d0", "d1"], [[1]], [[0, 7]])


def test_targets_split_by_database_and_keep_the_labels_in_their_file(tmp_path: Path) -> None:
    day = ["r2", "r3", "r9", "l2", "l9", "x3"]
    t = RetrievalTargets.from_frame_indices(["n2"], [2], day, [2, 3, 9, 2, 9, 3], 1, 5)
    assert t.groups(0) == [([0, 1, 3, 5], [2, 4])]  # one database: the joint lists
    labelled = t.with_databases(["right", "right", "right", "left", "left", "extra"])
    # per database, in order of first positive; "extra" has a positive but no negative: left out
    assert labelled.groups(0) == [([0, 1], [2]), ([3], [4])]
    assert RetrievalTargets.load(labelled.save(tmp_path / "targets.json")) == labelled
    assert RetrievalTargets.load(t.save(tmp_path / "plain.json")).databases is None
    with pytest.raises(DatasetError, match="6 day images"):
        t.with_databases(["right", "left"])
    with pytest.raises(DatasetError, match="n2 has no database holding both"):
        t.with_databases(["a", "a", "b", "a", "b", "a"])  # a: positives only, b: negatives only


def test_triplet_loss_hand_computed() -> None:
    a = torch.tensor([0.6, 0.8])
    pos = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # squared distances 0.8, 0.4 -> nearest 0.4
    neg = torch.tensor([[0.6, -0.8], [-1.0, 0.0]])  # 2.56, 3.2 -> hardest 2.56
    assert float(triplet_retrieval_loss(a, pos, neg, margin=2.5)) == pytest.approx(0.4 - 2.56 + 2.5)
    assert float(triplet_retrieval_loss(a, pos, neg, margin=0.1)) == 0.0


def test_softmax_loss_hand_computed_and_limits() -> None:
    a = torch.tensor([0.6, 0.8])
    pos = torch.tensor([[1.0, 0.0], [0.0, 1.0]])  # squared distances 0.8, 0.4
    neg = torch.tensor([[0.6, -0.8], [-1.0, 0.0]])  # 2.56, 3.2
    t = 0.5
    pos_w = np.exp(-np.array([0.8, 0.4]) / t).sum()
    expected = -np.log(pos_w / (pos_w + np.exp(-np.array([2.56, 3.2]) / t).sum()))
    assert float(softmax_retrieval_loss(a, pos, neg, t)) == pytest.approx(expected, rel=1e-5)
    far = torch.tensor([[-0.6, -0.8]])
    assert float(softmax_retrieval_loss(a, pos, far, 0.01)) < 1e-6  # every negative far: nothing to learn
    assert float(softmax_retrieval_loss(a, far, pos, 0.01)) > 100  # a negative nearer than the positive


def test_config_round_trip_and_refusals() -> None:
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], lambda_gan=0.0, lambda_retrieval=1.0, retrieval_sides=(96, 128))
    assert TrainConfig.from_dict(config.to_dict()) == config
    assert TrainConfig.from_dict(TRAIN_PRESETS["todaygan"].to_dict()) == TRAIN_PRESETS["todaygan"]
    with pytest.raises(ConfigError, match="two domains"):
        TrainConfig(generator=GeneratorConfig(n_domains=3))
    with pytest.raises(ConfigError, match="at least one > 0"):
        TrainConfig(lambda_gan=0.0, lambda_cycle=0.0)
    with pytest.raises(ConfigError, match="retrieval_loss"):
        TrainConfig(retrieval_loss="hinge")
    with pytest.raises(ConfigError, match="retrieval_jitter"):
        TrainConfig(retrieval_jitter=0.7)
    with pytest.raises(ConfigError, match="retrieval_temperature"):
        TrainConfig(retrieval_temperature=0.0)
    with pytest.raises(ConfigError, match="retrieval_crop"):
        TrainConfig(retrieval_crop=0.8)
    with pytest.raises(ConfigError, match="retrieval_negatives"):
        TrainConfig(retrieval_negatives=-1)


def _train_term(trainer: Trainer, term: Callable[[_Step], torch.Tensor], steps: int,
                step: _Step | None = None) -> tuple[list[float], list[float]]:
    """``steps`` generator updates on one loss term alone: its values and the night encoder's gradient sums."""
    step = step or _Step(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32))
    losses, encoder_grads = [], []
    for _ in range(steps):
        loss = term(step)
        trainer.opt_g.zero_grad()
        loss.backward()
        encoder_grads.append(float(sum(p.grad.abs().sum() for p in trainer.generator.encoders[1].parameters()
                                       if p.grad is not None)))
        trainer.opt_g.step()
        losses.append(float(loss.detach()))
    return losses, encoder_grads


def _tiny_retrieval_trainer(gardens_point: Path, tmp_path: Path, margin: float, **options: object) -> Trainer:
    night = [gardens_point / "night_right" / "Image020.jpg"]
    day = [gardens_point / side / f"Image{i:03d}.jpg" for side in ("day_right",) for i in (19, 20, 21, 60, 80)]
    targets = RetrievalTargets.from_frame_indices(night, [20], day, [19, 20, 21, 60, 80])
    settings: dict[str, object] = dict(lambda_gan=0.0, lambda_cycle=0.0, lambda_retrieval=1.0, retrieval_sides=(96,),
                                       retrieval_margin=margin, flip=False, lr_g=2e-3)
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], **(settings | options))  # type: ignore[arg-type]
    return Trainer(config, day, night, tmp_path / "run", device="cpu", retrieval=targets, progress=False)


@pytest.mark.parametrize("options", [{}, {"retrieval_loss": "softmax", "retrieval_jitter": 0.15,
                                      "generator": GeneratorConfig(ngf=4, n_blocks=2, residual=True),
                                      "vlad_soft_assignment": 100.0}],
                         ids=["triplet", "softmax-jitter-residual-soft"])
def test_retrieval_term_decreases_and_reaches_the_generator(gardens_point: Path, tmp_path: Path,
                                                            options: dict[str, object]) -> None:
    trainer = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=2.0, **options)  # margin: hinge active
    losses, encoder_grads = _train_term(trainer, trainer._term_retrieval, 8)
    # The night encoder learns (a residual generator's zeroed last conv holds it back for one step).
    assert all(g > 0 for g in encoder_grads[1:]), encoder_grads
    assert losses[-1] < losses[0], losses
    # the config's soft assignment reaches the trainer's DenseVLAD
    assert trainer._vlad_module is not None
    assert trainer._vlad_module.soft_assignment == options.get("vlad_soft_assignment", 0.0)


def test_per_database_term_is_the_mean_of_each_databases_softmax(gardens_point: Path, tmp_path: Path) -> None:
    night = [gardens_point / "night_right" / "Image020.jpg"]
    frames = [19, 20, 60, 20, 21, 80]
    day = [gardens_point / side / f"Image{i:03d}.jpg" for side, i in zip(["day_right"] * 3 + ["day_left"] * 3, frames)]
    targets = RetrievalTargets.from_frame_indices(night, [20], day, frames).with_databases(
        ["day_right"] * 3 + ["day_left"] * 3)
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], lambda_gan=0.0, lambda_cycle=0.0, lambda_retrieval=1.0,
                                 retrieval_sides=(96,), retrieval_loss="softmax", retrieval_temperature=0.05,
                                 flip=False, retrieval_per_database=True)
    trainer = Trainer(config, day, night, tmp_path / "run", device="cpu", retrieval=targets, progress=False)
    step = _Step(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32))
    loss = trainer._term_retrieval(step)
    loss.backward()
    assert any(p.grad is not None and p.grad.abs().sum() > 0 for p in trainer.generator.parameters())
    # the anchor again, on the same (differentiable) path as the term's
    anchor = trainer._vlad(trainer._night_to_day(trainer._full_image(str(night[0]), 96, False)))[0].detach()
    days = trainer._day_vectors(96, False)
    with torch.no_grad():
        right = softmax_retrieval_loss(anchor, days[[0, 1]], days[[2]], 0.05)
        left = softmax_retrieval_loss(anchor, days[[3, 4]], days[[5]], 0.05)
        joint = softmax_retrieval_loss(anchor, days[[0, 1, 3, 4]], days[[2, 5]], 0.05)
    assert float(loss.detach()) == pytest.approx(float(right + left) / 2, rel=1e-5)
    assert abs(float(loss.detach()) - float(joint)) > 1e-3  # the joint pool is another loss
    # The pull adds each database's mean squared distance to its positives, at its weight.
    pulled = Trainer(dataclasses.replace(config, retrieval_pull=0.5), day, night, tmp_path / "pull", device="cpu",
                     retrieval=targets, progress=False)
    pulled.generator.load_state_dict(trainer.generator.state_dict())
    pull = [(anchor - days[ids]).pow(2).sum(-1).mean() for ids in ([0, 1], [3, 4])]
    assert float(pulled._term_retrieval(step).detach()) == pytest.approx(
        float(right + left + 0.5 * (pull[0] + pull[1])) / 2, rel=1e-5)
    with pytest.raises(ConfigError, match="retrieval_pull"):
        dataclasses.replace(config, retrieval_pull=-1.0)
    with pytest.raises(ConfigError, match="vlad_soft_assignment"):
        dataclasses.replace(config, vlad_soft_assignment=-1.0)
    with pytest.raises(ConfigError, match="database label per day image"):
        Trainer(config, day, night, tmp_path / "other", device="cpu", progress=False,
                retrieval=dataclasses.replace(targets, databases=None))


def test_retrieval_queries_average_that_many_draws(gardens_point: Path, tmp_path: Path) -> None:
    # jitter makes each draw another query (one night image here), so the mean is of distinct losses
    trainer = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=2.0, retrieval_loss="softmax",
                                      retrieval_jitter=0.15, retrieval_queries=3)
    step = _Step(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32))
    state = trainer._retrieval_rng.getstate()
    with torch.no_grad():
        term = float(trainer._term_retrieval(step))
        after = trainer._retrieval_rng.getstate()
        trainer._retrieval_rng.setstate(state)
        single = [float(trainer._night_retrieval_query()) for _ in range(3)]
    assert trainer._retrieval_rng.getstate() == after  # the same draws, in the same order
    assert len(set(single)) == 3 and term == pytest.approx(sum(single) / 3, rel=1e-6)
    with pytest.raises(ConfigError, match="retrieval_queries must be >= 1"):
        dataclasses.replace(trainer.config, retrieval_queries=0)


def test_photometric_augmentation_retones_the_night_query_monotonically(gardens_point: Path,
                                                                        tmp_path: Path) -> None:
    trainer = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=2.0, retrieval_loss="softmax",
                                      retrieval_photometric=0.5)
    night = trainer._full_image(str(gardens_point / "night_right" / "Image020.jpg"), 96, False)
    first, second = trainer._photometric(night), trainer._photometric(night)
    assert first.shape == night.shape and float(first.min()) >= -1 and float(first.max()) <= 1
    assert float((first - night).abs().mean()) > 0.01 and not torch.equal(first, second)  # a new tone per draw
    # a gamma and a gain: the order of the pixel values is kept wherever the clip does not tie them
    order = torch.argsort(night.flatten())
    assert bool((first.flatten()[order].diff() >= -1e-6).all())
    # the term runs through it and reaches the generator; 0 leaves the image and the draws alone
    _, encoder_grads = _train_term(trainer, trainer._term_retrieval, 2)
    assert encoder_grads[-1] > 0
    plain = _tiny_retrieval_trainer(gardens_point, tmp_path / "plain", margin=2.0)
    state = plain._retrieval_rng.getstate()
    assert plain._photometric(night) is night and plain._retrieval_rng.getstate() == state
    with pytest.raises(ConfigError, match="retrieval_photometric must be in"):
        dataclasses.replace(trainer.config, retrieval_photometric=1.5)


def test_synthetic_retrieval_term_queries_one_side_against_the_other_and_learns(gardens_point: Path,
                                                                               tmp_path: Path) -> None:
    from nightday.translate import NightCamera

    night = [gardens_point / "night_right" / f"Image{i:03d}.jpg" for i in (20, 60)]
    frames = [20, 60, 20, 60]
    sides = ["day_right", "day_right", "day_left", "day_left"]
    day = [gardens_point / side / f"Image{i:03d}.jpg" for side, i in zip(sides, frames)]
    targets = RetrievalTargets.from_frame_indices(night, [20, 60], day, frames).with_databases(sides)
    queries = targets.day_queries()
    assert queries.night == [str(p) for p in day]
    assert queries.positives == [[2], [3], [0], [1]] and queries.negatives == [[3], [2], [1], [0]]  # the other side
    camera = NightCamera(noise=(6.0, 6.0), jpeg_quality=(90, 90))
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], generator=GeneratorConfig(ngf=4, n_blocks=2, residual=True),
                                 lambda_gan=0.0, lambda_cycle=0.0, lambda_synthetic_retrieval=1.0,
                                 retrieval_sides=(96,), retrieval_loss="softmax", flip=False, lr_g=2e-3,
                                 synthetic=camera)
    trainer = Trainer(config, day, night, tmp_path / "run", device="cpu", retrieval=targets, progress=False)
    losses, encoder_grads = _train_term(trainer, trainer._term_synthetic_retrieval, 10)
    assert all(g > 0 for g in encoder_grads[1:]), encoder_grads  # the night encoder learns from day images
    assert sum(losses[-3:]) < sum(losses[:3]), losses
    with pytest.raises(ConfigError, match="lambda_synthetic_retrieval > 0 needs retrieval targets"):
        Trainer(config, day, night, tmp_path / "none", device="cpu", progress=False)
    with pytest.raises(DatasetError, match="no day image"):
        RetrievalTargets(["n"], ["d0", "d9"], [[0]], [[1]]).day_queries()  # d0 has no other positive


def test_consistent_crops_cut_the_same_window_from_night_and_day(gardens_point: Path, tmp_path: Path,
                                                                  monkeypatch: pytest.MonkeyPatch) -> None:
    from nightday.translate._train import _cut

    x = torch.arange(10 * 20, dtype=torch.float32).reshape(1, 1, 10, 20)
    assert torch.equal(_cut(x, (0.2, 0.5, 0.5, 0.25)), x[..., 2:7, 10:15]) and _cut(x, None) is x
    trainer = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=2.0, retrieval_loss="softmax",
                                      retrieval_crop=0.4, retrieval_negatives=1)
    windows = [trainer._crop_window() for _ in range(50)]
    assert all(w is not None and 0.6 <= w[2] <= 1 and 0.6 <= w[3] <= 1 and w[0] + w[2] <= 1 and w[1] + w[3] <= 1
               for w in windows)
    assert len({w[:2] for w in windows if w is not None}) == 50  # a new window every step
    seen: list[tuple[int, ...]] = []
    vlad = trainer._vlad
    monkeypatch.setattr(trainer, "_vlad", lambda images: seen.append(tuple(images.shape[-2:])) or vlad(images))
    loss = trainer._term_retrieval(_Step(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32)))
    loss.backward()
    # one night window, then its 3 positives (frames 19-21) and one of its 2 negatives, all the same size
    assert len(seen) == 5 and len(set(seen)) == 1 and seen[0] != (54, 96), seen
    assert torch.isfinite(loss) and any(p.grad is not None and p.grad.abs().sum() > 0
                                        for p in trainer.generator.parameters())
    assert not trainer._day_cache  # crops are never served from the whole-image cache


def test_retrieval_run_logs_the_term_and_resumes(gardens_point: Path, tmp_path: Path) -> None:
    trainer = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=0.5)
    trainer.fit(max_steps=2)
    record = (tmp_path / "run" / "log.jsonl").read_text().splitlines()[-1]
    assert '"loss_retrieval"' in record and '"loss_G": 0.0' in record
    with pytest.raises(ConfigError, match="retrieval targets"):
        Trainer(trainer.config, [gardens_point / "day_right" / "Image000.jpg"],
                [gardens_point / "night_right" / "Image000.jpg"], tmp_path / "other", device="cpu")


def test_day_vectors_are_kept_for_a_restart_and_encoded_anew_when_a_file_changes(
        gardens_point: Path, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    first = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=0.5)
    vectors = first._day_vectors(96, False)
    stored = tmp_path / "run" / "retrieval_day_vectors" / "side96.pt"
    assert stored.is_file() and vectors.shape == (5, 16384)
    # A restarted trainer reads them instead of encoding: encoding is made to fail.
    again = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=0.5)
    monkeypatch.setattr(again, "_vlad", lambda images: pytest.fail("encoded although the vectors were stored"))
    assert torch.equal(again._day_vectors(96, False), vectors)
    monkeypatch.undo()
    # The flipped images are another file, written when first asked for.
    flipped = tmp_path / "run" / "retrieval_day_vectors" / "side96_flipped.pt"
    assert not flipped.exists()
    assert not torch.equal(first._day_vectors(96, True), vectors) and flipped.is_file()
    # A day image that changed is encoded again.
    copy = tmp_path / "day.jpg"
    copy.write_bytes((gardens_point / "day_right" / "Image060.jpg").read_bytes())
    changed = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=0.5)
    assert changed.retrieval is not None
    changed.retrieval = dataclasses.replace(changed.retrieval, day=[*changed.retrieval.day[:3], str(copy),
                                                                    changed.retrieval.day[4]])
    calls: list[int] = []
    vlad = changed._vlad
    monkeypatch.setattr(changed, "_vlad", lambda images: calls.append(1) or vlad(images))
    assert torch.allclose(changed._day_vectors(96, False), vectors) and len(calls) == 5


def test_translator_options_travel_with_the_checkpoint(tmp_path: Path) -> None:
    from nightday.translate import ComboGenerator

    t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2)), device="cpu", denoise="nlm",
                   denoise_strength=7.0, size=64, clip_highlights=200)
    loaded = Translator.from_checkpoint(t.save(tmp_path / "t.safetensors"), device="cpu")
    assert (loaded.denoise, loaded.denoise_strength, loaded.size, loaded.clip_highlights) == ("nlm", 7.0, 64, 200)
    bright = np.full((8, 8, 3), 250, np.uint8)
    assert loaded.prepare(bright).max() == 200  # the clip is part of the pre-step
    assert Translator.from_checkpoint(tmp_path / "t.safetensors", device="cpu", denoise="none").denoise == "none"


def test_pretrained_registry() -> None:
    translator = Translator.pretrained("gardens-point", device="cpu")
    assert translator.translate(np.zeros((36, 64, 3), np.uint8)).shape == (36, 64, 3)
    assert set(PRETRAINED) >= {"gardens-point", "gardens-point-gan"}
    for entry in PRETRAINED.values():
        assert entry.command and entry.frames and entry.licence
        assert entry.path.is_file() and entry.path.suffix == ".safetensors"
    missing = dataclasses.replace(PRETRAINED["gardens-point"], filename="data/gone.safetensors")
    with pytest.raises(CheckpointError, match="'gardens-point' is missing from the installation"):
        _ = missing.path
    with pytest.raises(CheckpointError, match="available"):
        Translator.pretrained("robotcar-please")


def test_gardens_point_preset_is_the_shipped_files_recipe() -> None:
    import json

    from safetensors import safe_open

    import nightday.demo

    path = Path(nightday.demo.__file__).parent / "data" / "translator.safetensors"
    with safe_open(str(path), "pt") as handle:
        recorded = json.loads(handle.metadata()["nightday"])["extra"]["train_config"]
    # The run was bounded by minutes (epochs 1000) and chosen at step 360; the preset ends at epoch 15.
    shipped = dataclasses.replace(TrainConfig.from_dict(recorded), epochs=15, decay_start=15)
    assert shipped == TRAIN_PRESETS["gardens-point"]


def test_denoised_copies_resume_number_shared_names_and_refuse_another_pre_step(gardens_point: Path,
                                                                                 tmp_path: Path) -> None:
    import shutil

    from nightday.io import read_rgb
    from nightday.retrieve import denoise
    from nightday.translate import denoised_copies

    for side in ("a", "b"):
        (tmp_path / side).mkdir()
        shutil.copy(gardens_point / "night_right" / "Image000.jpg", tmp_path / side / "Image000.png")
    sources = [tmp_path / "a" / "Image000.png", tmp_path / "b" / "Image000.png"]
    out = denoised_copies(sources, tmp_path / "copies", "nlm", 7.0)
    assert [p.name for p in out] == ["00000_Image000.png", "00001_Image000.png"]
    np.testing.assert_array_equal(read_rgb(out[0]), denoise(read_rgb(sources[0]), "nlm", 7.0))  # PNG: lossless
    stamp = out[0].stat().st_mtime_ns
    assert denoised_copies(sources, tmp_path / "copies", "nlm", 7.0) == out and out[0].stat().st_mtime_ns == stamp
    with pytest.raises(ConfigError, match="remove it or give another folder"):
        denoised_copies(sources, tmp_path / "copies", "nlm", 5.0)
    with pytest.raises(ConfigError, match="remove it or give another folder"):
        denoised_copies(sources, tmp_path / "copies", "nlm", 7.0, clip_highlights=200)
    clipped = denoised_copies(sources[:1], tmp_path / "clipped", "nlm", 7.0, clip_highlights=200)
    assert read_rgb(clipped[0]).max() == 200


def test_original_folder_takes_translator_options(todaygan_fixture: Path) -> None:
    translator = Translator.from_checkpoint(todaygan_fixture, device="cpu", batch_size=8)
    assert translator.batch_size == 8 and translator.generator.config.ngf == 8


def test_neighbour_pairs_are_adjacent_pixels_of_each_cell() -> None:
    from nightday.translate._train import _neighbour_pair

    x = torch.arange(2 * 1 * 6 * 8, dtype=torch.float32).reshape(2, 1, 6, 8)
    first, second = _neighbour_pair(x, seed=3)
    assert first.shape == second.shape == (2, 1, 3, 4)
    for n in range(2):
        for i in range(3):
            for j in range(4):
                cell = x[n, 0, 2 * i : 2 * i + 2, 2 * j : 2 * j + 2].flatten().tolist()
                a, b = cell.index(float(first[n, 0, i, j])), cell.index(float(second[n, 0, i, j]))
                assert {a, b} in ({0, 1}, {0, 2}, {1, 3}, {2, 3})  # horizontal or vertical neighbours
    again = _neighbour_pair(x, seed=3)
    assert torch.equal(again[0], first) and torch.equal(again[1], second)


def _one_crop_trainer(gardens_point: Path, tmp_path: Path, **weights: float) -> Trainer:
    """A tiny residual generator on frame 020 (night_right, day_right), 64 px crops, only ``weights`` on."""
    night = [gardens_point / "night_right" / "Image020.jpg"]
    day = [gardens_point / "day_right" / "Image020.jpg"]
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], generator=GeneratorConfig(ngf=4, n_blocks=2, residual=True),
                                 lambda_gan=0.0, lambda_cycle=0.0, lr_g=2e-3, load_size=360, fine_size=64,
                                 flip=False, **weights)  # type: ignore[arg-type]
    assert TrainConfig.from_dict(config.to_dict()) == config
    return Trainer(config, day, night, tmp_path / "run", device="cpu", progress=False)


def _off_identity(trainer: Trainer) -> None:
    """Move the identity-at-start generator off the identity (a fixed draw), so a term has a loss to lower."""
    with torch.no_grad():
        for p in trainer.generator.parameters():
            p.add_(0.05 * torch.randn(p.shape, generator=torch.Generator().manual_seed(1)))


def test_self_denoise_term_learns_on_a_real_night_crop(gardens_point: Path, tmp_path: Path) -> None:
    trainer = _one_crop_trainer(gardens_point, tmp_path, lambda_self_denoise=1.0)
    crop = trainer.dataset[0]["night"][None]
    losses, encoder_grads = _train_term(trainer, trainer._term_self_denoise, 10, _Step(crop, crop))
    assert encoder_grads[-1] > 0
    assert losses[-1] < losses[0], losses


def test_night_camera_degrades_a_real_day_image_like_the_night_camera(gardens_point: Path) -> None:
    from nightday.io import read_rgb
    from nightday.translate import NightCamera, to_tensor

    day = to_tensor(read_rgb(gardens_point / "day_right" / "Image020.jpg")[:256, :256])
    camera = NightCamera(gamma=(0.7, 0.7), noise=(8.0, 8.0), correlation=(1.0, 1.0), jpeg_quality=(95, 95))
    noisy, clean = camera.degrade(day, torch.Generator().manual_seed(0))
    assert noisy.shape == clean.shape == day.shape
    assert torch.equal(noisy[:, 0], noisy[:, 2]) and torch.equal(clean[:, 1], clean[:, 2])  # gray
    rgb = (day + 1) / 2
    gray = 0.2989 * rgb[:, 0] + 0.5870 * rgb[:, 1] + 0.1140 * rgb[:, 2]
    assert torch.allclose((clean[:, 0] + 1) / 2, gray.clamp(0, 1) ** 0.7, atol=1e-5)  # brightened, noise-free
    residual = ((noisy - clean)[0, 0] * 127.5).numpy()
    flat = residual[8:-8, 8:-8]
    corr = np.corrcoef(flat[:, 1:].ravel(), flat[:, :-1].ravel())[0, 1]
    assert 2.0 < flat.std() < 8.0  # 8 levels at mid-grey, less towards black and white
    assert 0.6 < corr < 0.95  # exp(-1 / 4) = 0.78 for sigma 1, plus JPEG
    again = camera.degrade(day, torch.Generator().manual_seed(0))[0]
    assert torch.equal(again, noisy)
    white = NightCamera(correlation=(0.0, 0.0), jpeg_quality=(100, 100)).degrade(day, torch.Generator().manual_seed(0))
    r = ((white[0] - white[1])[0, 0] * 127.5).numpy()[8:-8, 8:-8]
    assert abs(np.corrcoef(r[:, 1:].ravel(), r[:, :-1].ravel())[0, 1]) < 0.2
    assert NightCamera.from_dict(camera.to_dict()) == camera
    smoothed = NightCamera(gamma=(0.7, 0.7), noise=(8.0, 8.0), correlation=(1.0, 1.0), jpeg_quality=(95, 95),
                           denoise="nlm", denoise_strength=10.0).degrade(day, torch.Generator().manual_seed(0))[0]
    assert float((smoothed - clean).abs().mean()) < 0.8 * float((noisy - clean).abs().mean())  # the pre-step ran
    clipped_camera = NightCamera(clip_highlights=100)
    clipped = clipped_camera.degrade(day, torch.Generator().manual_seed(0))[0]
    assert float(clipped.max()) <= 100 / 255 * 2 - 1 + 1e-6 and float(noisy.max()) > 0  # input clipped, not target
    assert NightCamera.from_dict(clipped_camera.to_dict()) == clipped_camera
    with pytest.raises(ConfigError, match="denoise"):
        NightCamera(denoise="median")
    with pytest.raises(ConfigError, match="NightCamera.noise"):
        NightCamera(noise=(5.0, 2.0))
    with pytest.raises(ConfigError, match=r"\(N, 3, H, W\)"):
        camera.degrade(day[0])


def test_night_camera_auto_exposure_sets_the_input_median_and_leaves_the_target(gardens_point: Path) -> None:
    from nightday.io import read_rgb
    from nightday.translate import NightCamera, to_tensor

    # day_right 020 is a dark frame (median 29 of 255); Gardens Point's night frames sit near 128
    day = to_tensor(read_rgb(gardens_point / "day_right" / "Image020.jpg"))
    plain = NightCamera(noise=(2.0, 2.0), jpeg_quality=(100, 100))
    exposed = dataclasses.replace(plain, exposure_median=(0.5, 0.5))
    noisy, clean = plain.degrade(day, torch.Generator().manual_seed(0))
    noisy_e, clean_e = exposed.degrade(day, torch.Generator().manual_seed(0))
    assert torch.equal(clean, clean_e)  # the target keeps the day tone, and the draws before it are the same
    median = float(((noisy_e[0, 0] + 1) * 127.5).median())
    assert 120 <= median <= 136, median
    assert float(((noisy[0, 0] + 1) * 127.5).median()) < 60  # without it the input stays dark
    assert NightCamera.from_dict(exposed.to_dict()) == exposed
    with pytest.raises(ConfigError, match="NightCamera.exposure_median"):
        NightCamera(exposure_median=(0.6, 0.4))


def test_synthetic_terms_learn_and_round_trip(gardens_point: Path, tmp_path: Path) -> None:
    from nightday.translate import NightCamera

    day = [gardens_point / "day_right" / "Image020.jpg"]
    night = [gardens_point / "night_right" / "Image020.jpg"]
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], generator=GeneratorConfig(ngf=4, n_blocks=2, residual=True),
                                 lambda_gan=0.0, lambda_cycle=0.0, lambda_synthetic=1.0, lambda_synthetic_vlad=1.0,
                                 synthetic=NightCamera(noise=(6.0, 6.0)), lr_g=5e-4, load_size=360, fine_size=64,
                                 flip=False)
    assert TrainConfig.from_dict(config.to_dict()) == config
    old = config.to_dict()
    del old["synthetic"]  # configs saved before the synthetic terms existed still load
    assert TrainConfig.from_dict(old).synthetic == NightCamera()
    trainer = Trainer(config, day, night, tmp_path / "run", device="cpu", progress=False)
    crop = trainer.dataset[0]["day"][None]
    for term in (trainer._term_synthetic, trainer._term_synthetic_vlad):  # each term alone lowers itself
        losses = []
        for _ in range(6):
            trainer._retrieval_rng.seed(5)  # the same degradation every time
            loss = term(_Step(crop, crop))
            trainer.opt_g.zero_grad()
            loss.backward()
            trainer.opt_g.step()
            losses.append(float(loss.detach()))
        assert losses[-1] < losses[0], (term.__name__, losses)
    grads = [p.grad for p in trainer.generator.encoders[1].parameters() if p.grad is not None]
    assert grads and float(sum(g.abs().sum() for g in grads)) > 0  # the night encoder learns from day images
    result = trainer.train_step(crop, trainer.dataset[0]["night"][None])
    assert result["loss_synthetic"] > 0 and result["loss_synthetic_vlad"] > 0


def test_structure_term_reads_structure_not_tone_and_learns(gardens_point: Path, tmp_path: Path) -> None:
    trainer = _one_crop_trainer(gardens_point, tmp_path, lambda_structure=1.0)
    crop = trainer.dataset[0]["night"][None]

    def structure(x: torch.Tensor, y: torch.Tensor) -> float:  # the term, for input x translated to y
        return float(trainer._term_structure(_Step(x, x, fake_a=y)))

    darker = (crop + 1) * 0.8 - 1  # a gain: dense SIFT normalises it away
    noisy = (crop + 0.1 * torch.randn(crop.shape, generator=torch.Generator().manual_seed(0))).clamp(-1, 1)
    assert structure(crop, darker) < 0.2 * structure(crop, noisy)
    _off_identity(trainer)

    def term(step: _Step) -> torch.Tensor:
        step.fake_a = trainer._night_to_day(step.b)
        return trainer._term_structure(step)

    losses, encoder_grads = _train_term(trainer, term, 8, _Step(crop, crop))
    assert encoder_grads[0] > 0
    assert losses[-1] < 0.8 * losses[0], losses
    result = trainer.train_step(trainer.dataset[0]["day"][None], crop)
    assert result["loss_structure"] > 0


def test_vlad_identity_term_learns_on_a_real_day_crop(gardens_point: Path, tmp_path: Path) -> None:
    trainer = _one_crop_trainer(gardens_point, tmp_path, lambda_vlad_identity=1.0)
    crop = trainer.dataset[0]["day"][None]
    assert float(trainer._term_vlad_identity(_Step(crop, crop)).detach()) < 1e-6  # identity at start: the crop's own VLAD
    _off_identity(trainer)
    losses, encoder_grads = _train_term(trainer, trainer._term_vlad_identity, 8, _Step(crop, crop))
    assert encoder_grads[0] > 0  # a day crop teaches the night encoder
    assert losses[-1] < 0.8 * losses[0], losses


def test_tone_term_decreases_reaches_the_generator_and_takes_the_nearest_positive(gardens_point: Path,
                                                                                  tmp_path: Path) -> None:
    trainer = _tiny_retrieval_trainer(gardens_point, tmp_path, margin=0.1, lambda_retrieval=0.0, lambda_tone=1.0,
                                      tone_cell=8)
    losses, encoder_grads = _train_term(trainer, trainer._term_tone, 8)
    assert all(g > 0 for g in encoder_grads), encoder_grads
    assert losses[-1] < losses[0], losses
    # the value is the L1 to the positive (day 19, 20, 21) whose pooled tone is closest
    night = trainer._night_to_day(trainer._full_image(trainer.retrieval.night[0], 96, False))
    tone = trainer._tone(night)
    assert tone.shape[-2:] == (96 * 360 // 640 // 8, 96 // 8)
    with torch.no_grad():
        each = [float((tone - trainer._tone(trainer._day_image(i, 96, False), tone.shape[-2:])).abs().mean())
                for i in trainer.retrieval.positives[0]]
        assert float(trainer._term_tone(_Step(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32)))) == \
            pytest.approx(min(each), rel=1e-5)


def test_tone_term_needs_retrieval_targets(gardens_point: Path, tmp_path: Path) -> None:
    config = dataclasses.replace(TRAIN_PRESETS["tiny"], lambda_tone=1.0)
    day = [gardens_point / "day_right" / "Image020.jpg"]
    with pytest.raises(ConfigError, match="lambda_tone"):
        Trainer(config, day, day, tmp_path / "run", device="cpu", progress=False)
    with pytest.raises(ConfigError, match="tone_cell"):
        dataclasses.replace(TRAIN_PRESETS["tiny"], tone_cell=0)
