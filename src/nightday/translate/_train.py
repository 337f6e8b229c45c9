"""Trainer: ToDayGAN training with exact resume, logs, samples, AMP and data parallelism."""

from __future__ import annotations

import contextlib
import copy
import dataclasses
import json
import logging
import math
import os
import random
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from nightday._checks import whole_number
from nightday._nn import autocast, strict_from_dict
from nightday._preprocess import check_denoise
from nightday._progress import progress_bar, show_progress
from nightday.discriminators import DiscriminatorConfig, MultiViewDiscriminator, lsgan_loss, multiview_loss
from nightday.errors import CheckpointError, ConfigError, DatasetError, OutputError
from nightday.io import atomic_write
from nightday.translate._checkpoint import save_generator
from nightday.translate._data import UnpairedImages, denoised_copies, scan_images
from nightday.translate._generator import DAY, GENERATOR_PRESETS, NIGHT, ComboGenerator, GeneratorConfig
from nightday.translate._inference import (
    Translator,
    _pad_to_multiple,
    resolve_device,
    saved_options,
    to_image,
    to_tensor,
)
from nightday.translate._losses import RetrievalTargets, softmax_retrieval_loss, triplet_retrieval_loss
from nightday.translate._synthetic import NightCamera

__all__ = ["TrainConfig", "Trainer", "ImagePool", "TRAIN_PRESETS"]

logger = logging.getLogger(__name__)

