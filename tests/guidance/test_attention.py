"""Attention processors checked against diffusers' own processors, layer by layer.

Every check reads the UNet from outside through ordinary torch hooks: the inputs of each attention
module, phi = M V fed to its output projection ``to_out[0]`` (what masks act on), and the projected
activation fed on to ``to_out[1]`` (what blending acts on).  References come from diffusers'
``AttnProcessor2_0`` / ``AttnAddedKVProcessor2_0`` run on the recorded inputs: the controlled
processor runs the same fused kernel, and the explicit-softmax ``AttnProcessor`` differs from it by
up to 2e-5 at activations of 3 (seen on IF's null-prompt rows), more than these checks allow.
"""
from __future__ import annotations

from contextlib import contextmanager

import pytest
import torch
from diffusers.models.attention_processor import AttnAddedKVProcessor2_0, AttnProcessor2_0
from guidance_components import if_denoiser, noisy, sd_denoiser

from meshup_nb.guidance import (
    AttentionControl,
    BlendedScoreDistillation,
    ControlledAttnProcessor,
    GuidanceConfig,
    attention_layers,
    attention_variant,
    controlled_attention,
)
from meshup_nb.guidance.attention import Segment

T = 500


@contextmanager
def recorder(unet):
    """Record per attention layer: module inputs (hidden_states, encoder_hidden_states), phi and
    the projected (and blended) activation."""
    modules = dict(unet.named_modules())
    record = {"inputs": {}, "phi": {}, "projected": {}, "temb": None, "on": True}
    handles = []
    for name in attention_layers(unet):
        attn = modules[name]

        def pre(module, args, kwargs, name=name):
            if record["on"]:
                hs = args[0] if args else kwargs["hidden_states"]
                record["inputs"][name] = (hs, kwargs.get("encoder_hidden_states"))

        def out_pre(module, args, name=name):
            if record["on"]:
                record["phi"][name] = args[0]

        def projected_pre(module, args, name=name):
            if record["on"]:
                record["projected"][name] = args[0]

        handles.append(attn.register_forward_pre_hook(pre, with_kwargs=True))
        handles.append(attn.to_out[0].register_forward_pre_hook(out_pre))
        handles.append(attn.to_out[1].register_forward_pre_hook(projected_pre))

    def temb_pre(module, args):
        if record["on"]:
            record["temb"] = args[1]

    handles.append(unet.down_blocks[0].resnets[0].register_forward_pre_hook(temb_pre))
    try:
        yield record
    finally:
        for h in handles:
            h.remove()


def reference_phi(record, attn, hidden_states, encoder_hidden_states):
    """phi of diffusers' stock processor on the given inputs."""
    out = {}
    handle = attn.to_out[0].register_forward_pre_hook(lambda m, a: out.setdefault("phi", a[0]))
    record["on"] = False
    try:
        proc = AttnAddedKVProcessor2_0() if attn.added_kv_proj_dim is not None else AttnProcessor2_0()
        proc(attn, hidden_states, encoder_hidden_states=encoder_hidden_states)
    finally:
        record["on"] = True
        handle.remove()
    return out["phi"]


def reference_projected(record, attn, hidden_states, encoder_hidden_states):
    """The stock processor's phi through the output projection: what blending acts on."""
    with torch.no_grad():
        return attn.to_out[0](reference_phi(record, attn, hidden_states, encoder_hidden_states))


def image_only_phi(attn, hidden_states):
    """Added-KV attention with the text keys removed (what a zero mask must leave)."""
    hs = hidden_states.view(*hidden_states.shape[:2], -1).transpose(1, 2)
    hs = attn.group_norm(hs.transpose(1, 2)).transpose(1, 2)
    q, k, v = (attn.head_to_batch_dim(f(hs)) for f in (attn.to_q, attn.to_k, attn.to_v))
    return attn.batch_to_head_dim(torch.bmm(attn.get_attention_scores(q, k), v))


def rows(branch: int, B: int) -> slice:
    return slice(branch * B, (branch + 1) * B)


def close(a, b, atol=2e-6):
    # fused (SDPA) vs explicit softmax differ by float rounding only; the fused path's 4-D inputs
    # get the flash kernel, whose blockwise softmax rounds to ~3e-5 relative (math kernel: 1e-5)
    torch.testing.assert_close(a, b, rtol=1e-4, atol=atol)


