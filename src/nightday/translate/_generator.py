"""The ComboGAN/ToDayGAN generator: one ResNet encoder and one decoder per domain."""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass
from typing import Any

import torch
from torch import nn

from nightday._nn import init_weights, strict_from_dict
from nightday.errors import ConfigError

__all__ = ["GeneratorConfig", "ResnetBlock", "ResnetEncoder", "ResnetDecoder", "ComboGenerator", "GENERATOR_PRESETS"]

DAY, NIGHT = 0, 1


@dataclass(frozen=True)
class GeneratorConfig:
    """Architecture of :class:`ComboGenerator`.

    Args:
        ngf: channels after the first convolution (64 in the paper).
        n_blocks: residual blocks in total; the encoder gets ``n_blocks // 2``, the
            decoder the rest (9 -> 4 + 5, as the original code).
        n_domains: number of domains (2: day = 0, night = 1, as the RobotCar model).
        in_channels: image channels.
        upsample: ``"transpose"`` (the original's 4x4 stride-2 transposed convolutions,
            required to load original checkpoints) or ``"resize"`` (nearest 2x upsampling
            then a 3x3 convolution, which avoids the checkerboard artefacts of transposed
            convolutions; Odena et al., Distill 2016).
        residual: add the input to the decoder's output (``clamp(x + decoder(z), -1, 1)``)
            and zero the decoder's last convolution, so a new generator is exactly the
            identity and training learns a correction (for retrieval-aware fine-tuning,
            where the night image is already closer to its day place than any GAN
            output at step 0). ``False`` is the original architecture.
        n_downsampling: stride-2 convolutions of each encoder (and 2x upsamplings of each
            decoder); 2 is the original.
        dropout: the probability of a dropout layer between the two convolutions of every
            residual block (CycleGAN's ``use_dropout`` at 0.5; 0: none, the original
            architecture, whose layer indices the checkpoints of the original code need).
            Active in training only; a regulariser for training on a few dozen places.

    Example:
        >>> GeneratorConfig().encoder_blocks, GeneratorConfig().decoder_blocks
        (4, 5)
    """

    ngf: int = 64
    n_blocks: int = 9
    n_domains: int = 2
    in_channels: int = 3
    upsample: str = "transpose"
    residual: bool = False
    n_downsampling: int = 2
    dropout: float = 0.0

    def __post_init__(self) -> None:
        if self.ngf < 1 or self.n_blocks < 0 or self.n_domains < 1 or self.in_channels < 1:
            raise ConfigError(f"invalid generator configuration {self!r}")
        if not 1 <= self.n_downsampling <= 5:
            raise ConfigError(f"n_downsampling must be in 1..5, got {self.n_downsampling}")
        if not 0 <= self.dropout < 1:
            raise ConfigError(f"dropout must be in [0, 1) (0: none), got {self.dropout}")
        if self.upsample not in ("transpose", "resize"):
            raise ConfigError(f"upsample must be 'transpose' or 'resize', got {self.upsample!r}")

    @property
    def multiple(self) -> int:
        """What input sides must be a multiple of (``2 ** n_downsampling``).

        Example:
            >>> GeneratorConfig().multiple, GeneratorConfig(n_downsampling=3).multiple
            (4, 8)
        """
        return 2 ** self.n_downsampling

    @property
    def encoder_blocks(self) -> int:
        """Residual blocks in each encoder.

        Example:
            >>> GeneratorConfig(n_blocks=6).encoder_blocks
            3
        """
        return self.n_blocks // 2

    @property
    def decoder_blocks(self) -> int:
        """Residual blocks in each decoder.

        Example:
            >>> GeneratorConfig(n_blocks=9).decoder_blocks
            5
        """
        return self.n_blocks - self.n_blocks // 2

    def to_json(self) -> str:
        """JSON of the fields (stored inside checkpoints).

        Example:
            >>> import json
            >>> GeneratorConfig.from_dict(json.loads(GeneratorConfig(ngf=8).to_json())) == GeneratorConfig(ngf=8)
            True
        """
        return json.dumps(dataclasses.asdict(self), sort_keys=True)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> GeneratorConfig:
        """Build from a dict, rejecting unknown keys with a clear error.

        Example:
            >>> GeneratorConfig.from_dict({"ngf": 8, "n_blocks": 2}).ngf
            8
            >>> GeneratorConfig.from_dict({"ngf": 8, "blocks": 2})  # doctest: +ELLIPSIS
            Traceback (most recent call last):
              ...
            nightday.errors.ConfigError: unknown GeneratorConfig fields ['blocks']; known: ['dropout', ...]
        """
        return strict_from_dict(cls, data)