GanLoss = Literal["relativistic", "lsgan"]


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a ToDayGAN training run (saved inside every checkpoint).

    Args:
        generator, discriminator: the architectures.
        epochs: total epochs; the learning rates are constant until ``decay_start``
            (default ``epochs // 2``), then decay linearly to zero.
        batch_size: images per domain per step (per process when distributed).
        load_size, fine_size, flip: resize the shorter side, random crop, random flip.
        lr_g, lr_d, beta1: Adam settings (the issue's 2e-4 / 1e-4 / 0.5).
        lambda_cycle: weight of the SmoothL1 cycle loss (10).
        lambda_identity: weight of the identity loss (SmoothL1 between the 3x3/2
            average-pooled autoencoded image and input; original code's ``--lambda_identity``).
        lambda_forward: weight of the forward loss (the same SmoothL1 between the
            downsampled translation and its input; ``--lambda_forward``).
        lambda_gan: weight of the adversarial terms (1; 0 trains without discriminators,
            e.g. a retrieval-only fine-tuning).
        lambda_retrieval: weight of the retrieval term: a triplet loss on the DenseVLAD of
            the translated night image against its positive / hardest negative day images
            (needs ``Trainer(retrieval=RetrievalTargets(...))``).
        retrieval_margin: the triplet margin on squared distances of unit vectors.
        retrieval_loss: ``"triplet"`` (nearest positive vs hardest negative, with
            ``retrieval_margin``) or ``"softmax"`` (the contrastive form over every
            positive and negative at ``retrieval_temperature``, which moves the
            translation away from all wrong places at once, not only the closest).
        retrieval_temperature: temperature of the softmax form, on squared distances.
        retrieval_pull: added to the retrieval term, this weight times the mean squared
            distance of the translation's DenseVLAD to its positives' (0: off). The triplet
            and softmax forms only rank the positives ahead of the negatives; the pull also
            moves the translation onto the day images' descriptors themselves, so that it
            matches a database taken from another viewpoint, whose day images are close to
            those positives, not only the databases it was trained to rank.
        retrieval_jitter: before the retrieval term's DenseVLAD, shrink the translation by a
            random factor in ``[1 - jitter, 1]`` (antialiased bilinear) and drop up to 3
            rows and columns at its top-left (0: off). DenseVLAD samples a fixed 2-pixel
            grid, so a generator can lower the loss with pixel patterns aligned to that
            grid that match nothing in other images (an adversarial perturbation, not a
            translation); averaging the loss over shifts and scales removes that shortcut
            (expectation over transformations, Athalye et al., ICML 2018).
        retrieval_photometric: photometric augmentation of the retrieval term's night images
            (0: off). Before the generator, each night image (in [0, 1]) is raised to a gamma
            drawn log-uniformly from ``[exp(-s), exp(s)]`` and scaled by a gain from
            ``[exp(-s/2), exp(s/2)]`` (clipped), against the same positives and negatives. With
            a few dozen night places the term can be lowered by fitting each training image's
            exact tone; a family of tones per place leaves only the mapping that holds for all.
        retrieval_crop: consistent crops for the retrieval term (0: whole images). Each
            step cuts one window, each side a random fraction in ``[1 - crop, 1]`` of the
            image at a random place, out of the night image *and* out of every positive and
            negative day image (the same relative window), and compares their DenseVLADs.
            Every window is a new retrieval problem, so the term cannot be lowered by
            memorising a few whole-frame descriptors; the day vectors are then computed
            per step (no cache), which is why ``retrieval_negatives`` exists.
        retrieval_negatives: negatives per step, drawn at random from the night image's
            negatives (0: all of them); with ``retrieval_per_database``, that many from each
            database.
        retrieval_sides: the longer image side(s) at which the retrieval term sees the
            whole night image (one drawn per step); use the resolution(s) DenseVLAD will
            encode at (640 by default).
        retrieval_per_database: compute the retrieval term inside each reference database
            of the targets (``RetrievalTargets.databases``) and average, instead of over all
            day images at once. A localizer searches one database at a time; over a joint
            pool, the loss is already low when the translation sits next to the positives
            of the easiest database (e.g. the day images taken from the night camera's
            side of the path) and far from another database's positives.
        retrieval_queries: queries per step of each retrieval term, their losses averaged
            (1 by default). With one whole image a step, a run of a few hundred steps shows
            each training place to the term only a few times, while the crop terms see
            thousands of crops; more queries a step give the term that many more draws,
            at the cost of a slower step.
        lambda_vlad_identity: weight of an unpaired term: the DenseVLAD of a day crop
            passed through the night-to-day path should stay that crop's (squared L2).
        lambda_structure: weight of an unpaired structure term: the dense RootSIFT of each
            night crop's translation should stay its input's, descriptor by descriptor
            (squared L2 at every grid point and bin size; what DenseVLAD aggregates, before
            the vocabulary). It needs no day image and no position and leaves the
            translation free in what dense SIFT does not read (tone, colour, contrast
            within its normalisation), where the forward term anchors every pixel.
        lambda_self_denoise: weight of an unpaired, self-supervised denoising term on the
            night crops (Neighbor2Neighbor, Huang et al., CVPR 2021): two half-resolution
            images made of neighbouring pixels of each 2x2 cell share the scene but not the
            sensor noise, so the night-to-day path learns to map one onto the other, which
            only the noise-free image does. It needs no day image and no position, and it
            learns the night camera's own noise, where a classical denoiser assumes one.
        self_denoise_gamma: weight of Neighbor2Neighbor's regulariser (the same pair taken
            from the translation of the full crop, without gradient), which keeps the
            half-resolution training from over-smoothing.
        lambda_synthetic: weight of a paired, position-free denoising term: each day crop
            degraded by the synthetic night camera ``synthetic`` (gray, brightened,
            spatially correlated signal-dependent noise, JPEG; see :class:`NightCamera`)
            goes through the night-to-day path, whose output is pulled to the clean crop
            (L1). Pixel-aligned pairs in quantity, from day images alone.
        lambda_synthetic_vlad: weight of the same pairs' descriptor term: squared distance
            between the DenseVLADs of the restored and the clean crop (what retrieval
            reads of the restoration, rather than every pixel).
        lambda_synthetic_retrieval: weight of a retrieval term on synthetic night: a whole
            retrieval day image degraded by ``synthetic``, translated, and scored by the
            retrieval loss against the day images of the same place in the *other*
            databases (see :meth:`RetrievalTargets.day_queries`; e.g. synthetic night of a
            day_right frame retrieving day_left). It adds queries across the change of
            viewpoint that the real night images alone do not give in number.
        lambda_tone: weight of a paired low-frequency term for night images with a position
            (needs retrieval targets, as the retrieval term does): a whole training night image
            is translated and the gray tone of its translation, average-pooled to cells of
            ``tone_cell`` pixels, is pulled (L1) to that of the nearest of its positive day
            images (the one whose pooled tone is closest). At night lit ceilings and lamps are
            bright and open ground and sky dark, by day often the reverse; the GAN learns that
            unpaired, this term shows it from the pairs. Pooling makes it tolerant of the
            few-pixel misalignment between a night frame and the day frames of the same place.
        tone_cell: the pooling cell of ``lambda_tone`` in pixels of the translated image (16).
        vlad_soft_assignment: the sharpness ``alpha`` of a soft assignment that lends the
            DenseVLAD of every descriptor term (retrieval, VLAD identity, synthetic VLAD) a
            gradient through its hard assignment (straight-through: the vectors stay
            DenseVLAD's; 0: off, the argmin passes none; see
            :func:`~nightday.vlad.dense_vlad_torch`). Without it the generator can only move
            each descriptor within the cell of its centre; with it, also towards the centre
            the target's descriptors fall into. 100 gives RootSIFT descriptors a mean top
            weight of about 0.85 over the shipped vocabulary.
        synthetic: the synthetic night camera of the three terms above.
        weight_decay_g: decoupled weight decay of the generator (AdamW, Loshchilov & Hutter,
            ICLR 2019): every step multiplies its weights by ``1 - lr_g * weight_decay_g``
            (0: off, plain Adam as in the original code). On an identity-at-start residual
            generator it shrinks the learned residual towards the pre-step's image, a prior
            for fine-tuning on a few dozen places. The product ``lr_g * weight_decay_g`` is
            what matters: with ``lr_g=1e-4``, 10 shrinks the weights by about 0.1 % a step.
        ema_decay: keep an exponential moving average of the generator's weights,
            ``avg = decay * avg + (1 - decay) * weights`` after every generator step (0: off;
            e.g. 0.99 averages over about the last 100 steps). With it on, the generator
            files a run writes (``latest_generator.safetensors``, the epoch checkpoints)
            hold the averaged weights, ``Trainer.inference_generator`` returns them and
            ``state.pt`` keeps both for resuming. A trajectory average smooths the
            step-to-step noise of a few-hundred-step run (Polyak averaging; the averaged
            generator of progressive GANs and StyleGAN).
        init_generator: a generator checkpoint (``.safetensors``) to start from.
        pool_size: history of fakes shown to the discriminators (50; 0 disables).
        gan_loss: ``"relativistic"`` (ToDayGAN) or ``"lsgan"`` (CycleGAN baseline).
        seed: seeds weights, data order, augmentation and the pool.
        save_every: checkpoint every N epochs (and at the end).
        save_every_steps: also checkpoint every N steps (long epochs).
        sample_every: write a PNG sample grid every N steps (0: never).
        log_every: log line every N steps.
        amp: mixed precision (fp16 + grad scaling on CUDA, bf16 on CPU).
        workers: DataLoader worker processes.

    Example:
        >>> dataclasses.replace(TRAIN_PRESETS["todaygan"], epochs=10).decay_epoch
        5
    """

    generator: GeneratorConfig = field(default_factory=GeneratorConfig)
    discriminator: DiscriminatorConfig = field(default_factory=DiscriminatorConfig)
    epochs: int = 200
    decay_start: int | None = None
    batch_size: int = 1
    load_size: int = 286
    fine_size: int = 256
    flip: bool = True
    lr_g: float = 2e-4
    lr_d: float = 1e-4
    beta1: float = 0.5
    lambda_cycle: float = 10.0
    lambda_identity: float = 0.0
    lambda_forward: float = 0.0
    lambda_gan: float = 1.0
    lambda_retrieval: float = 0.0
    retrieval_margin: float = 0.1
    retrieval_loss: str = "triplet"
    retrieval_temperature: float = 0.05
    retrieval_pull: float = 0.0
    retrieval_jitter: float = 0.0
    retrieval_photometric: float = 0.0
    retrieval_crop: float = 0.0
    retrieval_negatives: int = 0
    retrieval_sides: tuple[int, ...] = (640,)
    retrieval_per_database: bool = False
    retrieval_queries: int = 1
    lambda_vlad_identity: float = 0.0
    lambda_structure: float = 0.0
    lambda_self_denoise: float = 0.0
    self_denoise_gamma: float = 1.0
    lambda_synthetic: float = 0.0
    lambda_synthetic_vlad: float = 0.0
    lambda_synthetic_retrieval: float = 0.0
    lambda_tone: float = 0.0
    tone_cell: int = 16
    vlad_soft_assignment: float = 0.0
    synthetic: NightCamera = field(default_factory=NightCamera)
    ema_decay: float = 0.0
    weight_decay_g: float = 0.0
    init_generator: str | None = None
    pool_size: int = 50
    gan_loss: GanLoss = "relativistic"
    seed: int = 0
    save_every: int = 5
    save_every_steps: int | None = None
    sample_every: int = 500
    log_every: int = 10
    amp: bool = False
    workers: int = 0

    def __post_init__(self) -> None:
        if self.epochs < 1 or self.batch_size < 1:
            raise ConfigError(f"epochs and batch_size must be >= 1, got epochs {self.epochs}, batch_size {self.batch_size}")
        if self.fine_size > self.load_size:
            raise ConfigError(f"fine_size {self.fine_size} must not exceed load_size {self.load_size}")
        if self.fine_size % self.generator.multiple:
            raise ConfigError(f"fine_size must be a multiple of {self.generator.multiple} (2 ** the generator's "
                              f"n_downsampling), got {self.fine_size}")
        if self.gan_loss not in ("relativistic", "lsgan"):
            raise ConfigError(f"gan_loss must be 'relativistic' or 'lsgan', got {self.gan_loss!r}")
        if self.generator.n_domains != 2:
            raise ConfigError(f"the Trainer trains two domains (day, night); got n_domains={self.generator.n_domains}")
        if self.retrieval_loss not in ("triplet", "softmax"):
            raise ConfigError(f"retrieval_loss must be 'triplet' or 'softmax', got {self.retrieval_loss!r}")
        if not 0 <= self.retrieval_jitter < 0.5:
            raise ConfigError(f"retrieval_jitter must be in [0, 0.5), got {self.retrieval_jitter}")
        if not 0 <= self.retrieval_photometric <= 1:
            raise ConfigError(f"retrieval_photometric must be in [0, 1], got {self.retrieval_photometric}")
        if not 0 <= self.retrieval_crop <= 0.5:
            raise ConfigError(f"retrieval_crop must be in [0, 0.5], got {self.retrieval_crop}")
        if self.retrieval_negatives < 0:
            raise ConfigError(f"retrieval_negatives must be >= 0 (0: all), got {self.retrieval_negatives}")
        if self.retrieval_queries < 1:
            raise ConfigError(f"retrieval_queries must be >= 1, got {self.retrieval_queries}")
        if self.retrieval_pull < 0:
            raise ConfigError(f"retrieval_pull must be >= 0, got {self.retrieval_pull}")
        if self.tone_cell < 1:
            raise ConfigError(f"tone_cell must be >= 1 pixel, got {self.tone_cell}")
        if self.vlad_soft_assignment < 0:
            raise ConfigError(f"vlad_soft_assignment must be >= 0 (0: off), got {self.vlad_soft_assignment}")
        if not 0 <= self.weight_decay_g * self.lr_g < 1:
            raise ConfigError(f"weight_decay_g must be >= 0 with lr_g * weight_decay_g < 1 (0: off), "
                              f"got {self.weight_decay_g} at lr_g {self.lr_g}")
        if not 0 <= self.ema_decay < 1:
            raise ConfigError(f"ema_decay must be in [0, 1) (0: off), got {self.ema_decay}")
        if self.retrieval_temperature <= 0:
            raise ConfigError(f"retrieval_temperature must be > 0, got {self.retrieval_temperature}")
        if not self.retrieval_sides or min(self.retrieval_sides) < 64:
            raise ConfigError(f"retrieval_sides must be image sides of at least 64 pixels, got {self.retrieval_sides}")
        whole_number(self.workers, "workers", minimum=0, meaning="DataLoader worker processes; 0: the main process")
        weights = {name: getattr(self, name) for name in (
            "lambda_gan", "lambda_cycle", "lambda_identity", "lambda_forward", "lambda_retrieval",
            "lambda_vlad_identity", "lambda_structure", "lambda_self_denoise", "lambda_synthetic",
            "lambda_synthetic_vlad", "lambda_synthetic_retrieval", "lambda_tone")}
        negative = [f"{name} {value}" for name, value in weights.items() if value < 0]
        if negative or max(weights.values()) == 0:
            raise ConfigError(f"loss weights must be >= 0 and at least one > 0, got {', '.join(negative)}" if negative
                              else "loss weights must be >= 0 and at least one > 0, got all 0: nothing to train")

    @property
    def decay_epoch(self) -> int:
        """First epoch whose learning rate is decayed.

        Example:
            >>> TRAIN_PRESETS["todaygan"].decay_epoch  # epochs // 2 ...
            100
            >>> TRAIN_PRESETS["gardens-point"].decay_epoch  # ... or decay_start
            15
        """
        return self.epochs // 2 if self.decay_start is None else self.decay_start

    def to_dict(self) -> dict[str, Any]:
        """Plain dict (JSON-serialisable).

        Example:
            >>> import json
            >>> settings = TRAIN_PRESETS["tiny"].to_dict()
            >>> settings["epochs"], settings["generator"]["ngf"], len(json.dumps(settings)) > 0
            (2, 4, True)
        """
        return dataclasses.asdict(self)

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> TrainConfig:
        """Inverse of :meth:`to_dict`.

        Example:
            >>> import json
            >>> preset = TRAIN_PRESETS["gardens-point"]
            >>> TrainConfig.from_dict(json.loads(json.dumps(preset.to_dict()))) == preset
            True
        """
        data = dict(data)
        if "retrieval_sides" in data:
            data["retrieval_sides"] = tuple(data["retrieval_sides"])
        gen = GeneratorConfig.from_dict(data.pop("generator"))
        disc = DiscriminatorConfig.from_dict(data.pop("discriminator"))
        if "synthetic" in data:  # absent from configs written before the synthetic terms
            data["synthetic"] = NightCamera.from_dict(data["synthetic"])
        return strict_from_dict(cls, {**data, "generator": gen, "discriminator": disc})


#: The weights of the terms that read retrieval targets (night images with positions): the
#: Trainer refuses them > 0 without ``retrieval=``.
TARGETED_WEIGHTS = ("lambda_retrieval", "lambda_synthetic_retrieval", "lambda_tone")

#: Named settings: the paper's (286/256 crops and its best 512/384), the CycleGAN
#: baseline of Table 1, and tiny ones for tests.
TRAIN_PRESETS: dict[str, TrainConfig] = {
    "todaygan": TrainConfig(),
    "todaygan-best": TrainConfig(load_size=512, fine_size=384),
    "cyclegan": TrainConfig(discriminator=DiscriminatorConfig(views="C", single_scale=True), gan_loss="lsgan",
                            lr_d=2e-4),
    # The shipped "gardens-point" translator's recipe (Translator.pretrained("gardens-point")):
    # a fresh identity-at-start residual generator behind non-local means, trained with the
    # softmax retrieval term, the synthetic-night anchors, a light GAN (views L,G) and the cycle.
    # Its file was chosen at step 360 on validation frames; with 100 day images and batch 4 an
    # epoch is 25 steps, so 15 epochs end at step 375. Needs Trainer(retrieval=...); the Trainer
    # passes the night images through the same pre-step (Trainer(pre_step=True), the default).
    "gardens-point": TrainConfig(
        generator=GENERATOR_PRESETS["residual-small"],
        discriminator=DiscriminatorConfig(views="L,G", ndf=16, n_layers=4),
        epochs=15, decay_start=15, batch_size=4, load_size=360, fine_size=128, lr_g=1e-4,
        lambda_cycle=1.0, lambda_forward=1.0, lambda_gan=0.1, lambda_retrieval=1.0, retrieval_loss="softmax",
        retrieval_temperature=0.05, retrieval_sides=(640, 480), lambda_synthetic=1.0, lambda_synthetic_vlad=1.0,
        synthetic=NightCamera(denoise="nlm"), sample_every=0, log_every=10, save_every=10),
    "tiny": TrainConfig(generator=GeneratorConfig(ngf=4, n_blocks=2), discriminator=DiscriminatorConfig(ndf=4,
                        n_layers=3), epochs=2, load_size=40, fine_size=32, pool_size=4, sample_every=0,
                        log_every=1, save_every=1),
}


class ImagePool:
    """History of generated images (Shrivastava et al.), with its own RNG for exact resume.

    Example:
        >>> import torch
        >>> pool = ImagePool(0)
        >>> x = torch.ones(2, 3, 4, 4)
        >>> pool.query(x) is x
        True
    """

    def __init__(self, size: int, seed: int = 0) -> None:
        self.size = size
        self.images: list[torch.Tensor] = []
        self.rng = random.Random(seed)

    def query(self, images: torch.Tensor) -> torch.Tensor:
        """Return a batch mixing the new images and, once full, stored ones (p = 0.5 each).

        Example:
            >>> import torch
            >>> pool = ImagePool(2, seed=0)
            >>> first = pool.query(torch.zeros(2, 3, 4, 4))  # the pool fills up first: the new images come back
            >>> len(pool.images), torch.equal(first, torch.zeros(2, 3, 4, 4))
            (2, True)
            >>> pool.query(torch.ones(4, 3, 4, 4)).shape  # then each image is swapped for a stored one with p = 0.5
            torch.Size([4, 3, 4, 4])
        """
        if self.size == 0:
            return images
        out = []
        for image in images.detach():
            image = image[None]
            if len(self.images) < self.size:
                self.images.append(image.clone())
                out.append(image)
            elif self.rng.random() > 0.5:
                j = self.rng.randrange(self.size)
                out.append(self.images[j].clone())
                self.images[j] = image.clone()
            else:
                out.append(image)
        return torch.cat(out)

    def state_dict(self) -> dict[str, Any]:
        """Stored images (on CPU) and RNG state.

        Example:
            >>> import torch
            >>> pool = ImagePool(4, seed=1)
            >>> _ = pool.query(torch.rand(3, 3, 4, 4))
            >>> len(pool.state_dict()["images"])
            3
        """
        return {"images": [i.cpu() for i in self.images], "rng": self.rng.getstate()}

    def load_state_dict(self, state: dict[str, Any], device: torch.device) -> None:
        """Restore :meth:`state_dict`.

        Example:
            >>> import torch
            >>> pool, copy = ImagePool(1, seed=1), ImagePool(1, seed=7)
            >>> _ = pool.query(torch.rand(1, 3, 4, 4))
            >>> copy.load_state_dict(pool.state_dict(), torch.device("cpu"))
            >>> batch = torch.rand(8, 3, 4, 4)
            >>> torch.equal(pool.query(batch), copy.query(batch))  # same stored images, same random choices
            True
        """
        self.images = [i.to(device) for i in state["images"]]
        version, internal, gauss = state["rng"]
        self.rng.setstate((version, tuple(internal), gauss))


@dataclass
class _Step:
    """What one training step's loss terms share: the batch and what the generator made of it."""

    a: torch.Tensor
    b: torch.Tensor
    enc: tuple[torch.Tensor, torch.Tensor] = ()  # type: ignore[assignment]
    fake_a: torch.Tensor = None  # type: ignore[assignment]
    fake_b: torch.Tensor = None  # type: ignore[assignment]
    rec_a: torch.Tensor | None = None
    rec_b: torch.Tensor | None = None
    pred_real_a: list[list[torch.Tensor]] = field(default_factory=list)
    pred_real_b: list[list[torch.Tensor]] = field(default_factory=list)
    synthetic: tuple[torch.Tensor, torch.Tensor] | None = None  # (restored, clean) of the degraded day crops


def _check_init_pre_step(init_generator: str, camera: NightCamera) -> None:
    """Warn when ``init_generator`` records a pre-step other than the run's: it learned on night
    images prepared one way and would now train (and be saved) behind another."""
    from nightday.translate._checkpoint import read_metadata
    from nightday.translate._inference import _options_of

    saved = _options_of(read_metadata(init_generator).get("extra", {}))
    if not saved:  # a bare generator file: nothing to compare
        return
    theirs = (saved.get("denoise", "none"), saved.get("denoise_strength"), saved.get("clip_highlights"))
    ours = (camera.denoise, camera.denoise_strength, camera.clip_highlights)

    def effective(pre: tuple[Any, ...]) -> tuple[Any, ...]:
        # a strength left at its default (None) and the default given explicitly are the same pre-step
        return pre[0], check_denoise(pre[0], pre[1]), pre[2]

    if effective(theirs) != effective(ours):
        logger.warning("init_generator %s was trained behind the pre-step denoise=%r, denoise_strength=%r, "
                       "clip_highlights=%r, but this run's is denoise=%r, denoise_strength=%r, clip_highlights=%r; "
                       "set TrainConfig.synthetic (NightCamera) to match unless the change is meant",
                       init_generator, *theirs, *ours)


#: For each pixel of a 2x2 cell (0 top-left, 1 top-right, 2 bottom-left, 3 bottom-right), its two
#: horizontal / vertical neighbours inside the cell.
_NEIGHBOURS = torch.tensor([[1, 2], [0, 3], [0, 3], [1, 2]])


def _neighbour_pair(x: torch.Tensor, seed: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Neighbor2Neighbor's sub-sampler: from every 2x2 cell, one random pixel and one of its neighbours.

    Returns two ``(N, C, H // 2, W // 2)`` images; the same ``seed`` picks the same pixels.
    """
    n, c, h, w = x.shape
    cells = x[..., : h // 2 * 2, : w // 2 * 2].reshape(n, c, h // 2, 2, w // 2, 2)
    cells = cells.permute(0, 1, 2, 4, 3, 5).reshape(n, c, h // 2, w // 2, 4)
    generator = torch.Generator().manual_seed(seed)
    first = torch.randint(0, 4, (n, 1, h // 2, w // 2, 1), generator=generator)
    second = _NEIGHBOURS[first, torch.randint(0, 2, first.shape, generator=generator)]
    first, second = first.to(x.device), second.to(x.device)
    return (cells.gather(-1, first.expand(n, c, -1, -1, 1))[..., 0],
            cells.gather(-1, second.expand(n, c, -1, -1, 1))[..., 0])


def _cut(x: torch.Tensor, window: tuple[float, float, float, float] | None) -> torch.Tensor:
    """The relative window ``(top, left, height, width)`` of ``(..., H, W)`` (all of it for None)."""
    if window is None:
        return x
    h, w = x.shape[-2:]
    top, left, height, width = window
    y0, x0 = int(top * h), int(left * w)
    return x[..., y0 : y0 + max(1, round(height * h)), x0 : x0 + max(1, round(width * w))]


def _downsample(x: torch.Tensor) -> torch.Tensor:
    return F.avg_pool2d(x, 3, stride=2)


class _Distributed:
    """torch.distributed context: rank, world size, and gradient averaging (as DDP does)."""

    def __init__(self, device: torch.device) -> None:
        import torch.distributed as dist

        self.dist = dist
        self.world = int(os.environ.get("WORLD_SIZE", "1"))
        self.enabled = self.world > 1
        self.owns_group = False
        if self.enabled and not dist.is_initialized():
            dist.init_process_group(backend="nccl" if device.type == "cuda" else "gloo")
            self.owns_group = True
        self.rank = dist.get_rank() if self.enabled else 0

    def average_gradients(self, params: Sequence[nn.Parameter]) -> None:
        if not self.enabled:
            return
        grads = [p.grad for p in params if p.grad is not None]
        if not grads:
            return
        flat = torch.cat([g.reshape(-1) for g in grads])
        self.dist.all_reduce(flat)
        flat /= self.world
        offset = 0
        for g in grads:
            n = g.numel()
            g.copy_(flat[offset : offset + n].view_as(g))
            offset += n

    def close(self) -> None:
        if self.owns_group:
            self.dist.destroy_process_group()


def _pre_stepped_night(camera: NightCamera, night: Sequence[str | os.PathLike[str]],
                       retrieval: RetrievalTargets | None, folder: Path,
                       ) -> tuple[Sequence[str | os.PathLike[str]], RetrievalTargets | None, list[str]]:
    """The night images (folders or files) and the retrieval targets' night images through
    ``camera``'s pre-step, as files in ``folder``; and the unreadable night files skipped."""
    if camera.denoise == "none" and camera.clip_highlights is None:
        return night, retrieval, []
    files, unreadable = scan_images(night, "night")
    sources = list(dict.fromkeys([str(f) for f in files] + (list(retrieval.night) if retrieval is not None else [])))
    copies = denoised_copies(sources, folder, camera.denoise, camera.denoise_strength, camera.clip_highlights)
    mapping = dict(zip(sources, map(str, copies)))
    if retrieval is not None:
        retrieval = dataclasses.replace(retrieval, night=[mapping[n] for n in retrieval.night])
    return [mapping[str(f)] for f in files], retrieval, unreadable


def _changed_settings(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> list[str]:
    """``key saved -> current`` for each setting (nested ones dotted) that differs between two
    ``TrainConfig.to_dict()``, for the warning of a resume with other settings.

    Example:
        >>> _changed_settings({"lr_g": 0.0002, "synthetic": {"denoise": "nlm"}},
        ...                   {"lr_g": 0.001, "synthetic": {"denoise": "nlm"}})
        ['lr_g 0.0002 -> 0.001']
    """
    changed = []
    for key in sorted(set(saved) | set(current)):
        old, new = saved.get(key), current.get(key)
        if isinstance(old, dict) and isinstance(new, dict):
            changed.extend(_changed_settings(old, new, f"{prefix}{key}."))
        elif old != new and not (isinstance(old, (list, tuple)) and isinstance(new, (list, tuple))
                                 and list(old) == list(new)):
            changed.append(f"{prefix}{key} {old!r} -> {new!r}")
    return changed


class Trainer:
    """Train a ToDayGAN (ComboGAN generator + multi-view discriminators) on unpaired folders.

    A run directory holds ``log.jsonl`` (one JSON object per logged step),
    ``samples/`` (PNG grids: real / translated / reconstructed for both domains),
    ``checkpoints/`` (``latest_generator.safetensors``, ``epoch_XXXX_generator.safetensors``,
    ``state.pt``: everything needed to resume exactly) and ``config.json``.
    It must not lie inside a training folder (a ``ConfigError`` says so), or a resumed run
    would read its samples and denoised copies as training images.

    Launch with ``torchrun --nproc-per-node N`` for data parallelism: each process
    takes its slice of every step's batch, gradients are averaged across processes
    before each optimiser step, and only rank 0 writes files.

    Args:
        config: the run's settings.
        day, night: folders of unpaired day (domain 0) and night (domain 1) images;
            several folders per domain are allowed (the paper's L/R rows).
        out_dir: the run directory.
        device: ``"auto"``, ``"cpu"``, ``"cuda"``...; under torchrun, ``cuda:LOCAL_RANK``.

        retrieval: night images with positive / negative day images, for the retrieval
            term (``lambda_retrieval > 0``); see :class:`RetrievalTargets`.
        pre_step: pass the night images, and the retrieval targets' night images, through
            the translator's classical pre-step (``config.synthetic``'s ``denoise`` and
            ``clip_highlights``) once, into ``out_dir/denoised_night`` (:func:`denoised_copies`;
            resumable), so that the generator trains on what it will translate. ``False``:
            they already went through it. Nothing is copied when the config has no pre-step.

    Example:
        >>> import tempfile, pathlib, numpy as np
        >>> from PIL import Image
        >>> root = pathlib.Path(tempfile.mkdtemp())
        >>> for domain in ("day", "night"):
        ...     (root / domain).mkdir()
        ...     for i in range(2):
        ...         pixels = np.random.default_rng(i).integers(0, 255, (48, 48, 3), dtype=np.uint8)
        ...         Image.fromarray(pixels).save(root / domain / f"{i}.png")
        >>> trainer = Trainer(TRAIN_PRESETS["tiny"], [root / "day"], [root / "night"], root / "run",
        ...                   device="cpu", progress=False)
        >>> trainer.fit(max_steps=2).relative_to(root).as_posix()  # fit: the path of the latest generator
        'run/checkpoints/latest_generator.safetensors'
        >>> trainer.global_step, (root / "run" / "log.jsonl").is_file()
        (2, True)
        >>> state = trainer.state_dict()  # what save_state writes, and load_state reads back
        >>> state["format"], state["global_step"], "opt_g" in state and "pools" in state
        ('nightday.TrainerState/1', 2, True)
        >>> trainer.save_state().name
        'state.pt'
        >>> sorted(p.name for p in (root / "run" / "checkpoints").iterdir())  # fit also ended epoch 1
        ['epoch_0001_generator.safetensors', 'latest_generator.safetensors', 'state.pt']
        >>> trainer.close()  # leaves the process group under torchrun; nothing to leave here
    """

    def __init__(self, config: TrainConfig, day: Sequence[str | os.PathLike[str]], night: Sequence[str | os.PathLike[str]],
                 out_dir: str | os.PathLike[str], device: str | torch.device = "auto", progress: bool | None = None,
                 retrieval: RetrievalTargets | None = None, pre_step: bool = True) -> None:
        self.config = config
        run = Path(out_dir).resolve()
        for folder in (*day, *night):
            if Path(folder).is_dir() and run.is_relative_to(Path(folder).resolve()):
                raise ConfigError(f"out_dir {out_dir} is inside the training folder {folder}: its samples and "
                                  "denoised copies would be read as training images when the run resumes; "
                                  "put the run elsewhere")
        if Path(out_dir).exists() and not Path(out_dir).is_dir():  # before any work, not as a traceback after it
            raise OutputError(f"{out_dir}: exists and is not a directory; give a folder for the run")
        unreadable: list[str] = []
        if pre_step:
            night, retrieval, unreadable = _pre_stepped_night(config.synthetic, night, retrieval,
                                                              Path(out_dir) / "denoised_night")
        for weight in TARGETED_WEIGHTS:
            if getattr(config, weight) > 0 and retrieval is None:
                raise ConfigError(f"{weight} > 0 needs retrieval targets: Trainer(..., retrieval=RetrievalTargets(...))")
        if config.retrieval_per_database and (retrieval is None or retrieval.databases is None):
            raise ConfigError("retrieval_per_database needs retrieval targets with a database label per day image: "
                              "RetrievalTargets(..., databases=[...]) or targets.with_databases([...])")
        self.retrieval = retrieval
        self._retrieval_rng = random.Random(config.seed * 7919 + 1)
        self._vlad_module: nn.Module | None = None
        self._day_cache: dict[tuple[int, bool], torch.Tensor] = {}
        self._day_images: dict[tuple[int, int], torch.Tensor] = {}
        self._day_queries = retrieval.day_queries() if retrieval is not None and config.lambda_synthetic_retrieval > 0 \
            else None
        # each day query's index among the day images (day_queries() keeps their paths in ``night``)
        self._day_query_index: list[int] = []
        if self._day_queries is not None:
            where = {path: i for i, path in enumerate(self._day_queries.day)}
            self._day_query_index = [where[path] for path in self._day_queries.night]
        self.out_dir = Path(out_dir)
        local_rank = int(os.environ.get("LOCAL_RANK", "0"))
        device = resolve_device(device)
        if device.type == "cuda" and int(os.environ.get("WORLD_SIZE", "1")) > 1:
            device = torch.device("cuda", local_rank)
        self.device = device
        self.distributed = _Distributed(self.device)
        self.is_main = self.distributed.rank == 0
        self.progress = progress
        self.dataset = UnpairedImages(day, night, config.load_size, config.fine_size, config.flip, config.seed)
        per_step = config.batch_size * self.distributed.world
        if len(self.dataset) < per_step:
            raise DatasetError(f"{len(self.dataset)} images per domain at most, fewer than one step needs ({per_step})")
        self.steps_per_epoch = len(self.dataset) // per_step
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(config.seed)
            self.generator = ComboGenerator(config.generator).to(self.device)
            self.discriminators = nn.ModuleList(
                MultiViewDiscriminator(config.discriminator) for _ in range(config.generator.n_domains)
            ).to(self.device)
        if config.init_generator:
            from nightday.translate._checkpoint import load_generator

            start = load_generator(config.init_generator)
            if start.config != config.generator:
                raise ConfigError(f"init_generator {config.init_generator} is a {start.config}, "
                                  f"but the run's generator is {config.generator}")
            self.generator.load_state_dict(start.state_dict())
            _check_init_pre_step(config.init_generator, config.synthetic)
        #: the moving average of the generator's weights (``config.ema_decay > 0``), else None
        self.ema_generator: ComboGenerator | None = None
        if config.ema_decay > 0:
            self.ema_generator = copy.deepcopy(self.generator).requires_grad_(False)
        if config.weight_decay_g > 0:
            self.opt_g: torch.optim.Optimizer = torch.optim.AdamW(
                self.generator.parameters(), lr=config.lr_g, betas=(config.beta1, 0.999),
                weight_decay=config.weight_decay_g)
        else:  # plain Adam: the original code's optimizer, bit for bit
            self.opt_g = torch.optim.Adam(self.generator.parameters(), lr=config.lr_g, betas=(config.beta1, 0.999))
        self.opt_d = torch.optim.Adam(self.discriminators.parameters(), lr=config.lr_d, betas=(config.beta1, 0.999))
        self.pools = [ImagePool(config.pool_size, seed=config.seed * 1000 + d) for d in range(2)]
        self.scaler = torch.amp.GradScaler("cuda", enabled=config.amp and self.device.type == "cuda")
        self.epoch = 0
        self.step_in_epoch = 0
        self.global_step = 0
        self.skipped_images = unreadable + self.dataset.skipped
        self._set_lr()

    # ------------------------------------------------------------------ schedule
    def lr_factor(self, epoch: int) -> float:
        """Learning-rate multiplier of an epoch: 1 before ``decay_epoch``, then linear to 0.

        Example:
            >>> import dataclasses, tempfile, pathlib
            >>> from PIL import Image
            >>> root = pathlib.Path(tempfile.mkdtemp())
            >>> Image.new("RGB", (48, 48), (90, 90, 90)).save(root / "frame.png")  # one image serves as both domains here
            >>> config = dataclasses.replace(TRAIN_PRESETS["tiny"], epochs=10, decay_start=6)
            >>> trainer = Trainer(config, [root / "frame.png"], [root / "frame.png"], root / "run",
            ...                   device="cpu", progress=False)
            >>> [round(trainer.lr_factor(epoch), 2) for epoch in (0, 5, 6, 8, 10)]
            [1.0, 1.0, 1.0, 0.5, 0.0]
        """
        start, total = self.config.decay_epoch, self.config.epochs
        if epoch < start or total == start:
            return 1.0
        return max(0.0, 1.0 - (epoch - start) / (total - start))

    def _set_lr(self) -> None:
        factor = self.lr_factor(self.epoch)
        for group in self.opt_g.param_groups:
            group["lr"] = self.config.lr_g * factor
        for group in self.opt_d.param_groups:
            group["lr"] = self.config.lr_d * factor

    # ------------------------------------------------------------------ one step
    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        precision = "fp32" if not self.config.amp else "fp16" if self.device.type == "cuda" else "bf16"
        return autocast(self.device, precision)

    def _gan_g(self, real: list[list[torch.Tensor]], fake: list[list[torch.Tensor]]) -> torch.Tensor:
        if self.config.gan_loss == "relativistic":
            return multiview_loss(real, fake, for_discriminator=False)
        return sum(lsgan_loss(f, True) for f in fake) / len(fake)  # type: ignore[return-value]

    def _gan_d(self, real: list[list[torch.Tensor]], fake: list[list[torch.Tensor]]) -> torch.Tensor:
        if self.config.gan_loss == "relativistic":
            return multiview_loss(real, fake, for_discriminator=True)
        return sum(lsgan_loss(r, True) + lsgan_loss(f, False) for r, f in zip(real, fake)) / len(fake)  # type: ignore

    def train_step(self, day: torch.Tensor, night: torch.Tensor) -> dict[str, Any]:
        """One iteration in both directions; returns the losses and the images of the step.

        Mirrors the original ``optimize_parameters``: discriminator predictions on the
        real images, generator update (the weighted sum of the configured terms, each
        one small method below: GAN, cycle, identity, forward, retrieval, VLAD
        identity, structure, self-denoising, synthetic night), then the discriminator
        update on pooled fakes with half the relativistic loss (skipped when
        ``lambda_gan`` is 0).

        Example:
            >>> import torch, tempfile, pathlib
            >>> from PIL import Image
            >>> root = pathlib.Path(tempfile.mkdtemp())
            >>> Image.new("RGB", (48, 48), (90, 90, 90)).save(root / "frame.png")  # one image serves as both domains here
            >>> trainer = Trainer(TRAIN_PRESETS["tiny"], [root / "frame.png"], [root / "frame.png"], root / "run",
            ...                   device="cpu", progress=False)
            >>> out = trainer.train_step(torch.zeros(1, 3, 32, 32), torch.zeros(1, 3, 32, 32))  # a day and a night batch
            >>> out["loss_cycle"] >= 0, "loss_retrieval" in out, len(out["images"]) > 0
            (True, True, True)
        """
        c = self.config
        g, d = self.generator, self.discriminators
        a, b = day.to(self.device), night.to(self.device)
        step = _Step(a, b)
        with self._autocast():
            enc_a, enc_b = g.encode(a, DAY), g.encode(b, NIGHT)
            step.enc = (enc_a, enc_b)
            step.fake_b, step.fake_a = g.decode(enc_a, NIGHT, skip=a), g.decode(enc_b, DAY, skip=b)
            terms: dict[str, torch.Tensor] = {}
            loss_g = torch.zeros((), device=self.device)
            for name, weight, term in (
                ("loss_G", c.lambda_gan, self._term_gan),
                ("loss_cycle", c.lambda_cycle, self._term_cycle),
                ("loss_identity", c.lambda_identity, self._term_identity),
                ("loss_forward", c.lambda_forward, self._term_forward),
                ("loss_retrieval", c.lambda_retrieval, self._term_retrieval),
                ("loss_vlad_identity", c.lambda_vlad_identity, self._term_vlad_identity),
                ("loss_structure", c.lambda_structure, self._term_structure),
                ("loss_self_denoise", c.lambda_self_denoise, self._term_self_denoise),
                ("loss_synthetic", c.lambda_synthetic, self._term_synthetic),
                ("loss_synthetic_vlad", c.lambda_synthetic_vlad, self._term_synthetic_vlad),
                ("loss_synthetic_retrieval", c.lambda_synthetic_retrieval, self._term_synthetic_retrieval),
                ("loss_tone", c.lambda_tone, self._term_tone),
            ):
                terms[name] = term(step) if weight > 0 else torch.zeros((), device=self.device)
                if weight > 0:
                    loss_g = loss_g + weight * terms[name]
        self.opt_g.zero_grad(set_to_none=True)
        self.scaler.scale(loss_g).backward()  # type: ignore[no-untyped-call]
        self.scaler.unscale_(self.opt_g)
        self.distributed.average_gradients(list(g.parameters()))
        self.scaler.step(self.opt_g)
        self._update_ema()

        loss_d = torch.zeros((), device=self.device)
        if c.lambda_gan > 0:
            with self._autocast():
                pooled_b = self.pools[NIGHT].query(step.fake_b.detach())
                pooled_a = self.pools[DAY].query(step.fake_a.detach())
                loss_d = 0.5 * (self._gan_d(step.pred_real_b, d[NIGHT](pooled_b))
                                + self._gan_d(step.pred_real_a, d[DAY](pooled_a)))
            self.opt_d.zero_grad(set_to_none=True)
            self.scaler.scale(loss_d).backward()  # type: ignore[no-untyped-call]
            self.scaler.unscale_(self.opt_d)
            self.distributed.average_gradients(list(d.parameters()))
            self.scaler.step(self.opt_d)
        self.scaler.update()
        record: dict[str, Any] = {name: float(value.detach()) for name, value in terms.items()}
        record.update(loss_D=float(loss_d.detach()), loss_total_G=float(loss_g.detach()))
        rec_a = step.rec_a if step.rec_a is not None else step.fake_b
        rec_b = step.rec_b if step.rec_b is not None else step.fake_a
        record["images"] = (a, step.fake_b, rec_a, b, step.fake_a, rec_b)
        return record

    @property
    def inference_generator(self) -> ComboGenerator:
        """The generator to translate with: the weight average when ``ema_decay > 0``, else the trained one.

        Example:
            >>> import tempfile, pathlib
            >>> from PIL import Image
            >>> root = pathlib.Path(tempfile.mkdtemp())
            >>> for name in ("day/0.png", "night/0.png"):
            ...     (root / name).parent.mkdir()
            ...     Image.new("RGB", (48, 48), (90, 120, 60)).save(root / name)
            >>> config = dataclasses.replace(TRAIN_PRESETS["tiny"], batch_size=1, ema_decay=0.99)
            >>> trainer = Trainer(config, [root / "day"], [root / "night"], root / "run", device="cpu")
            >>> trainer.inference_generator is trainer.ema_generator
            True
        """
        return self.ema_generator if self.ema_generator is not None else self.generator

    def translator(self, device: str | torch.device = "cpu") -> Translator:
        """A copy of :attr:`inference_generator` behind the run's pre-step (``config.synthetic``'s
        ``denoise`` and ``clip_highlights``): the whole night pipeline, for
        ``Localizer(translator=...)`` or :meth:`Translator.save`.

        Example:
            >>> import tempfile, pathlib
            >>> from PIL import Image
            >>> root = pathlib.Path(tempfile.mkdtemp())
            >>> for domain in ("day", "night"):
            ...     (root / domain).mkdir(); Image.new("RGB", (48, 48), (40, 60, 90)).save(root / domain / "0.png")
            >>> nlm = dataclasses.replace(TRAIN_PRESETS["tiny"], batch_size=1, synthetic=NightCamera(denoise="nlm"))
            >>> t = Trainer(nlm, [root / "day"], [root / "night"], root / "run", device="cpu").translator()
            >>> t.denoise, sorted(p.name for p in (root / "run" / "denoised_night").iterdir())
            ('nlm', ['0.png', 'denoise.json'])
        """
        camera = self.config.synthetic
        return Translator(copy.deepcopy(self.inference_generator), device=device, denoise=camera.denoise,
                          denoise_strength=camera.denoise_strength, clip_highlights=camera.clip_highlights)

    @torch.no_grad()
    def _update_ema(self) -> None:
        if self.ema_generator is None:
            return
        decay = self.config.ema_decay
        for avg, param in zip(self.ema_generator.parameters(), self.generator.parameters()):
            avg.lerp_(param.detach(), 1.0 - decay)
        for avg_buffer, buffer in zip(self.ema_generator.buffers(), self.generator.buffers()):
            avg_buffer.copy_(buffer)

    # ---------------------------------------------------------------- loss terms
    def _term_gan(self, step: _Step) -> torch.Tensor:
        d = self.discriminators
        step.pred_real_a, step.pred_real_b = d[DAY](step.a), d[NIGHT](step.b)
        return (self._gan_g(step.pred_real_b, d[NIGHT](step.fake_b))
                + self._gan_g(step.pred_real_a, d[DAY](step.fake_a)))

    def _term_cycle(self, step: _Step) -> torch.Tensor:
        g = self.generator
        step.rec_a = g.decode(g.encode(step.fake_b, NIGHT), DAY, skip=step.fake_b)
        step.rec_b = g.decode(g.encode(step.fake_a, DAY), NIGHT, skip=step.fake_a)
        return F.smooth_l1_loss(step.rec_a.float(), step.a) + F.smooth_l1_loss(step.rec_b.float(), step.b)

    def _term_identity(self, step: _Step) -> torch.Tensor:
        g = self.generator
        enc_a, enc_b = step.enc
        return (F.smooth_l1_loss(_downsample(g.decode(enc_a, DAY, skip=step.a).float()), _downsample(step.a))
                + F.smooth_l1_loss(_downsample(g.decode(enc_b, NIGHT, skip=step.b).float()), _downsample(step.b)))

    def _term_forward(self, step: _Step) -> torch.Tensor:
        return (F.smooth_l1_loss(_downsample(step.fake_b.float()), _downsample(step.a))
                + F.smooth_l1_loss(_downsample(step.fake_a.float()), _downsample(step.b)))

    def _term_retrieval(self, step: _Step) -> torch.Tensor:
        return self._queries_averaged(self._night_retrieval_query)

    def _term_synthetic_retrieval(self, step: _Step) -> torch.Tensor:
        return self._queries_averaged(self._synthetic_retrieval_query)

    def _term_tone(self, step: _Step) -> torch.Tensor:
        """L1 between the pooled gray tone of a translated night image and its nearest positive's."""
        item, side, flip, night = self._draw_night()
        tone = self._tone(self._night_to_day(night))
        with torch.no_grad():
            targets = torch.cat([self._tone(self._day_image(i, side, flip), tone.shape[-2:])
                                 for i in self._targets().positives[item]])
        return (tone - targets).abs().mean(dim=(1, 2, 3)).min()

    def _tone(self, images: torch.Tensor, grid: tuple[int, int] | torch.Size | None = None) -> torch.Tensor:
        """Gray ``[0, 1]`` tone of ``[-1, 1]`` images, mean-pooled to ``grid`` (default: cells of ``tone_cell``)."""
        gray = self._gray(images).unsqueeze(1)
        if grid is None:
            cell = self.config.tone_cell
            grid = (max(1, gray.shape[-2] // cell), max(1, gray.shape[-1] // cell))
        return F.adaptive_avg_pool2d(gray, (int(grid[0]), int(grid[1])))

    def _queries_averaged(self, query: Callable[[], torch.Tensor]) -> torch.Tensor:
        """The mean of ``retrieval_queries`` draws of one retrieval query's loss (one draw when 1)."""
        if self.config.retrieval_queries == 1:
            return query()
        return torch.stack([query() for _ in range(self.config.retrieval_queries)]).mean()

    def _night_retrieval_query(self) -> torch.Tensor:
        """The retrieval loss of one training night image drawn at random."""
        item, side, flip, night = self._draw_night()
        window = self._crop_window()
        anchor = self._vlad(self._jitter(self._night_to_day(self._photometric(_cut(night, window)))))[0]
        return self._retrieval_loss(anchor, self._targets(), item, side, flip, window)

    def _targets(self) -> RetrievalTargets:
        """The run's retrieval targets (the constructor refuses the terms that read them without)."""
        assert self.retrieval is not None
        return self.retrieval

    def _draw_night(self) -> tuple[int, int, bool, torch.Tensor]:
        """A training night image with a position, drawn at random: its index in the targets, the
        side and flip of its view (:meth:`_retrieval_view`) and the whole image at that view."""
        retrieval = self._targets()
        item = self._retrieval_rng.randrange(len(retrieval.night))
        side, flip = self._retrieval_view()
        return item, side, flip, self._full_image(retrieval.night[item], side, flip)

    def _synthetic_retrieval_query(self) -> torch.Tensor:
        """The retrieval loss of one day image drawn at random, through the synthetic night camera."""
        queries = self._day_queries
        assert queries is not None  # the constructor makes it when the weight is > 0
        item = self._retrieval_rng.randrange(len(queries.night))
        side, flip = self._retrieval_view()
        day = self._day_image(self._day_query_index[item], side, flip)
        noisy, _ = self.config.synthetic.degrade(day, self._camera_draws())
        anchor = self._vlad(self._jitter(self._night_to_day(noisy)))[0]
        return self._retrieval_loss(anchor, queries, item, side, flip, None)

    def _retrieval_view(self) -> tuple[int, bool]:
        """This query's image side (one of ``retrieval_sides``) and whether it is flipped."""
        side = self._retrieval_rng.choice(self.config.retrieval_sides)
        return side, self.config.flip and self._retrieval_rng.random() < 0.5

    def _camera_draws(self) -> torch.Generator:
        """A CPU generator for one call of the synthetic night camera, seeded from the run's draws."""
        return torch.Generator().manual_seed(self._retrieval_rng.randrange(2**31))

    def _retrieval_loss(self, anchor: torch.Tensor, targets: RetrievalTargets, item: int, side: int, flip: bool,
                        window: tuple[float, float, float, float] | None) -> torch.Tensor:
        """The configured retrieval loss of query ``item`` of ``targets`` (its DenseVLAD ``anchor``)."""
        groups = (targets.groups(item) if self.config.retrieval_per_database
                  else [(targets.positives[item], targets.negatives[item])])
        days = self._day_vectors(side, flip) if window is None else None
        losses = []
        for positive_ids, negative_ids in groups:
            if 0 < self.config.retrieval_negatives < len(negative_ids):
                negative_ids = self._retrieval_rng.sample(negative_ids, self.config.retrieval_negatives)
            if days is not None:
                positives, negatives = days[positive_ids], days[negative_ids]
            else:
                with torch.no_grad():
                    positives, negatives = (
                        torch.cat([self._vlad(_cut(self._day_image(i, side, flip), window)) for i in ids])
                        for ids in (positive_ids, negative_ids))
            if self.config.retrieval_loss == "softmax":
                loss = softmax_retrieval_loss(anchor, positives, negatives, self.config.retrieval_temperature)
            else:
                loss = triplet_retrieval_loss(anchor, positives, negatives, self.config.retrieval_margin)
            if self.config.retrieval_pull > 0:
                loss = loss + self.config.retrieval_pull * (anchor - positives).pow(2).sum(-1).mean()
            losses.append(loss)
        return torch.stack(losses).mean()

    def _term_vlad_identity(self, step: _Step) -> torch.Tensor:
        with torch.no_grad():
            target = self._vlad(step.a)
        return (self._vlad(self._night_to_day(step.a)) - target).pow(2).sum(-1).mean()

    def _term_structure(self, step: _Step) -> torch.Tensor:
        with torch.no_grad():
            target = self._dense_rootsift(step.b)
        return (self._dense_rootsift(step.fake_a) - target).pow(2).sum(-1).mean()

    def _term_self_denoise(self, step: _Step) -> torch.Tensor:
        seed = self._retrieval_rng.randrange(2**31)
        first, second = _neighbour_pair(step.b, seed)
        out = self._night_to_day(first)
        with torch.no_grad():
            full = self._night_to_day(step.b)
            full_first, full_second = _neighbour_pair(full, seed)
        diff = out.float() - second
        return diff.pow(2).mean() + self.config.self_denoise_gamma * (diff - (full_first - full_second)).pow(2).mean()

    def _synthetic_pair(self, step: _Step) -> tuple[torch.Tensor, torch.Tensor]:
        """The day crops through the synthetic night camera and back: ``(restored, clean)``, once per step."""
        if step.synthetic is None:
            noisy, clean = self.config.synthetic.degrade(step.a, self._camera_draws())
            step.synthetic = (self._night_to_day(noisy), clean)
        return step.synthetic

    def _term_synthetic(self, step: _Step) -> torch.Tensor:
        restored, clean = self._synthetic_pair(step)
        return F.l1_loss(restored.float(), clean)

    def _term_synthetic_vlad(self, step: _Step) -> torch.Tensor:
        restored, clean = self._synthetic_pair(step)
        with torch.no_grad():
            target = self._vlad(clean)
        return (self._vlad(restored) - target).pow(2).sum(-1).mean()

    # ---------------------------------------------------------------- retrieval helpers
    def _night_to_day(self, x: torch.Tensor) -> torch.Tensor:
        """Night encoder, day decoder, on any size (reflection-padded to the generator's multiple)."""
        padded, h, w = _pad_to_multiple(x, self.generator.config.multiple)
        return self.generator(padded, src=NIGHT, dst=DAY)[..., :h, :w]

    def _photometric(self, x: torch.Tensor) -> torch.Tensor:
        """A random gamma and gain on a ``[-1, 1]`` image (``retrieval_photometric``; identity when 0)."""
        strength = self.config.retrieval_photometric
        if strength == 0:
            return x
        rng = self._retrieval_rng
        gamma, gain = math.exp(rng.uniform(-strength, strength)), math.exp(rng.uniform(-strength / 2, strength / 2))
        return (gain * ((x + 1) * 0.5).clamp(0, 1).pow(gamma)).clamp(0, 1) * 2 - 1

    def _crop_window(self) -> tuple[float, float, float, float] | None:
        """This step's relative window ``(top, left, height, width)`` (``retrieval_crop``; None when 0)."""
        crop = self.config.retrieval_crop
        if crop == 0:
            return None
        rng = self._retrieval_rng
        height, width = 1.0 - crop * rng.random(), 1.0 - crop * rng.random()
        return (1.0 - height) * rng.random(), (1.0 - width) * rng.random(), height, width

    def _day_image(self, index: int, side: int, flip: bool) -> torch.Tensor:
        """Retrieval day image ``index`` at ``side`` (kept in memory once read), flipped or not."""
        assert self.retrieval is not None
        key = (index, side)
        if key not in self._day_images:
            self._day_images[key] = self._full_image(self.retrieval.day[index], side, False)
        image = self._day_images[key]
        return image.flip(-1) if flip else image

    def _jitter(self, x: torch.Tensor) -> torch.Tensor:
        """A random shrink and a shift of up to 3 pixels (``retrieval_jitter``; identity when 0)."""
        jitter = self.config.retrieval_jitter
        if jitter == 0:
            return x
        rng = self._retrieval_rng
        scale = 1.0 - jitter * rng.random()
        h, w = x.shape[-2:]
        x = F.interpolate(x, size=(max(1, round(h * scale)), max(1, round(w * scale))), mode="bilinear",
                          antialias=True, align_corners=False)
        dy, dx = rng.randrange(4), rng.randrange(4)
        return x[..., dy:, dx:]

    def _vlad(self, images: torch.Tensor) -> torch.Tensor:
        """DenseVLAD (16384-D) of ``[-1, 1]`` images."""
        if self._vlad_module is None:
            from nightday.vlad import DenseVLADModule

            self._vlad_module = DenseVLADModule(
                gray_levels="none", soft_assignment=self.config.vlad_soft_assignment).to(self.device)
        return self._vlad_module(((images.float() + 1) * 0.5).clamp(0, 1))

    def _dense_rootsift(self, images: torch.Tensor) -> torch.Tensor:
        """Dense RootSIFT ``(B, N, 128)`` of ``[-1, 1]`` images: DenseVLAD's descriptors, before the vocabulary."""
        from nightday.vlad._torch import _rootsift, dense_sift_torch

        return _rootsift(dense_sift_torch(self._gray(images), quantize="ste")[0])

    @staticmethod
    def _gray(images: torch.Tensor) -> torch.Tensor:
        """Continuous gray ``(B, H, W)`` in ``[0, 1]`` (MATLAB weights, as DenseVLAD's) of ``[-1, 1]`` RGB images."""
        from nightday.vlad._torch import rgb_to_gray_torch

        return rgb_to_gray_torch(((images.float() + 1) * 0.5).clamp(0, 1), "none")

    def _full_image(self, path: str, side: int, flip: bool) -> torch.Tensor:
        """A whole training image, its longer side ``side`` (PIL bicubic, as DenseVLAD resizes)."""
        from PIL import Image

        from nightday.io import read_rgb

        rgb = read_rgb(path)
        h, w = rgb.shape[:2]
        scale = side / max(h, w)
        if scale != 1:
            size = (max(1, round(w * scale)), max(1, round(h * scale)))
            rgb = np.asarray(Image.fromarray(rgb).resize(size, Image.Resampling.BICUBIC))
        x = to_tensor(np.ascontiguousarray(rgb[:, ::-1] if flip else rgb))
        return x.to(self.device)

    def _day_vectors(self, side: int, flip: bool) -> torch.Tensor:
        """DenseVLADs of every retrieval day image at ``side`` (flipped or not), computed once.

        They are kept in ``out_dir/retrieval_day_vectors/`` with the day images' paths, sizes and
        modification times, so a resumed or restarted run reads them instead of encoding every day
        image again; a changed list or file encodes anew.
        """
        key = (side, flip)
        if key not in self._day_cache:
            assert self.retrieval is not None
            what = f"{len(self.retrieval.day)} retrieval day images at side {side}{' (flipped)' if flip else ''}"
            path = self.out_dir / "retrieval_day_vectors" / f"side{side}{'_flipped' if flip else ''}.pt"
            stamp = [(str(p), st.st_size, st.st_mtime_ns) for p in self.retrieval.day for st in [os.stat(p)]]
            stored = torch.load(path, map_location="cpu") if path.is_file() else None
            if stored is not None and stored.get("day_images") == stamp:
                self._day_cache[key] = stored["vectors"].to(self.device)
                logger.info("read the DenseVLADs of %s from %s", what, path)
            else:
                with torch.no_grad(), progress_bar(len(stamp), f"retrieval day images, side {side}", "img",
                                                   show_progress(self.progress) and self.is_main) as bar:
                    vectors = []
                    for p in self.retrieval.day:
                        vectors.append(self._vlad(self._full_image(p, side, flip)))
                        bar.update(1)
                    self._day_cache[key] = torch.cat(vectors)
                logger.info("encoded %s", what)
                if self.is_main:
                    with atomic_write(path) as handle:
                        torch.save({"day_images": stamp, "vectors": self._day_cache[key].cpu()}, handle)
        return self._day_cache[key]

    # ------------------------------------------------------------------ data
    def _batches(self) -> Iterator[tuple[torch.Tensor, torch.Tensor]]:
        """The remaining batches of the current epoch for this process."""
        c = self.config
        self.dataset.set_epoch(self.epoch)
        per_step = c.batch_size * self.distributed.world
        rank = self.distributed.rank
        batches = [
            list(range(s * per_step + rank * c.batch_size, s * per_step + (rank + 1) * c.batch_size))
            for s in range(self.step_in_epoch, self.steps_per_epoch)
        ]
        loader = torch.utils.data.DataLoader(self.dataset, batch_sampler=batches, num_workers=c.workers,
                                             persistent_workers=False)
        for sample in loader:
            yield sample["day"], sample["night"]

    # ------------------------------------------------------------------ loop
    def fit(self, max_steps: int | None = None) -> Path:
        """Train until ``config.epochs`` are done (or ``max_steps`` global steps).

        Returns:
            The path of the latest generator checkpoint.

        The class example calls it.
        """

        c = self.config
        if self.is_main:
            if self.global_step == 0 and (self.out_dir / "checkpoints" / "state.pt").is_file():
                logger.warning("%s holds a training run already (checkpoints/state.pt): this new run overwrites its "
                               "checkpoints; call load_state() before fit() to continue it instead", self.out_dir)
            self.out_dir.mkdir(parents=True, exist_ok=True)
            with atomic_write(self.out_dir / "config.json", "w") as handle:
                json.dump(c.to_dict(), handle, indent=2)
            if self.skipped_images:
                logger.warning("%d unreadable training images skipped", len(self.skipped_images))
        total = c.epochs * self.steps_per_epoch if max_steps is None else min(max_steps, c.epochs * self.steps_per_epoch)
        bar = progress_bar(total, "train", "step", show_progress(self.progress) and self.is_main,
                           initial=min(self.global_step, total))
        last_time, last_step = time.perf_counter(), self.global_step
        try:
            while self.epoch < c.epochs:
                for day, night in self._batches():
                    if max_steps is not None and self.global_step >= max_steps:
                        self.save_state()
                        return self._latest()
                    result = self.train_step(day, night)
                    self.global_step += 1
                    self.step_in_epoch += 1
                    bar.update(1)
                    if self.is_main and c.log_every and self.global_step % c.log_every == 0:
                        now = time.perf_counter()
                        rate = (self.global_step - last_step) * c.batch_size * self.distributed.world / (now - last_time)
                        last_time, last_step = now, self.global_step
                        self._log(result, rate)
                        bar.set_postfix(G=f"{result['loss_G']:.3f}", D=f"{result['loss_D']:.3f}")
                    if self.is_main and c.sample_every and self.global_step % c.sample_every == 0:
                        self._write_sample(result["images"])
                    if c.save_every_steps and self.global_step % c.save_every_steps == 0:
                        self.save_state()
                self.epoch += 1
                self.step_in_epoch = 0
                self._set_lr()
                if self.epoch % c.save_every == 0 or self.epoch == c.epochs:
                    self.save_state(epoch_checkpoint=True)
            return self._latest()
        except KeyboardInterrupt:
            self.save_state()
            raise
        finally:
            bar.close()

    def _latest(self) -> Path:
        return self.out_dir / "checkpoints" / "latest_generator.safetensors"

    def _log(self, result: dict[str, Any], rate: float) -> None:
        record = {k: v for k, v in result.items() if k != "images"}
        record.update(step=self.global_step, epoch=self.epoch, lr_g=self.opt_g.param_groups[0]["lr"],
                      lr_d=self.opt_d.param_groups[0]["lr"], images_per_s=round(rate, 3),
                      skipped_images=len(self.skipped_images))
        with open(self.out_dir / "log.jsonl", "a", encoding="utf-8") as handle:
            handle.write(json.dumps(record) + "\n")
        active = " ".join(f"{k.removeprefix('loss_')} {v:.4f}" for k, v in record.items()
                          if k.startswith("loss_") and k != "loss_total_G" and v)
        logger.info("step %d epoch %d %s", self.global_step, self.epoch, active or "(all terms 0)")

    def _sample_images(self, images: tuple[torch.Tensor, ...]) -> tuple[torch.Tensor, ...]:
        """The sample grid's translations as inference gives them.

        The step's own outputs are used when they are that already; with dropout in the
        generator or a weight average they are not, and the first image of each domain is
        translated again by :attr:`inference_generator` in eval mode (no random numbers drawn).
        """
        if self.config.generator.dropout == 0 and self.ema_generator is None:
            return images
        g = self.inference_generator
        training = g.training
        g.eval()
        try:
            with torch.no_grad(), self._autocast():
                a, b = images[0][:1], images[3][:1]
                fake_b, fake_a = g(a, DAY, NIGHT), g(b, NIGHT, DAY)
                return a, fake_b, g(fake_b, NIGHT, DAY), b, fake_a, g(fake_a, DAY, NIGHT)
        finally:
            g.train(training)

    def _write_sample(self, images: tuple[torch.Tensor, ...]) -> Path:
        from PIL import Image

        images = self._sample_images(images)
        rows = [np.concatenate([to_image(t[0]) for t in images[:3]], axis=1),
                np.concatenate([to_image(t[0]) for t in images[3:]], axis=1)]
        path = self.out_dir / "samples" / f"step_{self.global_step:07d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        with atomic_write(path) as handle:
            Image.fromarray(np.concatenate(rows, axis=0)).save(handle, format="PNG")
        return path

    # ------------------------------------------------------------------ checkpoints
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to continue exactly: weights, optimisers, schedule, pools, RNG.

        The class example calls it.
        """
        return {
            "format": "nightday.TrainerState/1",
            "config": json.dumps(self.config.to_dict()),
            "generator": self.generator.state_dict(),
            **({"ema_generator": self.ema_generator.state_dict()} if self.ema_generator is not None else {}),
            "discriminators": self.discriminators.state_dict(),
            "opt_g": self.opt_g.state_dict(),
            "opt_d": self.opt_d.state_dict(),
            "scaler": self.scaler.state_dict(),
            "pools": [p.state_dict() for p in self.pools],
            "epoch": self.epoch,
            "step_in_epoch": self.step_in_epoch,
            "global_step": self.global_step,
            "torch_rng": torch.get_rng_state(),
            "retrieval_rng": self._retrieval_rng.getstate(),
        }

    def save_state(self, epoch_checkpoint: bool = False) -> Path | None:
        """Write ``checkpoints/state.pt`` and the latest generator (rank 0 only).

        The class example calls it.
        """
        if not self.is_main:
            return None
        folder = self.out_dir / "checkpoints"
        folder.mkdir(parents=True, exist_ok=True)
        with atomic_write(folder / "state.pt") as handle:
            torch.save(self.state_dict(), handle)
        camera = self.config.synthetic
        # the pre-step too, so that every checkpoint loads as the whole night pipeline (Translator.from_checkpoint)
        extra = {"epoch": self.epoch, "global_step": self.global_step, "train_config": self.config.to_dict(),
                 "translator": saved_options(None, camera.denoise, camera.denoise_strength, camera.clip_highlights)}
        if self.ema_generator is not None:
            extra["ema_decay"] = self.config.ema_decay
        save_generator(self.inference_generator, folder / "latest_generator.safetensors", extra=extra)
        if epoch_checkpoint:
            save_generator(self.inference_generator, folder / f"epoch_{self.epoch:04d}_generator.safetensors", extra=extra)
        logger.info("saved checkpoint at epoch %d step %d", self.epoch, self.global_step)
        return folder / "state.pt"

    def load_state(self, path: str | os.PathLike[str] | None = None) -> None:
        """Resume from ``state.pt`` (default: this run's latest).

        The generator and discriminator configurations must be the run's; other settings (the
        learning rate, the loss weights, ``epochs``...) take this trainer's, and a warning lists each
        that differs from the run's.

        Raises:
            CheckpointError: missing file, or written for another configuration.

        Example:
            >>> import tempfile, pathlib
            >>> from PIL import Image
            >>> root = pathlib.Path(tempfile.mkdtemp())
            >>> images = {domain: root / f"{domain}.png" for domain in ("day", "night")}
            >>> for path in images.values():
            ...     Image.new("RGB", (48, 48), (90, 90, 90)).save(path)
            >>> def trainer():  # image files or folders alike
            ...     return Trainer(TRAIN_PRESETS["tiny"], [images["day"]], [images["night"]], root / "run",
            ...                    device="cpu", progress=False)
            >>> first = trainer()
            >>> _ = first.fit(max_steps=1)
            >>> first.save_state().name
            'state.pt'
            >>> again = trainer()  # a new process, say, after the machine went away
            >>> again.load_state()
            >>> again.global_step
            1
        """
        path = Path(path) if path is not None else self.out_dir / "checkpoints" / "state.pt"
        if not path.is_file():
            raise CheckpointError(f"{path}: no training state to resume from")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:
            raise CheckpointError(f"{path}: unreadable training state ({exc})") from exc
        if state.get("format") != "nightday.TrainerState/1":
            raise CheckpointError(f"{path}: not a nightday training state")
        saved = TrainConfig.from_dict(json.loads(state["config"]))
        if saved.generator != self.config.generator or saved.discriminator != self.config.discriminator:
            raise CheckpointError(
                f"{path}: written for generator {saved.generator} / discriminator {saved.discriminator}, "
                f"but this trainer has {self.config.generator} / {self.config.discriminator}"
            )
        changed = _changed_settings(saved.to_dict(), self.config.to_dict())
        if changed:
            logger.warning("resuming %s with %d setting(s) other than the run's: %s", path, len(changed),
                           ", ".join(changed[:8]) + (", ..." if len(changed) > 8 else ""))
        self.generator.load_state_dict(state["generator"])
        if self.ema_generator is not None:
            if "ema_generator" not in state:
                raise CheckpointError(f"{path}: written without ema_decay, so it has no averaged generator to resume "
                                      "(resume with the run's own ema_decay, or start a new run)")
            self.ema_generator.load_state_dict(state["ema_generator"])
        self.discriminators.load_state_dict(state["discriminators"])
        self.opt_g.load_state_dict(state["opt_g"])
        self.opt_d.load_state_dict(state["opt_d"])
        self.scaler.load_state_dict(state["scaler"])
        for pool, pool_state in zip(self.pools, state["pools"]):
            pool.load_state_dict(pool_state, self.device)
        self.epoch, self.step_in_epoch = int(state["epoch"]), int(state["step_in_epoch"])
        self.global_step = int(state["global_step"])
        torch.set_rng_state(state["torch_rng"])
        if "retrieval_rng" in state:
            version, internal, gauss = state["retrieval_rng"]
            self._retrieval_rng.setstate((version, tuple(internal), gauss))
        self._set_lr()
        logger.info("resumed from %s at epoch %d step %d", path, self.epoch, self.global_step)

    def close(self) -> None:
        """Leave the process group this trainer created, if any.

        The class example calls it.
        """
        self.distributed.close()
