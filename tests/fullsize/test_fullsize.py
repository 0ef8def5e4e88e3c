"""The published IF / SD architectures with random weights through the library (issue 23).

The full-size checks (marker ``fullsize``) take minutes and several GB each on the CPU, so the
default run leaves them out; ``meshup-nb bench fullsize --json`` runs the same checks, each in a
process of its own, and reports seconds and peak RSS. The default run keeps the cheap tests below:
the configs against the model cards, the same check functions on tiny UNets of both attention
styles and on narrowed copies of the real configs, and the two bugs the real shapes found.
"""
from __future__ import annotations

import pytest
import torch
from guidance.guidance_components import (
    alphas_cumprod,
    if_denoiser,
    make_clip,
    make_sd_unet,
    make_tokenizer,
)

from meshup_nb.bench import fullsize
from meshup_nb.guidance import BlendedScoreDistillation, CLIPTextEncoder, Denoiser


# ---- the configs ---------------------------------------------------------------------------------
def test_parameter_counts_match_the_model_cards():
    # model cards: IF-I-XL 4.3B, IF-I-M 400M (IF README: "[400M]"), SD-1.5 UNet 860M; the SD VAE 84M
    assert fullsize.parameter_count("if-xl")["unet"] == pytest.approx(4.3e9, rel=0.01)
    assert fullsize.parameter_count("if-m")["unet"] == pytest.approx(4.0e8, rel=0.08)
    sd = fullsize.parameter_count("sd-1.5")
    assert sd["unet"] == pytest.approx(8.6e8, rel=0.01)
    assert sd["vae"] == pytest.approx(8.4e7, rel=0.01)


def test_configs_have_the_published_text_widths_and_grids():
    assert fullsize.load_config("if-i-xl-unet")["encoder_hid_dim"] == 4096  # T5-XXL
    assert fullsize.load_config("if-i-m-unet")["encoder_hid_dim"] == 4096
    sd = fullsize.load_config("sd-1.5-unet")
    assert sd["cross_attention_dim"] == 768 and sd["sample_size"] == 64  # CLIP ViT-L/14, 512 px / 8
    with pytest.raises(FileNotFoundError, match="available"):
        fullsize.load_config("sd-9")


def test_random_text_encoders_have_the_right_width():
    for kind, width in (("t5", 4096), ("clip", 768)):
        enc = fullsize.random_text_encoder(kind, width)
        assert enc(["a dog"]).shape == (1, 77, width)


# ---- the checks on tiny UNets (cheap; the same code as the full-size run) ----------------------------
def sd_pixel_64() -> Denoiser:
    """SD-style attention (attn1 / attn2) at a 64x64 grid: finer than ROIConfig.roi_resolution (32)."""
    return Denoiser(make_sd_unet(sample_size=64), CLIPTextEncoder(make_clip(), make_tokenizer(bos=True, max_length=8)),
                    alphas_cumprod(), resolution=64, suffix=", a 3d rendering", default_guidance_scale=7.5)


@pytest.mark.parametrize("check", fullsize.CHECKS)
@pytest.mark.parametrize("make", [if_denoiser, sd_pixel_64], ids=["if", "sd64"])
def test_checks_pass_on_tiny_unets(make, check):
    out = fullsize.CHECK_FUNCTIONS[check](make())
    assert out["calls"] >= out["layers"] > 0


def test_localised_roi_map_keeps_the_finest_grid():
    out = fullsize.check_localised(sd_pixel_64())
    assert out["roi_grids"][0] == 64 and out["roi_map"][-2:] == [64, 64]


def test_probe_catches_an_unrestored_processor():
    from diffusers.models.attention_processor import AttnProcessor

    den = sd_pixel_64()
    before = den.unet.attn_processors
    den.unet.set_attn_processor(AttnProcessor())
    assert not fullsize._same_processors(before, den.unet)


def test_probe_catches_a_layer_left_uncontrolled():
    den = if_denoiser()
    with fullsize.ProcessorProbe(den.unet) as probe:
        den.predict_noise(torch.zeros(1, 3, 16, 16), 10, den.encode(["a dog"]))
    assert probe.check({1}, 16)["layers"] == len(probe.kinds)
    with pytest.raises(fullsize.CheckError, match="not the guidance processor"):
        probe.check({1}, 16, controlled="blend")
    with pytest.raises(fullsize.CheckError, match="batch 1"):
        probe.check({4}, 16)


# ---- the bugs the real shapes found -----------------------------------------------------------------
def test_blend_only_layers_use_4d_fused_attention(monkeypatch):
    """3-D inputs make torch's SDPA fall back to the math kernel, which materialises every score
    matrix: for SD-1.5 at 64x64 latents a 4096^2 matrix per head and image (the full-size BSD step
    ran out of memory on the CPU)."""
    import torch.nn.functional as F

    den = sd_pixel_64()
    seen = []
    sdpa = F.scaled_dot_product_attention

    def spy(q, *args, **kwargs):
        seen.append(q.ndim)
        return sdpa(q, *args, **kwargs)

    monkeypatch.setattr(F, "scaled_dot_product_attention", spy)
    x = torch.rand(1, 3, 64, 64, generator=torch.Generator().manual_seed(0))
    out = BlendedScoreDistillation(den)(x, ["a dog", "a cat"], [0.5, 0.3], generator=torch.Generator().manual_seed(1))
    assert torch.isfinite(out.loss) and seen and set(seen) == {4}


# ---- narrowed copies of the real configs: same blocks, layers and grids -------------------------------
@pytest.mark.slow
def test_bench_child_runs_sd_localised_on_the_narrowed_real_config():
    """The bench's own path (a subprocess per check, JSON back) on the real SD-1.5 topology: attn1
    at 64, 32, 16 and 8 latent pixels, narrow channels."""
    out = fullsize._in_subprocess("sd-1.5", "localised", "1")
    assert out["ok"], out.get("error")
    assert out["roi_grids"] == [64, 32, 16, 8] and out["roi_map"][-1] == 64 and out["peak_rss_mb"] > 0
    assert out["grids"]["cross"] == out["grids"]["self"] == [64, 32, 16, 8]


def test_bench_child_reports_a_failing_check():
    out = fullsize._in_subprocess("sd-9", "bsd", "1")
    assert not out["ok"] and "unknown model" in out["error"]


@pytest.mark.fullsize
@pytest.mark.parametrize("model", ["sd-1.5", "if-m"])
@pytest.mark.parametrize("check", fullsize.CHECKS)
def test_checks_pass_on_narrowed_real_configs(model, check):
    out = fullsize.run_check(model, check, quick=True)
    if check == "localised":
        assert out["roi_grids"] == ([64, 32, 16, 8] if model == "sd-1.5" else [32, 16, 8])


# ---- full size (meshup-nb bench fullsize runs these with timings) -------------------------------------
@pytest.mark.fullsize
@pytest.mark.parametrize("model", ["sd-1.5", "if-m"])
@pytest.mark.parametrize("check", fullsize.CHECKS)
def test_full_size(model, check):
    out = fullsize.run_check(model, check)
    if check == "localised":
        assert out["roi_grids"] == ([64, 32, 16, 8] if model == "sd-1.5" else [32, 16, 8])