#: Named architectures: the paper's RobotCar model and small ones for tests and the demo.
GENERATOR_PRESETS: dict[str, GeneratorConfig] = {
    "todaygan": GeneratorConfig(ngf=64, n_blocks=9),
    "small": GeneratorConfig(ngf=32, n_blocks=9),
    "tiny": GeneratorConfig(ngf=8, n_blocks=9),
    "residual-small": GeneratorConfig(ngf=16, n_blocks=6, upsample="resize", residual=True),
}


def _norm(channels: int) -> nn.Module:
    return nn.InstanceNorm2d(channels, affine=False)


class ResnetBlock(nn.Module):
    """Reflection pad, 3x3 conv, instance norm, PReLU, (dropout), pad, conv, norm, plus the input.

    Args:
        dim: channels in and out.
        dropout: probability of the dropout layer after the PReLU (0: no layer, the original's
            ``conv_block``; with one, the second convolution is ``conv_block.6``, as in CycleGAN).

    Example:
        >>> import torch
        >>> ResnetBlock(8)(torch.zeros(1, 8, 5, 5)).shape
        torch.Size([1, 8, 5, 5])
    """

    def __init__(self, dim: int, dropout: float = 0.0) -> None:
        super().__init__()
        # Layer indices match the original ``conv_block`` so state_dicts load unchanged.
        layers: list[nn.Module] = [nn.ReflectionPad2d(1), nn.Conv2d(dim, dim, 3), _norm(dim), nn.PReLU()]
        if dropout > 0:
            layers.append(nn.Dropout(dropout))
        layers += [nn.ReflectionPad2d(1), nn.Conv2d(dim, dim, 3), _norm(dim)]
        self.conv_block = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.conv_block(x)


