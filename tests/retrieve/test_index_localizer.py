"""The faiss index against brute force, and the Localizer end to end on real images."""

from __future__ import annotations

import logging
import tempfile
from pathlib import Path

import numpy as np
import pytest

from nightday.errors import ConfigError, DatasetError, ShapeError
from nightday.retrieve import Localizer, Pose, QueryBank, ReferenceIndex, recall_at_n
from nightday.vlad import DenseVLAD, DenseVLADConfig


def _data(n: int, q: int, d: int, seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(seed)
    return rng.standard_normal((n, d)).astype(np.float32), rng.standard_normal((q, d)).astype(np.float32)


def test_flat_index_equals_brute_force(tmp_path: Path) -> None:
    refs, queries = _data(500, 20, 32)
    index = ReferenceIndex(32)
    index.add(refs, [f"r{i}" for i in range(500)])
    res = index.search(queries, k=5)
    brute = ((queries[:, None] - refs[None]) ** 2).sum(-1)
    np.testing.assert_array_equal(res.indices, np.argsort(brute, axis=1)[:, :5])
    np.testing.assert_allclose(res.distances, np.sort(brute, axis=1)[:, :5], rtol=1e-4)
    assert res.names[0][0] == f"r{res.indices[0, 0]}"
    loaded = ReferenceIndex.load(index.save(tmp_path / "idx"))
    np.testing.assert_array_equal(loaded.search(queries, 5).indices, res.indices)


@pytest.mark.parametrize("kind", ["ivf", "hnsw"])
def test_approximate_indexes_have_high_recall(kind: str) -> None:
    refs, queries = _data(2000, 50, 16, seed=1)
    exact = ReferenceIndex(16)
    exact.add(refs, [str(i) for i in range(2000)])
    approx = ReferenceIndex(16, kind=kind, nprobe=16)  # type: ignore[arg-type]
    approx.add(refs, [str(i) for i in range(2000)])
    truth = exact.search(queries, 1).indices[:, 0]
    found = approx.search(queries, 10).indices
    assert recall_at_n(found, [[t] for t in truth], ns=(10,))[10] >= 0.9


def test_factory_index_compresses_saves_and_checks_its_string(tmp_path: Path) -> None:
    refs, queries = _data(3000, 50, 32, seed=2)
    names = [str(i) for i in range(3000)]
    exact = ReferenceIndex(32)
    exact.add(refs, names)
    pq = ReferenceIndex(32, kind="factory", factory="IVF16,PQ16x4", nprobe=16)
    pq.add(refs, names)
    truth = exact.search(queries, 1).indices[:, 0]
    assert recall_at_n(pq.search(queries, 10).indices, [[t] for t in truth], ns=(10,))[10] >= 0.8
    assert pq.index_bytes() < exact.index_bytes() / 6  # 8 bytes of codes + an 8-byte id per 128-byte vector
    loaded = ReferenceIndex.load(pq.save(tmp_path / "pq"))
    assert loaded.factory == "IVF16,PQ16x4"
    np.testing.assert_array_equal(loaded.search(queries, 5).indices, pq.search(queries, 5).indices)
    with pytest.raises(ConfigError, match="not valid for 32-D"):
        ReferenceIndex(32, kind="factory", factory="PQ7")
    with pytest.raises(ConfigError, match="factory string goes with"):
        ReferenceIndex(32, kind="flat", factory="PQ8")
    with pytest.raises(ConfigError, match="index_factory"):
        Localizer(index_kind="factory")


def test_rerank_restores_exact_order_among_near_duplicates(tmp_path: Path) -> None:
    rng = np.random.default_rng(3)
    centres = rng.standard_normal((200, 32)).astype(np.float32)
    refs = np.repeat(centres, 10, axis=0) + 0.05 * rng.standard_normal((2000, 32)).astype(np.float32)
    queries = refs[7::20] + 0.02 * rng.standard_normal((100, 32)).astype(np.float32)
    names = [str(i) for i in range(2000)]
    exact = ReferenceIndex(32)
    exact.add(refs, names)
    truth = exact.search(queries, 1).indices[:, 0]
    coarse = ReferenceIndex(32, kind="factory", factory="PQ4x4")  # 2 bytes a reference: ties everywhere
    coarse.add(refs, names)
    reranked = ReferenceIndex(32, kind="factory", factory="PQ4x4", rerank=100)
    reranked.add(refs, names)
    plain = float(np.mean(coarse.search(queries, 5).indices[:, 0] == truth))
    better = reranked.search(queries, 5)
    assert float(np.mean(better.indices[:, 0] == truth)) > max(0.9, plain + 0.2), plain
    np.testing.assert_allclose(better.distances[:, 0], exact.search(queries, 1).distances[:, 0], rtol=1e-4)
    loaded = ReferenceIndex.load(reranked.save(tmp_path / "rr"), mmap=True)
    assert loaded.rerank == 100 and np.shares_memory(loaded.vectors, loaded.vectors)
    np.testing.assert_array_equal(loaded.search(queries, 5).indices, better.indices)
    with pytest.raises(ConfigError, match="rerank"):
        ReferenceIndex(32, rerank=-1)


def test_index_errors_and_short_k() -> None:
    index = ReferenceIndex(3)
    with pytest.raises(DatasetError, match="empty"):
        index.search(np.zeros((1, 3), np.float32))
    index.add(np.eye(3, dtype=np.float32), ["a", "b", "c"])
    with pytest.raises(ShapeError):
        index.search(np.zeros((1, 4), np.float32))
    res = index.search(np.zeros((1, 3), np.float32), k=5)
    assert res.indices[0, 3:].tolist() == [-1, -1] and res.names[0][3:] == ["", ""]
    with pytest.raises(DatasetError, match="unique: 'a' is in the index already"):
        index.add(np.eye(3, dtype=np.float32)[:1], ["a"])
    with pytest.raises(DatasetError, match="unique: 'd' is given twice"):
        index.add(np.eye(3, dtype=np.float32)[:2], ["d", "d"])
    assert len(index) == 3
    # k of 0 or below reached faiss (a bare AssertionError), a float numpy.pad (a TypeError)
    for k in (0, -1, 2.5, True):
        with pytest.raises(ConfigError, match=f"k must be a whole number >= 1 .*got {k!r}"):
            index.search(np.zeros((1, 3), np.float32), k=k)  # type: ignore[arg-type]
    assert index.search(np.eye(3, dtype=np.float32)[:1], k=np.int64(1)).names == [["a"]]  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="index dimension must be a whole number >= 1"):
        ReferenceIndex(0)
    with pytest.raises(ConfigError, match="nprobe must be a whole number >= 1"):
        ReferenceIndex(3, kind="ivf", nprobe=0)
    with pytest.raises(ConfigError, match=r"pca_dim must be a whole number >= 1 \(None: no PCA\), got 1.5"):
        Localizer(pca_dim=1.5)  # type: ignore[arg-type]
    localizer = Localizer(pca_dim=None)
    localizer.index = ReferenceIndex(16384)
    localizer.index.add(np.eye(1, 16384, dtype=np.float32), ["a"])
    with pytest.raises(ConfigError, match="batch must be a whole number >= 1"):
        localizer.localize([np.zeros((40, 40), np.uint8)], batch=0)


