"""Image reading and atomic file writes shared by every nightday module.

All readers return RGB ``uint8`` arrays of shape ``(H, W, 3)`` (or gray ``(H, W)``)
whatever the source: a path (JPEG/PNG/..., EXIF orientation applied, 16-bit and
RGBA converted), a :class:`PIL.Image.Image`, or a numpy array.

Example:
    >>> import numpy as np
    >>> from nightday.io import read_rgb
    >>> read_rgb(np.zeros((4, 5), np.uint8)).shape
    (4, 5, 3)
"""

from __future__ import annotations

import contextlib
import os
import tempfile
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import IO, Any

import cv2
import numpy as np
from PIL import Image, ImageOps, UnidentifiedImageError

from nightday.errors import ConfigError, DatasetError, ImageReadError, OutputError

__all__ = [
    "IMAGE_SUFFIXES",
    "ImageLike",
    "atomic_write",
    "check_output",
    "image_name",
    "list_images",
    "read_rgb",
    "resize_max_side",
    "rgb_to_gray_matlab",
]

#: Anything nightday accepts as an image.
ImageLike = str | os.PathLike[str] | Image.Image | np.ndarray

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp", ".ppm", ".pgm")


def _describe(image: object) -> str:
    if isinstance(image, (str, os.PathLike)):
        return str(image)
    return f"<{type(image).__name__}>"


def _array_to_rgb(array: np.ndarray, source: str) -> np.ndarray:
    if array.ndim == 3 and array.shape[2] == 1:
        array = array[:, :, 0]
    if array.ndim not in (2, 3) or (array.ndim == 3 and array.shape[2] not in (3, 4)):
        raise ImageReadError(
            f"{source}: expected an image array of shape (H, W), (H, W, 3) or (H, W, 4), "
            f"got {array.shape}"
        )
    if array.size == 0:
        raise ImageReadError(f"{source}: the image is empty (shape {array.shape})")
    if array.dtype == np.uint16:
        array = (array.astype(np.float32) / 257.0 + 0.5).astype(np.uint8)
    elif array.dtype == np.bool_:
        array = array.astype(np.uint8) * 255
    elif np.issubdtype(array.dtype, np.floating):
        array = _float_to_uint8(array, source)
    elif array.dtype != np.uint8:
        raise ImageReadError(
            f"{source}: unsupported image dtype {array.dtype}; pass uint8, uint16 or float in [0, 1]"
        )
    if array.ndim == 2:
        array = np.repeat(array[:, :, None], 3, axis=2)
    elif array.shape[2] == 4:
        array = array[:, :, :3]
    return np.ascontiguousarray(array)


#: A float image whose maximum is at most this is read as [0, 1]: values a little above 1 are the
#: overshoot of a bicubic resize or a sharpening of a [0, 1] image (clipped), not a 0-255 image, which
#: would be all but black at such a maximum.
_UNIT_FLOAT_MAX = 2.0


def _float_to_uint8(array: np.ndarray, source: str) -> np.ndarray:
    """A float image in [0, 1] (or 0-255) as uint8; ranges that are neither are refused, not clipped."""
    if not np.isfinite(array).all():
        raise ImageReadError(f"{source}: float image contains NaN or inf values")
    low, high = float(array.min()), float(array.max())
    if low < -0.5:
        raise ImageReadError(f"{source}: float image has values down to {low:.3g}; pass values in [0, 1] "
                             "(a [-1, 1] tensor: (x + 1) / 2) or 0-255")
    if high > 255.5:
        raise ImageReadError(f"{source}: float image has values up to {high:.3g}; pass values in [0, 1] or "
                             "0-255 (16-bit data as a uint16 array)")
    scale = 255.0 if high <= _UNIT_FLOAT_MAX else 1.0
    return np.clip(array * scale + 0.5, 0, 255).astype(np.uint8)


def _pil_to_rgb(img: Image.Image, source: str) -> np.ndarray:
    img = ImageOps.exif_transpose(img)
    if img.mode in ("I;16", "I;16B", "I;16L", "I"):
        array = np.asarray(img, dtype=np.int64)
        maximum = 65535 if img.mode.startswith("I;16") or array.max(initial=0) > 255 else 255
        return _array_to_rgb((array.astype(np.float64) * (255.0 / maximum) + 0.5).astype(np.uint8), source)
    if img.mode in ("RGBA", "LA", "PA") or (img.mode == "P" and "transparency" in img.info):
        img = img.convert("RGBA")
    elif img.mode != "RGB":
        img = img.convert("RGB")
    return _array_to_rgb(np.asarray(img), source)


