"""RootSIFT, vocabulary, VLAD aggregation and PCA-whitening."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from nightday.errors import ConfigError, PCAError, ShapeError, VocabularyError
from nightday.vlad import PCAWhitening, Vocabulary, intra_normalize, rootsift, vlad_aggregate


def test_rootsift_unit_norm_and_zero_rows() -> None:
    rng = np.random.default_rng(1)
    d = rng.integers(0, 256, (50, 128)).astype(np.uint8)
    d[3] = 0
    r = rootsift(d)
    assert r.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(np.delete(r, 3, 0), axis=1), 1.0, rtol=1e-5)
    assert not r[3].any()


def test_shipped_vocabulary() -> None:
    voc = Vocabulary.torii15()
    assert voc.centers.shape == (128, 128) and voc.centers.dtype == np.float32
    np.testing.assert_allclose(np.linalg.norm(voc.centers, axis=1), 1.0, rtol=1e-5)
    # A zero descriptor goes to the centre of smallest float32 squared norm (reference tie rule).
    assert voc.assign(np.zeros((1, 128), np.float32))[0] == int(np.square(voc.centers).sum(1).argmin())


def test_assignment_matches_brute_force() -> None:
    voc = Vocabulary.torii15()
    x = rootsift(np.random.default_rng(2).integers(0, 50, (2000, 128)).astype(np.uint8))
    brute = ((x[:, None, :].astype(np.float64) - voc.centers[None].astype(np.float64)) ** 2).sum(-1).argmin(1)
    assert (voc.assign(x) == brute).mean() > 0.999  # float32 vs float64 near-ties only


def test_vlad_toy_hand_worked() -> None:
    voc = Vocabulary(np.array([[1.0, 0.0], [0.0, 1.0]], np.float32))
    x = np.array([[0.9, 0.1], [1.0, 0.3], [0.2, 0.8]], np.float32)
    # Centre 0 gets rows 0 and 1: residual sum (-0.1, 0.4); centre 1 gets row 2: (0.2, -0.2).
    expected = np.concatenate([np.array([-0.1, 0.4]) / np.hypot(0.1, 0.4), np.array([0.2, -0.2]) / np.hypot(0.2, 0.2)])
    expected /= np.linalg.norm(expected)
    np.testing.assert_allclose(vlad_aggregate(x, voc), expected, rtol=1e-5)


def test_vlad_invariants_intra_normalised() -> None:
    voc = Vocabulary.torii15()
    x = rootsift(np.random.default_rng(3).integers(0, 255, (5000, 128)).astype(np.uint8))
    v = vlad_aggregate(x, voc, chunk=777)
    assert v.shape == (16384,)
    np.testing.assert_allclose(np.linalg.norm(v), 1.0, rtol=1e-5)
    blocks = np.linalg.norm(v.reshape(128, 128), axis=1)
    used = blocks > 0
    np.testing.assert_allclose(blocks[used], blocks[used][0], rtol=1e-4)  # every used centre equal weight
    np.testing.assert_allclose(v, vlad_aggregate(x, voc, chunk=100000), atol=1e-6)


def test_intra_normalize_all_zero() -> None:
    assert not intra_normalize(np.zeros((4, 3))).any()


def test_vocabulary_errors_and_round_trip(tmp_path: Path) -> None:
    with pytest.raises(VocabularyError, match="shape"):
        Vocabulary(np.zeros(5))
    voc = Vocabulary.fit(np.random.default_rng(0).random((1000, 16), dtype=np.float32), 8, niter=4)
    path = voc.save(tmp_path / "voc.npy")
    np.testing.assert_array_equal(Vocabulary.load(path).centers, voc.centers)
    with pytest.raises(VocabularyError, match="expected a vocabulary of shape"):
        Vocabulary.load(path, expected_shape=(128, 128))
    with pytest.raises(ShapeError, match="expected shape"):
        voc.assign(np.zeros((2, 128), np.float32))
    with pytest.raises(VocabularyError, match="no such vocabulary file"):
        Vocabulary.load(tmp_path / "missing.npy")


def test_pca_whitening_fit_transform_round_trip(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    x = (rng.standard_normal((200, 30)) * np.linspace(5, 0.1, 30)).astype(np.float32)
    pca = PCAWhitening(dim=10).fit(x)
    y = pca.transform(x)
    assert y.shape == (200, 10)
    np.testing.assert_allclose(np.linalg.norm(y, axis=1), 1.0, rtol=1e-5)
    # Whitened: before the final L2, the projected training data has ~unit variance per axis.
    raw = (x - x.mean(0)) @ pca.components.T
    np.testing.assert_allclose(raw.var(0, ddof=1), 1.0, rtol=1e-3)
    loaded = PCAWhitening.load(pca.save(tmp_path / "pca.npz"))
    np.testing.assert_allclose(loaded.transform(x), y, atol=1e-6)
    with pytest.raises(PCAError, match="fitted for 30-D vectors"):
        pca.transform(np.zeros((2, 31), np.float32))


def test_pca_gram_path_equals_covariance_path() -> None:
    rng = np.random.default_rng(4)
    x = rng.standard_normal((20, 50)).astype(np.float32)  # N < D: Gram-matrix path
    small = PCAWhitening(dim=100).fit(x)
    assert small.output_dim == 19  # capped at N - 1
    y = small.transform(x)
    wide = np.concatenate([x, np.zeros((20, 0), np.float32)], axis=1)
    cov_basis = np.linalg.eigh(np.cov(wide.T.astype(np.float64)))[1][:, ::-1][:, :19]
    gram_basis = small.components.T / np.linalg.norm(small.components.T, axis=0)
    np.testing.assert_allclose(np.abs((cov_basis * gram_basis).sum(0)), 1.0, atol=1e-4)
    assert y.shape == (20, 19)


@pytest.mark.parametrize("shape", [(20, 50), (200, 30)], ids=["gram", "covariance"])
def test_pca_torch_fit_matches_numpy_fit(shape: tuple[int, int]) -> None:
    rng = np.random.default_rng(5)
    x = (rng.standard_normal(shape) * np.linspace(4, 0.2, shape[1])).astype(np.float32)
    ref = PCAWhitening(dim=10, center=True).fit(x)
    got = PCAWhitening(dim=10, center=True).fit(x, device="cpu")
    np.testing.assert_allclose(got.eigenvalues, ref.eigenvalues, rtol=1e-5)
    np.testing.assert_allclose(got.mean, ref.mean, atol=1e-6)
    # each direction may come out with the other sign; distances never see it
    signs = np.sign((got.components * ref.components).sum(axis=1, keepdims=True))
    np.testing.assert_allclose(got.components * signs, ref.components, rtol=1e-4, atol=1e-5)
    a, b = ref.transform(x[:5]), got.transform(x[:5])
    np.testing.assert_allclose(((a[:, None] - a[None]) ** 2).sum(-1), ((b[:, None] - b[None]) ** 2).sum(-1),
                               atol=1e-5)
    with pytest.raises(ConfigError, match="not a torch device"):
        PCAWhitening(dim=3).fit(x, device="no-such-device")


def test_pca_unfitted_and_bad_file(tmp_path: Path) -> None:
    with pytest.raises(PCAError, match="not fitted"):
        PCAWhitening().transform(np.zeros(4))
    bad = tmp_path / "bad.npz"
    bad.write_bytes(b"nope")
    with pytest.raises(PCAError, match="not a nightday PCA file"):
        PCAWhitening.load(bad)
    # an npz with the right arrays but another format is refused, not read as a whitening
    fitted = PCAWhitening(dim=2).fit(np.random.default_rng(0).standard_normal((5, 4)).astype(np.float32))
    other = tmp_path / "other.npz"
    np.savez(other, components=fitted.components, mean=fitted.mean, eigenvalues=fitted.eigenvalues,
             config=np.array('{"dim": 2, "center": false, "eps": 1e-9, "format": "someone.Else/2"}'))
    with pytest.raises(PCAError, match="unsupported PCA file format 'someone.Else/2'"):
        PCAWhitening.load(other)


def test_a_vocabulary_fitted_on_real_rootsift_serves_both_backends(gardens_point: Path) -> None:
    from nightday.vlad import DenseVLAD, DenseVLADConfig, dense_sift, rootsift

    config = DenseVLADConfig(max_side=160)
    frames = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 40, 80)]
    grays = [DenseVLAD(config).gray(f) for f in frames]
    descriptors = np.concatenate([rootsift(dense_sift(g).descriptors) for g in grays])
    voc = Vocabulary.fit(descriptors, 16, niter=5, max_samples=5000)
    assert voc.centers.shape == (16, 128) and len(descriptors) > 5000  # it was subsampled
    torch_vlad = DenseVLAD(config, vocabulary=voc)
    opencv_vlad = DenseVLAD(DenseVLADConfig(max_side=160, backend="opencv"), vocabulary=voc)
    assert torch_vlad.vlad_dim == 16 * 128
    for frame in frames:
        a, b = torch_vlad.encode(frame), opencv_vlad.encode(frame)
        assert a.shape == (2048,) and float(a @ b) > 0.9999
    with pytest.raises(VocabularyError, match="max_samples=8 keeps fewer descriptors than the 16 centres"):
        Vocabulary.fit(descriptors, 16, max_samples=8)
