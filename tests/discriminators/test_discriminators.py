"""Views, multi-scale PatchGAN, the paper's variants and the losses."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from nightday.discriminators import (
    DISCRIMINATOR_PRESETS,
    ORIGINAL_BLUR_KERNEL,
    BlurredRGB,
    DenseRootSift,
    DiscriminatorConfig,
    Gradients,
    Luminance,
    MagnitudeOrientation,
    MultiScalePatchGAN,
    MultiViewDiscriminator,
    lsgan_loss,
    make_view,
    multiview_loss,
    original_blur_kernel,
    relativistic_lsgan_loss,
    scale_weights,
)
from nightday.errors import ConfigError, ShapeError


def test_blur_kernel_matches_fixture_and_scipy(todaygan_fixture) -> None:  # type: ignore[no-untyped-def]
    fixture = np.load(todaygan_fixture / "blur_kernel_5x5.npy")
    np.testing.assert_allclose(ORIGINAL_BLUR_KERNEL, fixture, atol=1e-8)
    np.testing.assert_allclose(original_blur_kernel(), fixture, atol=1e-7)
    from scipy.ndimage import gaussian_filter

    delta = np.zeros((5, 5))
    delta[2, 2] = 1
    np.testing.assert_allclose(original_blur_kernel(), gaussian_filter(delta, 3), atol=1e-12)


def test_views_toy() -> None:
    x = torch.zeros(1, 3, 8, 8)
    x[:, :, :, 4:] = 1.0  # bright right half
    g = Gradients()(x)  # subsampled to 4x4, valid -> 2x2
    assert g.shape == (1, 2, 2, 2)
    assert torch.all(g[:, 0] > 0) and torch.all(g[:, 1] == 0)  # x-gradient only, pointing right
    lum = Luminance()(torch.ones(1, 3, 2, 2))
    assert torch.allclose(lum, torch.full_like(lum, 1.0), atol=1e-6)
    flat = BlurredRGB()(torch.ones(1, 3, 9, 9))
    assert abs(float(flat[0, 0, 4, 4]) - ORIGINAL_BLUR_KERNEL.sum()) < 1e-5  # interior keeps mass
    assert float(flat[0, 0, 0, 0]) < 0.5  # zero padding at the border, as the original
    gauss = BlurredRGB("gaussian").weight
    assert abs(float(gauss.sum()) - 1) < 1e-5 and float(gauss.max() / gauss.min()) > 1.1
    mo = MagnitudeOrientation()(x)
    assert mo.shape == (1, 2, 2, 2) and torch.all(mo[:, 1].abs() < 0.01)  # orientation ~0 rad


def test_views_are_differentiable() -> None:
    x = torch.rand(1, 3, 16, 16, dtype=torch.float64, requires_grad=True)
    for spec in ("C", "L", "G", "M", "C+L+G"):
        view = make_view(spec).double()
        assert torch.autograd.gradcheck(lambda t, v=view: v(t).sum(), (x,), eps=1e-6, atol=1e-4), spec


def test_dense_rootsift_view_is_densevlads_descriptors_on_a_real_image(gardens_point) -> None:  # type: ignore[no-untyped-def]
    """The S view stacks, at each place, the RootSIFT descriptors DenseVLAD's encoder reads there."""
    from PIL import Image

    from nightday.vlad import DenseSiftConfig, dense_sift, phow_grid
    from nightday.vlad._torch import rgb_to_gray_torch

    rgb = np.array(Image.open(gardens_point / "night_right" / "Image000.jpg").convert("RGB").resize((96, 64)))
    x = torch.from_numpy(rgb).permute(2, 0, 1)[None].float() / 127.5 - 1
    view = DenseRootSift()
    out = view(x)
    grid = phow_grid(64, 96, DenseSiftConfig())
    ny, nx = min(g[2] for g in grid), min(g[3] for g in grid)
    assert view.channels == 512 and out.shape == (1, 512, ny, nx)
    # against the VLFeat-equal OpenCV/numpy dense SIFT (integer levels) of the same gray image
    gray = rgb_to_gray_torch(((x + 1) * 0.5).clamp(0, 1), "none")[0].numpy()
    reference = dense_sift(gray, backend="opencv")
    start, first_centres = 0, None
    for k, (_, _, rows, cols) in enumerate(grid):
        # position (i, j) of every scale is the same place: the grids share centres, coarser ones end sooner
        centres = reference.keypoints[start:start + rows * cols].reshape(rows, cols, 2)[:ny, :nx]
        first_centres = centres if first_centres is None else first_centres
        assert np.array_equal(centres, first_centres), k
        block = reference.descriptors[start:start + rows * cols].reshape(rows, cols, 128)[:ny, :nx].astype(np.float64)
        root = np.sqrt(block / (block.sum(-1, keepdims=True) + 1e-12))
        mine = out[0, 128 * k:128 * (k + 1)].permute(1, 2, 0).double().numpy()
        assert np.abs(mine - root).max() < 0.05, k  # continuous vs floored levels, nothing else
        assert np.abs(mine - root).mean() < 0.01, k
        start += rows * cols
    x.requires_grad_(True)
    view(x).sum().backward()
    assert x.grad is not None and float(x.grad.abs().sum()) > 0
    d = MultiViewDiscriminator(DiscriminatorConfig(views="L,G,S", ndf=4, n_layers=3))
    assert [len(v) for v in d(x.detach())] == [3, 2, 2]  # S is at half resolution, like G: one layer fewer


