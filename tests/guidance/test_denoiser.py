"""Denoiser: text encoding and its cache, input preparation, predictions, loaders."""
from __future__ import annotations

import json

import pytest
import torch
from guidance_components import (
    SUFFIX,
    alphas_cumprod,
    if_denoiser,
    make_clip,
    make_if_unet,
    make_sd_unet,
    make_t5,
    make_tokenizer,
    make_vae,
    sd_latent_denoiser,
)

from meshup_nb.guidance import (
    CLIPTextEncoder,
    Denoiser,
    T5TextEncoder,
    TextEncoder,
    WeightsNotFoundError,
    load_denoiser,
)

# a module saved and loaded again against the one in memory: the loaded copy may run other kernels
# (memory layout, blocking by CPU: AVX2 vs AVX-512), which moves float32 results by ~1e-6 in a
# model this small (measured 1.07e-6 on an AVX2-only CPU); 10x that, relative and absolute
LOADED_COPY = dict(rtol=1e-5, atol=1e-5)


class CountingEncoder:
    def __init__(self, inner):
        self.inner, self.calls = inner, []
        self.tokenizer = inner.tokenizer

    @property
    def embedding(self):
        return self.inner.embedding

    def __call__(self, prompts):
        self.calls.append(list(prompts))
        return self.inner(prompts)


def test_adapters_follow_the_protocol():
    t5 = T5TextEncoder(make_t5(), make_tokenizer())
    clip = CLIPTextEncoder(make_clip(), make_tokenizer(bos=True, max_length=8))
    for enc in (t5, clip):
        assert isinstance(enc, TextEncoder)
        assert isinstance(enc.embedding, torch.nn.Embedding)
    assert t5(["a dog"]).shape == (1, 77, 12)
    assert clip(["a dog", ""]).shape == (2, 8, 12)


def test_t5_uses_the_padding_mask_and_lower_case():
    model = make_t5()
    enc = T5TextEncoder(model, make_tokenizer())
    padded = enc(["A Dog"])
    close_ids = torch.tensor([[4, 5, 1]])  # "a dog </s>" without padding
    unpadded = model(close_ids)[0]
    torch.testing.assert_close(padded[:, :3], unpadded, rtol=0, atol=1e-6)
    torch.testing.assert_close(padded, enc(["a dog"]), rtol=0, atol=0)  # one module, the same ids: bit for bit


def test_encode_appends_suffix_caches_and_invalidates():
    inner = T5TextEncoder(make_t5(), make_tokenizer())
    counting = CountingEncoder(inner)
    den = Denoiser(make_if_unet(), counting, alphas_cumprod(), resolution=16, suffix=SUFFIX)
    emb = den.encode(["a dog", "", "a dog"])
    assert counting.calls == [["", "a dog" + SUFFIX]]  # null prompt gets no suffix; one call per text
    torch.testing.assert_close(emb[0], inner(["a dog, a 3d rendering"])[0])
    torch.testing.assert_close(emb[1], inner([""])[0])
    assert torch.equal(emb[0], emb[2])
    again = den.encode("a dog")
    assert len(counting.calls) == 1 and torch.equal(again[0], emb[0])
    with torch.no_grad():  # textual inversion edits a token row in place
        counting.embedding.weight[5] += 1.0
    edited = den.encode(["a dog"])
    assert len(counting.calls) == 2 and not torch.allclose(edited[0], emb[0])
    den.clear_cache()
    den.encode(["a dog"])
    assert len(counting.calls) == 3
    with pytest.raises(TypeError, match="non-empty list of str"):
        den.encode([])


def test_prepare_pixel_resizes_maps_and_keeps_gradients():
    den = if_denoiser()
    images = torch.full((2, 3, 32, 32), 0.25, requires_grad=True)
    x0 = den.prepare(images)
    assert x0.shape == (2, 3, 16, 16)
    torch.testing.assert_close(x0, torch.full_like(x0, -0.5))
    x0.sum().backward()
    torch.testing.assert_close(images.grad.sum(), torch.tensor(2.0 * x0.numel()))
    with pytest.raises(ValueError, match=r"\(B,3,H,W\)"):
        den.prepare(torch.zeros(2, 4, 16, 16))


