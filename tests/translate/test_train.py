"""Training: a tiny real-image run moves its losses, resumes exactly, runs distributed."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from nightday.errors import CheckpointError, ConfigError, DatasetError
from nightday.translate import TRAIN_PRESETS, GeneratorConfig, Trainer, Translator, save_generator

TINY = TRAIN_PRESETS["tiny"]


@pytest.fixture(scope="module")
def folders(tmp_path_factory: pytest.TempPathFactory, gardens_point: Path, tokyo_pair: Path) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("data")
    day, night = root / "day", root / "night"
    day.mkdir()
    night.mkdir()
    for i in range(4):
        shutil.copy(gardens_point / "day_right" / f"Image{i:03d}.jpg", day / f"gp{i}.jpg")
        shutil.copy(gardens_point / "night_right" / f"Image{i:03d}.jpg", night / f"gp{i}.jpg")
    shutil.copy(tokyo_pair / "day_database.png", day / "tokyo.png")
    shutil.copy(tokyo_pair / "night_query.jpg", night / "tokyo.jpg")
    return day, night


def _weights(trainer: Trainer) -> list[torch.Tensor]:
    return [p.detach().clone() for p in list(trainer.generator.parameters()) + list(trainer.discriminators.parameters())]


def test_tiny_run_writes_logs_checkpoints_and_losses_move(folders: tuple[Path, Path], tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, epochs=3, sample_every=5)
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False)
    before = _weights(trainer)
    latest = trainer.fit()
    records = [json.loads(line) for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines()]
    assert len(records) == 3 * 5 and {"loss_G", "loss_D", "loss_cycle", "lr_g", "images_per_s"} <= set(records[0])
    assert records[-1]["lr_g"] < records[0]["lr_g"]  # linear decay in the second half
    cycles = [r["loss_cycle"] for r in records]
    assert min(cycles[-5:]) < max(cycles[:5])  # the cycle loss goes down
    assert any(not torch.equal(a, b) for a, b in zip(before, _weights(trainer)))
    assert (tmp_path / "run" / "checkpoints" / "epoch_0003_generator.safetensors").is_file()
    assert list((tmp_path / "run" / "samples").glob("*.png"))
    translator = Translator.from_checkpoint(tmp_path / "run", device="cpu")
    assert translator.generator.config == config.generator and latest.is_file()


def test_run_checkpoints_load_behind_the_run_pre_step(folders: tuple[Path, Path], tmp_path: Path) -> None:
    """A run trained on denoised, clipped night frames: its latest and epoch checkpoints load as that
    whole pipeline (they once loaded with no pre-step, so the generator met raw night frames), and a
    file written before checkpoints recorded it takes the pre-step of its train_config."""
    camera = dataclasses.replace(TINY.synthetic, denoise="nlm", denoise_strength=7.0, clip_highlights=200)
    config = dataclasses.replace(TINY, epochs=1, synthetic=camera)
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False)
    trainer.fit(max_steps=1)
    trainer.save_state(epoch_checkpoint=True)
    night = sorted(folders[1].iterdir())[0]
    expected = trainer.translator().translate(night)
    old = save_generator(trainer.inference_generator, tmp_path / "old.safetensors",
                         extra={"train_config": config.to_dict()})
    for path in (tmp_path / "run", tmp_path / "run" / "checkpoints" / "epoch_0000_generator.safetensors", old):
        loaded = Translator.from_checkpoint(path, device="cpu")
        assert (loaded.denoise, loaded.denoise_strength, loaded.clip_highlights) == ("nlm", 7.0, 200), path
        np.testing.assert_array_equal(loaded.translate(night), expected)
    # given options still win, and a run without a pre-step loads without one
    assert Translator.from_checkpoint(old, device="cpu", denoise="none", clip_highlights=None).denoise == "none"
    plain = Trainer(dataclasses.replace(TINY, epochs=1), [folders[0]], [folders[1]], tmp_path / "plain",
                    device="cpu", progress=False)
    plain.fit(max_steps=1)
    loaded = Translator.from_checkpoint(tmp_path / "plain", device="cpu")
    assert (loaded.denoise, loaded.clip_highlights) == ("none", None)


def test_init_generator_behind_another_pre_step_warns(folders: tuple[Path, Path], tmp_path: Path,
                                                      caplog: pytest.LogCaptureFixture) -> None:
    """Fine-tuning a generator behind a pre-step it did not learn on is logged with both pre-steps;
    the same pre-step (a default strength given or not) is not."""
    nlm = dataclasses.replace(TINY.synthetic, denoise="nlm", denoise_strength=None)
    start = Translator(Trainer(dataclasses.replace(TINY, synthetic=nlm), [folders[0]], [folders[1]], tmp_path / "a",
                               device="cpu", progress=False).generator, device="cpu", denoise="nlm",
                       denoise_strength=5.0).save(tmp_path / "start.safetensors")
    with caplog.at_level("WARNING", logger="nightday.translate._train"):
        Trainer(dataclasses.replace(TINY, init_generator=str(start), synthetic=nlm), [folders[0]], [folders[1]],
                tmp_path / "same", device="cpu", progress=False)
        assert not caplog.records
        Trainer(dataclasses.replace(TINY, init_generator=str(start)), [folders[0]], [folders[1]], tmp_path / "other",
                device="cpu", progress=False)
    assert len(caplog.records) == 1 and "start.safetensors" in caplog.text and "denoise='nlm'" in caplog.text


def test_dense_rootsift_discriminator_trains_and_resumes(folders: tuple[Path, Path], tmp_path: Path) -> None:
    """views with S: the descriptor branch learns, its gradient reaches the generator, the state resumes."""
    config = dataclasses.replace(TINY, epochs=1, load_size=56, fine_size=48, lambda_cycle=0.0,
                                 discriminator=dataclasses.replace(TINY.discriminator, views="S"))
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False)
    branch = [p.detach().clone() for p in trainer.discriminators[0].branches["s"].parameters()]
    generator = [p.detach().clone() for p in trainer.generator.parameters()]
    trainer.fit(max_steps=2)
    assert any(not torch.equal(a, b) for a, b in zip(branch, trainer.discriminators[0].branches["s"].parameters()))
    # the GAN term is the generator's only loss here, so any change comes through the S view
    assert any(not torch.equal(a, b) for a, b in zip(generator, trainer.generator.parameters()))
    resumed = Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False)
    resumed.load_state()
    for a, b in zip(_weights(trainer), _weights(resumed)):
        assert torch.equal(a, b)


def test_resume_is_exact(folders: tuple[Path, Path], tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, epochs=2, pool_size=2)
    straight = Trainer(config, [folders[0]], [folders[1]], tmp_path / "a", device="cpu", progress=False)
    straight.fit(max_steps=7)
    first = Trainer(config, [folders[0]], [folders[1]], tmp_path / "b", device="cpu", progress=False)
    first.fit(max_steps=3)  # stops mid-epoch 0 and saves its state
    resumed = Trainer(config, [folders[0]], [folders[1]], tmp_path / "b", device="cpu", progress=False)
    resumed.load_state()
    assert (resumed.epoch, resumed.step_in_epoch, resumed.global_step) == (0, 3, 3)
    resumed.fit(max_steps=7)  # crosses into epoch 1
    for a, b in zip(_weights(straight), _weights(resumed)):
        assert torch.equal(a, b)


def test_resume_with_other_settings_and_a_fresh_run_over_an_old_one_warn(
        folders: tuple[Path, Path], tmp_path: Path, caplog: pytest.LogCaptureFixture) -> None:
    config = dataclasses.replace(TINY, epochs=2, pool_size=2)
    Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False).fit(max_steps=2)
    faster = dataclasses.replace(config, lr_g=1e-3, epochs=3)
    with caplog.at_level("WARNING", logger="nightday.translate._train"):
        resumed = Trainer(faster, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False)
        resumed.load_state()
    assert "with 2 setting(s) other than the run's: epochs 2 -> 3, lr_g 0.0002 -> 0.001" in caplog.text
    assert resumed.opt_g.param_groups[0]["lr"] == pytest.approx(1e-3)  # the new settings are the ones used
    caplog.clear()
    with caplog.at_level("WARNING", logger="nightday.translate._train"):
        resumed.fit(max_steps=3)  # a resumed run continues without a word
        assert "holds a training run already" not in caplog.text
        Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False).fit(max_steps=1)
    assert "holds a training run already (checkpoints/state.pt): this new run overwrites" in caplog.text


def test_config_errors_name_the_values() -> None:
    with pytest.raises(ConfigError, match="got lambda_cycle -1.0, lambda_tone -2.0"):
        dataclasses.replace(TINY, lambda_cycle=-1.0, lambda_tone=-2.0)
    zero = {name: 0.0 for name in ("lambda_gan", "lambda_cycle", "lambda_identity", "lambda_forward")}
    with pytest.raises(ConfigError, match="got all 0: nothing to train"):
        dataclasses.replace(TINY, **zero)
    with pytest.raises(ConfigError, match="got epochs 0, batch_size 1"):
        dataclasses.replace(TINY, epochs=0, batch_size=1)


def test_ema_generator_averages_every_step_is_saved_and_resumes(folders: tuple[Path, Path], tmp_path: Path) -> None:
    decay = 0.5
    config = dataclasses.replace(TINY, epochs=2, pool_size=2, ema_decay=decay)
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "a", device="cpu", progress=False)
    expected = [p.detach().clone() for p in trainer.generator.parameters()]
    for _ in range(3):  # the average, computed by hand from the weights after each step
        trainer.fit(max_steps=trainer.global_step + 1)
        expected = [decay * e + (1 - decay) * p.detach() for e, p in zip(expected, trainer.generator.parameters())]
    averaged = list(trainer.inference_generator.parameters())
    assert trainer.inference_generator is trainer.ema_generator
    for e, a in zip(expected, averaged):
        torch.testing.assert_close(a, e)
    assert any(not torch.allclose(a, p) for a, p in zip(averaged, trainer.generator.parameters()))
    saved = Translator.from_checkpoint(tmp_path / "a", device="cpu").generator.state_dict()
    for name, value in trainer.ema_generator.state_dict().items():  # type: ignore[union-attr]
        assert torch.equal(saved[name], value)
    trainer.fit(max_steps=7)
    resumed = Trainer(config, [folders[0]], [folders[1]], tmp_path / "b", device="cpu", progress=False)
    resumed.fit(max_steps=3)
    resumed = Trainer(config, [folders[0]], [folders[1]], tmp_path / "b", device="cpu", progress=False)
    resumed.load_state()
    resumed.fit(max_steps=7)
    for a, b in zip(trainer.inference_generator.parameters(), resumed.inference_generator.parameters()):
        assert torch.equal(a, b)
    plain = Trainer(TINY, [folders[0]], [folders[1]], tmp_path / "c", device="cpu", progress=False)
    assert plain.ema_generator is None and plain.inference_generator is plain.generator
    with pytest.raises(ConfigError, match="ema_decay"):
        dataclasses.replace(TINY, ema_decay=1.0)
    plain.fit(max_steps=1)  # a state written without the average
    with pytest.raises(CheckpointError, match="without ema_decay"):
        Trainer(dataclasses.replace(TINY, ema_decay=0.9), [folders[0]], [folders[1]], tmp_path / "c",
                device="cpu", progress=False).load_state()


def test_weight_decay_shrinks_the_generator_by_lr_times_decay(folders: tuple[Path, Path], tmp_path: Path) -> None:
    decay = 50.0
    config = dataclasses.replace(TINY, pool_size=2, weight_decay_g=decay)
    plain = Trainer(dataclasses.replace(config, weight_decay_g=0.0), [folders[0]], [folders[1]], tmp_path / "a",
                    device="cpu", progress=False)
    decayed = Trainer(config, [folders[0]], [folders[1]], tmp_path / "b", device="cpu", progress=False)
    assert type(plain.opt_g) is torch.optim.Adam and type(decayed.opt_g) is torch.optim.AdamW
    start = [p.detach().clone() for p in decayed.generator.parameters()]
    plain.fit(max_steps=1)
    decayed.fit(max_steps=1)  # the same data and gradient; AdamW also shrinks by lr * decay
    for p0, a, b in zip(start, plain.generator.parameters(), decayed.generator.parameters()):
        torch.testing.assert_close(b.detach(), a.detach() - config.lr_g * decay * p0, atol=1e-6, rtol=0)
    assert Trainer(config, [folders[0]], [folders[1]], tmp_path / "b", device="cpu",
                   progress=False).config.weight_decay_g == decay
    with pytest.raises(ConfigError, match="weight_decay_g"):
        dataclasses.replace(TINY, weight_decay_g=-1.0)


def test_sample_grid_shows_the_inference_translation_with_dropout(folders: tuple[Path, Path], tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, pool_size=2, generator=dataclasses.replace(TINY.generator, dropout=0.5))
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "run", device="cpu", progress=False)
    day, night = next(iter(trainer._batches()))
    result = trainer.train_step(day, night)
    rng = torch.get_rng_state()
    shown = trainer._sample_images(result["images"])
    assert torch.equal(torch.get_rng_state(), rng) and trainer.generator.training  # no draws, mode restored
    g = trainer.generator.eval()
    with torch.no_grad():
        expected = g(result["images"][3][:1])  # night -> day, dropout off
    assert torch.equal(shown[4], expected) and not torch.equal(shown[4], result["images"][4][:1])
    assert trainer._write_sample(result["images"]).is_file()
    plain = Trainer(TINY, [folders[0]], [folders[1]], tmp_path / "plain", device="cpu", progress=False)
    images = plain.train_step(day, night)["images"]
    assert plain._sample_images(images) is images  # nothing to recompute without dropout or averaging


def test_resume_from_other_architecture_fails(folders: tuple[Path, Path], tmp_path: Path) -> None:
    Trainer(TINY, [folders[0]], [folders[1]], tmp_path / "r", device="cpu", progress=False).fit(max_steps=1)
    other = dataclasses.replace(TINY, generator=GeneratorConfig(ngf=8, n_blocks=2))
    trainer = Trainer(other, [folders[0]], [folders[1]], tmp_path / "r", device="cpu", progress=False)
    with pytest.raises(CheckpointError, match="written for generator"):
        trainer.load_state()


def test_an_interrupted_run_saves_where_it_stopped_and_resumes(folders: tuple[Path, Path], tmp_path: Path,
                                                                monkeypatch: pytest.MonkeyPatch) -> None:
    config = dataclasses.replace(TINY, epochs=2)
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "r", device="cpu", progress=False)
    step = trainer.train_step
    calls = []

    def interrupted(*args: object) -> object:
        calls.append(1)
        if len(calls) == 5:
            raise KeyboardInterrupt  # Ctrl-C during the fifth step
        return step(*args)  # type: ignore[arg-type]

    monkeypatch.setattr(trainer, "train_step", interrupted)
    with pytest.raises(KeyboardInterrupt):
        trainer.fit()
    resumed = Trainer(config, [folders[0]], [folders[1]], tmp_path / "r", device="cpu", progress=False)
    resumed.load_state()
    assert (resumed.epoch, resumed.step_in_epoch, resumed.global_step) == (0, 4, 4)
    for a, b in zip(_weights(trainer), _weights(resumed)):
        assert torch.equal(a, b)  # the four finished steps are kept
    resumed.fit(max_steps=7)
    assert resumed.global_step == 7


def test_damaged_training_states_are_named(folders: tuple[Path, Path], tmp_path: Path) -> None:
    trainer = Trainer(TINY, [folders[0]], [folders[1]], tmp_path / "r", device="cpu", progress=False)
    with pytest.raises(CheckpointError, match="state.pt: no training state to resume from"):
        trainer.load_state()
    state = tmp_path / "state.pt"
    state.write_bytes(b"half a file")
    with pytest.raises(CheckpointError, match="state.pt: unreadable training state"):
        trainer.load_state(state)
    torch.save({"format": "something else"}, state)
    with pytest.raises(CheckpointError, match="state.pt: not a nightday training state"):
        trainer.load_state(state)


def test_bad_training_data(folders: tuple[Path, Path], tmp_path: Path) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DatasetError, match="no images found"):
        Trainer(TINY, [empty], [folders[1]], tmp_path / "x", device="cpu")
    with pytest.raises(ConfigError, match=r"is inside the training folder .*night: its samples"):
        Trainer(TINY, [folders[0]], [folders[1]], folders[1] / "run", device="cpu")  # a resume would train on them
    assert not (folders[1] / "run").exists()
    night = tmp_path / "night"
    shutil.copytree(folders[1], night)
    (night / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    trainer = Trainer(TINY, [folders[0]], [night], tmp_path / "y", device="cpu", progress=False)
    assert len(trainer.skipped_images) == 1 and "corrupt.jpg" in trainer.skipped_images[0]
    trainer.fit(max_steps=1)
    record = json.loads((tmp_path / "y" / "log.jsonl").read_text().splitlines()[0])
    assert record["skipped_images"] == 1


def test_night_images_go_through_the_translators_pre_step(folders: tuple[Path, Path], tmp_path: Path) -> None:
    from PIL import Image

    from nightday.retrieve import clip_highlights, denoise
    from nightday.translate import NightCamera, RetrievalTargets

    day, night = folders
    config = dataclasses.replace(TINY, synthetic=NightCamera(denoise="gaussian", denoise_strength=1.5,
                                                             clip_highlights=200))
    # a corrupt file beside them is named and skipped, as without a pre-step
    mixed = tmp_path / "night"
    shutil.copytree(night, mixed)
    (mixed / "corrupt.jpg").write_bytes(b"\xff\xd8\xff\xe0 truncated")
    gp = sorted(mixed.glob("gp*.jpg"))
    targets = RetrievalTargets([str(gp[0])], [str(p) for p in sorted(day.glob("gp*.jpg"))], [[0]], [[3]])
    trainer = Trainer(config, [day], [mixed], tmp_path / "run", device="cpu", progress=False, retrieval=targets)
    copies = tmp_path / "run" / "denoised_night"
    assert [p.name for p in trainer.dataset.files[1]] == sorted(p.name for p in night.iterdir())
    assert all(p.parent == copies for p in trainer.dataset.files[1])
    assert trainer.retrieval is not None and trainer.retrieval.night == [str(copies / "gp0.jpg")]
    assert len(trainer.skipped_images) == 1 and "corrupt.jpg" in trainer.skipped_images[0]
    expected = clip_highlights(denoise(np.asarray(Image.open(gp[1]).convert("RGB")), "gaussian", 1.5), 200)
    copy = np.asarray(Image.open(copies / "gp1.jpg").convert("RGB")).astype(int)
    assert copy.max() <= 200 + 8 and np.abs(copy - expected.astype(int)).mean() < 3  # the copy is a JPEG
    translator = trainer.translator()
    assert (translator.denoise, translator.denoise_strength, translator.clip_highlights) == ("gaussian", 1.5, 200)
    assert translator.generator is not trainer.generator and trainer.generator.training
    # pre_step=False: the caller's images, as given
    raw = Trainer(config, [day], [night], tmp_path / "raw", device="cpu", progress=False, pre_step=False)
    assert [p.parent for p in raw.dataset.files[1]] == [night] * 5 and not (tmp_path / "raw").exists()


def test_amp_bf16_on_cpu_runs(folders: tuple[Path, Path], tmp_path: Path) -> None:
    config = dataclasses.replace(TINY, amp=True)
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "amp", device="cpu", progress=False)
    trainer.fit(max_steps=2)
    assert all(torch.isfinite(p).all() for p in trainer.generator.parameters())


def test_amp_with_the_descriptor_terms_runs(folders: tuple[Path, Path], tmp_path: Path) -> None:
    """Under bf16 autocast the dense SIFT terms (structure, the S view) ran into numpy's sqrt on bf16."""
    config = dataclasses.replace(TINY, amp=True, load_size=56, fine_size=48, lambda_structure=1.0,
                                 discriminator=dataclasses.replace(TINY.discriminator, views="L,S"))
    trainer = Trainer(config, [folders[0]], [folders[1]], tmp_path / "amp", device="cpu", progress=False)
    trainer.fit(max_steps=2)
    records = [json.loads(line) for line in (tmp_path / "amp" / "log.jsonl").read_text().splitlines()]
    assert all(np.isfinite(r["loss_structure"]) and r["loss_structure"] > 0 for r in records)
    assert all(torch.isfinite(p).all() for p in trainer.generator.parameters())


