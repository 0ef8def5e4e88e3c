"""SDS / BSD: blend identities, CFG variants, gradients, batching, validation."""
from __future__ import annotations

import pytest
import torch
from guidance_components import if_denoiser, noisy, sd_denoiser, sd_latent_denoiser

from meshup_nb.guidance import BlendedScoreDistillation, GuidanceConfig, validate_weights

T = 500


def close(a, b, atol=2e-6):
    torch.testing.assert_close(a, b, rtol=0, atol=atol)


def test_weight_one_gives_the_target_prediction(denoiser, images):
    bsd = BlendedScoreDistillation(denoiser)
    x_t = noisy(denoiser, images)
    out = bsd.predict(x_t, T, [denoiser.encode(["a dog"])], [1.0])
    close(out.blend, out.targets[0])
    assert (out.blend - out.plain).abs().max() > 1e-3
    # the same with a second target at weight 0 (it is not run: it contributes nothing)
    two = bsd.predict(x_t, T, [denoiser.encode(["a cat"]), denoiser.encode(["a dog"])], [0.0, 1.0])
    assert set(two.targets) == {1}
    close(two.blend, out.blend)


def test_if_without_text_embedding_blend_weight_one_keeps_null_time_features(images):
    den = if_denoiser()
    x_t = noisy(den, images)
    bsd = BlendedScoreDistillation(den, GuidanceConfig(blend_text_embedding=False))
    out = bsd.predict(x_t, T, [den.encode(["a dog"])], [1.0])
    assert (out.blend - out.targets[0]).abs().max() > 1e-5  # the official code's behaviour


def test_weight_zero_gives_the_null_prediction(denoiser, images):
    bsd = BlendedScoreDistillation(denoiser)
    x_t = noisy(denoiser, images)
    out = bsd.predict(x_t, T, [denoiser.encode(["a dog"]), denoiser.encode(["a cat"])], [0.0, 0.0])
    assert out.targets == {}
    null = denoiser.predict_noise(x_t, T, denoiser.encode(["", ""]))
    close(out.blend, null, atol=1e-5)
    close(out.plain, null, atol=1e-5)


def test_unconditional_branch_runs_without_blending(denoiser, images):
    bsd = BlendedScoreDistillation(denoiser)
    x_t = noisy(denoiser, images)
    out = bsd.predict(x_t, T, [denoiser.encode(["a dog"])], [0.8])
    null = denoiser.predict_noise(x_t, T, denoiser.encode(["", ""]))
    close(out.plain, null, atol=1e-5)
    assert (out.blend - null).abs().max() > 1e-3