def test_localizer_end_to_end_on_gardens_point(gardens_point: Path, caplog: pytest.LogCaptureFixture) -> None:
    frames = [10, 20, 30, 40, 50, 60, 70, 80]
    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in frames]
    names = [f"day_right/Image{i:03d}.jpg" for i in frames]
    poses = {n: Pose((1, 0, 0, 0), (float(i), 0.0, 0.0)) for n, i in zip(names, frames)}
    encoder = DenseVLAD(DenseVLADConfig(max_side=320))
    localizer = Localizer(encoder, pca_dim=4096, workers=2, progress=False)
    with caplog.at_level("WARNING", logger="nightday.retrieve"):
        index = localizer.build(refs, poses, names=names)
    assert index.dim == 16384 and encoder.pca is None  # too few references to whiten: raw vectors, logged
    assert "8 references are too few to fit a 4096-D PCA-whitening on" in caplog.text
    queries = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (20, 60)]
    results = localizer.localize(queries, k=3, dual=True, names=["q20", "q60"])
    assert [r.references[0] for r in results] == ["day_right/Image020.jpg", "day_right/Image060.jpg"]
    assert results[0].pose == poses["day_right/Image020.jpg"]
    assert results[0].distances[0] == pytest.approx(0.0, abs=1e-4)
    assert len(results[0].from_flipped) == 3
    # more references than pca_dim: the whitening is fitted on them, without a warning
    whitened = DenseVLAD(DenseVLADConfig(max_side=320))
    caplog.clear()
    with caplog.at_level("WARNING", logger="nightday.retrieve"):
        small = Localizer(whitened, pca_dim=4, workers=2, progress=False).build(refs, poses, names=names)
    assert small.dim == 4 and whitened.pca is not None and whitened.pca.fitted and "too few" not in caplog.text


def test_dual_merge_keeps_smaller_distance_per_reference() -> None:
    from nightday.retrieve._index import SearchResult

    localizer = Localizer(DenseVLAD(), pca_dim=None)
    localizer.index = ReferenceIndex(2)
    localizer.index.add(np.zeros((3, 2), np.float32), ["a", "b", "c"])
    found = SearchResult(distances=np.array([[1.0, 5.0], [2.0, 0.5]], np.float32),
                         indices=np.array([[0, 1], [0, 2]]), names=[["a", "b"], ["a", "c"]])
    merged = localizer._merge("q", found, range(0, 2), k=3)
    assert merged.references == ["c", "a", "b"]
    np.testing.assert_allclose(merged.distances, [0.5, 1.0, 5.0])
    assert merged.from_flipped == [True, False, False]


def test_query_denoising_options(gardens_point: Path) -> None:
    from nightday.errors import ConfigError
    from nightday.io import read_rgb
    from nightday.retrieve import denoise

    night = read_rgb(gardens_point / "night_right" / "Image030.jpg")
    # The night camera's noise: the high-frequency residual shrinks under each denoiser.
    def noise(img: np.ndarray) -> float:
        g = img.astype(np.float32).mean(2)
        return float(np.abs(g[1:-1, 1:-1] - 0.25 * (g[:-2, 1:-1] + g[2:, 1:-1] + g[1:-1, :-2] + g[1:-1, 2:])).mean())

    # Measured on this frame: NLM h=5 0.81x, h=10 0.58x, Gaussian sigma=1 0.34x the raw residual.
    assert noise(denoise(night, "nlm")) < 0.9 * noise(night)
    assert noise(denoise(night, "nlm", 10.0)) < noise(denoise(night, "nlm", 5.0))
    assert noise(denoise(night, "gaussian", 1.0)) < 0.5 * noise(night)
    assert denoise(night, "none") is night
    with pytest.raises(ConfigError, match="denoise must be"):
        Localizer(DenseVLAD(), denoise="median")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="strength must be positive"):
        Localizer(DenseVLAD(), denoise="nlm", denoise_strength=0)
    localizer = Localizer(DenseVLAD(), denoise="gaussian", denoise_strength=2.0)
    (prepared,) = localizer.query_images(gardens_point / "night_right" / "Image030.jpg", dual=False)
    np.testing.assert_array_equal(prepared, denoise(night, "gaussian", 2.0))


def test_denoising_in_front_of_a_denoising_translator_is_flagged(caplog: pytest.LogCaptureFixture) -> None:
    from nightday.translate import Translator

    translator = Translator.pretrained("gardens-point", device="cpu")  # non-local means inside
    with caplog.at_level("WARNING"):
        Localizer(DenseVLAD(), translator=translator)
        Localizer(DenseVLAD(), denoise="nlm")
    assert not caplog.records
    with caplog.at_level("WARNING"):
        Localizer(DenseVLAD(), translator=translator, denoise="gaussian")
    assert "has its own nlm pre-step; denoise='gaussian' denoises the queries a second time" in caplog.text


