"""BSD with per-pixel weights: the paper's rule pixel by pixel, constant maps as the scalar rule."""
from __future__ import annotations

import pytest
import torch
from guidance_components import if_denoiser, noisy

from meshup_nb.guidance import AttentionControl, BlendedScoreDistillation, GuidanceConfig
from meshup_nb.guidance.attention import Segment
from meshup_nb.guidance.bsd import cfg_weights, resolve_cfg, split_weights

T = 500


def _call(bsd, images, weights, seed=0):
    x = images.clone().requires_grad_(True)
    out = bsd(x, ["a dog", "a cat"], weights, generator=torch.Generator().manual_seed(seed))
    out.loss.backward()
    return out, x.grad


def test_constant_maps_are_the_scalar_call_bit_for_bit(denoiser, images):
    bsd = BlendedScoreDistillation(denoiser)
    B, H, W = images.shape[0], 16, 16
    # float32 maps hold 0.3 as 0.30000001...: the scalar call uses the very numbers the maps hold
    w0, w1 = float(torch.tensor(0.3)), float(torch.tensor(0.6))
    scalar, g_scalar = _call(bsd, images, [w0, w1])
    mapped, g_mapped = _call(bsd, images, [torch.full((B, H, W), w0), torch.full((B, 1, H, W), w1)])
    assert torch.equal(scalar.loss, mapped.loss) and torch.equal(g_scalar, g_mapped)


def test_the_per_pixel_path_with_constant_maps_equals_the_scalar_rule(denoiser, images):
    bsd = BlendedScoreDistillation(denoiser)
    x_t = noisy(denoiser, images)
    embs = [denoiser.encode(["a dog"]), denoiser.encode(["a cat"])]
    scalar = bsd.predict(x_t, T, embs, [0.3, 0.6])
    maps = {0: torch.full((2, 16, 16), 0.3), 1: torch.full((2, 16, 16), 0.6)}  # forced past the constant check
    per_pixel = bsd._predict(x_t, T, embs, [0.3, 0.6], [None, None], None, None, False, maps)
    torch.testing.assert_close(per_pixel.blend, scalar.blend, rtol=0, atol=1e-5)
    assert (scalar.blend - scalar.plain).abs().max() > 1e-3  # the blend is not the null prediction


def test_each_pixel_blends_with_its_own_weights_at_an_attention_layer():
    # one image, 4x4 tokens; rows [target 0 | blend]; target weight 1 on the left half, 0 on the right
    w = torch.zeros(1, 4, 4)
    w[..., :2] = 1.0
    control = AttentionControl(n_images=1, weights={0: 1.0}, pixel_weights={0: w})
    x = torch.randn(2, 16, 3)
    segments = [Segment("target", 0, 0, 1, 0), Segment("blend", -1, 0, 1, 1)]
    with control.call(segments, (4, 4), persist=False):
        out = control.blend("layer", x, spatial=True)
    left = w[0].flatten() == 1.0
    assert torch.equal(out[1, left], x[0, left])  # w = 1: the target's activation
    assert torch.equal(out[1, ~left], x[1, ~left])  # w = 0: the blending branch's own
    assert torch.equal(out[0], x[0])  # target rows are left alone


def test_layer_grids_area_average_the_map_and_blend_points_use_each_views_mean():
    w = torch.zeros(1, 4, 4)
    w[0, 0, 0] = 1.0  # one pixel of 16: a quarter of the top-left cell at 2x2, 1/16 of the mean
    control = AttentionControl(n_images=1, weights={0: 1.0}, pixel_weights={0: w})
    segments = [Segment("target", 0, 0, 1, 0), Segment("blend", -1, 0, 1, 1)]
    target, own = torch.ones(1, 4, 1), torch.zeros(1, 4, 1)
    with control.call(segments, (4, 4), persist=False):
        coarse = control.blend("down", torch.cat([target, own]), spatial=True)
        point = control.blend("add_embedding", torch.tensor([[1.0, 1.0], [0.0, 0.0]]))
    torch.testing.assert_close(coarse[1, :, 0], torch.tensor([0.25, 0.0, 0.0, 0.0]))
    torch.testing.assert_close(point[1], torch.full((2,), 1 / 16))


def test_a_map_that_is_zero_everywhere_does_not_run_its_target(images):
    den = if_denoiser()
    bsd = BlendedScoreDistillation(den)
    x_t = noisy(den, images)
    half = torch.zeros(2, 16, 16)
    half[..., :8] = 0.5
    out = bsd.predict(x_t, T, [den.encode(["a dog"]), den.encode(["a cat"])], [torch.zeros(2, 16, 16), half])
    assert set(out.targets) == {1}


@pytest.mark.parametrize("maps, match", [
    ([torch.zeros(3, 8, 8), 0.5], r"shape \(3, 8, 8\); expected \(B=2"),
    ([torch.full((2, 8, 8), 0.5), torch.zeros(2, 4, 4)], "the other maps' shape"),
    ([torch.full((2, 8, 8), 1.5), 0.0], r"values in \[1.5, 1.5\]"),
    ([torch.full((2, 8, 8), float("nan")), 0.0], "values in"),
    ([torch.linspace(0, 1, 128).reshape(2, 8, 8), 0.5], "sum to 1.5 > 1 at some pixel"),
])
def test_bad_maps_are_refused_in_one_line(maps, match):
    with pytest.raises(ValueError, match=match) as info:
        split_weights(maps, 2, 2)
    assert "\n" not in str(info.value)


def test_maps_summing_to_one_within_the_tolerance_pass_and_keep_their_largest_value():
    ramp = torch.linspace(0, 1, 128).reshape(2, 8, 8)
    numbers, maps = split_weights([0.5 * ramp + 5e-7, 1.0 - 0.5 * ramp], 2, 2)  # totals 1 + 5e-7
    assert set(maps) == {0, 1} and numbers == [pytest.approx(0.5 + 5e-7), 1.0]


def test_auto_cfg_with_maps_is_one_rule_per_call():
    ramp = torch.linspace(0, 1, 128).reshape(2, 8, 8)
    # one target below 1 somewhere: self-blending, the modified CFG (zero gradient where w = 0)
    numbers, maps = split_weights([ramp], 1, 2)
    assert resolve_cfg("auto", cfg_weights(numbers, maps)) == "modified"
    numbers, maps = split_weights([ramp, 1.0 - ramp], 2, 2)
    assert resolve_cfg("auto", cfg_weights(numbers, maps)) == "standard"
    bsd = BlendedScoreDistillation(if_denoiser(), GuidanceConfig(cfg="auto"))
    images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(1))
    # the modified CFG's gradient is w(t) s (eps_blend - eps_plain): with the map 0 everywhere but
    # one pixel it is small, where the standard formula's would carry the unconditional score
    tiny = torch.zeros(2, 16, 16)
    tiny[:, 0, 0] = 0.01
    out = bsd(images, ["a dog"], [tiny], generator=torch.Generator().manual_seed(0))
    standard = BlendedScoreDistillation(bsd.denoiser, GuidanceConfig(cfg="standard"))(
        images, ["a dog"], [tiny], generator=torch.Generator().manual_seed(0))
    assert out.grad_norm < 0.1 * standard.grad_norm