def test_prepare_latent_encodes_with_the_vae_and_gradients():
    den = sd_latent_denoiser()
    assert den.latent and den.resolution == 16 and den.model_resolution == 8
    images = torch.rand(2, 3, 16, 16, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    x0 = den.prepare(images)
    expected = den.vae.encode(images * 2 - 1).latent_dist.mean * den.vae.config.scaling_factor
    torch.testing.assert_close(x0, expected)
    x0.square().sum().backward()
    assert images.grad.abs().max() > 0


def test_predict_noise_cuts_learned_variance():
    den = if_denoiser()
    x = torch.randn(2, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    emb = den.encode(["a dog", ""])
    eps = den.predict_noise(x, 300, emb)
    full = den.unet(x, torch.tensor([300, 300]), encoder_hidden_states=emb).sample
    assert full.shape[1] == 6 and eps.shape == (2, 3, 16, 16)
    torch.testing.assert_close(eps, full[:, :3])


def test_predict_noise_converts_v_prediction():
    unet = make_sd_unet()
    clip = CLIPTextEncoder(make_clip(), make_tokenizer(bos=True, max_length=8))
    den = Denoiser(unet, clip, alphas_cumprod(), resolution=16, prediction_type="v_prediction")
    x = torch.randn(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    emb = den.encode(["a dog"])
    v = unet(x, torch.tensor([300]), encoder_hidden_states=emb).sample
    abar = den.alphas_cumprod[300]
    torch.testing.assert_close(den.predict_noise(x, 300, emb), abar.sqrt() * v + (1 - abar).sqrt() * x)
    with pytest.raises(ValueError, match="sample"):
        Denoiser(unet, clip, alphas_cumprod(), resolution=16, prediction_type="sample")


def _save_if_dir(root, variant=None):
    from diffusers import DDPMScheduler

    unet, t5, tok = make_if_unet(), make_t5(), make_tokenizer()
    unet.save_pretrained(root / "unet", variant=variant)
    t5.save_pretrained(root / "text_encoder", variant=variant)
    tok.save_pretrained(root / "tokenizer")
    DDPMScheduler(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2").save_pretrained(root / "scheduler")
    (root / "model_index.json").write_text(json.dumps({"_class_name": "IFPipeline"}))
    return unet, T5TextEncoder(t5, tok)


def test_load_if_directory_round_trip(tmp_path):
    from diffusers import DDPMScheduler

    unet, enc = _save_if_dir(tmp_path)
    den = load_denoiser(tmp_path)
    assert not den.latent and den.resolution == 16 and den.suffix == SUFFIX
    assert den.default_guidance_scale == 100.0 and isinstance(den.text_encoder, T5TextEncoder)
    expected_abar = DDPMScheduler(num_train_timesteps=1000, beta_schedule="squaredcos_cap_v2").alphas_cumprod
    torch.testing.assert_close(den.alphas_cumprod, expected_abar)
    emb = den.encode(["a dog"])
    torch.testing.assert_close(emb, enc(["a dog" + SUFFIX]), **LOADED_COPY)
    x = torch.randn(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    ref = unet(x, torch.tensor([400]), encoder_hidden_states=emb).sample[:, :3]
    torch.testing.assert_close(den.predict_noise(x, 400, emb), ref, **LOADED_COPY)
    # offload (CPU execution device here) and attention slicing give the same predictions
    off = load_denoiser(tmp_path, offload=True, attention_slicing=True)
    assert off.attention_slice == "auto"
    assert {type(p).__name__ for p in off.unet.attn_processors.values()} == {"SlicedAttnAddedKVProcessor"}
    torch.testing.assert_close(off.predict_noise(x, 400, off.encode(["a dog"])), ref, rtol=0, atol=1e-5)


def test_load_fp16_variant(tmp_path):
    _save_if_dir(tmp_path, variant="fp16")
    den = load_denoiser(tmp_path, variant="fp16", dtype=torch.float16, suffix="", guidance_scale=20)
    assert den.dtype == torch.float16 and den.text_encoder.model.dtype == torch.float16
    assert den.suffix == "" and den.default_guidance_scale == 20.0
    assert den.encode(["a dog"]).dtype == torch.float16


def test_load_sd_directory_round_trip(tmp_path):
    from diffusers import DDPMScheduler

    unet, clip, tok, vae = make_sd_unet(in_channels=4, sample_size=8), make_clip(), make_tokenizer(True, 8), make_vae()
    unet.save_pretrained(tmp_path / "unet")
    clip.save_pretrained(tmp_path / "text_encoder")
    tok.save_pretrained(tmp_path / "tokenizer")
    vae.save_pretrained(tmp_path / "vae")
    DDPMScheduler(num_train_timesteps=1000, prediction_type="v_prediction").save_pretrained(tmp_path / "scheduler")
    den = load_denoiser(tmp_path)
    assert den.latent and den.resolution == 16 and den.prediction_type == "v_prediction"
    assert isinstance(den.text_encoder, CLIPTextEncoder)
    images = torch.rand(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    expected = vae.encode(images * 2 - 1).latent_dist.mean * vae.config.scaling_factor
    torch.testing.assert_close(den.prepare(images), expected, **LOADED_COPY)
    torch.testing.assert_close(den.encode(["a cat"]), CLIPTextEncoder(clip, tok)(["a cat" + SUFFIX]), **LOADED_COPY)


@pytest.mark.parametrize("name, model_id", [("if-xl", "DeepFloyd/IF-I-XL-v1.0"),
                                            ("sd-1.5", "stable-diffusion-v1-5/stable-diffusion-v1-5")])
def test_missing_weights_error_names_the_model_and_the_ways_out(name, model_id, tmp_path):
    with pytest.raises(WeightsNotFoundError) as info:
        load_denoiser(name, cache_dir=tmp_path)
    message = str(info.value)
    assert model_id in message
    assert "licence" in message and "huggingface-cli login" in message
    assert 'load_denoiser("tiny")' in message and "local_files_only=False" in message


def test_missing_directory_and_unknown_names(tmp_path):
    with pytest.raises(FileNotFoundError, match="neither a model name"):
        load_denoiser(tmp_path / "nowhere")
    with pytest.raises(WeightsNotFoundError, match=r"(?s)does not hold a complete diffusers model.*unet/"):
        (tmp_path / "empty").mkdir()
        (tmp_path / "empty" / "text_encoder").mkdir()
        make_t5().save_pretrained(tmp_path / "empty" / "text_encoder")
        load_denoiser(tmp_path / "empty")


def test_the_first_generation_loader_wires_its_components(monkeypatch):
    import meshup_nb.models.tiny as tiny

    seen = {}

    def fake(device, dtype):
        seen.update(device=device, dtype=dtype)
        return dict(
            unet=make_sd_unet(), text_encoder=CLIPTextEncoder(make_clip(), make_tokenizer(True, 8)),
            alphas_cumprod=alphas_cumprod(), resolution=16, guidance_scale=10.0, suffix=SUFFIX,
        )

    monkeypatch.setattr(tiny, "load_components", fake)
    den = load_denoiser("tiny-v1", dtype=torch.float32)
    assert seen == {"device": torch.device("cpu"), "dtype": torch.float32}
    assert den.name == "tiny-v1" and den.bundled == "tiny-v1" and den.default_guidance_scale == 10.0
    assert den.suffix == SUFFIX
    assert den.resolution == 16 and not den.latent