@pytest.mark.parametrize("make", [if_denoiser, sd_denoiser], ids=["if", "sd"])
def test_two_target_blend_is_linear_in_weights_at_every_layer(make, images):
    den = make()
    bsd = BlendedScoreDistillation(den)
    x_t, B = noisy(den, images), images.shape[0]
    embs = [den.encode(["a dog"]), den.encode(["a turtle"])]
    w = [0.3, 0.5]
    modules = dict(den.unet.named_modules())
    with recorder(den.unet) as rec:
        bsd.predict(x_t, T, embs, w)
    assert set(rec["projected"]) == set(attention_layers(den.unet))
    for name, (hs, enc) in rec["inputs"].items():
        attn, fed = modules[name], rec["projected"][name]
        ref = [reference_projected(rec, attn, hs[rows(b, B)], None if enc is None else enc[rows(b, B)])
               for b in range(4)]
        # branches [target 0, target 1, blend, plain]: targets and plain are untouched by blending
        # the projection's matmul sums in a thread-dependent order: 3e-6 seen on 2 cores
        for b in (0, 1, 3):
            close(fed[rows(b, B)], ref[b], atol=1e-5)
        expected = w[0] * fed[rows(0, B)] + w[1] * fed[rows(1, B)] + (1 - sum(w)) * ref[2]
        close(fed[rows(2, B)], expected, atol=1e-5)
    temb = rec["temb"]
    if den.unet.config.addition_embed_type == "text":  # IF: pooled text embedding blended too
        close(temb[rows(2, B)], w[0] * temb[rows(0, B)] + w[1] * temb[rows(1, B)] + (1 - sum(w)) * temb[rows(3, B)])
        assert not torch.allclose(temb[rows(2, B)], temb[rows(3, B)])
    else:
        close(temb[rows(2, B)], temb[rows(3, B)])


