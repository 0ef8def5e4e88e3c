"""Attention variants and blend points are open for extension through their public registries.

The SD3-style joint attention below exists only in this test: one processor class and one blend
point, registered for the test's scope, and the guidance machinery installs, blends, masks and
captures with them as it does with the built-in IF / SD variants.
"""
from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from guidance_components import if_denoiser, noisy

from meshup_nb.guidance import (
    ATTENTION_VARIANTS,
    BLEND_POINTS,
    AttentionControl,
    BlendedScoreDistillation,
    BlendPoint,
    ControlledAttnAddedKVProcessor2_0,
    ControlledAttnProcessor,
    ControlledAttnProcessor2_0,
    GuidanceConfig,
    UnsupportedAttentionError,
    attention_layers,
    controlled_attention,
)
from meshup_nb.guidance.attention import TEXT_EMBEDDING_LAYER, Segment
from meshup_nb.guidance.attention_variants import AttentionInputs

BUILT_IN_VARIANTS = [ControlledAttnAddedKVProcessor2_0, ControlledAttnProcessor2_0]


class JointAttnVariant(ControlledAttnProcessor):
    """diffusers' ``JointAttnProcessor2_0`` (SD3): image and text tokens both query the keys
    [image; text].  The keys are reordered to [text; image] (a permutation of the keys leaves every
    softmax row as it was), image queries go through the guidance's ``_attend`` / ``_project``, text
    queries through plain attention."""

    kinds = ("joint",)

    @classmethod
    def matches(cls, module, name):
        return getattr(module, "add_q_proj", None) is not None

    @classmethod
    def layer_kind(cls, module):
        return "joint"

    @staticmethod
    def _heads(attn, x):
        return x.view(x.shape[0], -1, attn.heads, x.shape[-1] // attn.heads).transpose(1, 2)

    @classmethod
    def _streams(cls, attn, tokens, text):
        q, k, v = (cls._heads(attn, f(tokens)) for f in (attn.to_q, attn.to_k, attn.to_v))
        cq, ck, cv = (cls._heads(attn, f(text)) for f in (attn.add_q_proj, attn.add_k_proj, attn.add_v_proj))
        if attn.norm_q is not None:
            q, k = attn.norm_q(q), attn.norm_k(k)
        if attn.norm_added_q is not None:
            cq, ck = attn.norm_added_q(cq), attn.norm_added_k(ck)
        return q, cq, torch.cat([ck, k], 2), torch.cat([cv, v], 2), ck.shape[2]

    @classmethod
    def attention_inputs(cls, attn, tokens, encoder_hidden_states):
        q, _, key, value, n_text = cls._streams(attn, tokens, encoder_hidden_states)
        return AttentionInputs(q, key, value, n_text)

    def __call__(self, attn, hidden_states, encoder_hidden_states=None, attention_mask=None, **kwargs):
        q, cq, key, value, n_text = self._streams(attn, hidden_states, encoder_hidden_states)

        def merge(x):
            return x.transpose(1, 2).reshape(x.shape[0], -1, attn.heads * x.shape[-1])

        image = self._project(attn, merge(self._attend(attn, q, key, value, None, n_text)))
        text = merge(F.scaled_dot_product_attention(cq, key, value))
        return image, text if attn.context_pre_only else attn.to_add_out(text)


def _pooled_text(model):
    return model.time_text_embed  # SD3 adds the pooled prompt to the time embedding, as IF does


POOLED_TEXT = BlendPoint("time_text_embed", _pooled_text)


def sd3_model():
    from diffusers import SD3Transformer2DModel

    torch.manual_seed(8)
    model = SD3Transformer2DModel(
        sample_size=8, patch_size=2, in_channels=4, num_layers=2, attention_head_dim=4, num_attention_heads=2,
        joint_attention_dim=12, caption_projection_dim=8, pooled_projection_dim=6, out_channels=4,
        pos_embed_max_size=8,
    )
    return model.eval().requires_grad_(False)


def sd3_inputs():
    """Three rows [target (prompt A) | blend (null) | plain (null)] of one image, and prompt B."""
    g = torch.Generator().manual_seed(9)
    x = torch.randn(1, 4, 8, 8, generator=g).expand(3, -1, -1, -1)
    prompt_a, prompt_b, null = (torch.randn(1, 5, 12, generator=g) for _ in range(3))
    pooled_a, pooled_null = torch.randn(1, 6, generator=g), torch.randn(1, 6, generator=g)
    text = torch.cat([prompt_a, null, null])
    pooled = torch.cat([pooled_a, pooled_null, pooled_null])
    return x, text, pooled, prompt_b


SEGMENTS = [Segment("target", 0, 0, 1, 0), Segment("blend", -1, 0, 1, 1), Segment("plain", -1, 0, 1, 2)]


def run(model, control, x, text, pooled):
    t = torch.full((len(x),), 500)
    with torch.no_grad(), controlled_attention(model, control):
        assert all(isinstance(p, JointAttnVariant) for p in model.attn_processors.values())
        with control.call(SEGMENTS, (8, 8), persist=False):
            out = model(x, encoder_hidden_states=text, pooled_projections=pooled, timestep=t).sample
    control.finish()
    return out


def test_the_built_in_variants_are_all_that_is_registered():
    # every test that registers a variant or a blend point must leave the registries as it found them
    assert list(ATTENTION_VARIANTS) == BUILT_IN_VARIANTS
    assert [p.name for p in BLEND_POINTS] == [TEXT_EMBEDDING_LAYER]


def test_a_variant_defined_here_is_installed_blended_masked_and_captured_like_the_built_in_ones():
    model = sd3_model()
    x, text, pooled, prompt_b = sd3_inputs()
    t = torch.full((3,), 500)
    with pytest.raises(UnsupportedAttentionError, match="transformer_blocks.0.attn .*ATTENTION_VARIANTS.register"):
        attention_layers(model)
    originals = model.attn_processors
    with torch.no_grad():
        stock = model(x, encoder_hidden_states=text, pooled_projections=pooled, timestep=t).sample
    with ATTENTION_VARIANTS.scoped(JointAttnVariant), BLEND_POINTS.scoped(POOLED_TEXT):
        assert attention_layers(model) == {"transformer_blocks.0.attn": "joint", "transformer_blocks.1.attn": "joint"}

        # outside a guidance call the variant is the stock processor (keys in another order)
        control = AttentionControl(n_images=1, weights={0: 0.6})
        with torch.no_grad(), controlled_attention(model, control):
            plain_call = model(x, encoder_hidden_states=text, pooled_projections=pooled, timestep=t).sample
        torch.testing.assert_close(plain_call, stock, rtol=1e-5, atol=1e-5)

        # the blend rule at every layer, after the output projection
        modules = dict(model.named_modules())
        projected, fed, handles = {}, {}, []
        for name in attention_layers(model):
            out = modules[name].to_out
            handles.append(out[0].register_forward_hook(lambda m, a, o, name=name: projected.__setitem__(name, o)))
            handles.append(out[1].register_forward_pre_hook(lambda m, a, name=name: fed.__setitem__(name, a[0])))
        try:
            run(model, control, x, text, pooled)
        finally:
            for h in handles:
                h.remove()
        assert set(fed) == {"transformer_blocks.0.attn", "transformer_blocks.1.attn"}
        for name in fed:
            own, got = projected[name], fed[name]
            # rows the blend leaves alone are passed on as computed, with no arithmetic: bit for bit
            torch.testing.assert_close(got[[0, 2]], own[[0, 2]], rtol=0, atol=0)  # target and plain untouched
            torch.testing.assert_close(got[1], 0.6 * own[0] + 0.4 * own[1], rtol=1e-5, atol=1e-6)

        # w = 1 gives the target exactly when the pooled-text blend point is blended too, and the
        # point is selected by its name like an attention layer
        full = run(model, AttentionControl(n_images=1, weights={0: 1.0}), x, text, pooled)
        torch.testing.assert_close(full[1], full[0], rtol=1e-5, atol=1e-5)
        layers_only = AttentionControl(n_images=1, weights={0: 1.0}, blend_layers=("transformer_blocks.*",))
        assert (run(model, layers_only, x, text, pooled)[1] - full[0]).abs().max() > 1e-3

        # a zero mask removes the target's text from its image queries; captured rows are
        # distributions over the layer's 4x4 pixels
        zero = torch.zeros(1, 8, 8)
        pixels = torch.tensor([[0, 45]])
        masked = {}
        for prompt in ("a", "b"):
            control = AttentionControl(n_images=1, weights={0: 0.6}, masks={0: zero}, capture_pixels=pixels)
            rows = text if prompt == "a" else torch.cat([prompt_b, text[1:]])
            masked[prompt] = run(model, control, x, rows, pooled)[0]
            assert set(control.captured) == set(fed)
            for got in control.captured.values():
                assert got.shape == (1, 2, 4, 4)
                torch.testing.assert_close(got.sum((-2, -1)), torch.ones(1, 2))
        torch.testing.assert_close(masked["a"], masked["b"], rtol=1e-5, atol=1e-6)
        unmasked = run(model, AttentionControl(n_images=1, weights={0: 0.6}), x, text, pooled)
        assert (unmasked[0] - masked["a"]).abs().max() > 1e-3  # the text did matter there
    after = model.attn_processors
    assert after.keys() == originals.keys() and all(after[k] is originals[k] for k in originals)
    assert list(ATTENTION_VARIANTS) == BUILT_IN_VARIANTS and POOLED_TEXT not in BLEND_POINTS
    with pytest.raises(UnsupportedAttentionError):
        attention_layers(model)


def test_registrations_last_for_their_scope_even_on_error_and_can_be_undone():
    with pytest.raises(RuntimeError, match="boom"):
        with ATTENTION_VARIANTS.scoped(JointAttnVariant):
            assert list(ATTENTION_VARIANTS)[0] is JointAttnVariant  # tried before the built-ins
            raise RuntimeError("boom")
    assert list(ATTENTION_VARIANTS) == BUILT_IN_VARIANTS
    with ATTENTION_VARIANTS.scoped():  # whatever the block registers or removes is undone on exit
        assert ATTENTION_VARIANTS.register(JointAttnVariant) is JointAttnVariant  # a class decorator
        ATTENTION_VARIANTS.register(ControlledAttnProcessor2_0)  # again: moved to the front
        assert list(ATTENTION_VARIANTS) == [ControlledAttnProcessor2_0, JointAttnVariant, ControlledAttnAddedKVProcessor2_0]
        ATTENTION_VARIANTS.unregister(JointAttnVariant)
        assert JointAttnVariant not in ATTENTION_VARIANTS
    assert list(ATTENTION_VARIANTS) == BUILT_IN_VARIANTS
    with pytest.raises(ValueError, match="JointAttnVariant is not registered"):
        ATTENTION_VARIANTS.unregister(JointAttnVariant)
    with pytest.raises(ValueError, match="handles layers of kind \\('joint',\\), got 'self'"):
        JointAttnVariant(AttentionControl(n_images=1), "layer", "self")


@pytest.mark.parametrize("blend_layers, flag, embedding, attention", [
    (None, True, True, True),
    (None, False, False, True),  # the official code's IF blending
    (("add_embedding",), True, True, False),
    (("*attentions*",), True, False, True),
], ids=["all", "flag-off", "embedding-only", "attention-only"])
def test_ifs_text_embedding_is_a_blend_point_selected_by_blend_layers(blend_layers, flag, embedding, attention, images):
    den = if_denoiser()
    unet, B = den.unet, images.shape[0]
    bsd = BlendedScoreDistillation(den, GuidanceConfig(blend_layers=blend_layers, blend_text_embedding=flag))
    record, handles = {"processors": set()}, []
    handles.append(unet.down_blocks[0].resnets[0].register_forward_pre_hook(
        lambda m, a: record.__setitem__("temb", a[1])))
    for name, module in dict(unet.named_modules()).items():
        if name in attention_layers(unet):
            handles.append(module.register_forward_pre_hook(
                lambda m, a, k: record["processors"].add(isinstance(m.processor, ControlledAttnProcessor)),
                with_kwargs=True))
    try:
        bsd.predict(noisy(den, images), 500, [den.encode(["a dog"])], [0.6])
    finally:
        for h in handles:
            h.remove()
    temb = record["temb"]
    target, blend, plain = temb[:B], temb[B : 2 * B], temb[2 * B :]
    if embedding:
        torch.testing.assert_close(blend, 0.6 * target + 0.4 * plain, rtol=1e-4, atol=2e-6)
        assert (blend - plain).abs().max() > 1e-4
    else:
        # the same inputs in other rows of one batch: a multi-threaded GEMM may round them apart by
        # a float32 ulp (4.8e-7 seen at 2 threads), while a blended embedding differs by > 1e-4 above
        torch.testing.assert_close(blend, plain, rtol=1e-5, atol=2e-6)
    assert record["processors"] == {attention}  # attention layers with nothing to do keep their own
