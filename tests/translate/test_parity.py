"""Exact parity with the original ToDayGAN code's fixture (generator, discriminator, losses)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from nightday.discriminators import multiview_loss
from nightday.errors import CheckpointError
from nightday.translate import (
    GeneratorConfig,
    Translator,
    convert_original,
    load_generator,
    load_original_discriminator,
)

VIEWS = ("rgb", "gray", "grad")


def assert_matches(ours: np.ndarray, reference: np.ndarray, name: str = "") -> None:
    """Equal to float32 precision: within 1e-5 of the reference tensor's largest magnitude (at least 1).

    A float32 sum is exact to about 1e-7 of its terms' size, not of its result's, and the
    original outputs are float32 too: the encoder's features reach 12.8, and on another CPU
    (other kernels, other summation orders) an element of 8.9 comes out 1.7e-5 away, where the
    same network in float64 is 1.1e-5 away from the fixture. A fixed 1e-5 would test the CPU.
    """
    np.testing.assert_allclose(ours, reference, rtol=0, atol=1e-5 * max(1.0, float(np.abs(reference).max())),
                               err_msg=name)


@pytest.fixture(scope="module")
def expected(todaygan_fixture: Path) -> dict[str, np.ndarray]:
    with np.load(todaygan_fixture / "expected.npz") as data:
        return {k: data[k] for k in data.files}


def test_generator_reproduces_original_outputs(todaygan_fixture: Path, expected: dict[str, np.ndarray]) -> None:
    translator = Translator.from_todaygan(todaygan_fixture, epoch=150, device="cpu", ngf=8, n_blocks=9)
    g = translator.generator
    night = torch.from_numpy(expected["night"])
    with torch.no_grad():
        encoded = g.encode(night, 1)
        fake_day = g.decode(encoded, 0)
        rec_night = g(fake_day, src=0, dst=1)
        flipped = g(torch.flip(night, dims=[3]), src=1, dst=0)
    for name, ours in [("encoded_night", encoded), ("fake_day", fake_day), ("rec_night", rec_night),
                       ("fake_day_from_flipped_night", flipped)]:
        assert_matches(ours.numpy(), expected[name], name)
    # The public Translator path (padding, inference mode) gives the same image.
    out = translator.translate_tensor(night)
    assert_matches(out.numpy(), expected["fake_day"])


def test_dual_evaluation_flip(todaygan_fixture: Path, expected: dict[str, np.ndarray]) -> None:
    from nightday.translate import to_image

    translator = Translator.from_todaygan(todaygan_fixture, device="cpu")
    night_rgb = to_image(torch.from_numpy(expected["night"]))
    day, day_of_flipped = translator.translate_with_flip(night_rgb)
    ref = to_image(torch.from_numpy(expected["fake_day_from_flipped_night"]))
    # uint8 input quantisation only: the fixture input is float, ours round-trips via uint8.
    assert np.abs(day_of_flipped.astype(int) - ref.astype(int)).mean() < 1.0


def test_discriminator_and_losses_reproduce_original(todaygan_fixture: Path, expected: dict[str, np.ndarray]) -> None:
    d = load_original_discriminator(todaygan_fixture / "150_net_D0.pth").eval()
    with torch.no_grad():
        real = d(torch.from_numpy(expected["day"]))
        fake = d(torch.from_numpy(expected["fake_day"]))
    for kind, preds in (("real", real), ("fake", fake)):
        for view, scales in zip(VIEWS, preds):
            assert len(scales) == (3 if view == "grad" else 4)
            for i, p in enumerate(scales):
                assert_matches(p.numpy(), expected[f"D0_{kind}_{view}_{i}"], f"{kind} {view} {i}")
    np.testing.assert_allclose(float(multiview_loss(real, fake, True)), float(expected["loss_D"]), atol=1e-5)
    np.testing.assert_allclose(float(multiview_loss(real, fake, False)), float(expected["loss_G"]), atol=1e-5)


def test_wrong_config_names_file_and_suggests(todaygan_fixture: Path) -> None:
    with pytest.raises(CheckpointError) as info:
        Translator.from_todaygan(todaygan_fixture, ngf=64, n_blocks=9)
    message = str(info.value)
    assert "150_net_G0.pth" in message and "(64, 3, 7, 7)" in message and "(8, 3, 7, 7)" in message
    assert "ngf=8, n_blocks=9" in message
    with pytest.raises(CheckpointError, match="n_blocks=9"):
        Translator.from_todaygan(todaygan_fixture, ngf=8, n_blocks=6)
    with pytest.raises(CheckpointError, match="epochs present: 150"):
        Translator.from_todaygan(todaygan_fixture, epoch=200)


def test_missing_and_corrupt_files(todaygan_fixture: Path, tmp_path: Path) -> None:
    import shutil

    for f in todaygan_fixture.glob("150_net_G*.pth"):
        shutil.copy(f, tmp_path / f.name)
    (tmp_path / "150_net_G3.pth").write_bytes(b"garbage")
    with pytest.raises(CheckpointError, match="150_net_G3.pth: not a readable PyTorch state_dict"):
        Translator.from_todaygan(tmp_path)
    (tmp_path / "150_net_G3.pth").unlink()
    with pytest.raises(CheckpointError, match="missing 150_net_G3.pth"):
        Translator.from_todaygan(tmp_path, ngf=8, n_blocks=9)
    with pytest.raises(CheckpointError, match="missing 150_net_G3.pth"):  # inferring the layout names it too
        Translator.from_todaygan(tmp_path)
    for name in ("150_net_G1.pth", "150_net_G2.pth"):
        (tmp_path / name).unlink()
    with pytest.raises(CheckpointError, match="missing 150_net_G1.pth"):  # only G0 left
        Translator.from_todaygan(tmp_path)
    with pytest.raises(CheckpointError, match="directory not found"):
        Translator.from_todaygan(tmp_path / "nope")


def test_conversion_round_trip(todaygan_fixture: Path, expected: dict[str, np.ndarray], tmp_path: Path) -> None:
    path = convert_original(todaygan_fixture, tmp_path / "todaygan.safetensors")
    g = load_generator(path)
    assert g.config == GeneratorConfig(ngf=8, n_blocks=9)
    with torch.no_grad():
        out = g(torch.from_numpy(expected["night"]), src=1, dst=0)
    assert_matches(out.numpy(), expected["fake_day"])
    assert Translator.from_checkpoint(todaygan_fixture, device="cpu").generator.config.ngf == 8