def test_highlight_clipping_flattens_the_lamps_of_a_real_night_frame(gardens_point: Path) -> None:
    from nightday.errors import ConfigError
    from nightday.io import read_rgb
    from nightday.retrieve import clip_highlights, denoise

    night = read_rgb(gardens_point / "night_right" / "Image055.jpg")  # the corridor's ceiling lamps
    clipped = clip_highlights(night, 180)
    assert clipped.max() == 180 and (night > 180).mean() > 0.05  # this frame has lamps and lit walls
    np.testing.assert_array_equal(clipped[night <= 180], night[night <= 180])  # the rest is untouched
    assert clip_highlights(night, None) is night
    localizer = Localizer(DenseVLAD(), denoise="nlm", clip_highlights=200)
    (prepared,) = localizer.query_images(gardens_point / "night_right" / "Image055.jpg", dual=False)
    np.testing.assert_array_equal(prepared, clip_highlights(denoise(night, "nlm"), 200))
    for bad in (0, 255, 12.5, True):
        with pytest.raises(ConfigError, match="clip_highlights must be an integer level in 1-254"):
            Localizer(DenseVLAD(), clip_highlights=bad)  # type: ignore[arg-type]


def test_queries_are_prepared_at_the_encoders_scale(gardens_point: Path) -> None:
    """A query larger than the encoder's max_side is shrunk before its pre-step and translation (as the
    encoder would shrink it), so they work at the scale they were tuned and trained at."""
    from PIL import Image

    from nightday.io import read_rgb, resize_max_side
    from nightday.retrieve import denoise

    class Recording:
        def __init__(self) -> None:
            self.sizes: list[tuple[int, ...]] = []

        def translate(self, image: np.ndarray) -> np.ndarray:
            self.sizes.append(image.shape)
            return image

        def translate_with_flip(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return self.translate(image), self.translate(np.ascontiguousarray(image[:, ::-1]))

    night = read_rgb(gardens_point / "night_right" / "Image030.jpg")  # 640 x 360
    big = np.asarray(Image.fromarray(night).resize((1280, 720), Image.Resampling.BICUBIC))
    translator = Recording()
    encoder = DenseVLAD(DenseVLADConfig(max_side=320))
    localizer = Localizer(encoder, translator=translator, denoise="nlm")
    views = localizer.query_images(big, dual=True)
    assert translator.sizes == [(180, 320, 3)] * 2 and [v.shape for v in views] == [(180, 320, 3)] * 2
    np.testing.assert_array_equal(views[0], denoise(resize_max_side(big, 320), "nlm"))
    # without a pre-step or translator the vector is the encoder's own: it would have shrunk the same way
    (plain,) = Localizer(encoder).query_images(big, dual=False)
    np.testing.assert_array_equal(encoder.encode(plain), encoder.encode(big))
    # an encoder without a cap gets the query at its size
    assert Localizer(DenseVLAD(DenseVLADConfig(max_side=None))).query_images(big, dual=False)[0].shape == big.shape


def test_a_query_that_cannot_be_encoded_gets_no_pose(tmp_path: Path) -> None:
    class HalfBroken:
        def encode(self, image: object) -> np.ndarray:
            raise NotImplementedError

        def encode_many(self, images: list, workers: int | None = None, progress: bool | None = None) -> np.ndarray:
            out = np.ones((len(images), 2), np.float32)
            out[0] = np.nan  # the first query failed
            return out

    localizer = Localizer(HalfBroken(), pca_dim=None)
    localizer.index = ReferenceIndex(2)
    localizer.index.add(np.array([[0, 0], [1, 1]], np.float32), ["a", "b"], {"a": Pose((1, 0, 0, 0), (0, 0, 0))})
    results = localizer.localize([np.zeros((40, 40), np.uint8)] * 2, k=2, dual=False)
    assert results[0].references == [] and results[0].pose is None and results[0].error is None  # no reason given
    assert results[1].references[0] == "b"
    localizer.encoder.encode_many = None  # type: ignore[assignment]  # a bad k is refused before any encoding
    with pytest.raises(ConfigError, match="k must be a whole number >= 1"):
        localizer.localize([np.zeros((40, 40), np.uint8)], k=0, dual=False)


def test_pose_falls_through_to_the_best_reference_with_a_pose() -> None:
    from nightday.retrieve._index import SearchResult

    found = SearchResult(distances=np.array([[0.1, 0.2, 0.3]], np.float32), indices=np.array([[0, 1, 2]]),
                         names=[["a", "b", "c"]])
    for fallthrough, expected in ((True, ("b", Pose((1, 0, 0, 0), (2, 0, 0)))), (False, (None, None))):
        localizer = Localizer(DenseVLAD(), pca_dim=None, pose_fallthrough=fallthrough)
        localizer.index = ReferenceIndex(2)
        localizer.index.add(np.zeros((3, 2), np.float32), ["a", "b", "c"],
                            {"b": Pose((1, 0, 0, 0), (2, 0, 0)), "c": Pose((1, 0, 0, 0), (3, 0, 0))})
        merged = localizer._merge("q", found, range(0, 1), k=3)
        assert (merged.pose_reference, merged.pose) == expected


def test_reference_cache_keeps_equalised_and_plain_vectors_apart(tmp_path: Path, gardens_point: Path) -> None:
    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (5, 6)]
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    equalised = Localizer(encoder, equalize="day", pca_dim=None, progress=False).build(refs, cache_dir=tmp_path)
    plain = Localizer(encoder, pca_dim=None, progress=False).build(refs, cache_dir=tmp_path)
    assert not np.allclose(equalised.vectors, plain.vectors)  # the second build did not reuse the first's
    np.testing.assert_allclose(plain.vectors, encoder.encode_many(refs, progress=False), atol=1e-6)
    assert len([p for p in tmp_path.iterdir() if p.is_dir()]) == 2