def _is_plain_rgb8_png(img: Image.Image) -> bool:
    """An 8-bit RGB PNG without EXIF (PIL's header): nothing for :func:`_pil_to_rgb` to convert."""
    tile = getattr(img, "tile", [])  # an ImageFile's (a file just opened)
    if img.format != "PNG" or img.mode != "RGB" or "exif" in img.info or len(tile) != 1:
        return False
    args = tile[0][3]
    return (args[0] if isinstance(args, tuple) else args) == "RGB"  # "RGB;16B" is a 16-bit file


def _decode_png_rgb8(path: Path, shape: tuple[int, int]) -> np.ndarray | None:
    """OpenCV's PNG decoder on a file :func:`_is_plain_rgb8_png` accepted, or ``None`` if it fails.

    PNG is lossless, so these are the pixels PIL decodes (test), 1.5 ms sooner at 640x480
    (8.0 against 9.5 ms). Anything it cannot decode goes back to PIL, whose errors name the problem.
    """
    bgr = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if bgr is None or bgr.shape != (*shape, 3):
        return None
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def read_rgb(image: ImageLike) -> np.ndarray:
    """Read any supported image into an RGB ``uint8`` array.

    Args:
        image: a file path, a PIL image, or a numpy array (gray ``(H, W)``, RGB or
            RGBA; ``uint8``, ``uint16``, ``bool`` or float in [0, 1]: a float maximum up to 2 is
            taken as [0, 1] with a resize's overshoot, clipped, and a larger one as 0-255;
            values below -0.5 or above 255.5 are refused).

    Returns:
        A C-contiguous ``(H, W, 3)`` ``uint8`` array. EXIF orientation is applied,
        16-bit data is scaled to 8 bits, alpha is dropped, gray is replicated.

    Raises:
        ImageReadError: the file is missing, empty, not an image, or corrupt; or the
            array has an unsupported shape, dtype or float range. The message names the input.

    Example:
        >>> import numpy as np
        >>> read_rgb(np.full((2, 2, 4), 7, np.uint8))[0, 0].tolist()
        [7, 7, 7]
    """
    if isinstance(image, np.ndarray):
        return _array_to_rgb(image, "<array>")
    if isinstance(image, Image.Image):
        return _pil_to_rgb(image, "<PIL image>")
    if not isinstance(image, (str, os.PathLike)):
        raise ImageReadError(
            f"cannot read an image from {type(image).__name__}; pass a path, a PIL image or a numpy array"
        )
    path = Path(image)
    if not path.is_file():
        raise ImageReadError(f"{path}: no such image file")
    if path.stat().st_size == 0:
        raise ImageReadError(f"{path}: the file is empty")
    try:
        with Image.open(path) as img:
            if _is_plain_rgb8_png(img):
                fast = _decode_png_rgb8(path, (img.height, img.width))
                if fast is not None:
                    return fast
            img.load()
            return _pil_to_rgb(img, str(path))
    except UnidentifiedImageError as exc:
        raise ImageReadError(f"{path}: not an image file PIL can decode") from exc
    except Image.DecompressionBombError as exc:
        raise ImageReadError(
            f"{path}: {exc}. Shrink the image first, or raise PIL.Image.MAX_IMAGE_PIXELS if it is trusted"
        ) from exc
    except (OSError, SyntaxError, ValueError) as exc:
        raise ImageReadError(f"{path}: corrupt or truncated image ({exc})") from exc