def test_multiscale_patchgan_outputs_every_scale() -> None:
    d = MultiScalePatchGAN(3, ndf=4, n_layers=4)
    preds = d(torch.zeros(2, 3, 120, 160))
    assert [tuple(p.shape) for p in preds] == [(2, 31, 41), (2, 16, 21), (2, 9, 11), (2, 11, 13)]
    single_d = MultiScalePatchGAN(3, ndf=4, n_layers=4, single_scale=True)
    single = single_d(torch.zeros(2, 3, 120, 160))
    assert [tuple(p.shape) for p in single] == [(2, 11, 13)]
    assert (d.num_scales, single_d.num_scales) == (len(preds), len(single))  # what the losses weight by
    with pytest.raises(ConfigError, match="n_layers must be >= 1"):
        MultiScalePatchGAN(3, n_layers=0)
    with pytest.raises(ShapeError, match="2 scales \\(as the real ones\\)"):
        relativistic_lsgan_loss(preds[:2], preds[:3], True)


@pytest.mark.parametrize("preset", ["cyclegan", "C", "C,G", "L,G", "C,L", "C+L+G", "C,L,M", "C,L,G"])
def test_paper_table_variants_build_and_run(preset: str) -> None:
    config = DISCRIMINATOR_PRESETS[preset]
    d = MultiViewDiscriminator(DiscriminatorConfig(views=config.views, ndf=4, n_layers=3,
                                                   single_scale=config.single_scale))
    out = d(torch.rand(1, 3, 64, 64) * 2 - 1)
    assert len(out) == len(config.views.split(","))
    # Hand-computed: against itself the relativistic gap is 0, every scale's term is (0 -+ 1)^2 = 1,
    # and the original weighting divides sum(w * 1) by sum(w) * n: exactly 1 / n for n scales.
    for view_out in out:
        assert float(relativistic_lsgan_loss(view_out, view_out, True).detach()) == pytest.approx(1.0 / len(view_out))
    expected = sum(1.0 / len(v) for v in out) / len(out)
    assert float(multiview_loss(out, out, for_discriminator=False).detach()) == pytest.approx(expected)
    assert all((len(v) == 1) == config.single_scale for v in out)  # one decision, or one per scale


def test_bad_view_spec() -> None:
    with pytest.raises(ConfigError, match="unknown view"):
        MultiViewDiscriminator(DiscriminatorConfig(views="C,X"))
    with pytest.raises(ConfigError, match="no discriminator views in ' , '"):
        MultiViewDiscriminator(DiscriminatorConfig(views=" , "))
    with pytest.raises(ShapeError, match="luminance input"):
        Luminance()(torch.zeros(1, 1, 8, 8))


def test_loss_weighting_hand_worked() -> None:
    assert scale_weights(3) == [1.0, 2.0, 4.0]
    real = [torch.full((1, 2, 2), 1.0), torch.full((1, 1, 1), 2.0)]
    fake = [torch.zeros(1, 2, 2), torch.zeros(1, 1, 1)]
    # D: (1-0-1)^2 = 0 and (2-0-1)^2 = 1; weights 1, 3; / (4 * 2)
    assert float(relativistic_lsgan_loss(real, fake, True)) == pytest.approx(3 / 8)
    # G: (1+1)^2 = 4 and (2+1)^2 = 9 -> (4 + 27) / 8
    assert float(relativistic_lsgan_loss(real, fake, False)) == pytest.approx(31 / 8)
    assert float(lsgan_loss(fake, target_real=False)) == 0.0


def test_generator_side_does_not_train_real_branch() -> None:
    real = [torch.ones(1, 2, 2, requires_grad=True)]
    fake = [torch.zeros(1, 2, 2, requires_grad=True)]
    relativistic_lsgan_loss(real, fake, False).backward()
    assert real[0].grad is None and fake[0].grad is not None
