"""Generator shapes, gradients, checkpoints and the Translator on real images."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import torch

from nightday.errors import CheckpointError, ConfigError, DatasetError, ShapeError
from nightday.translate import (
    ComboGenerator,
    GeneratorConfig,
    Translator,
    load_generator,
    save_generator,
    to_tensor,
)

TINY = GeneratorConfig(ngf=4, n_blocks=3)


def test_shapes_and_block_split() -> None:
    g = ComboGenerator(TINY)
    assert len(g.encoders) == len(g.decoders) == 2
    assert TINY.encoder_blocks == 1 and TINY.decoder_blocks == 2
    z = g.encode(torch.zeros(2, 3, 32, 48), 1)
    assert z.shape == (2, 16, 8, 12)
    assert g.decode(z, 0).shape == (2, 3, 32, 48)
    with pytest.raises(ConfigError, match="domain 2 out of range"):
        g.encode(torch.zeros(1, 3, 8, 8), 2)


def test_modules_are_registered() -> None:
    g = ComboGenerator(TINY)
    names = {n.split(".")[0] for n, _ in g.named_parameters()}
    assert names == {"encoders", "decoders"}  # nn.ModuleLists, not plain lists
    assert g.to(torch.float64).encoders[1].model[1].weight.dtype == torch.float64


def test_gradcheck_tiny() -> None:
    g = ComboGenerator(GeneratorConfig(ngf=2, n_blocks=1)).double()
    x = torch.rand(1, 3, 8, 8, dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(lambda t: g(t, 1, 0).sum(), (x,), eps=1e-6, atol=1e-4)


def test_safetensors_round_trip(tmp_path: Path) -> None:
    g = ComboGenerator(TINY)
    path = save_generator(g, tmp_path / "g.safetensors", extra={"note": "test"})
    loaded = load_generator(path)
    for (k, a), (_, b) in zip(g.state_dict().items(), loaded.state_dict().items()):
        assert torch.equal(a, b), k
    with pytest.raises(CheckpointError, match="not a safetensors file"):
        (tmp_path / "bad.safetensors").write_bytes(b"xx")
        load_generator(tmp_path / "bad.safetensors")


def test_translator_any_size_and_inputs(tokyo_pair: Path) -> None:
    t = Translator(ComboGenerator(TINY), device="cpu")
    out = t.translate(tokyo_pair / "night_query.jpg")
    from PIL import Image

    w, h = Image.open(tokyo_pair / "night_query.jpg").size
    assert out.shape == (h, w, 3) and out.dtype == np.uint8
    odd = t.translate(np.zeros((37, 53, 3), np.uint8))
    assert odd.shape == (37, 53, 3)
    gray = t.translate(np.zeros((20, 20), np.uint8))  # non-RGB input is converted
    assert gray.shape == (20, 20, 3)
    # sides below the bottleneck's minimum (a thumbnail, a 1-pixel strip) are padded, not a torch error
    tiny = np.random.default_rng(0).integers(0, 255, (3, 3, 3), dtype=np.uint8)
    for config in (TINY, dataclasses.replace(TINY, n_downsampling=3)):
        small = Translator(ComboGenerator(config), device="cpu")
        for hw in ((1, 1), (3, 3), (2, 9)):
            assert small.translate(np.resize(tiny, (*hw, 3))).shape == (*hw, 3)
        assert [im.shape for im in small.translate_with_flip(tiny)] == [(3, 3, 3), (3, 3, 3)]
    with pytest.raises(ShapeError):
        t.translate_tensor(torch.zeros(3, 8, 8))


def test_translator_resize_batches_and_bf16() -> None:
    g = ComboGenerator(TINY)
    images = [np.random.default_rng(i).integers(0, 255, (40, 60, 3), dtype=np.uint8) for i in range(3)]
    t = Translator(g, device="cpu", batch_size=2)
    one_by_one = [t.translate(im) for im in images]
    batched = list(t.translate_many(images))
    for a, b in zip(one_by_one, batched):
        assert np.abs(a.astype(int) - b.astype(int)).max() <= 1
    resized = Translator(g, device="cpu", size=24).translate(images[0])
    assert resized.shape == (40, 60, 3)
    bf16 = Translator(g, device="cpu", precision="bf16").translate(images[0])
    assert np.abs(bf16.astype(int) - one_by_one[0].astype(int)).mean() < 8


def test_translate_directory_skips_finished(tmp_path: Path, gardens_point: Path) -> None:
    import shutil

    src = tmp_path / "in"
    src.mkdir()
    for name in ("Image000.jpg", "Image001.jpg"):
        shutil.copy(gardens_point / "night_right" / name, src / name)
    (src / "broken.jpg").write_bytes(b"nope")
    t = Translator(ComboGenerator(TINY), device="cpu")
    written = t.translate_directory(src, tmp_path / "out", progress=False)
    assert [p.name for p in written] == ["Image000.png", "Image001.png"]
    stamp = written[0].stat().st_mtime_ns
    again = t.translate_directory(src, tmp_path / "out", progress=False)
    assert again == written and written[0].stat().st_mtime_ns == stamp
    shutil.copy(gardens_point / "night_right" / "Image002.jpg", src / "Image001.png")
    with pytest.raises(DatasetError, match=r"Image001.jpg and .*Image001.png would both be translated to"):
        t.translate_directory(src, tmp_path / "out2", progress=False)  # one would overwrite the other
    assert not (tmp_path / "out2").exists()
    (src / "Image001.png").unlink()
    with pytest.raises(DatasetError, match="the output folder is the input folder"):
        t.translate_directory(src, src, progress=False)
    inside = t.translate_directory(src, src / "day", progress=False)
    again = t.translate_directory(src, src / "day", progress=False)  # its own outputs are not inputs
    assert [p.name for p in again] == [p.name for p in inside] == ["Image000.png", "Image001.png"]
    assert not (src / "day" / "day").exists()


def test_translate_directory_refuses_to_resume_another_translators_folder(
        tmp_path: Path, gardens_point: Path, caplog: pytest.LogCaptureFixture, monkeypatch: pytest.MonkeyPatch) -> None:
    import shutil

    src = tmp_path / "in"
    src.mkdir()
    shutil.copy(gardens_point / "night_right" / "Image000.jpg", src / "a.jpg")
    first = Translator(ComboGenerator(TINY), device="cpu")
    [out] = first.translate_directory(src, tmp_path / "out", progress=False)
    before = out.read_bytes()
    # the same generator behind a pre-step translates otherwise: its "finished" files are not its own
    denoised = Translator(first.generator, device="cpu", denoise="nlm")
    with pytest.raises(DatasetError, match=r"out holds 1 translations by another translator \(ngf 4, 3 blocks, "
                                           r"pre-step none.*this one: ngf 4, 3 blocks, pre-step nlm"):
        denoised.translate_directory(src, tmp_path / "out", progress=False)
    assert out.read_bytes() == before
    assert first.translate_directory(src, tmp_path / "out", progress=False) == [out]  # its own: resumed
    denoised.translate_directory(src, tmp_path / "out", overwrite=True, progress=False)
    assert out.read_bytes() != before
    assert denoised.translate_directory(src, tmp_path / "out", progress=False) == [out]  # now the folder's
    # an overwrite stopped half-way leaves both translators' files: resuming it without --overwrite is refused
    shutil.copy(gardens_point / "night_right" / "Image001.jpg", src / "b.jpg")
    first.translate_directory(src, tmp_path / "out", overwrite=True, progress=False)
    real = Translator.translate

    def stop_at_b(self: Translator, image: object) -> np.ndarray:
        if str(image).endswith("b.jpg"):
            raise KeyboardInterrupt
        return real(self, image)  # type: ignore[arg-type]

    monkeypatch.setattr(Translator, "translate", stop_at_b)
    with pytest.raises(KeyboardInterrupt):
        denoised.translate_directory(src, tmp_path / "out", overwrite=True, progress=False)
    monkeypatch.undo()
    with pytest.raises(DatasetError, match="an overwriting run into this folder stopped before the end"):
        denoised.translate_directory(src, tmp_path / "out", progress=False)
    denoised.translate_directory(src, tmp_path / "out", overwrite=True, progress=False)
    assert len(denoised.translate_directory(src, tmp_path / "out", progress=False)) == 2  # finished: resumable
    (src / "b.jpg").unlink()
    # a folder written before the record existed: kept, with a warning
    (tmp_path / "out" / ".nightday-translate.json").unlink()
    with caplog.at_level("WARNING", logger="nightday.translate._inference"):
        assert first.translate_directory(src, tmp_path / "out", progress=False) == [out]
    assert "holds 1 translations that no record ties to a translator" in caplog.text


def test_unknown_device_and_precision() -> None:
    with pytest.raises(ConfigError):
        Translator(ComboGenerator(TINY), device="cpu", precision="int8")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="unknown device"):
        Translator(ComboGenerator(TINY), device="tpu9")


def test_resize_upsampling_option(tmp_path: Path) -> None:
    config = GeneratorConfig(ngf=4, n_blocks=2, upsample="resize")
    g = ComboGenerator(config)
    assert g(torch.zeros(1, 3, 20, 28), 1, 0).shape == (1, 3, 20, 28)
    assert not any(isinstance(m, torch.nn.ConvTranspose2d) for m in g.modules())
    assert load_generator(save_generator(g, tmp_path / "r.safetensors")).config == config
    with pytest.raises(ConfigError, match="upsample"):
        GeneratorConfig(upsample="bilinear-ish")


def test_residual_generator_starts_as_the_identity_and_learns(tmp_path: Path, tokyo_pair: Path) -> None:
    from nightday.translate import GENERATOR_PRESETS, to_tensor

    config = dataclasses.replace(GENERATOR_PRESETS["residual-small"], ngf=4, n_blocks=2)
    g = ComboGenerator(config)
    night = next(p for p in sorted(tokyo_pair.iterdir()) if p.suffix.lower() in (".jpg", ".png"))
    x = torch.nn.functional.interpolate(to_tensor(Translator(g, device="cpu").prepare(night)), size=(64, 96))
    assert torch.equal(g(x), x)  # a new residual generator changes nothing
    z = g.encode(x, 1)
    with pytest.raises(ConfigError, match="residual"):
        g.decode(z, 0)
    loss = (g(x) - x.flip(-1)).abs().mean()
    loss.backward()
    assert g.decoders[0].model[-2].weight.grad.abs().sum() > 0  # the zeroed last conv is what learns first
    assert load_generator(save_generator(g, tmp_path / "res.safetensors")).config == config
    assert not GeneratorConfig().residual  # the original architecture (and its checkpoints) unchanged


def test_more_downsampling_encodes_at_a_coarser_scale_and_pads_to_its_multiple(tmp_path: Path, tokyo_pair: Path) -> None:
    config = GeneratorConfig(ngf=4, n_blocks=2, upsample="resize", residual=True, n_downsampling=3)
    g = ComboGenerator(config)
    assert config.multiple == 8 and GeneratorConfig().multiple == 4
    assert g.encode(torch.zeros(1, 3, 32, 48), 1).shape == (1, 32, 4, 6)  # 2^3 ngf channels at 1/8
    torch.nn.init.normal_(g.decoders[0].model[-2].weight, std=0.1)  # off the identity
    night = next(p for p in sorted(tokyo_pair.iterdir()) if p.suffix.lower() in (".jpg", ".png"))
    t = Translator(g, device="cpu", size=60)  # 60 is not a multiple of 8: padded and cropped back
    image = t.translate(night)
    assert image.shape == t.prepare(night).shape and not np.array_equal(image, t.prepare(night))
    assert load_generator(save_generator(g, tmp_path / "d3.safetensors")).config == config
    with pytest.raises(ConfigError, match="n_downsampling"):
        GeneratorConfig(n_downsampling=0)
    from nightday.translate import TrainConfig

    with pytest.raises(ConfigError, match="multiple of 8"):
        TrainConfig(generator=config, load_size=128, fine_size=100)


def test_dropout_acts_in_training_only_and_keeps_the_original_layout_when_off(tmp_path: Path,
                                                                              tokyo_pair: Path) -> None:
    config = GeneratorConfig(ngf=4, n_blocks=2, dropout=0.5)
    torch.manual_seed(0)
    g = ComboGenerator(config)
    torch.manual_seed(0)
    plain = ComboGenerator(dataclasses.replace(config, dropout=0.0))
    # no parameters of its own: the same seed gives the same weights, under shifted names
    assert [p.shape for p in g.parameters()] == [p.shape for p in plain.parameters()]
    assert all(torch.equal(a, b) for a, b in zip(g.parameters(), plain.parameters()))
    assert "encoders.0.model.10.conv_block.6.weight" in g.state_dict()
    assert "encoders.0.model.10.conv_block.5.weight" in plain.state_dict()
    night = next(p for p in sorted(tokyo_pair.iterdir()) if p.suffix.lower() in (".jpg", ".png"))
    x = torch.nn.functional.interpolate(to_tensor(Translator(plain, device="cpu").prepare(night)), size=(32, 48))
    g.train()
    assert not torch.equal(g(x), g(x))  # a fresh mask every call
    g.eval()
    torch.testing.assert_close(g(x), plain.eval()(x))  # off at inference: the same network
    loaded = load_generator(save_generator(g, tmp_path / "drop.safetensors"))
    assert loaded.config == config and torch.equal(Translator(loaded, device="cpu").generator(x), g(x))
    with pytest.raises(ConfigError, match="dropout"):
        GeneratorConfig(dropout=1.0)


def test_original_folder_with_dropout_blocks_loads_without_a_config(tmp_path: Path) -> None:
    from nightday.translate import infer_generator_config, load_original_generator

    torch.manual_seed(0)
    g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2, dropout=0.5)).eval()
    for i, net in enumerate([*g.encoders, *g.decoders]):  # the original code's file order
        torch.save(net.state_dict(), tmp_path / f"150_net_G{i}.pth")
    assert infer_generator_config(g.encoders[0].state_dict(), g.decoders[0].state_dict())["dropout"] == 0.5
    loaded = load_original_generator(tmp_path, 150).eval()
    assert loaded.config.dropout == 0.5
    x = torch.rand(1, 3, 32, 48)
    torch.testing.assert_close(loaded(x), g(x))
    # a config that leaves the dropout out gets a hint naming it
    with pytest.raises(CheckpointError, match=r"dropout=0\.5"):
        load_original_generator(tmp_path, 150, GeneratorConfig(ngf=4, n_blocks=2))
