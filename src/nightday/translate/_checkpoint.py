"""Checkpoints: the original ToDayGAN/ComboGAN file layout, and nightday's safetensors + JSON."""

from __future__ import annotations

import json
import logging
import os
import re
from pathlib import Path
from typing import Any

import torch

from nightday._nn import load_state_into, torch_load
from nightday.errors import CheckpointError
from nightday.translate._generator import ComboGenerator, GeneratorConfig

__all__ = [
    "load_original_generator",
    "infer_generator_config",
    "save_generator",
    "load_generator",
    "convert_original",
    "FORMAT",
]

logger = logging.getLogger(__name__)

FORMAT = "nightday.ComboGenerator/1"
#: The dropout probability of the original code's ``--use_dropout`` residual blocks.
ORIGINAL_DROPOUT = 0.5


def infer_generator_config(encoder: dict[str, torch.Tensor], decoder: dict[str, torch.Tensor]) -> dict[str, Any]:
    """Guess ``ngf`` and the block count from an original encoder and decoder state_dict.

    Residual blocks trained with the original code's ``--use_dropout`` hold a dropout layer
    (probability 0.5 there) before their second convolution, which moves it to
    ``conv_block.6``; for such files the result also has ``dropout: 0.5``, so that
    ``GeneratorConfig(**result)`` builds a generator they load into.

    Example:
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=3))
        >>> infer_generator_config(g.encoders[0].state_dict(), g.decoders[0].state_dict())
        {'ngf': 4, 'n_blocks': 3}
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2, dropout=0.5))
        >>> infer_generator_config(g.encoders[0].state_dict(), g.decoders[0].state_dict())
        {'ngf': 4, 'n_blocks': 2, 'dropout': 0.5}
    """
    first = encoder.get("model.1.weight", next(iter(encoder.values())))
    ngf = int(first.shape[0])
    block = re.compile(r"^model\.(\d+)\.conv_block\.1\.weight$")
    n_enc = sum(1 for k in encoder if block.match(k))
    n_dec = sum(1 for k in decoder if block.match(k))
    inferred: dict[str, Any] = {"ngf": ngf, "n_blocks": n_enc + n_dec}
    with_dropout = re.compile(r"^model\.(\d+)\.conv_block\.6\.weight$")
    if any(with_dropout.match(k) for k in (*encoder, *decoder)):
        inferred["dropout"] = ORIGINAL_DROPOUT
    return inferred


def original_epochs(directory: str | os.PathLike[str]) -> list[str]:
    """The epoch prefixes of original ``{epoch}_net_G0.pth`` files in a folder, oldest first.

    Numeric epochs sort by value and come before named ones such as ``latest``.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> for e in ("latest", "150", "20"):
        ...     _ = (d / f"{e}_net_G0.pth").write_bytes(b"")
        >>> original_epochs(d)
        ['20', '150', 'latest']
    """
    found = {p.name.split("_net_")[0] for p in Path(directory).glob("*_net_G0.pth")}
    return sorted(found, key=lambda e: (not e.isdigit(), int(e) if e.isdigit() else 0, e))