def test_equalised_references_are_shrunk_first_as_queries_are(gardens_point: Path) -> None:
    from nightday.io import read_rgb, resize_max_side
    from nightday.retrieve import equalize_histogram

    ref = gardens_point / "day_right" / "Image005.jpg"  # 640x360, above the encoder's max_side
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    localizer = Localizer(encoder, equalize="both", pca_dim=None, progress=False)
    shrunk_first = equalize_histogram(resize_max_side(read_rgb(ref), 160))
    np.testing.assert_allclose(localizer.build([ref]).vectors, encoder.encode_many([shrunk_first], progress=False),
                               atol=1e-6)
    np.testing.assert_array_equal(localizer.query_images(ref, dual=False)[0], shrunk_first)
    assert localizer._reference_variant() == "equalized160"


def test_the_cache_tells_images_of_the_same_name_apart(tmp_path: Path, gardens_point: Path) -> None:
    import os
    import shutil

    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    localizer = Localizer(encoder, pca_dim=None, progress=False)
    right = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (5, 6)]
    left = [gardens_point / "day_left" / f"Image{i:03d}.jpg" for i in (5, 6)]
    cache = tmp_path / "cache"
    first = localizer.build(right, names=["a", "b"], cache_dir=cache).vectors.copy()
    # other images under the same names: encoded, not taken from the cache
    np.testing.assert_allclose(localizer.build(left, names=["a", "b"], cache_dir=cache).vectors,
                               encoder.encode_many(left, progress=False), atol=1e-6)
    # an image re-exported at the same path (new content, new modification time) is encoded again
    folder = tmp_path / "refs"
    folder.mkdir()
    paths = [shutil.copy(p, folder / f"{n}.jpg") for p, n in zip(right, "ab")]
    np.testing.assert_allclose(localizer.build(paths, names=["a", "b"], cache_dir=tmp_path / "c2").vectors, first,
                               atol=1e-6)
    shutil.copy(left[0], paths[0])
    os.utime(paths[0], ns=(os.stat(paths[0]).st_atime_ns, os.stat(paths[0]).st_mtime_ns + 10**9))
    again = localizer.build(paths, names=["a", "b"], cache_dir=tmp_path / "c2").vectors
    np.testing.assert_allclose(again[0], encoder.encode(left[0]), atol=1e-6)
    np.testing.assert_allclose(again[1], first[1], atol=1e-6)
    # arrays are told apart by their bytes
    arrays = [np.random.default_rng(seed).integers(0, 255, (96, 128, 3), dtype=np.uint8) for seed in (0, 1)]
    a = localizer.build(arrays[:1], names=["x"], cache_dir=tmp_path / "c3").vectors
    b = localizer.build(arrays[1:], names=["x"], cache_dir=tmp_path / "c3").vectors
    assert not np.allclose(a, b)
    np.testing.assert_allclose(b, encoder.encode_many(arrays[1:], progress=False), atol=1e-6)


@pytest.mark.parametrize("dual", [False, True])
def test_an_unreadable_query_loses_only_itself(gardens_point: Path, tmp_path: Path, dual: bool,
                                               caplog: pytest.LogCaptureFixture) -> None:
    from nightday.vlad import DenseVLAD

    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 3, 6, 9)]
    localizer = Localizer(DenseVLAD(), pca_dim=None, progress=False)
    localizer.build(refs)
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not an image")
    queries = [gardens_point / "night_right" / "Image003.jpg", bad, tmp_path / "missing.jpg",
               gardens_point / "night_right" / "Image009.jpg"]
    with caplog.at_level("WARNING"):
        results = localizer.localize(queries, k=2, dual=dual)
    assert [Path(r.query).name for r in results] == ["Image003.jpg", "broken.jpg", "missing.jpg", "Image009.jpg"]
    assert results[1].references == [] and results[2].references == [] and results[1].pose is None
    assert results[0].references and results[3].references
    assert "broken.jpg" in caplog.text and "missing.jpg" in caplog.text
    # each lost query carries its own error, the others none
    assert [r.error is None for r in results] == [True, False, False, True]
    assert "broken.jpg" in str(results[1].error) and "missing.jpg" in str(results[2].error)
    # a batch of nothing but unreadable queries (batch=1 here) once failed the whole call
    for cache in (None, tmp_path / "cache"):
        one_by_one = localizer.localize(queries, k=2, dual=dual, batch=1, cache_dir=cache)
        assert [r.references for r in one_by_one] == [r.references for r in results]
        assert [r.error for r in one_by_one] == [r.error for r in results]
    # queries under one name (two folders' Image000.jpg, say): the broken one gets the error, wherever it is
    for cache in (None, tmp_path / "same_names"):
        twins = localizer.localize([queries[0], bad], k=2, dual=dual, names=["same", "same"], cache_dir=cache)
        assert twins[0].references and twins[0].error is None and "broken.jpg" in str(twins[1].error)
    # the hubness reduction leaves the lost queries out of every reference's neighbours
    scaled = localizer.localize(queries, k=2, dual=dual, csls_k=3)
    assert [r.error for r in scaled] == [r.error for r in results] and scaled[0].references
    pair = localizer.localize([queries[0], queries[3]], k=2, dual=dual, csls_k=3)  # the same without them
    assert [r.references for r in pair] == [scaled[0].references, scaled[3].references]
    np.testing.assert_allclose([r.distances for r in pair], [scaled[0].distances, scaled[3].distances], atol=1e-6)