def rgb_to_gray_matlab(rgb: np.ndarray) -> np.ndarray:
    """MATLAB ``rgb2gray`` as the DenseVLAD reference uses it.

    ``round(0.2989 R + 0.5870 G + 0.1140 B)`` as ``uint8``, with the float64 arithmetic of
    ``rgb @ weights`` deciding the exact halves.

    Args:
        rgb: ``(H, W, 3)`` ``uint8`` array.

    Returns:
        ``(H, W)`` ``uint8`` array.

    Example:
        >>> import numpy as np
        >>> int(rgb_to_gray_matlab(np.full((1, 1, 3), 200, np.uint8))[0, 0])
        200
    """
    # 10^4 x the weighted sum is an integer below 2^24, so float32 holds it and every partial
    # sum exactly, in any order; (n + 5000) / 10^4 is then at least 10^-4 away from an integer,
    # which float32 division cannot cross, except at the exact halves (1,703 of the 2^24
    # colours), where the float64 value lies a rounding error either side of k + 0.5 and
    # decides. Identical to the float64 formula on every colour (test), 3.6x faster.
    scaled = cv2.transform(np.ascontiguousarray(rgb).astype(np.float32), _GRAY_WEIGHTS_E4).reshape(rgb.shape[:2])
    scaled += np.float32(5000.0)
    gray = np.floor(scaled / np.float32(10000.0))
    halves = gray * np.float32(10000.0) == scaled
    out = gray.astype(np.uint8)
    if halves.any():
        out[halves] = _gray_float64(rgb[halves])
    return out


_GRAY_WEIGHTS = np.array([0.2989, 0.5870, 0.1140], dtype=np.float64)
_GRAY_WEIGHTS_E4 = np.array([[2989.0, 5870.0, 1140.0]], dtype=np.float32)


def _gray_float64(rgb: np.ndarray) -> np.ndarray:
    """``round(rgb @ weights)`` in float64 on ``(..., 3)`` uint8: the reference's own arithmetic."""
    return np.clip(np.round(rgb.astype(np.float64) @ _GRAY_WEIGHTS), 0, 255).astype(np.uint8)


def resize_max_side(rgb: np.ndarray, max_side: int | None) -> np.ndarray:
    """Shrink so the longer side is at most ``max_side`` (PIL bicubic, like the reference).

    Images already small enough are returned unchanged; images are never enlarged.

    Args:
        rgb: ``(H, W, 3)`` ``uint8`` array.
        max_side: the cap, or ``None`` for no resizing.

    Returns:
        The (possibly) resized ``uint8`` array.

    Example:
        >>> import numpy as np
        >>> resize_max_side(np.zeros((480, 1280, 3), np.uint8), 640).shape
        (240, 640, 3)
    """
    if max_side is None:
        return rgb
    h, w = rgb.shape[:2]
    longer = max(h, w)
    if longer <= max_side:
        return rgb
    scale = max_side / longer
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return np.asarray(Image.fromarray(rgb).resize(size, Image.Resampling.BICUBIC))


def _walk(root: Path) -> Iterator[Path]:
    """Every file below ``root``, through links to folders; a link to a folder that is already
    among the current folder's ancestors (a loop) is not entered."""
    ancestors = {str(root): frozenset([os.path.realpath(root)])}
    for folder, subfolders, files in os.walk(root, followlinks=True):
        inside = ancestors.pop(folder)
        kept = []
        for name in subfolders:
            real = os.path.realpath(os.path.join(folder, name))
            if real not in inside:
                kept.append(name)
                ancestors[os.path.join(folder, name)] = inside | {real}
        subfolders[:] = kept
        yield from (Path(folder) / name for name in files)


def list_images(directory: str | os.PathLike[str], recursive: bool = True) -> list[Path]:
    """Sorted image files in a directory.

    Args:
        directory: the folder to scan.
        recursive: also scan sub-folders, following links to folders (as datasets are often
            linked into a workspace) but not a link back into a folder it is already inside.

    Returns:
        The paths, sorted by their path relative to ``directory`` (through any link, not
        resolved: the names hloc and kapture would give them).

    Raises:
        DatasetError: the directory does not exist or holds no image.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp()); (d / "a.png").write_bytes(b"x") and None
        >>> [p.name for p in list_images(d)]
        ['a.png']
    """
    root = Path(directory)
    if not root.is_dir():
        raise DatasetError(f"{root}: no such directory")
    candidates = _walk(root) if recursive else root.iterdir()
    files = sorted(p for p in candidates if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES)
    if not files:
        raise DatasetError(
            f"{root}: no images found (looked for {', '.join(IMAGE_SUFFIXES)}"
            f"{' recursively' if recursive else ''})"
        )
    return files


