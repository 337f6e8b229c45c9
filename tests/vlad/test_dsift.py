"""Dense SIFT: layout on hand-built images, and fidelity to VLFeat 0.9.21 vl_phow."""

from __future__ import annotations

import numpy as np
import pytest

from nightday.errors import ImageTooSmallError, ShapeError
from nightday.vlad import DenseSIFT, DenseSiftConfig, dense_sift, phow_grid


def test_shape_and_grid_counts() -> None:
    feats = dense_sift(np.zeros((480, 640), np.float32))
    assert feats.descriptors.shape == (278766, 128)
    assert feats.keypoints.shape == (278766, 2)
    assert [g[2] * g[3] for g in phow_grid(480, 640)] == [70761, 70224, 69156, 68625]
    # All four scales share their grid centres.
    for size in (4, 6, 8, 10):
        assert feats.keypoints[feats.sizes == size][0].tolist() == [16.0, 16.0]


def test_flat_image_gives_zero_descriptors() -> None:
    feats = dense_sift(np.full((40, 40), 0.5, np.float32))
    assert not feats.descriptors.any()
    assert np.all(feats.contrast == 0)


def test_toy_vertical_edge_lands_in_right_column_and_orientation_zero() -> None:
    # One scale (offset 1): the frame centred at x=17 has bins at x = 11, 15, 19, 23. A
    # dark->bright step between columns 22 and 23 has gradient +x (theta = 0, orientation
    # bin 0) under bin bx = 3.
    image = np.zeros((36, 36), np.float32)
    image[:, 23:] = 1.0
    feats = dense_sift(image, DenseSiftConfig(sizes=(4,), step=2))
    row = int(np.flatnonzero((feats.keypoints[:, 0] == 17) & (feats.keypoints[:, 1] == 17))[0])
    desc = feats.descriptors[row].astype(np.float32).reshape(4, 4, 8)
    assert desc[:, :, 0].sum() == desc.sum()  # every gradient points along +x
    assert desc[:, :2, :].sum() == 0  # nothing in the two left columns
    by, bx, o = np.unravel_index(desc.argmax(), desc.shape)
    assert (bx, o) == (3, 0)
    # Within the layout o + 8 * (bx + 4 * by): the same value at the flat index.
    assert feats.descriptors[row][o + 8 * (bx + 4 * by)] == desc.max()


def test_toy_horizontal_edge_orientation_is_measured_downwards() -> None:
    # Bright below a row: gradient along +rows, theta = atan2(dI/drow, dI/dcol) = 90 deg -> bin 2.
    image = np.zeros((36, 36), np.float32)
    image[23:, :] = 1.0
    feats = dense_sift(image, DenseSiftConfig(sizes=(4,), step=2))
    row = int(np.flatnonzero((feats.keypoints[:, 0] == 17) & (feats.keypoints[:, 1] == 17))[0])
    desc = feats.descriptors[row].astype(np.float32).reshape(4, 4, 8)
    by, bx, o = np.unravel_index(desc.argmax(), desc.shape)
    assert (by, o) == (3, 2)
    assert desc[:2].sum() == 0


def test_descriptor_normalisation_invariants() -> None:
    rng = np.random.default_rng(0)
    feats = dense_sift(rng.random((48, 64), dtype=np.float32))
    d = feats.descriptors.astype(np.float32) / 512.0
    norms = np.linalg.norm(d, axis=1)
    nonzero = norms > 0
    # Unit norm up to uint8 truncation, and the 0.2 clamp caps every entry near 0.2/renorm.
    assert np.all(norms[nonzero] > 0.95) and np.all(norms[nonzero] <= 1.0 + 1e-6)


def test_too_small_and_wrong_shape() -> None:
    with pytest.raises(ImageTooSmallError, match="smaller than one dense SIFT footprint"):
        dense_sift(np.zeros((20, 100), np.float32))
    with pytest.raises(ShapeError, match="expected shape"):
        dense_sift(np.zeros((40, 40, 3), np.float32))


@pytest.mark.parametrize("backend", ["torch", "opencv"])
@pytest.mark.parametrize("name", ["day", "night"])
def test_matches_vlfeat_phow(vlfeat_tokyo: dict[str, np.ndarray], name: str, backend: str) -> None:
    feats = DenseSIFT(backend=backend)(vlfeat_tokyo[f"{name}_gray"])  # type: ignore[arg-type]
    assert len(feats) == int(vlfeat_tokyo[f"{name}_frame_count"])
    ref_frames = vlfeat_tokyo[f"{name}_frames_every16"]
    ref_desc = vlfeat_tokyo[f"{name}_descriptors_every16"].astype(np.int16)
    ours = feats.descriptors[::16].astype(np.int16)
    np.testing.assert_array_equal(feats.keypoints[::16][:, ::-1], ref_frames[:, :2])
    np.testing.assert_array_equal(feats.sizes[::16], ref_frames[:, 3])
    np.testing.assert_allclose(feats.contrast[::16], ref_frames[:, 2], rtol=1e-4, atol=1e-6)
    diff = np.abs(ours - ref_desc)
    # Only float rounding separates us from VLFeat: never more than one uint8 step,
    # and at most 0.05% of the entries (measured: opencv 0.013% day, 0.017% night;
    # torch 0.017% day, 0.020% night).
    assert diff.max() <= 1
    assert (diff > 0).mean() < 5e-4
    # Low-contrast descriptors are zeroed exactly where VLFeat zeroes them.
    np.testing.assert_array_equal(ours.max(1) == 0, ref_desc.max(1) == 0)


def test_opencv_sift_reference_backend_agrees_roughly(vlfeat_tokyo: dict[str, np.ndarray]) -> None:
    gray = vlfeat_tokyo["day_gray"][200:264, 300:380]
    ours = dense_sift(gray).descriptors.astype(np.float32)
    ref = dense_sift(gray, backend="opencv-sift").descriptors.astype(np.float32)
    keep = (ours.sum(1) > 0) & (ref.sum(1) > 0)
    cos = (ours[keep] * ref[keep]).sum(1) / np.linalg.norm(ours[keep], axis=1) / np.linalg.norm(ref[keep], axis=1)
    # Different windowing and smoothing: same layout, similar but not equal descriptors.
    assert np.median(cos) > 0.8


def test_step_two_grid_is_the_step_one_grid_subsampled() -> None:
    # Exercises the decimated sampling path (size multiple of step) against the plain one.
    rng = np.random.default_rng(5)
    image = rng.random((50, 61), dtype=np.float32)
    for size in (4, 5):
        config = dict(sizes=(size,))
        fine = dense_sift(image, DenseSiftConfig(step=1, **config))  # type: ignore[arg-type]
        coarse = dense_sift(image, DenseSiftConfig(step=2, **config))  # type: ignore[arg-type]
        index = {tuple(k): i for i, k in enumerate(fine.keypoints.tolist())}
        rows = [index[tuple(k)] for k in coarse.keypoints.tolist()]
        np.testing.assert_array_equal(fine.descriptors[rows], coarse.descriptors)
        np.testing.assert_allclose(fine.contrast[rows], coarse.contrast, rtol=1e-6)