class ResnetEncoder(nn.Module):
    """7x7 conv to ``ngf``, ``n_downsampling`` stride-2 3x3 convs (``2 ngf``, ``4 ngf``...), residual blocks.

    Shape:
        ``(N, C, H, W) -> (N, 2^d ngf, H / 2^d, W / 2^d)`` for ``d = n_downsampling`` (2: the
        original) and H, W multiples of ``2^d``.

    Example:
        >>> import torch
        >>> ResnetEncoder(3, ngf=4, n_blocks=1)(torch.zeros(1, 3, 16, 16)).shape
        torch.Size([1, 16, 4, 4])
    """

    def __init__(self, in_channels: int, ngf: int, n_blocks: int, n_downsampling: int = 2,
                 dropout: float = 0.0) -> None:
        super().__init__()
        layers: list[nn.Module] = [nn.ReflectionPad2d(3), nn.Conv2d(in_channels, ngf, 7), _norm(ngf), nn.PReLU()]
        for mult in (2 ** i for i in range(n_downsampling)):
            layers += [nn.Conv2d(ngf * mult, ngf * mult * 2, 3, stride=2, padding=1), _norm(ngf * mult * 2),
                       nn.PReLU()]
        layers += [ResnetBlock(ngf * 2 ** n_downsampling, dropout) for _ in range(n_blocks)]
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class ResnetDecoder(nn.Module):
    """Residual blocks, ``n_downsampling`` 2x upsamplings back to ``ngf``, 7x7 conv, tanh.

    Upsampling is the original's transposed 4x4 stride-2 convolution, or nearest 2x then a
    3x3 convolution (``upsample="resize"``).

    Example:
        >>> import torch
        >>> ResnetDecoder(3, ngf=4, n_blocks=1)(torch.zeros(1, 16, 4, 4)).shape
        torch.Size([1, 3, 16, 16])
    """

    def __init__(self, out_channels: int, ngf: int, n_blocks: int, upsample: str = "transpose",
                 n_downsampling: int = 2, dropout: float = 0.0) -> None:
        super().__init__()
        layers: list[nn.Module] = [ResnetBlock(ngf * 2 ** n_downsampling, dropout) for _ in range(n_blocks)]
        for mult in (2 ** i for i in range(n_downsampling, 0, -1)):
            if upsample == "transpose":
                layers += [nn.ConvTranspose2d(ngf * mult, ngf * mult // 2, 4, stride=2, padding=1)]
            else:
                layers += [nn.Upsample(scale_factor=2, mode="nearest"), nn.ReflectionPad2d(1),
                           nn.Conv2d(ngf * mult, ngf * mult // 2, 3)]
            layers += [_norm(ngf * mult // 2), nn.PReLU()]
        layers += [nn.ReflectionPad2d(3), nn.Conv2d(ngf, out_channels, 7), nn.Tanh()]
        self.model = nn.Sequential(*layers)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.model(x)


class ComboGenerator(nn.Module):
    """ComboGAN generator: ``decoders[dst](encoders[src](x))``.

    Inputs are RGB in [-1, 1], NCHW, with H and W multiples of ``config.multiple`` (4 by default; the
    :class:`~nightday.translate.Translator` pads any size).

    Args:
        config: the architecture (default: the paper's, ngf=64, 9 blocks, 2 domains).

    Example:
        >>> import torch
        >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
        >>> g(torch.zeros(1, 3, 16, 24), src=1, dst=0).shape
        torch.Size([1, 3, 16, 24])
    """

    def __init__(self, config: GeneratorConfig | None = None) -> None:
        super().__init__()
        self.config = config if config is not None else GeneratorConfig()
        c = self.config
        self.encoders = nn.ModuleList(
            ResnetEncoder(c.in_channels, c.ngf, c.encoder_blocks, c.n_downsampling, c.dropout)
            for _ in range(c.n_domains)
        )
        self.decoders = nn.ModuleList(
            ResnetDecoder(c.in_channels, c.ngf, c.decoder_blocks, c.upsample, c.n_downsampling, c.dropout)
            for _ in range(c.n_domains)
        )
        self.apply(init_weights)
        if c.residual:
            for decoder in self.decoders:
                assert isinstance(decoder, ResnetDecoder)
                last = decoder.model[-2]
                assert isinstance(last, nn.Conv2d) and last.bias is not None
                nn.init.zeros_(last.weight)
                nn.init.zeros_(last.bias)

    def _check_domain(self, domain: int) -> None:
        if not 0 <= domain < self.config.n_domains:
            raise ConfigError(f"domain {domain} out of range: this generator has {self.config.n_domains} domains")

    def encode(self, x: torch.Tensor, domain: int) -> torch.Tensor:
        """Encode images of ``domain`` into the shared latent space.

        Example:
            >>> import torch
            >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
            >>> g.encode(torch.zeros(1, 3, 16, 24), domain=1).shape  # ngf * 4 channels at a quarter size
            torch.Size([1, 16, 4, 6])
        """
        self._check_domain(domain)
        return self.encoders[domain](x)

    def decode(self, z: torch.Tensor, domain: int, skip: torch.Tensor | None = None) -> torch.Tensor:
        """Decode latents into images of ``domain``.

        Args:
            z: latents from :meth:`encode`.
            domain: the output domain.
            skip: the encoded image itself; required by a ``residual`` generator (whose
                output is ``clamp(skip + decoder(z))``), ignored otherwise.

        Raises:
            ConfigError: a residual generator called without ``skip``.

        Example:
            >>> import torch
            >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2, residual=True, upsample="resize"))
            >>> x = torch.zeros(1, 3, 16, 24)
            >>> torch.equal(g.decode(g.encode(x, 1), 0, skip=x), x)  # a new residual generator is the identity
            True
        """
        self._check_domain(domain)
        out = self.decoders[domain](z)
        if not self.config.residual:
            return out
        if skip is None:
            raise ConfigError("this generator is residual: decode(z, domain, skip=the encoded image)")
        return (skip + out).clamp(-1, 1)

    def forward(self, x: torch.Tensor, src: int = NIGHT, dst: int = DAY) -> torch.Tensor:
        """Translate ``x`` from domain ``src`` to domain ``dst`` (default night -> day).

        Example:
            >>> import torch
            >>> g = ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2))
            >>> g(torch.zeros(2, 3, 16, 16), src=0, dst=1).shape  # day -> night
            torch.Size([2, 3, 16, 16])
        """
        return self.decode(self.encode(x, src), dst, skip=x)

    def num_parameters(self) -> int:
        """Parameters of one encoder plus one decoder (what one translation uses).

        Example:
            >>> ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2)).num_parameters()
            14506
        """
        return sum(p.numel() for m in (self.encoders[0], self.decoders[0]) for p in m.parameters())