DIST_SCRIPT = r"""
import dataclasses, os, sys, torch
from nightday.translate import TRAIN_PRESETS, Trainer
day, night, out, batch = sys.argv[1], sys.argv[2], sys.argv[3], int(sys.argv[4])
config = dataclasses.replace(TRAIN_PRESETS["tiny"], pool_size=0, batch_size=batch)
trainer = Trainer(config, [day], [night], out, device="cpu", progress=False)
trainer.fit(max_steps=2)
rank = int(os.environ.get("RANK", "0"))
probe = torch.rand(1, 3, 32, 32, generator=torch.Generator().manual_seed(0)) * 2 - 1
with torch.no_grad():
    outputs = [trainer.generator(probe, 1, 0), trainer.generator(probe, 0, 1)]
weights = [p.detach() for p in trainer.generator.parameters()]
torch.save({"outputs": outputs, "weights": weights}, os.path.join(out, f"weights_rank{rank}.pt"))
trainer.close()
"""


def test_distributed_gloo_two_processes_equals_single_process(folders: tuple[Path, Path], tmp_path: Path) -> None:
    script = tmp_path / "dist_train.py"
    script.write_text(DIST_SCRIPT)
    env = {**os.environ, "OMP_NUM_THREADS": "1"}
    single = subprocess.run([sys.executable, str(script), str(folders[0]), str(folders[1]), str(tmp_path / "one"), "2"],
                            env=env, capture_output=True, text=True, timeout=300)
    assert single.returncode == 0, single.stderr
    dist = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2", "--master-port",
                           "29533", str(script), str(folders[0]), str(folders[1]), str(tmp_path / "two"), "1"],
                          env=env, capture_output=True, text=True, timeout=300)
    assert dist.returncode == 0, dist.stderr[-3000:]
    ref = torch.load(tmp_path / "one" / "weights_rank0.pt")
    rank0 = torch.load(tmp_path / "two" / "weights_rank0.pt")
    rank1 = torch.load(tmp_path / "two" / "weights_rank1.pt")
    for b, c in zip(rank0["weights"], rank1["weights"]):
        assert torch.equal(b, c)  # replicas stay identical
    # Same function as one process with the whole batch. (Weights are compared through
    # the outputs: conv biases followed by instance norm have a zero true gradient, and
    # Adam turns their float noise into +-lr steps that change nothing downstream.)
    for a, b in zip(ref["outputs"], rank0["outputs"]):
        torch.testing.assert_close(a, b, atol=1e-4, rtol=1e-4)
    assert not (tmp_path / "two" / "log.jsonl").read_text().count("\n") > 2  # rank 0 logs alone