def image_sequence(images: Sequence[ImageLike], argument: str = "images") -> Sequence[ImageLike]:
    """``images`` itself, once it is checked to be a sequence of images and not one image or a folder.

    A path, an image array or a dict given where a list of images is expected would otherwise be
    iterated: a folder's path character by character, an array row by row (each row read as a
    one-pixel-high image), a dict by its keys; the first two fail on every item or, worse, give
    one output per row.

    Raises:
        ConfigError: ``images`` is one path, one PIL image, one image array (2-D, or 3-D with 1, 3 or 4
            channels last) or a mapping; the message says what to pass instead.

    Example:
        >>> import numpy as np
        >>> len(image_sequence([np.zeros((8, 8), np.uint8)]))
        1
        >>> image_sequence("photos/")
        Traceback (most recent call last):
        ...
        nightday.errors.ConfigError: images: got one path ('photos/') where a sequence of images is expected; \
pass [path] for one image, or nightday.io.list_images(path) for a folder's images
    """
    if isinstance(images, (str, os.PathLike)):
        raise ConfigError(f"{argument}: got one path ({str(images)!r}) where a sequence of images is expected; "
                          "pass [path] for one image, or nightday.io.list_images(path) for a folder's images")
    if isinstance(images, Image.Image) or (
            isinstance(images, np.ndarray) and (images.ndim == 2 or (images.ndim == 3 and images.shape[2] in (1, 3, 4)))):
        shape = images.size[::-1] if isinstance(images, Image.Image) else images.shape
        raise ConfigError(f"{argument}: got one image of shape {tuple(shape)} where a sequence of images is "
                          "expected; pass [image]")
    if isinstance(images, Mapping):
        raise ConfigError(f"{argument}: got a mapping, whose iteration gives its keys; pass list(d.values()) "
                          "(and, where the call takes them, names=list(d))")
    return images


def image_name(image: ImageLike, root: str | os.PathLike[str] | None = None, index: int = 0) -> str:
    """A stable name for an image: its path relative to ``root``, else a placeholder.

    Example:
        >>> image_name("/data/db/a.jpg", "/data")
        'db/a.jpg'
    """
    if isinstance(image, (str, os.PathLike)):
        path = Path(image)
        if root is not None:
            with contextlib.suppress(ValueError):
                return path.relative_to(root).as_posix()
        return path.as_posix()
    return f"image_{index:06d}"


@contextlib.contextmanager
def atomic_write(path: str | os.PathLike[str], mode: str = "wb") -> Iterator[IO[Any]]:
    """Write a file so that readers never see a partial one.

    The data goes to a temporary file in the same folder, which is renamed over
    ``path`` only when the block finishes without an exception.

    Example:
        >>> import tempfile, pathlib
        >>> p = pathlib.Path(tempfile.mkdtemp()) / "x.txt"
        >>> with atomic_write(p, "w") as f:
        ...     _ = f.write("done")
        >>> p.read_text()
        'done'
    """
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp, 0o666 & ~umask)  # mkstemp makes 0600 files; give the usual permissions
    try:
        with os.fdopen(fd, mode) as handle:
            yield handle
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, target)
    except BaseException:
        with contextlib.suppress(FileNotFoundError):
            os.unlink(tmp)
        raise


def check_output(path: str | os.PathLike[str], file: bool = True) -> Path:
    """Check, before any work, that ``path`` can be written: a file (``file=True``) or a folder.

    Creates missing parent folders.

    Raises:
        OutputError: ``path`` is a directory where a file is wanted (or the reverse), or its
            folder cannot be created or written.

    Example:
        >>> import tempfile, pathlib
        >>> d = pathlib.Path(tempfile.mkdtemp())
        >>> check_output(d / "sub" / "vectors.npy").name
        'vectors.npy'
    """
    target = Path(path)
    if file and target.is_dir():
        raise OutputError(f"{target}: is a directory; give a file name")
    if not file and target.exists() and not target.is_dir():
        raise OutputError(f"{target}: exists and is not a directory")
    folder = target.parent if file else target
    try:
        folder.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise OutputError(f"{folder}: cannot create the output folder ({exc.strerror or exc})") from exc
    if not os.access(folder, os.W_OK):
        raise OutputError(f"{folder}: not writable; choose another output location")
    return target
