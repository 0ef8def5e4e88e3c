"""Cross-attention maps of a token (the paper's inverse-mask term reads the source LoRA's)."""
from __future__ import annotations

import pytest
import torch
from guidance_components import if_denoiser, noisy, sd_denoiser

from meshup_nb.guidance.crossmaps import token_attention_maps, token_positions


@pytest.mark.parametrize("make", [sd_denoiser, if_denoiser])
def test_token_maps_leave_the_unet_unchanged_and_follow_the_token(make):
    den = make()
    images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(5))
    x_t = noisy(den, images)
    emb = den.encode(["a dog"]).expand(2, -1, -1)
    processors = den.unet.attn_processors
    before = den.predict_noise(x_t, 500, emb)
    maps = token_attention_maps(den, x_t, 500, "a dog", "dog")
    assert maps.shape == (2, den.model_resolution, den.model_resolution)
    assert torch.allclose(maps.flatten(1).max(1).values, torch.ones(2)) and float(maps.min()) >= 0
    assert den.unet.attn_processors == processors  # the recorders are gone
    # the same module, inputs and batch in one process: the recorders must leave it bit for bit as it was
    torch.testing.assert_close(den.predict_noise(x_t, 500, emb), before, rtol=0, atol=0)
    assert not torch.allclose(maps, token_attention_maps(den, x_t, 500, "a dog", "a"))  # another token, another map
    first = 1 if make is sd_denoiser else 0  # CLIP's encoding starts with <s>, T5's does not
    assert token_positions(den, "a dog", "dog") == [first + 1]
    with pytest.raises(ValueError, match="is not in the encoding"):
        token_positions(den, "a dog", "cat")
