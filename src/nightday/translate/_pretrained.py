"""Registry of the translators shipped inside nightday, with their provenance."""

from __future__ import annotations

from dataclasses import dataclass
from importlib import resources
from pathlib import Path

from nightday.errors import CheckpointError

__all__ = ["PretrainedTranslator", "PRETRAINED", "pretrained_path"]


@dataclass(frozen=True)
class PretrainedTranslator:
    """Where a shipped translator came from.

    Attributes:
        name: the registry key (``Translator.pretrained(name)``).
        package, filename: where the file lives inside the installed package.
        data: the training data.
        frames: which frames trained it, which chose it, and which it never saw.
        command: the exact command that trained it.
        training_time: wall time of that command, and the machine.
        licence: the weights' licence and the data's terms.

    Example:
        >>> PRETRAINED["gardens-point"].package
        'nightday.demo'
        >>> PRETRAINED["gardens-point"].path.name
        'translator.safetensors'
    """

    name: str
    package: str
    filename: str
    data: str
    frames: str
    command: str
    training_time: str
    licence: str

    @property
    def path(self) -> Path:
        """The translator's file in the installed package (to copy it, or to start a fine-tune from it).

        Raises:
            CheckpointError: the file is missing from the installation.

        Example:
            >>> from nightday.translate import Translator
            >>> path = PRETRAINED["gardens-point"].path
            >>> path.suffix, Translator.from_checkpoint(path, device="cpu").denoise
            ('.safetensors', 'nlm')
        """
        path = Path(str(resources.files(self.package).joinpath(self.filename)))
        if not path.is_file():
            raise CheckpointError(f"shipped translator {self.name!r} is missing from the installation ({path})")
        return path


_GARDENS_POINT = ("Gardens Point Walking (QUT; A. Glover 2014, doi 10.5281/zenodo.4590133): "
                  "night_right, day_left, day_right")
_LICENCE = "weights BSD-3-Clause (nightday); data terms of the Gardens Point dataset (not stated where found)"

#: The shipped translators by name. "gardens-point" is the demo's.
PRETRAINED: dict[str, PretrainedTranslator] = {
    "gardens-point-gan": PretrainedTranslator(
        name="gardens-point-gan",
        package="nightday.demo",
        filename="data/gan_translator.safetensors",
        data=_GARDENS_POINT,
        frames="trained on frames 000-049 (GAN, cycle, identity and forward terms); never saw 050-099",
        command="python examples/train_gardens_point.py --gardens-point ../shared/datasets/gardens_point "
                "--out runs/gardens_point --threads 1 --export src/nightday/demo/data/gan_translator.safetensors",
        training_time="49.5 min, 1 CPU thread of a 2-core x86_64 VM",
        licence=_LICENCE,
    ),
    "gardens-point": PretrainedTranslator(
        name="gardens-point",
        package="nightday.demo",
        filename="data/translator.safetensors",
        data=_GARDENS_POINT,
        frames="non-local means (h=5) pre-step, then a residual generator (identity at start) trained with the "
               "softmax retrieval loss on night_right 000-049 (positives / negatives: day_right + day_left "
               "000-049), the synthetic-night denoising terms on day_right + day_left 000-049 crops, a light "
               "forward term and weak GAN (gray + gradient discriminator views) and cycle terms on the same "
               "000-049 crops; step chosen on night_right 050-069 against all 100 day frames; never saw 070-099",
        command="python examples/train_gardens_point_retrieval.py train --gardens-point "
                "../shared/datasets/gardens_point --out runs/gan_ret --generator residual-small --denoise nlm "
                "--lambda-forward 1 --lambda-synthetic 1 --lambda-synthetic-vlad 1 --batch-size 4 --load-size 360 "
                "--lr 1e-4 --lambda-retrieval 1 --loss softmax --temperature 0.05 --validate-every 40 "
                "--lambda-gan 0.1 --lambda-cycle 1 --views L,G --minutes 55 --threads 1, then: "
                "python examples/train_gardens_point_retrieval.py export --run runs/gan_ret "
                "--out src/nightday/demo/data/translator.safetensors --denoise nlm (float16)",
        training_time="32.1 min to the chosen step 360 (validation included; the run went on to 55.1 min), 1 CPU "
                      "thread of a 2-core x86_64 VM shared with a second run",
        licence=_LICENCE,
    ),
}


def pretrained_path(name: str) -> Path:
    """The file of a shipped translator.

    Raises:
        CheckpointError: no translator of that name is shipped.

    Example:
        >>> pretrained_path("gardens-point").suffix
        '.safetensors'
    """
    entry = PRETRAINED.get(name)
    if entry is None:
        raise CheckpointError(f"no shipped translator named {name!r}; available: {', '.join(sorted(PRETRAINED))}")
    return entry.path