@pytest.mark.parametrize("cached", [False, True])
def test_an_unreadable_reference_is_left_out_by_name(gardens_point: Path, tmp_path: Path, cached: bool,
                                                     caplog: pytest.LogCaptureFixture) -> None:
    from nightday.vlad import DenseVLAD, DenseVLADConfig

    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not an image")
    refs = [gardens_point / "day_right" / "Image000.jpg", bad, gardens_point / "day_right" / "Image009.jpg"]
    localizer = Localizer(DenseVLAD(DenseVLADConfig(max_side=160)), pca_dim=None, progress=False)
    with caplog.at_level("WARNING", logger="nightday.retrieve"):
        index = localizer.build(refs, names=["a", "broken", "b"], cache_dir=tmp_path / "cache" if cached else None)
    assert index.names == ["a", "b"]
    assert "1 references could not be encoded and are left out: broken" in caplog.text


def test_an_unreadable_query_with_a_plain_encoder(tmp_path: Path) -> None:
    class Mean:
        def encode(self, image: object) -> np.ndarray:
            raise NotImplementedError

        def encode_many(self, images: list, workers: int | None = None, progress: bool | None = None) -> np.ndarray:
            return np.array([[float(np.asarray(im).mean()), 1.0] for im in images], np.float32)

    localizer = Localizer(Mean(), pca_dim=None)
    localizer.index = ReferenceIndex(2)
    localizer.index.add(np.array([[0, 1], [255, 1]], np.float32), ["dark", "bright"])
    (tmp_path / "bad.png").write_bytes(b"\x89PNG broken")
    white = np.full((40, 40, 3), 255, np.uint8)
    results = localizer.localize([tmp_path / "bad.png", white], k=1, dual=False)
    assert results[0].references == [] and results[1].references == ["bright"]
    assert "bad.png" in str(results[0].error) and results[1].error is None


def test_query_cache_resumes_and_keeps_each_preparation_apart(gardens_point: Path, tmp_path: Path,
                                                              monkeypatch: pytest.MonkeyPatch) -> None:
    from nightday.translate import Translator

    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 3, 6, 9)]
    bad = tmp_path / "broken.jpg"
    bad.write_bytes(b"not an image")
    queries = [gardens_point / "night_right" / "Image003.jpg", bad, gardens_point / "night_right" / "Image009.jpg"]
    names = ["q3", "broken", "q9"]
    translator = Translator.pretrained("gardens-point-gan", device="cpu", size=64)
    localizer = Localizer(DenseVLAD(DenseVLADConfig(max_side=160)), translator=translator, pca_dim=None,
                          progress=False)
    localizer.build(refs)
    cache = tmp_path / "cache"
    plain = localizer.localize(queries, k=2, names=names)
    first = localizer.localize(queries, k=2, names=names, cache_dir=cache)
    assert [r.references for r in first] == [r.references for r in plain] and first[1].references == []
    np.testing.assert_allclose(first[0].distances, plain[0].distances, rtol=1e-5)
    (folder,) = [p for p in cache.iterdir() if p.is_dir()]
    assert len(list(folder.glob("*.npy"))) == 4  # two views of each readable query; the broken one is retried

    def untranslatable(*args: object) -> None:
        raise AssertionError("a cached query was translated again")

    monkeypatch.setattr(translator, "translate_with_flip", untranslatable)
    again = localizer.localize(queries[:1] + queries[2:], k=2, names=["q3", "q9"], cache_dir=cache)
    assert [r.references for r in again] == [first[0].references, first[2].references]
    monkeypatch.undo()
    # another pre-step, or another translator, gets its own folder
    localizer.denoise = "nlm"
    localizer.localize(queries[:1], k=1, names=["q3"], cache_dir=cache)
    localizer.translator = Translator.pretrained("gardens-point", device="cpu", size=64)
    localizer.localize(queries[:1], k=1, names=["q3"], cache_dir=cache)
    assert len([p for p in cache.iterdir() if p.is_dir()]) == 3

    class Opaque:
        def translate(self, rgb: np.ndarray) -> np.ndarray:
            return rgb

        def translate_with_flip(self, rgb: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            return rgb, rgb[:, ::-1]

    localizer.translator = Opaque()
    with pytest.raises(ConfigError, match="cache_key"):
        localizer.localize(queries[:1], names=["q3"], cache_dir=cache)


def test_queries_must_be_encoded_as_the_references_were(tmp_path: Path, gardens_point: Path) -> None:
    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 5)]
    localizer = Localizer(DenseVLAD(DenseVLADConfig(max_side=160)), pca_dim=None, progress=False)
    index = localizer.build(refs, names=["a", "b"])
    assert index.encoder is not None and index.encoder["max_side"] == 160
    loaded = ReferenceIndex.load(index.save(tmp_path / "index"))
    assert loaded.encoder == index.encoder
    other = Localizer(DenseVLAD(), pca_dim=None, progress=False)  # max_side 640
    other.index = loaded
    with pytest.raises(ConfigError, match="max_side=160"):
        other.localize(refs[:1])
    # the other backend reads the same scales: allowed
    opencv = Localizer(DenseVLAD(DenseVLADConfig(max_side=160, backend="opencv")), pca_dim=None, progress=False)
    opencv.index = loaded
    assert opencv.localize(refs[:1], k=1, dual=False)[0].references == ["a"]
    loaded.encoder = None  # an index without the record (0.1) is not checked
    assert other.localize(refs[:1], k=1, dual=False)[0].references