def test_zero_mask_removes_text_from_masked_pixels_sd(images):
    den = sd_denoiser()
    bsd = BlendedScoreDistillation(den)
    x_t, B = noisy(den, images), images.shape[0]
    mask = torch.ones(B, 16, 16)
    mask[:, :, :8] = 0.0  # left half masked
    modules = dict(den.unet.named_modules())
    kinds = attention_layers(den.unet)
    with recorder(den.unet) as rec:
        bsd.predict(x_t, T, [den.encode(["a dog"])], [0.6], masks=[mask])
    checked = 0
    for name, (hs, enc) in rec["inputs"].items():
        if kinds[name] != "cross":
            continue
        fed = rec["phi"][name][rows(0, B)]
        h = w = int(fed.shape[1] ** 0.5)
        grid = fed.reshape(B, h, w, -1)
        assert torch.all(grid[:, :, : w // 2] == 0), name  # masked pixels read nothing from the text
        ref = reference_phi(rec, modules[name], hs[rows(0, B)], enc[rows(0, B)]).reshape(B, h, w, -1)
        close(grid[:, :, w // 2 :], ref[:, :, w // 2 :])
        assert grid[:, :, w // 2 :].abs().max() > 0
        checked += 1
    assert checked == 4  # down, mid and two up attn2 layers


def test_zero_mask_leaves_image_attention_in_masked_pixels_if(images):
    den = if_denoiser()
    bsd = BlendedScoreDistillation(den)
    x_t, B = noisy(den, images), images.shape[0]
    mask = torch.ones(B, 16, 16)
    mask[:, :8] = 0.0  # top half masked
    modules = dict(den.unet.named_modules())
    with recorder(den.unet) as rec:
        bsd.predict(x_t, T, [den.encode(["a dog"])], [0.6], masks=[mask])
    for name, (hs, enc) in rec["inputs"].items():
        attn = modules[name]
        fed = rec["phi"][name][rows(0, B)]
        h, w = hs.shape[-2:]
        masked = fed.reshape(B, h, w, -1)[:, : h // 2]
        only_image = image_only_phi(attn, hs[rows(0, B)]).reshape(B, h, w, -1)[:, : h // 2]
        close(masked, only_image, atol=1e-5)
        full = reference_phi(rec, attn, hs[rows(0, B)], enc[rows(0, B)]).reshape(B, h, w, -1)
        close(fed.reshape(B, h, w, -1)[:, h // 2 :], full[:, h // 2 :], atol=1e-5)
        assert (masked - full[:, : h // 2]).abs().max() > 1e-4  # the text did matter there


def test_full_zero_mask_makes_target_prompt_irrelevant_sd(images):
    den = sd_denoiser()
    bsd = BlendedScoreDistillation(den)
    x_t = noisy(den, images)
    zero = torch.zeros(images.shape[0], 16, 16)

    def blend(prompt, masks):
        return bsd.predict(x_t, T, [den.encode([prompt]), den.encode(["a bunny"])], [0.5, 0.3], masks=masks).blend

    close(blend("a dog", [zero, None]), blend("a cat", [zero, None]))
    assert (blend("a dog", None) - blend("a cat", None)).abs().max() > 1e-4


@pytest.mark.parametrize("make", [if_denoiser, sd_denoiser], ids=["if", "sd"])
def test_captured_self_attention_rows(make, images):
    den = make()
    bsd = BlendedScoreDistillation(den)
    x_t, B = noisy(den, images), images.shape[0]
    pixels = torch.tensor([[0, 17, 255], [40, -1, 130]])
    modules = dict(den.unet.named_modules())
    kinds = attention_layers(den.unet)
    with recorder(den.unet) as rec:
        out = bsd.predict(x_t, T, [den.encode(["a dog"])], [0.7], capture_pixels=pixels)
    capturable = {n for n, k in kinds.items() if k in ("self", "joint")}
    assert set(out.attention_rows) == capturable
    for name, got in out.attention_rows.items():
        sums = got.sum((-2, -1))
        close(sums[pixels >= 0], torch.ones(int((pixels >= 0).sum())), atol=1e-5)
        assert torch.all(sums[pixels < 0] == 0)
        # reference: plain branch (last), diffusers' scores averaged over heads
        attn = modules[name]
        hs, enc = rec["inputs"][name]
        hs, enc = hs[rows(2, B)], None if enc is None else enc[rows(2, B)]
        h, w = got.shape[-2:]
        if kinds[name] == "joint":
            flat = hs.view(*hs.shape[:2], -1).transpose(1, 2)
            normed = attn.group_norm(flat.transpose(1, 2)).transpose(1, 2)
            k = torch.cat([attn.add_k_proj(enc), attn.to_k(normed)], 1)
            probs = attn.get_attention_scores(attn.head_to_batch_dim(attn.to_q(normed)), attn.head_to_batch_dim(k))
            probs = probs[..., enc.shape[1] :]
            probs = probs / probs.sum(-1, keepdim=True)
        else:
            q, k = attn.head_to_batch_dim(attn.to_q(hs)), attn.head_to_batch_dim(attn.to_k(hs))
            probs = attn.get_attention_scores(q, k)
        probs = probs.reshape(B, attn.heads, h * w, h * w).mean(1)
        scale = 16 // h
        for b in range(B):
            for p, pix in enumerate(pixels[b].tolist()):
                if pix < 0:
                    continue
                layer_pix = (pix // 16 // scale) * w + (pix % 16) // scale
                close(got[b, p].flatten(), probs[b, layer_pix], atol=1e-5)


@pytest.mark.parametrize("make", [if_denoiser, sd_denoiser], ids=["if", "sd"])
def test_processors_restored_after_guidance_and_after_errors(make, images):
    den = make()
    unet = den.unet
    x_t = noisy(den, images)
    emb = den.encode(["a dog", "a cat"])
    before = unet(x_t, T, encoder_hidden_states=emb).sample
    originals = unet.attn_processors
    bsd = BlendedScoreDistillation(den, GuidanceConfig(max_batch=3))
    bsd(images, ["a dog", "a cat"], [0.4, 0.4], masks=[torch.zeros(2, 16, 16), None],
        capture_pixels=torch.tensor([[1], [2]]), generator=torch.Generator().manual_seed(0))
    control = AttentionControl(n_images=2, weights={0: 0.5})
    with pytest.raises(RuntimeError, match="boom"):
        with controlled_attention(unet, control):
            assert all(isinstance(p, ControlledAttnProcessor) for p in unet.attn_processors.values())
            raise RuntimeError("boom")
    after = unet.attn_processors
    assert after.keys() == originals.keys()
    assert all(after[k] is originals[k] for k in originals)
    if hasattr(unet, "add_embedding"):
        assert len(unet.add_embedding._forward_hooks) == 0
    assert torch.equal(unet(x_t, T, encoder_hidden_states=emb).sample, before)


def test_layer_selection_limits_blending(images):
    den = sd_denoiser()
    x_t, B = noisy(den, images), images.shape[0]
    only = ("up_blocks.*attn2",)
    bsd = BlendedScoreDistillation(den, GuidanceConfig(blend_layers=only))
    modules = dict(den.unet.named_modules())
    with recorder(den.unet) as rec:
        bsd.predict(x_t, T, [den.encode(["a dog"])], [1.0])
    for name, (hs, enc) in rec["inputs"].items():
        blend = rec["projected"][name][rows(1, B)]
        ref = reference_projected(rec, modules[name], hs[rows(1, B)], None if enc is None else enc[rows(1, B)])
        if name.startswith("up_blocks") and name.endswith("attn2"):
            close(blend, rec["projected"][name][rows(0, B)], atol=1e-5)  # w = 1: the target's activation
        else:
            close(blend, ref, atol=1e-5)  # not selected: the blending branch's own activation


# ---- cost: the fast path is the stock processor; masks and captures match explicit references ----
def stock_processors(unet):
    modules = dict(unet.named_modules())
    return {
        key: AttnAddedKVProcessor2_0()
        if getattr(modules[key.removesuffix(".processor")], "added_kv_proj_dim", None) is not None
        else AttnProcessor2_0()
        for key in unet.attn_processors
    }


@pytest.mark.parametrize("make", [if_denoiser, sd_denoiser], ids=["if", "sd"])
def test_blend_only_layers_compute_the_stock_processor_bit_for_bit(make, images):
    den = make()
    unet = den.unet
    B = images.shape[0]
    x_t = noisy(den, images)
    null = den.encode([""]).expand(B, -1, -1)
    emb = torch.cat([den.encode(["a dog"]).expand(B, -1, -1), den.encode(["a turtle"]).expand(B, -1, -1), null, null])
    x = torch.cat([x_t] * 4)
    unet.set_attn_processor(stock_processors(unet))
    with torch.no_grad():
        stock = unet(x, T, encoder_hidden_states=emb).sample
        control = AttentionControl(n_images=B, weights={0: 0.3, 1: 0.5})
        segments = [Segment(r, j, 0, B, i * B)
                for i, (r, j) in enumerate([("target", 0), ("target", 1), ("blend", -1), ("plain", -1)])]
        with controlled_attention(unet, control):
            assert all(isinstance(p, ControlledAttnProcessor) for p in unet.attn_processors.values())
            outside_call = unet(x, T, encoder_hidden_states=emb).sample
            with control.call(segments, x_t.shape[-2:], persist=False):
                blended = unet(x, T, encoder_hidden_states=emb).sample
    assert torch.equal(outside_call, stock)
    for b in (0, 1, 3):  # targets and plain: not blended, so exactly the stock rows
        assert torch.equal(blended[rows(b, B)], stock[rows(b, B)])
    assert (blended[rows(2, B)] - stock[rows(2, B)]).abs().max() > 1e-4


def explicit_attention(attn, hs, enc, joint):
    """diffusers' explicit AttnProcessor / AttnAddedKVProcessor maths, split into pieces:
    (query, keys, values) in the (N*heads, L, d) layout and the probabilities."""
    if enc is not None and attn.norm_cross:
        enc = attn.norm_encoder_hidden_states(enc)
    if joint:
        hs = hs.view(*hs.shape[:2], -1).transpose(1, 2)
        hs = attn.group_norm(hs.transpose(1, 2)).transpose(1, 2)
        k = torch.cat([attn.add_k_proj(enc), attn.to_k(hs)], 1)
        v = torch.cat([attn.add_v_proj(enc), attn.to_v(hs)], 1)
    else:
        source = hs if enc is None else enc
        k, v = attn.to_k(source), attn.to_v(source)
    q, k, v = (attn.head_to_batch_dim(t) for t in (attn.to_q(hs), k, v))
    return q, k, v, attn.get_attention_scores(q, k)


@pytest.mark.parametrize("make, layer, sample", [
    (sd_denoiser, "down_blocks.0.attentions.0.transformer_blocks.0.attn2", 32),
    (sd_denoiser, "down_blocks.0.attentions.0.transformer_blocks.0.attn1", 32),
    (if_denoiser, "down_blocks.1.attentions.0", 16),
], ids=["sd-cross", "sd-self", "if-joint"])
@pytest.mark.parametrize("slicing", [None, "auto"], ids=["full", "sliced"])
def test_masked_and_captured_rows_match_explicit_attention(make, layer, sample, slicing):
    """Four branches of B=2 images, [target 0 (masked, captured) | target 1 | blend | plain], at
    one layer: masked rows follow the explicit masked softmax, all other rows are untouched, and
    the captured rows are the explicit probabilities averaged over heads."""
    den = make()
    attn = dict(den.unet.named_modules())[layer]
    kind = attention_layers(den.unet)[layer]
    joint, B, N = kind == "joint", 2, 8
    g = torch.Generator().manual_seed(7)
    side = sample // 2
    if joint:
        hs = torch.randn(N, attn.to_q.in_features, side, side, generator=g)
        enc = torch.randn(N, 5, attn.add_k_proj.in_features, generator=g)
    else:
        hs = torch.randn(N, side * side, attn.to_q.in_features, generator=g)
        enc = torch.randn(N, 5, attn.to_k.in_features, generator=g) if kind == "cross" else None
    mask = torch.rand(B, sample, sample, generator=g)
    mask[:, : sample // 2] = 0.0  # zeros (text removed) and fractions
    pixels = torch.tensor([[0, 37, sample * sample - 1], [5, -1, sample * sample // 2 + 3]])
    control = AttentionControl(n_images=B, masks={0: mask}, capture_pixels=pixels, capture_branch=("target", 0),
                               attention_slice=slicing)
    processor = attention_variant(attn, layer)(control, layer, kind)
    segments = [Segment(r, j, 0, B, i * B)
                for i, (r, j) in enumerate([("target", 0), ("target", 1), ("blend", -1), ("plain", -1)])]
    phi = {}
    handle = attn.to_out[0].register_forward_pre_hook(lambda m, a: phi.__setitem__("got", a[0]))
    try:
        with torch.no_grad(), control.call(segments, (sample, sample), persist=False):
            processor(attn, hs, encoder_hidden_states=enc)
        control.finish()
        with torch.no_grad():
            _, _, v, probs = explicit_attention(attn, hs, enc, joint)
    finally:
        handle.remove()
    heads = attn.heads
    m = torch.nn.functional.adaptive_avg_pool2d(mask[:, None], (side, side)).reshape(B, -1)
    m = torch.cat([m, torch.ones(N - B, side * side)]).repeat_interleave(heads, 0)[:, :, None]
    masked = probs.clone()
    if joint:  # text part times the mask, renormalised
        masked[..., :5] *= m
        masked = masked / masked.sum(-1, keepdim=True)
    elif kind == "cross":  # times the mask, not renormalised
        masked = masked * m
    expected = attn.batch_to_head_dim(torch.bmm(masked, v))
    close(phi["got"], expected, atol=1e-5)
    if kind == "cross":
        assert torch.all(phi["got"][:B].reshape(B, side, side, -1)[:, : side // 2] == 0)
    if kind == "self" or joint:
        got = control.captured[layer]
        assert got.shape == (B, 3, side, side)
        image_probs = probs[..., 5:] / probs[..., 5:].sum(-1, keepdim=True) if joint else probs
        per_image = image_probs[: B * heads].reshape(B, heads, side * side, side * side).mean(1)
        for b in range(B):
            for p, pix in enumerate(pixels[b].tolist()):
                if pix < 0:
                    assert torch.all(got[b, p] == 0)
                    continue
                layer_pix = (pix // sample // 2) * side + (pix % sample) // 2
                close(got[b, p].flatten(), per_image[b, layer_pix], atol=1e-6)
    else:
        assert layer not in control.captured