def test_modified_cfg_gives_zero_gradient_at_weight_zero(denoiser, images):
    bsd = BlendedScoreDistillation(denoiser, GuidanceConfig(cfg="modified"))
    x = images.clone().requires_grad_(True)
    out = bsd(x, ["a dog"], [0.0], generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    assert out.loss.item() == 0.0 and out.grad_norm == 0.0
    assert torch.all(x.grad == 0)
    # standard CFG at weight 0 is plain unconditional SDS: not zero
    x.grad = None
    BlendedScoreDistillation(denoiser)(x, ["a dog"], [0.0], generator=torch.Generator().manual_seed(0)).loss.backward()
    assert x.grad.abs().max() > 0
    # and the modified CFG does pull at weight > 0
    x.grad = None
    bsd(x, ["a dog"], [0.5], generator=torch.Generator().manual_seed(0)).loss.backward()
    assert x.grad.abs().max() > 0


@pytest.mark.parametrize("cfg", ["standard", "modified"])
def test_gradient_on_images_is_the_sds_gradient(cfg, images):
    den = sd_denoiser()  # pixel model at the images' resolution: x0 = 2 x - 1
    config = GuidanceConfig(cfg=cfg, guidance_scale=7.5, weighting="sds")
    bsd = BlendedScoreDistillation(den, config)
    x = images.clone().requires_grad_(True)
    targets, weights = ["a dog", "a cat"], [0.3, 0.4]
    out = bsd(x, targets, weights, generator=torch.Generator().manual_seed(3))
    out.loss.backward()
    # replay the same t and noise by hand
    g = torch.Generator().manual_seed(3)
    t = bsd.sample_timestep(g)
    noise = torch.randn(images.shape, generator=g)
    assert t == out.t
    x0 = images * 2 - 1
    pred = bsd.predict(den.add_noise(x0, noise, t), t, [den.encode([p]) for p in targets], weights)
    abar = float(den.alphas_cumprod[t])
    eps = noise if cfg == "modified" else pred.plain
    grad = (1 - abar) * (eps + 7.5 * (pred.blend - pred.plain) - noise)
    B = images.shape[0]
    close(x.grad, 2 * grad / B, atol=1e-5)
    close(out.loss, 0.5 * (grad**2).sum() / B, atol=1e-4)
    assert abs(out.grad_norm - float(grad.norm())) < 1e-4


def test_sds_equals_bsd_with_weight_one(denoiser, images):
    # sds() runs the UNet's stock (fused) attention, BSD its own: equal up to float rounding
    bsd = BlendedScoreDistillation(denoiser, GuidanceConfig(guidance_scale=7.5))
    grads = []
    for call in (lambda x: bsd.sds(x, "a dog", generator=torch.Generator().manual_seed(1)),
                 lambda x: bsd(x, ["a dog"], [1.0], generator=torch.Generator().manual_seed(1))):
        x = images.clone().requires_grad_(True)
        call(x).loss.backward()
        grads.append(x.grad)
    close(grads[0], grads[1], atol=1e-4)


def test_latent_model_gradient_reaches_the_images(images):
    den = sd_latent_denoiser()
    bsd = BlendedScoreDistillation(den)
    x = images.clone().requires_grad_(True)
    out = bsd(x, ["a dog", "a cat"], [0.5, 0.5], generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    assert x.grad.abs().max() > 0 and torch.isfinite(x.grad).all()


@pytest.mark.parametrize("make", [if_denoiser, sd_denoiser], ids=["if", "sd"])
def test_batched_and_split_execution_agree(make, images):
    den = make()
    x_t = noisy(den, images)
    embs = [den.encode(["a dog"]), den.encode(["a cat"])]
    mask = torch.ones(2, 16, 16)
    mask[:, 4:12, 4:12] = 0.0
    pixels = torch.tensor([[3, 77, 200], [18, 130, -1]])
    kwargs = dict(masks=[mask, None], capture_pixels=pixels)
    batched = BlendedScoreDistillation(den).predict(x_t, T, embs, [0.35, 0.45], **kwargs)
    # 4 branches x 2 images: one call per branch, and odd chunks that cut branches in two
    for max_batch in (2, 3, 1):
        split = BlendedScoreDistillation(den, GuidanceConfig(max_batch=max_batch)).predict(
            x_t, T, embs, [0.35, 0.45], **kwargs
        )
        for a, b in ((batched.blend, split.blend), (batched.plain, split.plain)):
            close(a, b, atol=1e-5)
        for j in batched.targets:
            close(batched.targets[j], split.targets[j], atol=1e-5)
        for name in batched.attention_rows:
            close(batched.attention_rows[name], split.attention_rows[name], atol=1e-5)


def test_attention_slicing_agrees(images):
    den = if_denoiser()
    x_t = noisy(den, images)
    embs = [den.encode(["a dog"])]
    pixels = torch.tensor([[3], [200]])
    full = BlendedScoreDistillation(den).predict(x_t, T, embs, [0.5], capture_pixels=pixels)
    den.attention_slice = "auto"
    sliced = BlendedScoreDistillation(den).predict(x_t, T, embs, [0.5], capture_pixels=pixels)
    close(full.blend, sliced.blend, atol=1e-5)
    for name in full.attention_rows:
        close(full.attention_rows[name], sliced.attention_rows[name], atol=1e-6)


@pytest.mark.parametrize(
    "weights, match",
    [
        ([-0.1, 0.5], r"non-negative.*-0\.1"),
        ([0.7, 0.5], r"sum to 1\.2"),
        ([0.5], r"1 weights \[0\.5\] for 2 targets"),
        ([float("nan"), 0.2], r"non-negative.*nan"),
    ],
)
def test_bad_weights_are_rejected(weights, match, images):
    bsd = BlendedScoreDistillation(sd_denoiser())
    with pytest.raises(ValueError, match=match):
        bsd(images, ["a dog", "a cat"], weights)


def test_weight_sum_tolerance():
    assert validate_weights([0.5, 0.5 + 5e-7], 2) == [0.5, 0.5 + 5e-7]
    with pytest.raises(ValueError, match="sum to"):
        validate_weights([0.5, 0.5 + 1e-5], 2)
    assert validate_weights(torch.tensor([0.25, 0.25]), 2) == [0.25, 0.25]


def test_bad_masks_and_embeddings_are_rejected(images):
    den = sd_denoiser()
    bsd = BlendedScoreDistillation(den)
    with pytest.raises(ValueError, match=r"values in \[2\.0, 2\.0\]"):
        bsd(images, ["a dog"], [0.5], masks=[torch.full((2, 16, 16), 2.0)])
    with pytest.raises(ValueError, match="1 masks for 2 targets"):
        bsd(images, ["a dog", "a cat"], [0.5, 0.5], masks=[None])
    with pytest.raises(ValueError, match=r"target 0 embeddings have shape \(1, 3, 12\)"):
        bsd(images, [torch.zeros(1, 3, 12)], [0.5])
    with pytest.raises(ValueError, match="NaN"):
        bsd(torch.full_like(images, float("nan")), ["a dog"], [0.5])


def test_embeddings_can_replace_prompts(images):
    den = sd_denoiser()
    bsd = BlendedScoreDistillation(den)
    by_text = bsd(images, ["a dog"], [0.6], generator=torch.Generator().manual_seed(2))
    by_emb = bsd(images, [den.encode(["a dog"])[0]], [0.6], generator=torch.Generator().manual_seed(2))
    assert by_text.loss.item() == by_emb.loss.item()


def test_nonfinite_predictions_are_zeroed_or_raised(images):
    den = sd_denoiser()
    real = den.predict_noise

    def broken(x_t, t, emb, cross_attention_kwargs=None):
        eps = real(x_t, t, emb)
        eps[:, 0, 0, 0] = float("nan")
        return eps

    den.predict_noise = broken
    x = images.clone().requires_grad_(True)
    with pytest.warns(RuntimeWarning, match="2 non-finite entries"):
        out = BlendedScoreDistillation(den)(x, ["a dog"], [0.5], generator=torch.Generator().manual_seed(0))
    out.loss.backward()
    assert out.nonfinite == 2 and torch.isfinite(out.loss)
    assert torch.isfinite(x.grad).all() and torch.all(x.grad[:, 0, 0, 0] == 0)
    with pytest.raises(FloatingPointError, match="non-finite"):
        BlendedScoreDistillation(den, GuidanceConfig(nonfinite="raise"))(x, ["a dog"], [0.5])


def test_grad_clip_bounds_the_gradient(images):
    bsd = BlendedScoreDistillation(sd_denoiser(), GuidanceConfig(grad_clip=1e-3, guidance_scale=100.0))
    x = images.clone().requires_grad_(True)
    bsd(x, ["a dog"], [0.5], generator=torch.Generator().manual_seed(0)).loss.backward()
    B = images.shape[0]
    assert x.grad.abs().max() <= 2 * 1e-3 / B * (1 + 1e-6)
    assert x.grad.abs().max() >= 2 * 1e-3 / B * 0.99  # guidance 100 saturates the clamp somewhere


def test_timestep_range_weighting_and_annealing():
    den = sd_denoiser()
    bsd = BlendedScoreDistillation(den, GuidanceConfig(t_max_final=0.5, anneal_start=100, anneal_end=300))
    assert bsd.timestep_range(None) == (20, 980)
    assert bsd.timestep_range(0) == (20, 980)
    assert bsd.timestep_range(200) == (20, 740)
    assert bsd.timestep_range(10_000) == (20, 500)
    g = torch.Generator().manual_seed(0)
    ts = [bsd.sample_timestep(g, step=10_000) for _ in range(200)]
    assert min(ts) >= 20 and max(ts) <= 500 and len(set(ts)) > 50
    abar = float(den.alphas_cumprod[400])
    assert bsd.weight(400) == pytest.approx(1 - abar)
    assert BlendedScoreDistillation(den, GuidanceConfig(weighting="uniform")).weight(400) == 1.0
    fantasia = BlendedScoreDistillation(den, GuidanceConfig(weighting="fantasia3d")).weight(400)
    assert fantasia == pytest.approx(abar**0.5 * (1 - abar))


def test_guidance_scale_defaults_to_the_denoiser():
    assert BlendedScoreDistillation(if_denoiser()).guidance_scale == 100.0
    assert BlendedScoreDistillation(sd_denoiser(), GuidanceConfig(guidance_scale=20)).guidance_scale == 20.0


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(cfg="classic"), "cfg='classic': allowed values are 'auto' | 'standard' | 'modified'"),
        (dict(weighting="sjc"), "weighting='sjc': allowed values are 'sds' | 'uniform' | 'fantasia3d'"),
        (dict(t_min=0.5, t_max=0.2), "t_min <= t_max"),
        (dict(max_batch=0), "max_batch must be"),
        (dict(nonfinite="ignore"), "nonfinite='ignore': allowed values are 'zero' | 'raise'"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        GuidanceConfig(**kwargs)


def test_capture_branch_blend_at_weight_zero_reads_the_plain_branch(images):
    den = sd_denoiser()
    x_t = noisy(den, images)
    pixels = torch.tensor([[5], [9]])
    embs = [den.encode(["a dog"])]
    plain = BlendedScoreDistillation(den).predict(x_t, T, embs, [0.0], capture_pixels=pixels)
    blend = BlendedScoreDistillation(den, GuidanceConfig(capture_branch="blend")).predict(
        x_t, T, embs, [0.0], capture_pixels=pixels
    )
    target = BlendedScoreDistillation(den, GuidanceConfig(capture_branch=0)).predict(
        x_t, T, embs, [0.0], capture_pixels=pixels
    )
    for name in plain.attention_rows:
        assert torch.equal(plain.attention_rows[name], blend.attention_rows[name])
    assert any(not torch.allclose(plain.attention_rows[n], target.attention_rows[n]) for n in plain.attention_rows)
    assert set(target.targets) == {0}


@pytest.mark.parametrize("make", [sd_denoiser, if_denoiser])
def test_per_view_timesteps_give_each_view_its_own_t_in_every_branch(make, images):
    den = make()
    bsd = BlendedScoreDistillation(den, GuidanceConfig(guidance_scale=7.5, timesteps="per_view", max_batch=3))
    x = torch.cat([images, images.flip(0)]).clone().requires_grad_(True)  # 4 views
    targets, weights = ["a dog", "a cat"], [0.3, 0.4]
    out = bsd(x, targets, weights, generator=torch.Generator().manual_seed(3))
    out.loss.backward()
    g = torch.Generator().manual_seed(3)
    lo, hi = bsd.timestep_range()
    t = torch.randint(lo, hi + 1, (4,), generator=g)
    noise = torch.randn(den.prepare(x).shape, generator=g)
    assert out.t == t.tolist() and len(set(out.t)) > 1
    x0 = den.prepare(x.detach())
    for b in range(4):  # each view on its own, at its own t, gives that view's gradient
        tb = int(t[b])
        pred = bsd.predict(den.add_noise(x0[b:b + 1], noise[b:b + 1], tb), tb,
                           [den.encode([p]) for p in targets], weights)
        grad = (1 - float(den.alphas_cumprod[tb])) * (pred.plain + 7.5 * (pred.blend - pred.plain) - noise[b:b + 1])
        x_b = x.detach()[b:b + 1].clone().requires_grad_(True)
        (den.prepare(x_b) * grad).sum().backward()
        close(x.grad[b:b + 1], x_b.grad / 4, atol=1e-5)
    assert BlendedScoreDistillation(den).sample_timesteps(4, torch.Generator().manual_seed(0)) == \
        BlendedScoreDistillation(den).sample_timestep(torch.Generator().manual_seed(0))  # None: one t per step
