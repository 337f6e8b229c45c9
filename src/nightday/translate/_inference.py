"""Translator: night -> day (or any src -> dst) for tensors, images, files and folders."""

from __future__ import annotations

import contextlib
import json
import logging
import os
from collections.abc import Iterator, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import torch
import torch.nn.functional as F

from nightday._nn import autocast
from nightday._preprocess import Denoise, check_clip_highlights, check_denoise, pre_step
from nightday.errors import CheckpointError, ConfigError, DatasetError, ShapeError
from nightday.io import ImageLike, atomic_write, check_output, image_sequence, list_images, read_rgb
from nightday.translate._generator import DAY, NIGHT, ComboGenerator, GeneratorConfig

__all__ = ["Translator", "resolve_device", "to_tensor", "to_image"]

logger = logging.getLogger(__name__)

Precision = Literal["fp32", "bf16", "fp16"]


def resolve_device(device: str | torch.device = "auto") -> torch.device:
    """``"auto"`` picks cuda, then mps, then cpu; anything else is passed to :class:`torch.device`.

    Example:
        >>> resolve_device("cpu").type
        'cpu'
    """
    if isinstance(device, torch.device):
        return device
    if device == "auto":
        if torch.cuda.is_available():
            return torch.device("cuda")
        if getattr(torch.backends, "mps", None) is not None and torch.backends.mps.is_available():
            return torch.device("mps")
        return torch.device("cpu")
    try:
        resolved = torch.device(device)
    except RuntimeError as exc:
        raise ConfigError(f"unknown device {device!r}; use 'auto', 'cpu', 'cuda', 'cuda:1' or 'mps'") from exc
    if resolved.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError(f"device {device!r} requested but CUDA is not available; use device='cpu' or 'auto'")
    return resolved


def to_tensor(rgb: np.ndarray) -> torch.Tensor:
    """RGB uint8 ``(H, W, 3)`` -> float32 ``(1, 3, H, W)`` in [-1, 1].

    Example:
        >>> to_tensor(np.full((2, 2, 3), 255, np.uint8)).max().item()
        1.0
    """
    array = np.ascontiguousarray(rgb)
    if not array.flags.writeable:
        array = array.copy()
    return torch.from_numpy(array).permute(2, 0, 1)[None].float().div(127.5).sub(1.0)


def to_image(tensor: torch.Tensor) -> np.ndarray:
    """``(3, H, W)`` or ``(1, 3, H, W)`` in [-1, 1] -> RGB uint8 ``(H, W, 3)`` (rounded).

    Example:
        >>> import torch
        >>> to_image(torch.zeros(3, 1, 1)).tolist()
        [[[128, 128, 128]]]
    """
    t = tensor.detach().float().cpu()
    if t.ndim == 4:
        t = t[0]
    return ((t.clamp(-1, 1) + 1.0) * 127.5).round().byte().permute(1, 2, 0).numpy()


def _pad_to_multiple(x: torch.Tensor, multiple: int) -> tuple[torch.Tensor, int, int]:
    """``x`` padded at the bottom and right to sides that are multiples of ``multiple`` and at least
    ``max(2 * multiple, 4)`` (the generator's 7x7 reflection pad and its instance norms at the
    bottleneck need that much), with its original ``h, w`` to crop the output back to."""
    h, w = x.shape[-2:]
    least = max(2 * multiple, 4)
    ph, pw = max((-h) % multiple, least - h), max((-w) % multiple, least - w)
    if ph or pw:
        mode = "reflect" if h > ph and w > pw else "replicate"
        x = F.pad(x, (0, pw, 0, ph), mode=mode)
    return x, h, w


#: The file in an output folder of :meth:`Translator.translate_directory` that records its translator.
_FOLDER_RECORD = ".nightday-translate.json"

#: Translator options stored in a checkpoint by :meth:`Translator.save`.
_SAVED_OPTIONS = ("size", "denoise", "denoise_strength", "clip_highlights")


def saved_options(size: int | None, denoise: str, denoise_strength: float | None,
                  clip_highlights: int | None) -> dict[str, Any]:
    """The translator options a generator file records under ``extra["translator"]``, which
    :meth:`Translator.from_checkpoint` restores.

    Example:
        >>> saved_options(None, "nlm", 5.0, 200)["clip_highlights"]
        200
    """
    return dict(zip(_SAVED_OPTIONS, (size, denoise, denoise_strength, clip_highlights)))


