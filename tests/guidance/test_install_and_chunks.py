"""controlled_attention leaves nothing behind when installing fails; token maps honour max_batch."""
from __future__ import annotations

import pytest
import torch
from guidance_components import if_denoiser, noisy, sd_denoiser

from meshup_nb.guidance import AttentionControl, controlled_attention
from meshup_nb.guidance.crossmaps import image_chunks, token_attention_maps


def test_a_failing_install_leaves_no_text_embedding_hook_and_the_original_processors(monkeypatch):
    unet = if_denoiser().unet
    assert unet.config.addition_embed_type == "text"  # the hook is installed for this UNet
    originals = unet.attn_processors
    control = AttentionControl(n_images=1, weights={0: 0.5})
    install = unet.set_attn_processor
    calls = []

    def failing(processors):
        calls.append(processors)
        install(processors)
        if len(calls) == 1:  # installed half-way, then an error
            raise RuntimeError("install failed")

    monkeypatch.setattr(unet, "set_attn_processor", failing)
    with pytest.raises(RuntimeError, match="install failed"):
        with controlled_attention(unet, control):
            pytest.fail("the body must not run")
    assert len(unet.add_embedding._forward_hooks) == 0
    assert unet.attn_processors == originals and len(calls) == 2


@pytest.mark.parametrize("make", [sd_denoiser, if_denoiser])
def test_token_maps_in_chunks_equal_one_call_and_keep_within_max_batch(make):
    den = make()
    images = torch.rand(5, 3, 16, 16, generator=torch.Generator().manual_seed(2))
    x_t = noisy(den, images)
    t = torch.tensor([100, 300, 500, 700, 900])
    sizes = []
    handle = den.unet.register_forward_pre_hook(lambda module, args: sizes.append(int(args[0].shape[0])))
    try:
        whole = token_attention_maps(den, x_t, t, "a dog", "dog")
        assert sizes == [5]
        sizes.clear()
        chunked = token_attention_maps(den, x_t, t, "a dog", "dog", max_batch=2)
    finally:
        handle.remove()
    assert sizes == [2, 2, 1]
    # float32 passes at another batch size may take other kernels: last-bit differences only
    torch.testing.assert_close(chunked, whole, rtol=1e-5, atol=1e-6)
    one_t = token_attention_maps(den, x_t, 500, "a dog", "dog", max_batch=3)  # one t shared by the chunks
    torch.testing.assert_close(one_t, token_attention_maps(den, x_t, 500, "a dog", "dog"), rtol=1e-5, atol=1e-6)


def test_image_chunks():
    assert image_chunks(5, None) == [slice(0, 5)]
    assert image_chunks(5, 2) == [slice(0, 2), slice(2, 4), slice(4, 5)]
    with pytest.raises(ValueError, match="max_batch must be >= 1"):
        image_chunks(3, 0)
