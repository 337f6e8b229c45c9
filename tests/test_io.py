"""Image reading: every kind of input and every kind of bad input."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from PIL import Image

from nightday.errors import DatasetError, ImageReadError
from nightday.io import atomic_write, list_images, read_rgb, resize_max_side, rgb_to_gray_matlab


def test_real_jpeg(tokyo_pair: Path) -> None:
    rgb = read_rgb(tokyo_pair / "night_query.jpg")
    assert rgb.dtype == np.uint8 and rgb.ndim == 3 and rgb.shape[2] == 3


def test_png_16bit_rgba_gray(tmp_path: Path) -> None:
    ramp = (np.arange(64 * 64, dtype=np.uint32).reshape(64, 64) * 16).astype(np.uint16)
    Image.fromarray(ramp).save(tmp_path / "g16.png")
    rgb = read_rgb(tmp_path / "g16.png")
    assert rgb.shape == (64, 64, 3) and rgb.max() > 200  # scaled to 8 bits, not clipped
    rgba = np.zeros((8, 8, 4), np.uint8)
    rgba[..., 0] = 200
    Image.fromarray(rgba, "RGBA").save(tmp_path / "a.png")
    assert read_rgb(tmp_path / "a.png")[0, 0].tolist() == [200, 0, 0]
    Image.fromarray(np.full((5, 6), 9, np.uint8)).save(tmp_path / "gray.png")
    assert read_rgb(tmp_path / "gray.png").shape == (5, 6, 3)


def test_exif_rotation_applied(tmp_path: Path) -> None:
    img = Image.fromarray(np.zeros((10, 20, 3), np.uint8))
    exif = img.getexif()
    exif[0x0112] = 6  # rotate 90 CW on display
    img.save(tmp_path / "rot.jpg", exif=exif)
    assert read_rgb(tmp_path / "rot.jpg").shape == (20, 10, 3)


@pytest.mark.parametrize("content,match", [(b"", "empty"), (b"not an image at all", "not an image"),
                                           (None, "corrupt")])
def test_bad_files_name_the_file(tmp_path: Path, content: bytes | None, match: str) -> None:
    path = tmp_path / "bad.jpg"
    if content is None:
        Image.fromarray(np.zeros((64, 64, 3), np.uint8)).save(path)
        path.write_bytes(path.read_bytes()[:200])  # truncated JPEG
    else:
        path.write_bytes(content)
    with pytest.raises(ImageReadError, match=match) as info:
        read_rgb(path)
    assert str(path) in str(info.value)


def test_missing_file_and_bad_arrays(tmp_path: Path) -> None:
    with pytest.raises(ImageReadError, match="no such image file"):
        read_rgb(tmp_path / "nope.png")
    with pytest.raises(ImageReadError, match="expected an image array"):
        read_rgb(np.zeros((2, 2, 2), np.uint8))
    with pytest.raises(ImageReadError, match="cannot read an image"):
        read_rgb(42)  # type: ignore[arg-type]


def test_arrays_of_every_supported_kind() -> None:
    rgb = np.random.default_rng(0).integers(0, 256, (4, 5, 3)).astype(np.uint8)
    assert np.array_equal(read_rgb(rgb[:, :, :1]), np.repeat(rgb[:, :, :1], 3, axis=2))  # (H, W, 1)
    assert np.array_equal(read_rgb(rgb.astype(np.uint16) * 257), rgb)
    assert read_rgb(np.eye(3, dtype=bool))[:, :, 0].tolist() == [[255, 0, 0], [0, 255, 0], [0, 0, 255]]
    unit = rgb.astype(np.float64) / 255
    assert np.array_equal(read_rgb(unit), rgb) and np.array_equal(read_rgb(unit.astype(np.float32)), rgb)
    assert np.array_equal(read_rgb(rgb.astype(np.float32)), rgb)  # 0-255 floats
    # a [0, 1] image a bicubic resize pushed a little past 1 is still [0, 1], clipped (it read as 0-255: black)
    overshoot = unit.copy()
    overshoot[0, 0] = [1.08, -0.03, 0.5]
    assert read_rgb(overshoot)[0, 0].tolist() == [255, 0, 128] and np.array_equal(read_rgb(overshoot)[1:], rgb[1:])
    with pytest.raises(ImageReadError, match=r"down to -1.*\(x \+ 1\) / 2"):
        read_rgb(unit * 2 - 1)  # a generator's [-1, 1] output
    with pytest.raises(ImageReadError, match="up to 6.55e"):
        read_rgb(rgb.astype(np.float32) * 257)
    with pytest.raises(ImageReadError, match="NaN or inf"):
        read_rgb(np.full((2, 2), np.nan))
    with pytest.raises(ImageReadError, match="unsupported image dtype int64"):
        read_rgb(rgb.astype(np.int64))
    with pytest.raises(ImageReadError, match="the image is empty"):
        read_rgb(np.zeros((0, 4, 3), np.uint8))


def test_png_fast_path_gives_pil_pixels(tmp_path: Path, tokyo_pair: Path) -> None:
    """8-bit RGB PNGs go through OpenCV's decoder: PIL's pixels exactly; other PNGs, and files
    OpenCV cannot decode, go through PIL as before."""
    import cv2

    from nightday.io import _decode_png_rgb8, _pil_to_rgb

    def with_pil(path: Path) -> np.ndarray:
        with Image.open(path) as img:
            img.load()
            return _pil_to_rgb(img, str(path))

    rng = np.random.default_rng(0)
    noise = tmp_path / "noise.png"
    Image.fromarray(rng.integers(0, 256, (37, 53, 3), dtype=np.uint8)).save(noise, compress_level=9)
    for path in (tokyo_pair / "day_database.png", noise):
        assert _decode_png_rgb8(path, with_pil(path).shape[:2]) is not None  # the fast path is taken
        np.testing.assert_array_equal(read_rgb(path), with_pil(path))
    deep = tmp_path / "deep.png"  # 16-bit RGB: PIL's scaling, not OpenCV's
    cv2.imwrite(str(deep), rng.integers(0, 65536, (8, 9, 3), dtype=np.uint16))
    np.testing.assert_array_equal(read_rgb(deep), with_pil(deep))
    cut = tmp_path / "cut.png"
    cut.write_bytes(noise.read_bytes()[:-400])
    assert _decode_png_rgb8(cut, (37, 53)) is None
    with pytest.raises(ImageReadError, match="cut.png"):
        read_rgb(cut)


def test_gray_weights_and_resize() -> None:
    rgb = np.array([[[255, 0, 0], [0, 255, 0], [0, 0, 255]]], np.uint8)
    assert rgb_to_gray_matlab(rgb).tolist() == [[76, 150, 29]]
    assert resize_max_side(np.zeros((540, 960, 3), np.uint8), 640).shape == (360, 640, 3)
    small = np.zeros((100, 50, 3), np.uint8)
    assert resize_max_side(small, 640) is small


def test_gray_equals_the_float64_formula_on_every_colour() -> None:
    """The integer-exact gray conversion against MATLAB's float64 formula on all 2^24 colours
    (the 1,703 exact halves included, which float64 rounds either way)."""
    from nightday.io import _gray_float64

    v = np.arange(256, dtype=np.uint8)
    for red in np.array_split(v, 8):  # 8 slabs of 2M colours keep the float64 reference small
        r, g, b = np.meshgrid(red, v, v, indexing="ij")
        rgb = np.stack([r, g, b], -1).reshape(-1, 4096, 3)
        np.testing.assert_array_equal(rgb_to_gray_matlab(rgb), _gray_float64(rgb))
    assert rgb_to_gray_matlab(np.full((1, 1, 3), 255, np.uint8)).shape == (1, 1)


def test_list_images_and_empty_dir(tmp_path: Path) -> None:
    with pytest.raises(DatasetError, match="no images found"):
        list_images(tmp_path)
    with pytest.raises(DatasetError, match="no such directory"):
        list_images(tmp_path / "missing")


def test_list_images_follows_folder_links_but_not_loops(tmp_path: Path) -> None:
    data, work = tmp_path / "data", tmp_path / "work"
    (data / "night").mkdir(parents=True)
    (data / "night" / "b.jpg").write_bytes(b"x")
    (data / "night" / "back").symlink_to(data)  # a loop: night/back/night/back/...
    (work / "day").mkdir(parents=True)
    (work / "day" / "a.png").write_bytes(b"x")
    (work / "night").symlink_to(data / "night", target_is_directory=True)  # a dataset linked in
    names = [p.relative_to(work).as_posix() for p in list_images(work)]
    assert names == ["day/a.png", "night/b.jpg"]  # named through the link; the loop's way back is not entered
    assert [p.name for p in list_images(work / "night", recursive=False)] == ["b.jpg"]


def test_atomic_write_leaves_nothing_on_failure(tmp_path: Path) -> None:
    target = tmp_path / "out.bin"
    with pytest.raises(RuntimeError), atomic_write(target) as handle:
        handle.write(b"partial")
        raise RuntimeError("interrupted")
    assert not target.exists() and list(tmp_path.iterdir()) == []