def _options_of(extra: dict[str, Any]) -> dict[str, Any]:
    """The saved options of a generator file's ``extra``; for a training checkpoint written before
    checkpoints recorded them (nightday 0.1.x), the pre-step of its ``train_config`` (the night images
    it trained on went through that pre-step, so the generator expects it)."""
    if "translator" in extra:
        return {k: extra["translator"][k] for k in _SAVED_OPTIONS if k in extra["translator"]}
    camera = (extra.get("train_config") or {}).get("synthetic") or {}
    if camera.get("denoise", "none") == "none" and camera.get("clip_highlights") is None:
        return {}
    logger.info("generator file without saved translator options: the pre-step of its train_config "
                "(denoise %s, clip_highlights %s)", camera.get("denoise"), camera.get("clip_highlights"))
    return saved_options(None, camera.get("denoise", "none"), camera.get("denoise_strength"),
                         camera.get("clip_highlights"))


def run_checkpoint(path: str | os.PathLike[str]) -> Path:
    """``path`` itself, or for a training run folder its latest generator checkpoint.

    Example:
        >>> import tempfile, pathlib
        >>> run = pathlib.Path(tempfile.mkdtemp())
        >>> (run / "checkpoints").mkdir(); (run / "checkpoints" / "latest_generator.safetensors").touch()
        >>> run_checkpoint(run).name
        'latest_generator.safetensors'
    """
    path = Path(path)
    latest = path / "checkpoints" / "latest_generator.safetensors"
    return latest if path.is_dir() and latest.is_file() else path


def directory_inputs(in_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str]) -> list[Path]:
    """The images :meth:`Translator.translate_directory` translates: those under ``in_dir``, less an
    ``out_dir`` inside it (its translations are not inputs: a rerun once translated them again).

    Raises:
        DatasetError: ``out_dir`` is ``in_dir``.

    Example:
        >>> import tempfile
        >>> root = Path(tempfile.mkdtemp())
        >>> (root / "day").mkdir()
        >>> for name in ("a.png", "day/a.png"):
        ...     _ = (root / name).write_bytes(b"")
        >>> [p.name for p in directory_inputs(root, root / "day")]
        ['a.png']
    """
    out = Path(out_dir).resolve()
    if out == Path(in_dir).resolve():
        raise DatasetError(f"{out_dir}: the output folder is the input folder; the translations would replace "
                           "or mix with the inputs, give another folder")
    return [src for src in list_images(in_dir) if not src.resolve().is_relative_to(out)]