def test_queries_must_be_projected_by_the_index_pca(tmp_path: Path, gardens_point: Path) -> None:
    """Another PCA-whitening of the same dimension gives vectors of the same length: only the
    index's record of the fitted projection tells it apart."""
    from nightday.vlad import PCAWhitening

    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 5, 40)]
    nights = [gardens_point / "night_right" / f"Image{i:03d}.jpg" for i in (0, 5, 40)]
    config = DenseVLADConfig(max_side=160)
    plain = DenseVLAD(config)
    pca = PCAWhitening(dim=2).fit(plain.encode_many(refs, progress=False))
    index = Localizer(DenseVLAD(config, pca=pca), pca_dim=None, progress=False).build(refs, names=["a", "b", "c"])
    assert index.dim == 2 and index.encoder is not None and index.encoder["pca"] == pca._fingerprint()
    loaded = ReferenceIndex.load(index.save(tmp_path / "index"))
    pca.save(tmp_path / "index" / "pca.npz")
    same = Localizer(DenseVLAD(config, pca=PCAWhitening.load(tmp_path / "index" / "pca.npz")), progress=False)
    same.index = loaded
    assert same.localize(refs[1:2], k=1, dual=False)[0].references == ["b"]
    refit = PCAWhitening(dim=2).fit(plain.encode_many(nights, progress=False))  # same shape, other vectors
    other = Localizer(DenseVLAD(config, pca=refit), progress=False)
    other.index = loaded
    with pytest.raises(ConfigError, match=f"projected by PCA-whitening {pca._fingerprint()}, and this "
                                          f"Localizer's encoder has {refit._fingerprint()}: give it the index's PCA"):
        other.localize(refs[:1], dual=False)
    del loaded.encoder["pca"]  # an index written before the PCA was recorded is not checked on it...
    assert other.localize(refs[:1], k=1, dual=False)[0].references
    raw = Localizer(plain, progress=False)
    raw.index = loaded
    with pytest.raises(ConfigError, match="holds 2-D vectors and this Localizer's encoder gives 16384-D"):
        raw.localize(refs[:1], dual=False)  # ...but on its dimension


def test_localizer_arguments_are_checked_before_any_work(gardens_point: Path) -> None:
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    with pytest.raises(ConfigError, match="equalize must be"):
        Localizer(encoder, equalize="query")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="object has no encode/encode_many"):
        Localizer(object())  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="str has no translate/translate_with_flip"):
        Localizer(encoder, translator="gardens-point")  # type: ignore[arg-type]
    localizer = Localizer(encoder, pca_dim=None, progress=False)
    day = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 30)]
    with pytest.raises(DatasetError, match="no reference index"):
        localizer.localize(day)
    with pytest.raises(DatasetError, match="no reference images"):
        localizer.build([])
    with pytest.raises(DatasetError, match="2 references but 1 names"):
        localizer.build(day, names=["a"])
    localizer.build(day, names=["a", "b"])
    with pytest.raises(DatasetError, match="2 queries but 3 names"):
        localizer.localize(day, names=["x", "y", "z"])


def test_a_translated_query_without_dual_is_the_translation_encoded(gardens_point: Path) -> None:
    from nightday.io import read_rgb, resize_max_side
    from nightday.translate import Translator

    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    translator = Translator.pretrained("gardens-point-gan", device="cpu", size=64)
    localizer = Localizer(encoder, translator=translator, pca_dim=None, progress=False)
    night = gardens_point / "night_right" / "Image030.jpg"
    (view,) = localizer.query_images(night, dual=False)
    # prepared at the encoder's scale, then translated, and not flipped
    np.testing.assert_array_equal(view, translator.translate(resize_max_side(read_rgb(night), 160)))
    refs = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 30, 60)]
    localizer.build(refs, names=["d0", "d30", "d60"])
    (result,) = localizer.localize([night], k=3, dual=False)
    distances = ((localizer.index.vectors - encoder.encode(view)) ** 2).sum(1)  # type: ignore[union-attr]
    assert result.references == [["d0", "d30", "d60"][i] for i in np.argsort(distances)]
    np.testing.assert_allclose(result.distances, np.sort(distances), rtol=1e-4, atol=1e-5)
    assert result.from_flipped == [False, False, False] and result.error is None


class _TableEncoder:
    """A plain encoder that reads each (tiny) image's vector from a table: pixel (0, 0) is its row."""

    def __init__(self, table: np.ndarray) -> None:
        self.table = table

    def encode(self, image: np.ndarray) -> np.ndarray:
        return self.table[int(image[0, 0, 0])]

    def encode_many(self, images: list, workers: int | None = None, progress: bool | None = None) -> np.ndarray:
        return np.stack([self.encode(im) for im in images])


def _table_image(row: int, flipped_row: int) -> np.ndarray:
    image = np.zeros((2, 2, 3), np.uint8)
    image[:, 0], image[:, 1] = row, flipped_row  # the flip puts flipped_row at (0, 0)
    return image


def _table_localizer(seed: int, queries: int, dim: int = 8) -> tuple[Localizer, list[np.ndarray], np.ndarray]:
    """20 unit references and ``queries`` table queries (row 20 + q, flipped view 20 + queries + q),
    with the table of unit vectors."""
    unit = np.random.default_rng(seed).standard_normal((20 + 2 * queries, dim)).astype(np.float32)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    localizer = Localizer(_TableEncoder(unit), pca_dim=None)
    localizer.index = ReferenceIndex(dim)
    localizer.index.add(unit[:20], [f"r{i}" for i in range(20)])
    return localizer, [_table_image(20 + q, 20 + queries + q) for q in range(queries)], unit


@pytest.mark.parametrize("dual", [False, True])
def test_csls_ranks_as_cross_domain_similarity_local_scaling(dual: bool) -> None:
    localizer, queries, unit = _table_localizer(3, 20)
    refs, views = unit[:20], unit[20:]  # 20 queries: view rows 20-39, flipped views 40-59
    found = localizer.localize(queries, k=20, dual=dual, csls_k=4)
    # CSLS (Conneau et al. 2018) in full: 2 cos(q, r) - mean cos of q to its 4 nearest references
    # - mean cos of r to its 4 nearest queries, with a dual query's cosine the larger of its views'
    cos = views[:20] @ refs.T
    if dual:
        cos = np.maximum(cos, views[20:] @ refs.T)
    r_query = np.sort(cos, axis=1)[:, -4:].mean(axis=1, keepdims=True)
    r_ref = np.sort(cos, axis=0)[-4:].mean(axis=0, keepdims=True)
    expected = np.argsort(-(2 * cos - r_query - r_ref), axis=1, kind="stable")
    assert [[int(n[1:]) for n in r.references] for r in found] == expected.tolist()
    # the distances are the ranking's: d(q, r) - h(r) / 2 with the squared distance d = 2 - 2 cos
    for r, row in zip(found, cos):
        ids = [int(n[1:]) for n in r.references]
        np.testing.assert_allclose(r.distances, 2 - 2 * row[ids] - (2 - 2 * r_ref[0, ids]) / 2, atol=1e-5)
        assert np.all(np.diff(r.distances) >= 0)
    plain = localizer.localize(queries, k=20, dual=dual)
    assert [r.references for r in plain] != [r.references for r in found]
    alone = localizer.localize(queries[:1], k=20, dual=dual, csls_k=4)  # one query: its plain order
    assert alone[0].references == plain[0].references