def load_original_generator(directory: str | os.PathLike[str], epoch: int | str = 150,
                            config: GeneratorConfig | None = None) -> ComboGenerator:
    """Load ``{epoch}_net_G{i}.pth`` files written by the original ToDayGAN code.

    Files ``G0 .. G{n-1}`` are the encoders of domains ``0 .. n-1``, ``G{n} ..
    G{2n-1}`` the decoders. With ``config=None`` the architecture is inferred
    from the files.

    Raises:
        CheckpointError: a file is missing or unreadable, or its tensors do not fit
            the configuration; the message names the file, the expected and found
            shapes, and the likely ``ngf`` / ``n_blocks``.

    Example:
        >>> import tempfile, pathlib, torch
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> nets = list(g.encoders) + list(g.decoders)  # the original file order
        >>> for i, net in enumerate(nets):
        ...     torch.save(net.state_dict(), d / f"150_net_G{i}.pth")
        >>> config = load_original_generator(d, 150).config
        >>> config.ngf, config.n_blocks, config.upsample
        (4, 2, 'transpose')
    """
    directory = Path(directory)
    if not directory.is_dir():
        raise CheckpointError(f"{directory}: checkpoint directory not found")
    files = sorted(directory.glob(f"{epoch}_net_G*.pth"))
    if not files:
        available = original_epochs(directory)
        raise CheckpointError(
            f"{directory}: no files {epoch}_net_G*.pth"
            + (f"; epochs present: {', '.join(available)}" if available else "; is this a ToDayGAN checkpoint folder?")
        )
    present = {int(m.group(1)) for p in files if (m := re.fullmatch(rf"{re.escape(str(epoch))}_net_G(\d+)\.pth", p.name))}
    n_domains = config.n_domains if config is not None else max(1, (max(present) + 2) // 2)
    paths = [directory / f"{epoch}_net_G{i}.pth" for i in range(2 * n_domains)]
    missing = [p.name for i, p in enumerate(paths) if i not in present]
    if missing:
        raise CheckpointError(
            f"{directory}: missing {', '.join(missing)}; an original checkpoint of {n_domains} domain(s) holds the "
            f"encoders {epoch}_net_G0..G{n_domains - 1} and the decoders G{n_domains}..G{2 * n_domains - 1}"
        )
    states = [torch_load(p) for p in paths]
    inferred = infer_generator_config(states[0], states[n_domains])
    arguments = ", ".join(f"{k}={v}" for k, v in inferred.items())
    hint = f"The files look like {arguments}: pass GeneratorConfig({arguments})"
    if config is None:
        config = GeneratorConfig(**inferred, n_domains=n_domains)
    generator = ComboGenerator(config)
    for i in range(n_domains):
        load_state_into(generator.encoders[i], states[i], paths[i], hint)
        load_state_into(generator.decoders[i], states[n_domains + i], paths[n_domains + i], hint)
    logger.info("loaded original ToDayGAN generator %s epoch %s (%s)", directory, epoch, config)
    return generator


def save_generator(generator: ComboGenerator, path: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> Path:
    """Save a generator as one safetensors file; the config and ``extra`` go in its JSON metadata.

    Example:
        >>> import tempfile, pathlib
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
        >>> p = save_generator(g, pathlib.Path(tempfile.mkdtemp()) / "g.safetensors")
        >>> load_generator(p).config == g.config
        True
    """
    from safetensors.torch import save

    from nightday.io import atomic_write

    path = Path(path)
    meta = {"format": FORMAT, "config": json.loads(generator.config.to_json()), "extra": extra or {}}
    tensors = {k: v.detach().cpu().contiguous() for k, v in generator.state_dict().items()}
    with atomic_write(path) as handle:
        handle.write(save(tensors, metadata={"nightday": json.dumps(meta)}))
    return path


def read_metadata(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The JSON metadata of a nightday safetensors checkpoint."""
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        from nightday.translate._pretrained import PRETRAINED

        shipped = f"; for the shipped translator use Translator.pretrained({str(path)!r})" if str(path) in PRETRAINED else ""
        raise CheckpointError(f"{path}: checkpoint file not found{shipped}")
    try:
        with safe_open(str(path), framework="pt") as handle:
            raw = (handle.metadata() or {}).get("nightday")
    except Exception as exc:
        original = ("; an original ToDayGAN file (.pth) loads with its folder: Translator.from_todaygan(folder, epoch) "
                    "or Translator.from_checkpoint(folder)") if path.suffix == ".pth" else ""
        raise CheckpointError(f"{path}: not a safetensors file ({exc}){original}") from exc
    if raw is None:
        raise CheckpointError(f"{path}: safetensors file without nightday metadata")
    try:
        meta = json.loads(raw)
    except ValueError as exc:
        raise CheckpointError(f"{path}: its nightday metadata is not valid JSON ({exc})") from exc
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = meta.get("format") if isinstance(meta, dict) else type(meta).__name__
        raise CheckpointError(f"{path}: unsupported checkpoint format {found!r}, expected {FORMAT}")
    if not isinstance(meta.get("config"), dict):
        raise CheckpointError(f"{path}: the metadata has no generator config; save it with save_generator")
    return meta


def load_generator(path: str | os.PathLike[str]) -> ComboGenerator:
    """Load a generator saved by :func:`save_generator` (no pickle involved).

    Example:
        >>> import tempfile, pathlib
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
        >>> p = save_generator(g, pathlib.Path(tempfile.mkdtemp()) / "g.safetensors")
        >>> load_generator(p).config.ngf
        4
    """
    from safetensors.torch import load_file

    path = Path(path)
    meta = read_metadata(path)
    config = GeneratorConfig.from_dict(meta["config"])
    generator = ComboGenerator(config)
    load_state_into(generator, load_file(str(path)), path, f"The file's own config is {config}.")
    return generator


def convert_original(directory: str | os.PathLike[str], out: str | os.PathLike[str], epoch: int | str = 150,
                     config: GeneratorConfig | None = None) -> Path:
    """Convert an original ToDayGAN checkpoint folder into one nightday safetensors file.

    Example:
        >>> import tempfile, pathlib, torch
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> for i, net in enumerate(list(g.encoders) + list(g.decoders)):
        ...     torch.save(net.state_dict(), d / f"150_net_G{i}.pth")
        >>> convert_original(d, d / "converted.safetensors").name
        'converted.safetensors'
    """
    generator = load_original_generator(directory, epoch, config)
    return save_generator(generator, out, extra={"converted_from": str(directory), "epoch": str(epoch)})