class Translator:
    """Translate images between domains with a :class:`ComboGenerator` (default night -> day).

    Args:
        generator: the generator (moved to ``device`` and set to eval mode here).
        device: ``"auto"`` (cuda, mps, cpu), or any torch device.
        src: source domain (1 = night for the RobotCar model).
        dst: target domain (0 = day).
        size: if set, resize so the shorter side is ``size`` (bicubic) before
            translating, like the original test script (512); the output is resized
            back to the input size.
        batch_size: images per forward in :meth:`translate_many`.
        precision: ``"fp32"``, or ``"bf16"`` / ``"fp16"`` autocast.
        denoise: classical denoising of the input before the generator (``"nlm"``,
            ``"gaussian"`` or ``"none"``; see :func:`nightday.retrieve.denoise`). Saved with
            :meth:`save` and restored by :meth:`from_checkpoint`, so a translator trained on
            denoised inputs is the whole night pipeline.
        denoise_strength: the denoiser's ``h`` or sigma (default per method).
        clip_highlights: after denoising, values above this level are clipped to it
            (see :func:`nightday.retrieve.clip_highlights`; ``None``: off). Saved like ``denoise``.

    Example:
        >>> import numpy as np
        >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2)), device="cpu")
        >>> t.translate(np.zeros((30, 41, 3), np.uint8)).shape  # any size
        (30, 41, 3)
    """

    def __init__(
        self,
        generator: ComboGenerator,
        device: str | torch.device = "auto",
        src: int = NIGHT,
        dst: int = DAY,
        size: int | None = None,
        batch_size: int = 4,
        precision: Precision = "fp32",
        denoise: Denoise = "none",
        denoise_strength: float | None = None,
        clip_highlights: int | None = None,
    ) -> None:
        check_denoise(denoise, denoise_strength)
        self.denoise: Denoise = denoise
        self.denoise_strength = denoise_strength
        self.clip_highlights = check_clip_highlights(clip_highlights)
        if precision not in ("fp32", "bf16", "fp16"):
            raise ConfigError(f"precision must be 'fp32', 'bf16' or 'fp16', got {precision!r}")
        if size is not None and size < 4:
            raise ConfigError(f"size must be at least 4, got {size}")
        self.device = resolve_device(device)
        self.generator = generator.to(self.device).eval()
        for domain in (src, dst):
            generator._check_domain(domain)
        self.src, self.dst = src, dst
        self.size = size
        self.batch_size = max(1, int(batch_size))
        self.precision: Precision = precision

    @classmethod
    def from_todaygan(cls, directory: str | os.PathLike[str], epoch: int | str = 150, *, device: str = "auto",
                      src: int = NIGHT, dst: int = DAY, size: int | None = None,
                      precision: Precision = "fp32", **config: Any) -> Translator:
        """Load a checkpoint folder written by the original ToDayGAN code.

        Args:
            directory: folder with ``{epoch}_net_G0.pth`` ... (encoders first, then decoders).
            epoch: the epoch prefix of the files.
            **config: :class:`GeneratorConfig` fields (e.g. ``ngf=64``); inferred from the
                files when omitted.

        Example:
            >>> # The published RobotCar model: Translator.from_todaygan("checkpoints/robotcar_2day", 150)
        """
        import inspect

        from nightday.translate._checkpoint import load_original_generator

        # Translator options (batch_size, denoise...) may come through **config too, e.g. from
        # from_checkpoint(folder, batch_size=8): only the rest are architecture fields.
        own = set(inspect.signature(cls.__init__).parameters) - {"self", "generator"}
        options = {k: config.pop(k) for k in list(config) if k in own}
        gen_config = GeneratorConfig.from_dict(config) if config else None
        generator = load_original_generator(directory, epoch, gen_config)
        return cls(generator, device=device, src=src, dst=dst, size=size, precision=precision, **options)

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike[str], **kwargs: Any) -> Translator:
        """Load a nightday checkpoint: a ``.safetensors`` generator file, a training run
        folder (its latest checkpoint), or an original ToDayGAN folder.

        The options saved with the generator (its pre-step: ``denoise``, ``denoise_strength``,
        ``clip_highlights``; ``size``) are restored, and ``kwargs`` override them. A training run's
        checkpoints record the run's pre-step; one written before they did (nightday 0.1.x) takes
        the pre-step of the ``train_config`` it carries.

        Raises:
            CheckpointError: none of those (a missing file, or a folder of something else).

        Example:
            >>> import tempfile, pathlib
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)), device="cpu", denoise="nlm")
            >>> path = t.save(pathlib.Path(tempfile.mkdtemp()) / "t.safetensors")
            >>> Translator.from_checkpoint(path).denoise, Translator.from_checkpoint(path, denoise="none").denoise
            ('nlm', 'none')
        """
        from nightday.translate._checkpoint import load_generator, original_epochs, read_metadata

        path = run_checkpoint(path)
        if path.is_dir():
            if epochs := original_epochs(path):
                return cls.from_todaygan(path, epochs[-1], **kwargs)
            raise CheckpointError(f"{path}: a folder with neither checkpoints/latest_generator.safetensors (a nightday "
                                  "training run) nor {epoch}_net_G*.pth files (original ToDayGAN); give one of those "
                                  "or a .safetensors generator or translator file")
        options = _options_of(read_metadata(path).get("extra", {}))
        options.update(kwargs)
        return cls(load_generator(path), **options)

    @classmethod
    def pretrained(cls, name: str, **kwargs: Any) -> Translator:
        """A translator shipped with nightday, by name (see :data:`PRETRAINED`).

        Args:
            name: a key of :data:`PRETRAINED` (``"gardens-point"``: the demo's).
            **kwargs: translator options (``device``, ``batch_size``...).

        Raises:
            CheckpointError: no translator of that name.

        Example:
            >>> Translator.pretrained("gardens-point", device="cpu").denoise in ("none", "nlm", "gaussian")
            True
        """
        from nightday.translate._pretrained import pretrained_path

        return cls.from_checkpoint(pretrained_path(name), **kwargs)

    def cache_key(self) -> str:
        """A short hash of everything that decides :meth:`translate`'s output: the generator's
        architecture and weights, the domains, ``size``, ``precision`` and the pre-step.

        Resumable jobs (``Localizer.localize(cache_dir=...)``, ``nightday localize``) keep query
        vectors under it, so another translator, or the same one with another pre-step, never
        reuses them.

        Example:
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2)), device="cpu")
            >>> t.cache_key() == Translator(t.generator, device="cpu").cache_key() != Translator(
            ...     t.generator, device="cpu", denoise="nlm").cache_key()
            True
        """
        import hashlib

        options = {"config": self.generator.config.to_json(), "src": self.src, "dst": self.dst, "size": self.size,
                   "precision": self.precision, "denoise": self.denoise, "clip_highlights": self.clip_highlights,
                   "denoise_strength": check_denoise(self.denoise, self.denoise_strength)
                   if self.denoise != "none" else None}
        digest = hashlib.sha1(json.dumps(options, sort_keys=True).encode())
        for name, tensor in sorted(self.generator.state_dict().items()):
            digest.update(name.encode())
            digest.update(tensor.detach().to("cpu").contiguous().reshape(-1).view(torch.uint8).numpy().tobytes())
        return digest.hexdigest()[:16]

    def save(self, path: str | os.PathLike[str], extra: dict[str, Any] | None = None) -> Path:
        """Save the generator and the translator's options (size, denoising) as one safetensors file.

        Example:
            >>> import tempfile, pathlib
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=2)), device="cpu", denoise="gaussian")
            >>> p = t.save(pathlib.Path(tempfile.mkdtemp()) / "t.safetensors")
            >>> Translator.from_checkpoint(p, device="cpu").denoise
            'gaussian'
        """
        from nightday.translate._checkpoint import save_generator

        options = saved_options(self.size, self.denoise, self.denoise_strength, self.clip_highlights)
        return save_generator(self.generator, path, extra={**(extra or {}), "translator": options})

    def _autocast(self) -> contextlib.AbstractContextManager[Any]:
        return autocast(self.device, self.precision)

    def translate_tensor(self, x: torch.Tensor, src: int | None = None, dst: int | None = None) -> torch.Tensor:
        """Translate an ``(N, 3, H, W)`` batch in [-1, 1]; any H, W (padded to the generator's multiple, cropped back).

        Returns a float32 tensor on the same device as ``x``.

        Example:
            >>> import torch
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)))
            >>> t.translate_tensor(torch.zeros(2, 3, 30, 41)).shape  # padded to a multiple of 4, cropped back
            torch.Size([2, 3, 30, 41])
        """
        if x.ndim != 4 or x.shape[1] != self.generator.config.in_channels:
            raise ShapeError("Translator input", tuple(x.shape), f"(N, {self.generator.config.in_channels}, H, W)")
        src = self.src if src is None else src
        dst = self.dst if dst is None else dst
        origin = x.device
        x = x.to(self.device, torch.float32)
        h0, w0 = x.shape[-2:]
        if self.size is not None and min(h0, w0) != self.size:
            scale = self.size / min(h0, w0)
            x = F.interpolate(x, size=(max(4, round(h0 * scale)), max(4, round(w0 * scale))), mode="bicubic",
                              align_corners=False).clamp(-1, 1)
        padded, h, w = _pad_to_multiple(x, self.generator.config.multiple)
        with torch.inference_mode(), self._autocast():
            y = self.generator(padded, src=src, dst=dst)
        y = y.float()[..., :h, :w]
        if y.shape[-2:] != (h0, w0):
            y = F.interpolate(y, size=(h0, w0), mode="bicubic", align_corners=False).clamp(-1, 1)
        return y.to(origin)

    def prepare(self, image: ImageLike) -> np.ndarray:
        """The RGB uint8 image the generator is given: read, then the configured denoising and clipping.

        Example:
            >>> import numpy as np
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)), clip_highlights=200)
            >>> int(t.prepare(np.full((24, 32, 3), 250, np.uint8)).max())
            200
        """
        return pre_step(read_rgb(image), self.denoise, self.denoise_strength, self.clip_highlights)

    def translate(self, image: ImageLike) -> np.ndarray:
        """Translate one image (path, PIL, numpy) into an RGB uint8 array of the same size.

        Example:
            >>> import numpy as np
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)))
            >>> day = t.translate(np.zeros((30, 41, 3), np.uint8))
            >>> day.shape, day.dtype
            ((30, 41, 3), dtype('uint8'))
        """
        return to_image(self.translate_tensor(to_tensor(self.prepare(image))))

    def translate_with_flip(self, image: ImageLike) -> tuple[np.ndarray, np.ndarray]:
        """Dual evaluation: the translation of the image and of its left-right mirror.

        The second image is the translation of the flipped input, *not* flipped back
        (retrieval then matches it as a second query).

        Example:
            >>> import numpy as np
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)), device="cpu")
            >>> day, mirrored_day = t.translate_with_flip(np.zeros((24, 40, 3), np.uint8))
            >>> day.shape == mirrored_day.shape == (24, 40, 3)
            True
        """
        x = to_tensor(self.prepare(image))
        both = self.translate_tensor(torch.cat([x, torch.flip(x, dims=[3])]))
        return to_image(both[0]), to_image(both[1])

    def translate_many(self, images: Sequence[ImageLike]) -> Iterator[np.ndarray]:
        """Translate images in batches (same-size images share a forward), in input order.

        Raises:
            ConfigError: ``images`` is one image or one path, not a sequence of them.

        Example:
            >>> import numpy as np
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)))
            >>> [im.shape for im in t.translate_many([np.zeros((32, 48, 3), np.uint8)])]
            [(32, 48, 3)]
        """
        image_sequence(images)
        batch: list[torch.Tensor] = []

        def flush() -> Iterator[np.ndarray]:
            if not batch:
                return
            sizes = {tuple(t.shape[-2:]) for t in batch}
            groups = [torch.cat(batch)] if len(sizes) == 1 else batch
            for group in groups:
                for out in self.translate_tensor(group):
                    yield to_image(out)
            batch.clear()

        for image in images:
            batch.append(to_tensor(self.prepare(image)))
            if len(batch) >= self.batch_size:
                yield from flush()
        yield from flush()

    def translate_directory(self, in_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                            overwrite: bool = False, progress: bool | None = None,
                            suffix: str = ".png") -> list[Path]:
        """Translate every image under ``in_dir`` into ``out_dir`` (same relative paths).

        Finished files are skipped unless ``overwrite``; each output is written
        atomically, so an interrupted run resumes cleanly. Unreadable images are
        logged and skipped. ``out_dir/.nightday-translate.json`` records which translator
        wrote the folder (:meth:`cache_key`), so that a rerun with another translator, or the
        same one with another pre-step or size, does not keep the first one's outputs as if
        they were its own.

        Returns:
            The output paths written or already present, in input order.

        Raises:
            DatasetError: two inputs would be written to the same file (``a.jpg`` and
                ``a.png`` both to ``a.png``), ``out_dir`` is ``in_dir``, or ``out_dir`` holds
                translations by another translator (without ``overwrite``), before anything is
                translated. An ``out_dir`` inside ``in_dir`` is left out of the inputs.

        Example:
            >>> import tempfile, pathlib, numpy as np
            >>> from PIL import Image
            >>> night, day = pathlib.Path(tempfile.mkdtemp()), pathlib.Path(tempfile.mkdtemp()) / "day"
            >>> Image.fromarray(np.zeros((24, 32, 3), np.uint8)).save(night / "n0.jpg")
            >>> t = Translator(ComboGenerator(GeneratorConfig(ngf=4, n_blocks=1)), device="cpu")
            >>> [p.name for p in t.translate_directory(night, day, progress=False)]
            ['n0.png']
            >>> [p.name for p in t.translate_directory(night, day, progress=False)]  # a rerun keeps what is done
            ['n0.png']
        """
        return self._translate_directory(in_dir, out_dir, overwrite=overwrite, progress=progress, suffix=suffix)[0]

    def _translate_directory(self, in_dir: str | os.PathLike[str], out_dir: str | os.PathLike[str], *,
                             overwrite: bool, progress: bool | None,
                             suffix: str) -> tuple[list[Path], list[tuple[Path, str]]]:
        """:meth:`translate_directory`'s work: ``(outputs written or present, (input, error) per input
        skipped as unreadable)``."""
        from PIL import Image

        from nightday._progress import show_progress
        from nightday.errors import ImageReadError

        in_dir, out_dir = Path(in_dir), Path(out_dir)
        sources = directory_inputs(in_dir, out_dir)
        outputs = [out_dir / src.relative_to(in_dir).with_suffix(suffix) for src in sources]
        first: dict[Path, Path] = {}
        for source, output in zip(sources, outputs):
            if (other := first.setdefault(output, source)) != source:
                raise DatasetError(f"{other} and {source} would both be translated to {output}; rename one of them "
                                   "or translate them from separate folders")
        check_output(out_dir, file=False)
        done: list[Path] = [o for o in outputs if o.is_file() and not overwrite]
        self._claim_output_folder(out_dir, kept=len(done), replacing=overwrite)
        present = set(done)
        todo = [(s, o) for s, o in zip(sources, outputs) if o not in present]
        logger.info("%d images, %d already translated", len(sources), len(done))
        from tqdm.auto import tqdm

        skipped: list[tuple[Path, str]] = []
        for source, target in tqdm(todo, desc="translate", unit="img", disable=not show_progress(progress)):
            try:
                result = self.translate(source)
            except ImageReadError as exc:
                logger.warning("skipped %s: %s", source, exc)
                skipped.append((source, str(exc)))
                continue
            target.parent.mkdir(parents=True, exist_ok=True)
            with atomic_write(target) as handle:
                Image.fromarray(result).save(handle, format=suffix.lstrip(".").upper().replace("JPG", "JPEG"))
            done.append(target)
        written = set(done)
        stale = [o for o in outputs if o.is_file() and o not in written]  # of inputs unreadable now
        if overwrite and not stale:  # every output is now this translator's: a later run may resume the folder
            self._claim_output_folder(out_dir, kept=0, replacing=False)
        order = {o: i for i, o in enumerate(outputs)}
        return sorted(done, key=lambda p: order[p]), skipped

    def _claim_output_folder(self, out_dir: Path, kept: int, replacing: bool) -> None:
        """Record this translator as the writer of ``out_dir``, after checking that the ``kept``
        finished outputs there are its own (the folder's record says which translator wrote them).
        ``replacing``: an overwriting run starts, after which, until it ends, the folder mixes two
        translators' files, so a run that would keep them is refused.

        Raises:
            DatasetError: ``kept`` outputs by another translator, or of an unfinished overwrite.
        """
        record_path = out_dir / _FOLDER_RECORD
        key = self.cache_key()
        recorded: dict[str, Any] = {}
        if record_path.is_file():
            try:
                recorded = json.loads(record_path.read_text(encoding="utf-8"))
            except (OSError, ValueError) as exc:
                raise DatasetError(f"{record_path}: unreadable record of the folder's translator ({exc}); remove it "
                                   "and rerun with --overwrite (overwrite=True) to redo the translations") from exc
        if kept and recorded.get("replacing"):
            raise DatasetError(f"{out_dir}: an overwriting run into this folder stopped before the end, so some of its "
                               "files are still another translator's; rerun with --overwrite (overwrite=True)")
        if kept and recorded.get("translator", key) != key:
            raise DatasetError(
                f"{out_dir} holds {kept} translations by another translator ({recorded.get('summary', '?')}, key "
                f"{recorded.get('translator')}; this one: {self._summary()}, key {key}); give another output folder, "
                "or --overwrite (overwrite=True) to translate them again")
        if kept and not recorded:
            logger.warning("%s holds %d translations that no record ties to a translator (written before nightday "
                           "recorded it): they are kept as this translator's; pass overwrite=True (--overwrite) to "
                           "redo them", out_dir, kept)
        if recorded.get("translator") != key or bool(recorded.get("replacing")) != replacing:
            out_dir.mkdir(parents=True, exist_ok=True)
            with atomic_write(record_path, "w") as handle:
                json.dump({"format": "nightday.translate_directory/1", "translator": key, "replacing": replacing,
                           "summary": self._summary(), "described": repr(self)}, handle, indent=1)

    def _summary(self) -> str:
        """A few words that tell translators apart in a message (the generator's size and the options)."""
        c = self.generator.config
        clip = f" + clip {self.clip_highlights}" if self.clip_highlights is not None else ""
        return (f"ngf {c.ngf}, {c.n_blocks} blocks{', residual' if c.residual else ''}, pre-step {self.denoise}{clip}, "
                f"size {self.size or 'native'}, {self.precision}")

    def __repr__(self) -> str:
        return (f"Translator({self.generator.config}, device={self.device}, src={self.src}, dst={self.dst}, "
                f"size={self.size}, precision={self.precision!r}, denoise={self.denoise!r}, "
                f"clip_highlights={self.clip_highlights})")