def test_csls_demotes_a_hub_among_real_descriptors(gardens_point: Path) -> None:
    frames = [0, 12, 24, 36, 48, 60, 72, 84]
    encoder = DenseVLAD(DenseVLADConfig(max_side=240))
    localizer = Localizer(encoder, pca_dim=None, progress=False)
    index = localizer.build([gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in frames],
                            names=[f"right{i}" for i in frames])
    queries = [gardens_point / "day_left" / f"Image{i:03d}.jpg" for i in frames]
    # a hub: the normalised mean of the queries' own descriptors, nearer to most of them than their frames
    hub = encoder.encode_many(queries, progress=False).mean(axis=0)
    index.add((hub / np.linalg.norm(hub))[None].astype(np.float32), ["hub"])
    plain = [r.references[0] for r in localizer.localize(queries, k=3, dual=False)]
    scaled = [r.references[0] for r in localizer.localize(queries, k=3, dual=False, csls_k=3)]
    assert plain.count("hub") == 7  # every query but one, whose own frame is nearer
    # demoted for all but the query whose frame is farthest (cosine 0.46 to the frame, 0.65 to the hub)
    assert sum(s == f"right{i}" for s, i in zip(scaled, frames)) == 7 and scaled.count("hub") == 1


@pytest.mark.parametrize("bad", [-1, 1.5, True])
def test_csls_k_is_checked(bad: object) -> None:
    localizer = Localizer(_TableEncoder(np.eye(2, dtype=np.float32)), pca_dim=None)
    localizer.index = ReferenceIndex(2)
    localizer.index.add(np.eye(2, dtype=np.float32), ["a", "b"])
    with pytest.raises(ConfigError, match="csls_k must be a whole number"):
        localizer.localize([_table_image(0, 1)], k=1, dual=False, csls_k=bad)  # type: ignore[arg-type]


def test_csls_reranks_the_first_candidates_of_a_large_index() -> None:
    from nightday.retrieve import CSLS_CANDIDATES

    rng = np.random.default_rng(4)
    unit = rng.standard_normal((10120, 8)).astype(np.float32)
    unit /= np.linalg.norm(unit, axis=1, keepdims=True)
    refs, queries = unit[:10000], unit[10000:]
    localizer = Localizer(_TableEncoder(queries), pca_dim=None)
    localizer.index = ReferenceIndex(8)
    localizer.index.add(refs, [str(i) for i in range(10000)])
    images = [np.full((2, 2, 3), q, np.uint8) for q in range(120)]
    found = localizer.localize(images, k=10, dual=False, csls_k=3)
    distances = ((queries[:, None] - refs[None]) ** 2).sum(-1)
    hub = np.sort(distances, axis=0)[:3].mean(axis=0) / 2  # every reference's mean distance to its 3 nearest queries
    first = np.argsort(distances, axis=1, kind="stable")[:, :CSLS_CANDIDATES]
    assert len(np.unique(first)) > 4096  # the candidates' vectors are read in more than one block
    for result, row, ids in zip(found, distances, first):
        expected = ids[np.argsort(row[ids] - hub[ids], kind="stable")][:10]
        assert [int(n) for n in result.references] == expected.tolist()




@pytest.mark.parametrize("dual", [False, True])
def test_a_query_bank_gives_one_query_at_a_time_the_batch_hubness_reduction(dual: bool) -> None:
    localizer, queries, _ = _table_localizer(5, 12)
    bank = QueryBank(capacity=100)
    online = [localizer.localize([q], k=20, dual=dual, csls_k=3, csls_bank=bank)[0] for q in queries]
    assert len(bank) == 12 and bank.vectors.shape == (12 * (2 if dual else 1), 8)
    # query i, localized after the i before it, ranks as the last query of a batch of the first i + 1
    for i in (0, 1, 4, 11):
        (*_, last) = localizer.localize(queries[: i + 1], k=20, dual=dual, csls_k=3)
        assert online[i].references == last.references
        np.testing.assert_allclose(online[i].distances, last.distances, atol=1e-5)
    # and the bank changed the ranking: without it each query alone keeps its plain order
    plain = [localizer.localize([q], k=20, dual=dual, csls_k=3)[0].references for q in queries]
    assert plain == [r.references for r in localizer.localize(queries, k=20, dual=dual)]
    assert plain != [r.references for r in online]


def test_a_query_bank_keeps_its_last_queries_and_can_stay_fixed() -> None:
    localizer, queries, _ = _table_localizer(6, 10)
    bank = QueryBank(capacity=4)
    for q in queries[:8]:
        localizer.localize([q], k=20, dual=False, csls_k=3, csls_bank=bank)
    assert len(bank) == 4  # queries 4-7
    fixed = QueryBank.load(bank.save(Path(tempfile.mkdtemp()) / "bank.npz"))
    fixed.update = False
    for q in queries[8:]:  # each against 4-7 and itself, and the bank stays as it was
        (banked,) = localizer.localize([q], k=20, dual=False, csls_k=3, csls_bank=fixed)
        (*_, batch) = localizer.localize([*queries[4:8], q], k=20, dual=False, csls_k=3)
        assert banked.references == batch.references
    assert len(fixed) == 4 and np.array_equal(fixed.vectors, bank.vectors)
    # a call with no query against a filled bank returns nothing and leaves the bank (it raised)
    assert localizer.localize([], k=20, dual=False, csls_k=3, csls_bank=bank) == [] and len(bank) == 4


