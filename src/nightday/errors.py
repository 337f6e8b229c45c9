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
    """

    def __reduce__(self) -> tuple[object, ...]:
        return (_rebuild, (type(self), str(self)), dict(self.__dict__))


def _rebuild(cls: type[NightdayError], message: str) -> NightdayError:
    error = cls.__new__(cls)
    Exception.__init__(error, message)
    return error


class OutputError(NightdayError, OSError):
    """An output path cannot be written (a directory where a file is wanted, no permission...)."""


class ImageReadError(NightdayError, ValueError):
    """An image could not be read or decoded (missing, empty, corrupt, not an image)."""


class ImageTooSmallError(NightdayError, ValueError):
    """An image is smaller than the operation needs (e.g. one dense SIFT footprint)."""


class ShapeError(NightdayError, ValueError):
    """An array or tensor has the wrong shape; the message carries actual and expected shapes."""

    def __init__(self, what: str, actual: object, expected: object, hint: str = "") -> None:
        self.actual = actual
        self.expected = expected
        message = f"{what}: expected shape {expected}, got {actual}"
        if hint:
            message += f". {hint}"
        super().__init__(message)


class VocabularyError(NightdayError, ValueError):
    """A visual vocabulary is malformed or does not fit the descriptors."""


class PCAError(NightdayError, ValueError):
    """A PCA-whitening is unfitted, malformed or fitted for another dimension."""


class CheckpointError(NightdayError, ValueError):
    """A checkpoint is missing, malformed or written for another architecture."""


class ConfigError(NightdayError, ValueError):
    """A configuration value is invalid."""


class PoseFileError(NightdayError, ValueError):
    """A pose, pairs or reconstruction file does not parse; the message names file and line."""


class DatasetError(NightdayError, ValueError):
    """A dataset or image folder is missing, empty or inconsistent."""
