"""DenseVLAD end to end: fidelity to the VLFeat reference vectors, batches, errors."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nightday.errors import ImageReadError, ImageTooSmallError, PCAError, VocabularyError
from nightday.io import read_rgb
from nightday.vlad import DenseVLAD, DenseVLADConfig, PCAWhitening, Vocabulary
from nightday.vlad._pipeline import EncodeFailure


@pytest.mark.parametrize("name", ["day", "night"])
def test_vlad_matches_vlfeat_reference_tokyo(vlfeat_tokyo: dict[str, np.ndarray], name: str) -> None:
    # The reference input is the exact gray image given to phow; encode it directly.
    gray8 = np.round(vlfeat_tokyo[f"{name}_gray"] * 255).astype(np.uint8)
    v = DenseVLAD().encode(gray8)
    ref = vlfeat_tokyo[f"{name}_vlad"]
    cos = float(v @ ref / np.linalg.norm(ref))
    # Measured 0.9999998 (day) / 0.9999999 (night): descriptors differ from VLFeat only
    # by +-1 rounding in 0.02% of entries. 0.9999 leaves room for BLAS differences only.
    assert cos > 0.9999


def test_vlad_matches_reference_from_image_files(tokyo_pair: Path, vlfeat_tokyo: dict[str, np.ndarray]) -> None:
    v = DenseVLAD().encode(tokyo_pair / "day_database.png")  # 640x480: no resize, real decode path
    ref = vlfeat_tokyo["day_vlad"]
    assert float(v @ ref / np.linalg.norm(ref)) > 0.9999


def test_gardens_point_subset_matches_reference(gardens_point: Path) -> None:
    with np.load(gardens_point.parents[1] / "fixtures" / "vlfeat_reference" / "gardens_point_vlad.npz") as data:
        names, ref = list(data["names"]), data["vlad"].astype(np.float32)
    picks = [i for i, n in enumerate(names) if n.endswith(("Image010.jpg", "Image055.jpg"))]
    images = [gardens_point / names[i] for i in picks]  # day_left/right 960x540 (resized), night 640x360
    ours = DenseVLAD().encode_many(images, workers=2, progress=False)
    cos = (ours * ref[picks]).sum(1) / np.linalg.norm(ref[picks], axis=1)
    # PIL bicubic resize and gray rounding are replicated; measured >= 0.9999 on all 300 frames
    # (benchmarks/bench_vlad.py --fidelity). float16 storage of the reference costs ~1e-6.
    assert cos.min() > 0.999, cos


def test_encode_inputs_agree(tokyo_pair: Path) -> None:
    from PIL import Image

    encoder = DenseVLAD()
    path = tokyo_pair / "night_query.jpg"  # 1024 px: resized to 640
    from_path = encoder.encode(path)
    from_pil = encoder.encode(Image.open(path))
    from_array = encoder.encode(np.asarray(Image.open(path).convert("RGB")))
    np.testing.assert_array_equal(from_path, from_pil)
    np.testing.assert_array_equal(from_path, from_array)


def test_encode_many_order_workers_and_skip(gardens_point: Path, tmp_path: Path) -> None:
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"\xff\xd8 not really a jpeg")
    tiny = np.zeros((16, 16), np.uint8)
    images = [gardens_point / "night_right" / "Image000.jpg", bad, tiny, gardens_point / "night_right" / "Image001.jpg"]
    failures: list[EncodeFailure] = []
    encoder = DenseVLAD()
    two = encoder.encode_many(images, workers=2, progress=False, on_error="skip", failures=failures)
    assert [f.index for f in failures] == [1, 2]
    assert "broken.jpg" in failures[0].error and "smaller than one dense SIFT footprint" in failures[1].error
    assert np.isnan(two[1]).all() and np.isnan(two[2]).all()
    one = encoder.encode_many([images[0], images[3]], workers=1, progress=False)
    np.testing.assert_allclose(two[[0, 3]], one, atol=1e-6)
    opencv = DenseVLAD(DenseVLADConfig(backend="opencv"))
    procs = opencv.encode_many(images, workers=2, progress=False, on_error="skip", parallel="process")
    np.testing.assert_allclose(procs[[0, 3]], opencv.encode_many([images[0], images[3]], workers=1, progress=False),
                               atol=1e-6)
    assert np.isnan(procs[1]).all()
    with pytest.warns(DeprecationWarning, match="parallel="):  # the keyword's name before 0.2.0
        old = opencv.encode_many(images[:1], workers=1, progress=False, backend="thread")
    np.testing.assert_allclose(old[0], procs[0], atol=1e-6)
    for workers in (1, 2):
        with pytest.raises(ImageReadError, match="broken.jpg"):
            encoder.encode_many(images, workers=workers, progress=False)


def test_errors_name_the_input(tmp_path: Path) -> None:
    with pytest.raises(ImageTooSmallError, match="smaller than one dense SIFT footprint"):
        DenseVLAD().encode(np.zeros((20, 20, 3), np.uint8))
    with pytest.raises(VocabularyError, match="128-D"):
        DenseVLAD(vocabulary=Vocabulary(np.zeros((4, 64), np.float32)))
    pca = PCAWhitening(dim=3).fit(np.random.default_rng(0).random((10, 100)))
    with pytest.raises(PCAError, match="fitted for 100-D"):
        DenseVLAD(pca=pca)


def test_fit_pca_on_references(gardens_point: Path) -> None:
    images = sorted((gardens_point / "day_right").glob("*.jpg"))[:6]
    encoder = DenseVLAD()
    raw = encoder.encode_many(images, workers=1, progress=False)
    encoder.fit_pca(raw, dim=4096)
    assert encoder.dim == 5  # capped at N - 1
    v = encoder.encode(images[0])
    assert v.shape == (5,) and abs(float(np.linalg.norm(v)) - 1) < 1e-5


def test_gray_inputs_larger_than_max_side_encode_as_their_rgb_replica(gardens_point: Path) -> None:
    from nightday.io import read_rgb, rgb_to_gray_matlab

    gray = rgb_to_gray_matlab(read_rgb(gardens_point / "night_right" / "Image010.jpg"))  # 960x540, above 320
    encoder = DenseVLAD(DenseVLADConfig(max_side=320))
    np.testing.assert_array_equal(encoder.gray(gray), encoder.gray(np.repeat(gray[:, :, None], 3, axis=2)))
    assert encoder.gray(gray).shape == (180, 320)
    np.testing.assert_allclose(encoder.encode(gray), encoder.encode(np.repeat(gray[:, :, None], 3, axis=2)), atol=1e-6)


def test_a_too_small_image_file_is_named(tmp_path: Path) -> None:
    from PIL import Image

    small = tmp_path / "thumb.png"
    Image.new("RGB", (20, 20)).save(small)
    with pytest.raises(ImageTooSmallError, match="thumb.png"):
        DenseVLAD().encode(small)


def test_an_image_the_resize_makes_too_small_says_which_max_side_to_raise(gardens_point: Path) -> None:
    strip = read_rgb(gardens_point / "day_right" / "Image030.jpg")[250:290]  # 960x40: 640x27 after the resize
    expected = r"960x40 pixels resized by max_side=640: the result of 640x27.*larger max_side"
    with pytest.raises(ImageTooSmallError, match=expected):
        DenseVLAD().encode(strip)
    failures: list[EncodeFailure] = []
    vectors = DenseVLAD().encode_many([strip, strip[:, :480]], progress=False, on_error="skip", failures=failures)
    assert [f.index for f in failures] == [0] and "larger max_side" in failures[0].error
    assert np.isnan(vectors[0]).all() and np.isfinite(vectors[1]).all()  # 480x40 is not resized, and is large enough
    assert DenseVLAD(DenseVLADConfig(max_side=None)).encode(strip).shape == (16384,)


def test_fit_pca_on_images_equals_the_fit_on_their_raw_vectors(gardens_point: Path) -> None:
    from nightday.errors import ShapeError

    images = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in range(0, 100, 20)]
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    raw = encoder.encode_many(images, progress=False)
    from_images = encoder.fit_pca(images, dim=3, progress=False)
    # a second fit from images encodes raw vectors, not ones projected by the first PCA
    again = encoder.fit_pca(images, dim=3, progress=False)
    from_vectors = DenseVLAD(DenseVLADConfig(max_side=160)).fit_pca(raw, dim=3)
    for pca in (from_images, again):
        np.testing.assert_allclose(pca.transform(raw), from_vectors.transform(raw), rtol=1e-4, atol=1e-5)
    with pytest.raises(ShapeError, match="not PCA-projected ones"):
        encoder.fit_pca(encoder.encode_many(images, progress=False), dim=2)  # 3-D projected vectors


def test_encoder_options_are_checked() -> None:
    from nightday.errors import ConfigError

    with pytest.raises(ConfigError, match="max_side must be positive"):
        DenseVLADConfig(max_side=0)
    with pytest.raises(ConfigError, match="unknown backend 'cuda'"):
        DenseVLADConfig(backend="cuda")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="on_error must be"):
        DenseVLAD().encode_many([np.zeros((40, 40), np.uint8)], on_error="ignore")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="parallel must be"):
        list(DenseVLAD().iter_encode([np.zeros((40, 40), np.uint8)], parallel="fork"))  # type: ignore[arg-type]