def test_a_query_bank_leaves_out_failed_queries_and_refuses_another_index(gardens_point: Path,
                                                                         tmp_path: Path) -> None:
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    localizer = Localizer(encoder, pca_dim=None, progress=False)
    localizer.build([gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 30, 60)], names=["d0", "d30", "d60"])
    bank = QueryBank()
    night = [gardens_point / "night_right" / "Image030.jpg", tmp_path / "missing.jpg"]
    results = localizer.localize(night, k=3, dual=True, csls_k=2, csls_bank=bank)
    assert results[0].references and results[1].error is not None
    assert len(bank) == 1 and bank.vectors.shape == (2, encoder.dim)  # the read query's two views
    assert bank.space == {"dim": encoder.dim, "key": encoder.describe()["key"], "pca": None}
    other = Localizer(DenseVLAD(DenseVLADConfig(max_side=120)), pca_dim=None, progress=False)
    other.build([gardens_point / "day_right" / "Image000.jpg"], names=["d0"])
    with pytest.raises(ConfigError, match="queries of another index"):
        other.localize(night[:1], k=1, dual=False, csls_k=2, csls_bank=bank)
    with pytest.raises(ConfigError, match="csls_bank needs csls_k > 0"):
        localizer.localize(night[:1], k=1, dual=False, csls_bank=bank)


def test_a_query_bank_warns_of_queries_prepared_otherwise(gardens_point: Path, tmp_path: Path,
                                                           caplog: pytest.LogCaptureFixture) -> None:
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    denoised = Localizer(encoder, denoise="nlm", pca_dim=None, progress=False)
    denoised.build([gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 30, 60)], names=["d0", "d30", "d60"])
    night = [gardens_point / "night_right" / f"Image{i:03d}.jpg" for i in (0, 30, 60)]
    bank = QueryBank()
    denoised.localize(night[:2], k=3, dual=False, csls_k=2, csls_bank=bank)
    assert bank.preparation == {"equalize": False, "denoise": "nlm", "strength": 5.0, "clip": None,
                                "prepared_at": 160}
    bank = QueryBank.load(bank.save(tmp_path / "bank.npz"))
    assert bank.preparation is not None and bank.preparation["denoise"] == "nlm"
    raw = Localizer(encoder, pca_dim=None, progress=False)
    raw.index = denoised.index
    with caplog.at_level(logging.WARNING, logger="nightday.retrieve._bank"):
        denoised.localize(night[2:], k=3, dual=True, csls_k=2, csls_bank=bank)  # the views do not count
        assert not caplog.records
        for _ in range(2):  # warned once, and still localized and banked
            (result,) = raw.localize(night[2:], k=3, dual=False, csls_k=2, csls_bank=bank)
            assert result.references
    assert len(caplog.records) == 1 and "'denoise': 'none'" in caplog.records[0].getMessage()
    assert "give each preparation its own bank" in caplog.records[0].getMessage() and len(bank) == 5


def test_a_query_bank_hashes_a_translator_once_and_tells_another_apart(gardens_point: Path,
                                                                       caplog: pytest.LogCaptureFixture) -> None:
    from nightday.translate import Translator

    shipped = Translator.pretrained("gardens-point", device="cpu")
    keys = []
    shipped.cache_key = lambda key=shipped.cache_key: keys.append(key()) or keys[-1]  # type: ignore[method-assign]
    localizer = Localizer(DenseVLAD(DenseVLADConfig(max_side=160)), translator=shipped, pca_dim=None, progress=False)
    localizer.build([gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in (0, 30, 60)])
    night = [gardens_point / "night_right" / f"Image{i:03d}.jpg" for i in (0, 30, 60)]
    bank = QueryBank()
    with caplog.at_level(logging.WARNING, logger="nightday.retrieve._bank"):
        for query in night[:2]:
            localizer.localize([query], k=3, dual=False, csls_k=2, csls_bank=bank)
        assert len(keys) == 1 and bank.preparation is not None and bank.preparation["translator"] == keys[0]
        assert not caplog.records
        localizer.translator = Translator(shipped.generator, device="cpu")  # no pre-step: another preparation
        localizer.localize(night[2:], k=3, dual=False, csls_k=2, csls_bank=bank)
    assert len(caplog.records) == 1 and len(bank) == 3


def test_a_query_bank_checks_what_it_is_given(tmp_path: Path) -> None:
    with pytest.raises(ConfigError, match="capacity must be a whole number >= 1"):
        QueryBank(capacity=0)
    bank = QueryBank()
    with pytest.raises(ConfigError, match="views must divide the 3 rows"):
        bank.add(np.ones((3, 4), np.float32), views=2)
    with pytest.raises(ConfigError, match="must be finite"):
        bank.add(np.full((2, 4), np.nan, np.float32))
    bank.add(np.ones((2, 4), np.float32))
    with pytest.raises(ShapeError, match=r"expected shape \(queries \* views, 4\), got \(2, 5\)"):
        bank.add(np.ones((2, 5), np.float32))
    with pytest.raises(ConfigError, match="ending in .npz"):
        bank.save(tmp_path / "bank.txt")
    (tmp_path / "bad.npz").write_bytes(b"not a bank")
    with pytest.raises(DatasetError, match="bad.npz: not a QueryBank"):
        QueryBank.load(tmp_path / "bad.npz")
    loaded = QueryBank.load(bank.save(tmp_path / "bank.npz"))
    assert len(loaded) == 2 and loaded.capacity == 1000 and np.array_equal(loaded.owners, bank.owners)
