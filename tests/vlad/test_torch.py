"""The torch DenseVLAD: batches and devices, fidelity to VLFeat, and the differentiable module."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image

from nightday.errors import ConfigError, ImageTooSmallError, ShapeError
from nightday.vlad import DenseSiftConfig, DenseVLAD, DenseVLADConfig, DenseVLADModule, Vocabulary
from nightday.vlad._torch import dense_sift_torch, dense_vlad_torch, rgb_to_gray_torch


def _rgb_tensor(path: Path, size: tuple[int, int] | None = None) -> torch.Tensor:
    image = Image.open(path).convert("RGB")
    if size is not None:
        image = image.resize(size, Image.Resampling.BICUBIC)
    return torch.from_numpy(np.asarray(image).copy()).permute(2, 0, 1)[None].float() / 255.0


def test_torch_is_the_default_backend_and_opencv_still_matches(vlfeat_tokyo: dict[str, np.ndarray]) -> None:
    assert DenseVLADConfig().backend == "torch"
    gray8 = np.round(vlfeat_tokyo["night_gray"] * 255).astype(np.uint8)
    ref = vlfeat_tokyo["night_vlad"] / np.linalg.norm(vlfeat_tokyo["night_vlad"])
    for backend in ("torch", "opencv"):
        v = DenseVLAD(DenseVLADConfig(backend=backend)).encode(gray8)  # type: ignore[arg-type]
        assert float(v @ ref) > 0.9999, backend  # measured 0.9999998 (torch and opencv)


def test_batch_equals_single_images(gardens_point: Path) -> None:
    encoder = DenseVLAD()
    paths = [gardens_point / "night_right" / f"Image{i:03d}.jpg" for i in (3, 40, 77)]
    grays = np.stack([encoder.gray(p) for p in paths])
    batch = encoder.encode_gray_batch(grays)
    for gray, vector in zip(grays, batch):
        np.testing.assert_allclose(encoder.encode_gray_batch(gray[None])[0], vector, atol=1e-6)
    # encode_many groups consecutive same-size images (and a 960x540 day image resized
    # to 640x360 joins them) and keeps input order.
    mixed = [paths[0], gardens_point / "day_right" / "Image003.jpg", np.zeros((50, 60), np.uint8), paths[1]]
    out = encoder.encode_many(mixed, workers=2, progress=False)
    np.testing.assert_allclose(out[0], batch[0], atol=1e-6)
    np.testing.assert_allclose(out[3], batch[1], atol=1e-6)
    np.testing.assert_allclose(out[2], encoder.encode(mixed[2]), atol=1e-6)


def test_encode_many_applies_pca_once_and_skips_failures(gardens_point: Path, tmp_path: Path) -> None:
    encoder = DenseVLAD()
    paths = [gardens_point / "day_right" / f"Image{i:03d}.jpg" for i in range(0, 30, 10)]
    encoder.fit_pca(encoder.encode_many(paths, progress=False), dim=2)
    broken = tmp_path / "broken.jpg"
    broken.write_bytes(b"\xff\xd8 not a jpeg")
    failures: list = []
    out = encoder.encode_many([paths[0], broken, paths[1]], on_error="skip", failures=failures, progress=False)
    assert out.shape == (3, 2) and np.isnan(out[1]).all() and np.isfinite(out[[0, 2]]).all()
    assert [f.index for f in failures] == [1] and "broken.jpg" in failures[0].error
    np.testing.assert_allclose(out[0], encoder.encode(paths[0]), atol=1e-5)


def test_bad_inputs_are_named_errors() -> None:
    encoder = DenseVLAD()
    with pytest.raises(ShapeError, match="same-size"):
        encoder.encode_gray_batch([np.zeros((40, 40), np.float32), np.zeros((40, 48), np.float32)])  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="not available"):
        DenseVLAD(device="cuda:7" if torch.cuda.is_available() else "cuda")
    with pytest.raises(ConfigError, match="not a torch device"):
        DenseVLAD(device="gpu-please")
    module = DenseVLADModule()
    with pytest.raises(ConfigError, match="float tensor"):
        module(torch.zeros(1, 3, 40, 40, dtype=torch.uint8))
    with pytest.raises(ShapeError, match=r"\(B, 3, H, W\)"):
        module(torch.zeros(3, 40, 40))
    with pytest.raises(ImageTooSmallError, match="footprint"):
        module(torch.zeros(1, 3, 20, 40))
    with pytest.raises(ConfigError, match="quantize"):
        DenseVLADModule(quantize="round")  # type: ignore[arg-type]


def test_module_equals_the_reference_pipeline_on_real_images(tokyo_pair: Path) -> None:
    encoder = DenseVLAD()
    for name in ("day_database.png", "night_query.jpg"):
        reference = encoder.encode(tokyo_pair / name)
        rgb = _rgb_tensor(tokyo_pair / name, None if name.endswith("png") else (640, 480))
        with torch.no_grad():
            ste = DenseVLADModule()(rgb)[0].numpy()
            continuous_gray = DenseVLADModule(gray_levels="none")(rgb)[0].numpy()
            unquantized = DenseVLADModule(quantize="none")(rgb)[0].numpy()
        # The straight-through module computes the reference forward: measured 0.9999999 (day),
        # 1.0 (night; resized by PIL here as for the reference).
        assert float(ste @ reference) > 0.9999, name
        # Gray not rounded to 256 levels: measured 0.99988 (day) / 0.99975 (night).
        assert float(continuous_gray @ reference) > 0.999, name
        # Skipping the descriptors' uint8 truncation changes RootSIFT's small entries:
        # measured 0.9924 (day) / 0.9930 (night). That is why "ste" is the default.
        assert 0.98 < float(unquantized @ reference) < 0.9999, name


def test_mixed_precision_regions_do_not_change_densevlad(tokyo_pair: Path) -> None:
    """Inside autocast (a TrainConfig(amp=True) step) DenseVLAD still runs in float32: the same vectors."""
    rgb = _rgb_tensor(tokyo_pair / "night_query.jpg", (128, 96))
    module = DenseVLADModule()
    with torch.no_grad():
        plain = module(rgb)
        sift = dense_sift_torch(rgb_to_gray_torch(rgb))[0]
    plain_grad_path = module(rgb.clone().requires_grad_(True)).detach()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        with torch.no_grad():  # was a TypeError (numpy's sqrt on bf16) before the float32 guard
            assert torch.equal(module(rgb), plain)
            assert torch.equal(dense_sift_torch(rgb_to_gray_torch(rgb))[0], sift)
        image = rgb.clone().requires_grad_(True)
        vector = module(image)  # was a scatter dtype error under autograd
        assert vector.dtype == torch.float32 and torch.equal(vector.detach(), plain_grad_path)
        (grad,) = torch.autograd.grad(vector[0, :2048].sum(), image)
        assert torch.isfinite(grad).all() and grad.abs().sum() > 0
        # a bf16 image, as a generator gives inside the region, is encoded in float32 too
        assert module(rgb.bfloat16()).dtype == torch.float32


def test_gradcheck_on_a_tiny_double_image() -> None:
    torch.manual_seed(0)
    config = DenseSiftConfig(sizes=(4,), step=3)
    centers = torch.from_numpy(Vocabulary.torii15().centers[:6]).double()
    image = torch.rand(1, 16, 17, dtype=torch.float64, requires_grad=True)

    def fn(x: torch.Tensor) -> torch.Tensor:
        return dense_vlad_torch(x, centers, config=config, quantize="none")

    assert torch.autograd.gradcheck(fn, (image,), eps=1e-6, atol=1e-5, rtol=1e-3)


def test_gradients_stay_finite_on_flat_regions(tokyo_pair: Path) -> None:
    # Flat patches give all-zero frames (contrast below the threshold); their norms are
    # zero and sqrt's derivative there is infinite: no NaN may leak into the gradient.
    image = _rgb_tensor(tokyo_pair / "day_database.png", (64, 48))
    image[..., :30, :40] = 0.5
    image.requires_grad_(True)
    for quantize in ("ste", "none"):
        vector = DenseVLADModule(quantize=quantize, gray_levels="none")(image)
        (grad,) = torch.autograd.grad(vector[0, :2048].sum(), image)
        assert torch.isfinite(vector).all() and torch.isfinite(grad).all() and grad.abs().sum() > 0, quantize


def test_gray_straight_through_keeps_reference_levels() -> None:
    rgb = torch.rand(1, 3, 4, 4, requires_grad=True)
    gray = rgb_to_gray_torch(rgb, "ste")
    assert torch.equal(gray * 255, (gray * 255).round())
    gray.sum().backward()
    assert rgb.grad is not None
    np.testing.assert_allclose(rgb.grad[0, :, 0, 0].numpy(), [0.2989, 0.5870, 0.1140], rtol=1e-6)


def test_optimising_pixels_reduces_the_distance_to_the_day_image(tokyo_pair: Path) -> None:
    module = DenseVLADModule(gray_levels="none")
    night = _rgb_tensor(tokyo_pair / "night_query.jpg", (160, 120))
    with torch.no_grad():
        day = module(_rgb_tensor(tokyo_pair / "day_database.png", (160, 120)))
    pixels = night.clone().requires_grad_(True)
    optimizer = torch.optim.Adam([pixels], lr=0.01)
    distances = []
    for _ in range(6):
        distance = (module(pixels.clamp(0, 1)) - day).pow(2).sum()
        optimizer.zero_grad()
        distance.backward()
        assert pixels.grad is not None and float(pixels.grad.abs().sum()) > 0
        optimizer.step()
        distances.append(float(distance.detach()))
    assert distances[-1] < 0.9 * distances[0], distances


def test_inplace_orientation_maps_equal_the_autograd_path_bit_for_bit(tokyo_pair: Path) -> None:
    # encode() takes the in-place arithmetic, DenseVLADModule the autograd one: one set of values.
    from nightday.vlad._torch import _orientation_maps, _presmooth

    gray = rgb_to_gray_torch(_rgb_tensor(tokyo_pair / "night_query.jpg", (160, 120)))
    smoothed = _presmooth(gray, DenseSiftConfig())
    noise = torch.rand(2, 30, 41, generator=torch.Generator().manual_seed(0))
    images = [smoothed[:, 0], smoothed[:, 3], torch.zeros(1, 24, 24), noise]
    for image in images:
        for pad in ((0, 0, 0, 0), (5, 6, 5, 6), (8, 9, 9, 9)):
            with torch.no_grad():
                fast = _orientation_maps(image.contiguous(), pad)
            reference = _orientation_maps(image.clone().requires_grad_(True), pad).detach()
            assert fast.shape == reference.shape
            assert torch.equal(fast, reference)


def test_scales_on_worker_threads_give_the_one_thread_result(gardens_point: Path) -> None:
    # Each scale runs on a pool thread with one torch thread, its sums its own, added in scale
    # order; one thread runs the same per-scale arithmetic in turn: the same vectors, bit for
    # bit, whatever the thread count (torchrun's one-thread ranks equal a two-thread process).
    import nightday.vlad._torch as backend

    encoder = DenseVLAD()
    paths = [gardens_point / "night_right" / f"Image{i:03d}.jpg" for i in (5, 60)]
    grays = np.stack([encoder.gray(p) for p in paths])
    threads = torch.get_num_threads()
    try:
        torch.set_num_threads(2)
        parallel = encoder.encode_gray_batch(grays)
        again = encoder.encode_gray_batch(grays)
        assert torch.get_num_threads() == 2  # the pool's one-thread setting stays in its threads
        assert backend._thread_pool(2).submit(torch.get_num_threads).result() == 1
        torch.set_num_threads(1)
        serial = encoder.encode_gray_batch(grays)
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_array_equal(parallel, again)
    np.testing.assert_array_equal(parallel, serial)


def test_opencv_presmoothing_equals_the_convolution(tokyo_pair: Path) -> None:
    # Without autograd the pre-smoothing is the opencv backend's sepFilter2D; with it, a conv.
    from nightday.vlad._torch import _presmooth

    gray = rgb_to_gray_torch(_rgb_tensor(tokyo_pair / "night_query.jpg", (160, 120)))
    with torch.no_grad():
        fast = _presmooth(gray, DenseSiftConfig())
        one = _presmooth(gray, DenseSiftConfig(), [2])
    conv = _presmooth(gray.clone().requires_grad_(True), DenseSiftConfig()).detach()
    assert fast.shape == conv.shape == (1, 4, 120, 160)
    torch.testing.assert_close(fast, conv, atol=1e-6, rtol=0)  # measured 3e-7 (float32 summation order)
    torch.testing.assert_close(one[:, 0], fast[:, 2], atol=0, rtol=0)


def _encode_in_child(encoder: DenseVLAD, grays: np.ndarray, queue: object) -> None:
    queue.put(encoder.encode_gray_batch(grays))  # type: ignore[attr-defined]


@pytest.mark.skipif(not hasattr(__import__("os"), "fork"), reason="needs fork")
def test_a_forked_child_encodes_after_the_parent_did() -> None:
    # The scale workers' threads do not survive fork: a child that inherited the parent's
    # pool would wait forever on it (it did, before the pools were dropped at fork).
    import multiprocessing
    import queue as queue_module

    threads = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        encoder = DenseVLAD()
        grays = np.random.default_rng(0).random((2, 80, 96)).astype(np.float32)
        parent = encoder.encode_gray_batch(grays)
        context = multiprocessing.get_context("fork")
        results = context.Queue()
        child = context.Process(target=_encode_in_child, args=(encoder, grays, results))
        child.start()
        try:
            from_child = results.get(timeout=120)
        except queue_module.Empty:
            pytest.fail("the forked child did not finish encoding within 120 s")
        finally:
            child.join(10)
            if child.is_alive():
                child.kill()
    finally:
        torch.set_num_threads(threads)
    np.testing.assert_array_equal(from_child, parent)


def test_scale_workers_split_torch_threads() -> None:
    from nightday.vlad._torch import _scale_workers

    threads = torch.get_num_threads()
    try:
        for total, expected in ((1, (1, 1)), (2, (2, 1)), (3, (3, 1)), (16, (4, 4))):
            torch.set_num_threads(total)
            assert _scale_workers(torch.zeros(1, 40, 40), 4) == expected
        assert _scale_workers(torch.zeros(1, 40, 40, requires_grad=True), 4) == (1, 1)  # autograd: caller
    finally:
        torch.set_num_threads(threads)


def test_low_contrast_frames_go_to_the_first_centre_of_smallest_norm(tokyo_pair: Path) -> None:
    """Zeroed (low-contrast) frames are assigned by the score alone, with no mask: exactly
    ``||c||^2`` on every centre, so the first centre of smallest norm, as in the opencv backend."""
    from nightday.vlad._torch import _assign, _descriptor_blocks, _rootsift

    voc = Vocabulary.torii15()
    gray = torch.from_numpy(DenseVLAD().gray(tokyo_pair / "day_database.png"))[None, :120, :160].contiguous()
    gray[:, 40:100, 30:130] = 0.5  # a flat patch: frames below the contrast threshold
    centers_t = torch.from_numpy(voc.centers).t().contiguous()
    sq = torch.from_numpy(voc._sq_norms)
    seen = 0
    with torch.no_grad():
        for descriptors, contrast in _descriptor_blocks(gray, DenseSiftConfig(), "floor", 4096):
            x = _rootsift(descriptors.clone()).reshape(-1, 128)
            index = _assign(x, centers_t, sq)
            zero = (contrast < DenseSiftConfig().contrast_threshold).reshape(-1)
            assert bool((x[zero] == 0).all())
            assert set(index[zero].tolist()) <= {int(np.argmin(voc._sq_norms))}
            # the same rule as Vocabulary.assign (another BLAS may round a near-tie the other way)
            assert float((index.numpy() == voc.assign(x.numpy())).mean()) > 0.999
            seen += int(zero.sum())
    assert seen > 100


def test_soft_assignment_keeps_the_vectors_and_lends_the_assignment_a_gradient(tokyo_pair: Path) -> None:
    night = _rgb_tensor(tokyo_pair / "night_query.jpg", (96, 72))
    day = _rgb_tensor(tokyo_pair / "day_database.png", (96, 72))
    with torch.no_grad():
        target = DenseVLADModule(gray_levels="none")(day)

    def vectors_and_grad(alpha: float, batch: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        pixels = batch.clone().requires_grad_(True)
        v = DenseVLADModule(gray_levels="none", soft_assignment=alpha)(pixels)
        (grad,) = torch.autograd.grad((v[0] - target[0]).pow(2).sum(), pixels)
        return v.detach(), grad

    def cosine(a: torch.Tensor, b: torch.Tensor) -> float:
        return float((a * b).sum() / (a.norm() * b.norm()))

    hard_v, hard_g = vectors_and_grad(0.0, night)
    soft_v, soft_g = vectors_and_grad(100.0, night)
    assert torch.equal(soft_v, hard_v)  # straight-through: DenseVLAD's values
    assert cosine(soft_g, hard_g) < 0.95  # the assignment's gradient is new
    # In a batch, each image's vector and gradient are its own.
    batch_v, batch_g = vectors_and_grad(100.0, torch.cat([night, day]))
    assert torch.equal(batch_v[0], soft_v[0]) and float(batch_g[1].abs().sum()) == 0.0
    torch.testing.assert_close(batch_g[:1], soft_g, rtol=1e-4, atol=1e-9)
    with pytest.raises(ConfigError, match="soft_assignment"):
        DenseVLADModule(soft_assignment=-1.0)
    with pytest.raises(ConfigError, match="soft_assignment"):
        dense_vlad_torch(torch.rand(1, 40, 40), target.new_zeros(128, 128), soft_assignment=-1.0)


@pytest.mark.parametrize("center", [False, True])
def test_module_with_a_pca_and_its_own_resize_equals_the_encoder(gardens_point: Path, center: bool) -> None:
    from nightday.io import read_rgb, resize_max_side
    from nightday.vlad import PCAWhitening

    frames = [read_rgb(gardens_point / "day_right" / f"Image{i:03d}.jpg") for i in range(0, 100, 10)]
    encoder = DenseVLAD(DenseVLADConfig(max_side=160))
    encoder.fit_pca(frames[:8], dim=5, center=center, progress=False)
    module = DenseVLADModule.from_dense_vlad(encoder)
    assert module.out_dim == 5

    def batch(images: list[np.ndarray]) -> torch.Tensor:
        return torch.from_numpy(np.stack(images)).permute(0, 3, 1, 2).float() / 255

    shrunk = [resize_max_side(im, 160) for im in frames[8:]]
    with torch.no_grad():
        projected = module(batch(shrunk)).numpy()
        full = module(batch(frames[8:])).numpy()  # 960x540: the module shrinks them itself
    # measured 9e-7 (2e-6 centred): the same projection and whitening as the encoder
    np.testing.assert_allclose(projected, encoder.encode_many(shrunk, progress=False), atol=2e-5)
    # torch's antialiased bicubic against PIL's: measured cosine 0.9992 and 0.9998
    assert (full * encoder.encode_many(frames[8:], progress=False)).sum(1).min() > 0.995
    other = PCAWhitening(dim=2).fit(np.random.default_rng(0).standard_normal((4, 64)).astype(np.float32))
    with pytest.raises(ShapeError, match="fit the PCA on VLADs of this vocabulary"):
        DenseVLADModule(pca=other)
    with pytest.raises(ShapeError, match="DenseVLADModule input"):
        module(np.zeros((1, 3, 40, 40), np.float32))  # type: ignore[arg-type]
