"""Exception hierarchy of nightday.

Every error raised on purpose by nightday derives from :class:`NightdayError`,
so ``except nightday.errors.NightdayError`` catches them all. Messages name the
offending input and say what to do.

Example:
    >>> from nightday.errors import NightdayError, ImageReadError
    >>> issubclass(ImageReadError, NightdayError)
    True
"""

from __future__ import annotations

__all__ = [
    "CheckpointError",
    "ConfigError",
    "DatasetError",
    "ImageReadError",
    "ImageTooSmallError",
    "NightdayError",
    "OutputError",
    "PCAError",
    "PoseFileError",
    "ShapeError",
    "VocabularyError",
]


class NightdayError(Exception):
    """Base class of every error nightday raises on purpose.

    Every subclass pickles as itself with its message (a worker process's error reaches
    the parent with its type), whatever its constructor takes.

    Example:
        >>> import pickle
        >>> from nightday.translate import TrainConfig
        >>> try:
        ...     TrainConfig(retrieval_loss="l2")
        ... except NightdayError as error:
        ...     type(pickle.loads(pickle.dumps(error))).__name__
        'ConfigError'
    """

    def __reduce__(self) -> tuple[object, ...]:
        return (_rebuild, (type(self), str(self)), dict(self.__dict__))


def _rebuild(cls: type[NightdayError], message: str) -> NightdayError:
    error = cls.__new__(cls)
    Exception.__init__(error, message)
    return error


class OutputError(NightdayError, OSError):
    """An output path cannot be written (a directory where a file is wanted, no permission...).

    Example:
        >>> import tempfile
        >>> from nightday.io import check_output
        >>> try:
        ...     check_output(tempfile.mkdtemp())
        ... except OSError as error:  # an OutputError is an OSError too
        ...     str(error).endswith("is a directory; give a file name")
        True
    """


class ImageReadError(NightdayError, ValueError):
    """An image could not be read or decoded (missing, empty, corrupt, not an image).

    Example:
        >>> from nightday.io import read_rgb
        >>> try:
        ...     read_rgb("no_such_image.jpg")
        ... except ImageReadError as error:
        ...     str(error)
        'no_such_image.jpg: no such image file'
    """


class ImageTooSmallError(NightdayError, ValueError):
    """An image is smaller than the operation needs (e.g. one dense SIFT footprint).

    Example:
        >>> import numpy as np
        >>> from nightday.vlad import DenseVLAD
        >>> try:
        ...     DenseVLAD().encode(np.zeros((8, 8, 3), np.uint8))
        ... except ImageTooSmallError as error:
        ...     str(error).split(";")[0]
        'image of 8x8 pixels is smaller than one dense SIFT footprint (32x32 for sizes (4, 6, 8, 10))'
    """


class ShapeError(NightdayError, ValueError):
    """An array or tensor has the wrong shape; the message carries actual and expected shapes.

    Example:
        >>> import numpy as np
        >>> from nightday.retrieve import ReferenceIndex
        >>> try:
        ...     ReferenceIndex(4).search(np.zeros((1, 3), np.float32))
        ... except ShapeError as error:
        ...     str(error), error.expected
        ('queries: expected shape (Q, 4), got (1, 3)', '(Q, 4)')
    """

    def __init__(self, what: str, actual: object, expected: object, hint: str = "") -> None:
        self.actual = actual
        self.expected = expected
        message = f"{what}: expected shape {expected}, got {actual}"
        if hint:
            message += f". {hint}"
        super().__init__(message)


class VocabularyError(NightdayError, ValueError):
    """A visual vocabulary is malformed or does not fit the descriptors.

    Example:
        >>> import numpy as np
        >>> from nightday.vlad import Vocabulary
        >>> try:
        ...     Vocabulary(np.zeros(5, np.float32))
        ... except VocabularyError as error:
        ...     str(error)
        "vocabulary 'custom': centres must be a (K, D) array, got shape (5,)"
    """


class PCAError(NightdayError, ValueError):
    """A PCA-whitening is unfitted, malformed or fitted for another dimension.

    Example:
        >>> import numpy as np
        >>> from nightday.vlad import PCAWhitening
        >>> try:
        ...     PCAWhitening(dim=16).transform(np.zeros((1, 32), np.float32))
        ... except PCAError as error:
        ...     str(error)
        'PCAWhitening is not fitted; call fit(vectors) or PCAWhitening.load(path)'
    """


class CheckpointError(NightdayError, ValueError):
    """A checkpoint is missing, malformed or written for another architecture.

    Example:
        >>> from nightday.translate import Translator
        >>> try:
        ...     Translator.from_checkpoint("no_such_file.safetensors")
        ... except CheckpointError as error:
        ...     str(error)
        'no_such_file.safetensors: checkpoint file not found'
    """


class ConfigError(NightdayError, ValueError):
    """A configuration value is invalid.

    Example:
        >>> from nightday.translate import TrainConfig
        >>> try:
        ...     TrainConfig(retrieval_loss="l2")
        ... except ValueError as error:  # a ConfigError is a ValueError too
        ...     type(error).__name__, str(error)
        ('ConfigError', "retrieval_loss must be 'triplet' or 'softmax', got 'l2'")
    """


class PoseFileError(NightdayError, ValueError):
    """A pose, pairs or reconstruction file does not parse; the message names file and line.

    Example:
        >>> import pathlib, tempfile
        >>> from nightday.retrieve import read_poses
        >>> path = pathlib.Path(tempfile.mkdtemp()) / "poses.txt"
        >>> _ = path.write_text("a.jpg 1 2\\n")
        >>> try:
        ...     read_poses(path)
        ... except PoseFileError as error:
        ...     str(error).split(":", 1)[1]
        "1: expected 'name qw qx qy qz tx ty tz', got 3 fields"
    """


class DatasetError(NightdayError, ValueError):
    """A dataset or image folder is missing, empty or inconsistent.

    Example:
        >>> from nightday.retrieve import Localizer
        >>> try:
        ...     Localizer().build([])
        ... except DatasetError as error:
        ...     str(error)
        'no reference images given'
    """
