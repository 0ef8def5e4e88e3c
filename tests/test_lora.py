"""DreamBooth-LoRA through peft on tiny seeded UNets: adapters attach, run and leave the base UNet
bit-for-bit unchanged, round-trip through files, and drive the Deformer (mesh concepts, source LoRA)."""
import numpy as np
import pytest
import torch
from guidance.guidance_components import if_denoiser, sd_denoiser
from sd_pipeline import sd_pipeline
from tiny_random import random_tiny_denoiser

from meshup_nb.concepts import Concept, load_concept, mesh_concept
from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.guidance import BlendedScoreDistillation, Denoiser, GuidanceConfig
from meshup_nb.inversion import ModelMismatchError
from meshup_nb.lora import (
    LoRAAdapter,
    LoRAConfig,
    attach_adapter,
    ddim_scheduler,
    fit_mesh_lora,
    fit_source_lora,
    remove_adapters,
    sample_images,
    use_adapters,
)
from meshup_nb.mesh import Mesh, icosphere

_tiny = random_tiny_denoiser


@pytest.fixture(scope="module")
def target() -> Mesh:
    sphere = icosphere(1)
    return Mesh.from_arrays(sphere.vertices * np.array([0.6, 1.6, 0.6]), sphere.faces)


def _config(**kw) -> LoRAConfig:
    return LoRAConfig(**{"iterations": 2, "views": 3, "raster_res": 32, "lr": 1e-2, **kw})


def _probe(den: Denoiser, prompt: str = "a cube") -> torch.Tensor:
    g = torch.Generator().manual_seed(3)
    x = torch.randn(2, 3, 32, 32, generator=g)
    with torch.no_grad():
        return den.predict_noise(x, 500, den.encode([prompt]).expand(2, -1, -1))


def _peft_layers(unet) -> int:
    from peft.tuners.tuners_utils import BaseTunerLayer

    return sum(isinstance(m, BaseTunerLayer) for m in unet.modules())


def test_adapters_attach_run_and_unload_leaving_the_base_unet_unchanged(target):
    den = _tiny()
    base = _probe(den)
    n_params = sum(p.numel() for p in den.unet.parameters())
    adapter = fit_mesh_lora(den, target, config=_config(), progress=False)
    assert adapter.token == "<concept0>" and adapter.prompt == "a <concept0>" and len(adapter.losses) == 2
    assert torch.equal(_probe(den), base)  # attached but disabled
    with use_adapters(den, [adapter]):
        active = _probe(den)
    assert not torch.allclose(active, base)
    assert torch.equal(_probe(den), base)
    remove_adapters(den)
    assert _peft_layers(den.unet) == 0
    assert sum(p.numel() for p in den.unet.parameters()) == n_params
    assert torch.equal(_probe(den), base)
    assert not any(p.requires_grad for p in den.unet.parameters())


def test_adapter_file_round_trip(target, tmp_path):
    den = _tiny()
    adapter = fit_mesh_lora(den, target, config=_config(), progress=False)
    with use_adapters(den, [adapter]):
        active = _probe(den, adapter.prompt)
    path = adapter.save(tmp_path / "target.safetensors")
    loaded = LoRAAdapter.load(path)
    assert loaded.weights.keys() == adapter.weights.keys()
    assert all(torch.equal(loaded.weights[k], adapter.weights[k]) for k in adapter.weights)
    assert (loaded.token, loaded.rank, loaded.target_modules) == (adapter.token, adapter.rank, adapter.target_modules)

    fresh = _tiny()
    base = _probe(fresh, adapter.prompt)
    attached = attach_adapter(fresh, loaded)
    assert attach_adapter(fresh, attached) == attached  # idempotent
    with use_adapters(fresh, [attached]):
        # another copy of the model: float32 to the last bits its kernels may choose (CPU-dependent)
        torch.testing.assert_close(_probe(fresh, attached.prompt), active, rtol=1e-5, atol=1e-5)
    remove_adapters(fresh, [attached])
    assert torch.equal(_probe(fresh, adapter.prompt), base)

    concept = load_concept(_tiny(), path)
    assert concept.kind == "mesh" and concept.prompt == adapter.prompt


def test_mismatched_adapter_is_refused(target, tmp_path):
    path = fit_mesh_lora(_tiny(0), target, config=_config(iterations=1), progress=False).save(tmp_path / "a.safetensors")
    other = _tiny(5)
    with pytest.raises(ModelMismatchError, match="fingerprint"):
        attach_adapter(other, LoRAAdapter.load(path))
    assert _peft_layers(other.unet) == 0


def test_prior_preservation_and_bad_settings(target):
    den = _tiny()
    sphere = icosphere(1)
    adapter = fit_mesh_lora(den, target, config=_config(prior_prompt="a sphere"), prior=sphere, progress=False)
    images = torch.rand(4, 3, 20, 20, generator=torch.Generator().manual_seed(0))
    second = fit_mesh_lora(den, target, config=_config(prior_prompt="a sphere"), prior=images, progress=False)
    assert adapter.token != second.token and len(second.losses) == 2
    with pytest.raises(ValueError, match="prior_prompt is None"):
        fit_mesh_lora(den, target, config=_config(), prior=images, progress=False)
    with pytest.raises(ValueError, match="does not know"):
        fit_mesh_lora(den, target, config=_config(prior_prompt="a giraffe"), progress=False)
    with pytest.raises(ValueError, match="match no module"):
        fit_mesh_lora(den, target, config=_config(target_modules=("nonexistent",)), progress=False)
    with pytest.raises(ValueError, match="not attached"):
        with use_adapters(den, ["nope"]):
            pass


def test_sample_images_for_the_prior():
    den = _tiny()
    x = sample_images(den, "a sphere", 3, steps=3, generator=torch.Generator().manual_seed(0), batch=2)
    assert x.shape == (3, 3, 32, 32) and x.min() >= 0 and x.max() <= 1
    y = sample_images(den, "a sphere", 3, steps=3, generator=torch.Generator().manual_seed(0), batch=2)
    assert torch.equal(x, y)
    z = sample_images(den, ["a sphere", "a cube", "a sphere"], steps=3, generator=torch.Generator().manual_seed(0),
                      batch=2)
    assert torch.equal(z[0], x[0]) and not torch.equal(z[1], x[1])  # one caption per image
    with pytest.raises(ValueError, match="one per image"):
        sample_images(den, ["a sphere", "a cube"], 3, steps=3)


@pytest.mark.parametrize("steps", [1, 4, 50])
def test_ddim_with_the_exact_noise_lands_on_the_clean_image(monkeypatch, steps):
    """DDIM (eta 0) is exact for a model that knows x0: eps = (x_t - sqrt(abar_t) x0) / sqrt(1 - abar_t)
    gives x0 back at every step, whatever the step count, as long as the last step reaches abar = 1."""
    den = _tiny()
    x0 = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(1)) * 1.6 - 0.8
    abar = den.alphas_cumprod.double()

    def oracle(x, t, emb):
        a = abar[int(t)]
        return ((x.double() - a.sqrt() * x0.repeat(2, 1, 1, 1).double()) / (1 - a).sqrt()).float()

    monkeypatch.setattr(den, "predict_noise", oracle)
    out = sample_images(den, "a sphere", 2, steps=steps, guidance_scale=7.0, generator=torch.Generator().manual_seed(0))
    assert torch.allclose(out, (x0 + 1) / 2, atol=1e-5)


def test_ddim_follows_diffusers_scheduler_settings():
    den = _tiny()
    s = ddim_scheduler(den, 10)
    assert s.timesteps.tolist() == list(range(900, -1, -100))  # "leading" spacing, diffusers' default
    assert torch.allclose(s.alphas_cumprod, den.alphas_cumprod.cpu(), atol=1e-6)
    assert s.config.clip_sample and s.final_alpha_cumprod == 1.0


def test_adapter_file_is_what_diffusers_load_lora_weights_reads(target, tmp_path):
    from peft import get_peft_model_state_dict

    den = sd_denoiser()
    adapter = fit_mesh_lora(den, target, config=_config(iterations=1, views=2, rank=2, alpha=3.0), progress=False)
    path = adapter.save(tmp_path / "pytorch_lora_weights.safetensors")
    fresh = sd_denoiser()  # the same base model, with no adapter
    pipe = sd_pipeline(fresh)
    pipe.load_lora_weights(str(path), adapter_name="from_meshup")
    config = pipe.unet.peft_config["from_meshup"]
    assert (config.r, config.lora_alpha, set(config.target_modules)) == (2, 3.0, set(adapter.target_modules))
    arrived = get_peft_model_state_dict(pipe.unet, adapter_name="from_meshup")
    assert arrived.keys() == adapter.weights.keys()
    assert all(torch.equal(arrived[k], adapter.weights[k]) for k in arrived)
    # and it computes what the adapter computes in meshup_nb (alpha / rank scaling included)
    pipe.load_textual_inversion(str(adapter.embedding.save(tmp_path / "token.safetensors")))
    x = torch.randn(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        theirs = fresh.predict_noise(x, 300, fresh.encode([adapter.prompt]))
        with use_adapters(den, [adapter]):
            ours = den.predict_noise(x, 300, den.encode([adapter.prompt]))
        assert not torch.allclose(theirs, den.predict_noise(x, 300, den.encode([adapter.prompt])))
    assert torch.allclose(theirs, ours, atol=1e-6)


def test_version_1_adapter_files_still_load(target, tmp_path):
    import json

    from safetensors.torch import save_file

    adapter = fit_mesh_lora(_tiny(), target, config=_config(iterations=1), progress=False)
    old = tmp_path / "old.safetensors"
    tensors = {f"lora.{k}": v for k, v in adapter.weights.items()} | {"token_embedding": adapter.token_embedding}
    save_file(tensors, str(old), metadata=dict(
        format="meshup_nb.lora", version="1", name=adapter.name, token=adapter.token, rank=str(adapter.rank),
        alpha=repr(adapter.alpha), target_modules=json.dumps(list(adapter.target_modules)), model=json.dumps("tiny"),
        fingerprint=adapter.fingerprint, template=adapter.template, kind="mesh"))
    loaded = LoRAAdapter.load(old)
    assert loaded.weights.keys() == adapter.weights.keys()
    assert all(torch.equal(loaded.weights[k], adapter.weights[k]) for k in adapter.weights)
    assert torch.equal(loaded.token_embedding, adapter.token_embedding)
    new = LoRAAdapter.load(loaded.save(tmp_path / "new.safetensors"))
    assert torch.equal(new.token_embedding, adapter.token_embedding) and new.alpha == adapter.alpha


def test_added_kv_unet_gets_adapters_too(target):
    den = if_denoiser()  # IF-style attention: added K/V projections get adapters as well
    x = torch.randn(1, 3, 16, 16, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        base = den.predict_noise(x, 400, den.encode(["a dog"]))
    adapter = fit_mesh_lora(den, target, config=_config(iterations=1, views=2), progress=False)
    assert "add_k_proj" in adapter.target_modules and adapter.token == "<concept0>"
    remove_adapters(den)
    with torch.no_grad():
        assert torch.equal(den.predict_noise(x, 400, den.encode(["a dog"])), base)


def test_mesh_concept_adapter_acts_on_its_own_and_the_blending_branch_only(target):
    den = _tiny()
    adapter = fit_mesh_lora(den, target, config=_config(iterations=3, lr=5e-2), progress=False)
    guidance = BlendedScoreDistillation(den, GuidanceConfig())
    x_t = torch.randn(2, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    targets = [den.encode([adapter.prompt]), den.encode(["a cube"])]
    without = guidance.predict(x_t, 500, targets, [0.3, 0.4])
    with_lora = guidance.predict(x_t, 500, targets, [0.3, 0.4], adapters=[adapter.name, None])
    assert torch.allclose(with_lora.plain, without.plain, atol=1e-6)  # the unconditional branch stays base
    assert torch.allclose(with_lora.targets[1], without.targets[1], atol=1e-6)  # so does the text concept
    assert not torch.allclose(with_lora.targets[0], without.targets[0], atol=1e-4)
    assert not torch.allclose(with_lora.blend, without.blend, atol=1e-4)
    with use_adapters(den, [adapter]):  # its own branch sees the adapter exactly as the whole-UNet switch
        whole = den.predict_noise(x_t, 500, targets[0].expand(2, -1, -1))
        with pytest.raises(RuntimeError, match="enabled"):
            guidance.predict(x_t, 500, targets, [0.3, 0.4], adapters=[adapter.name, None])
    assert torch.allclose(with_lora.targets[0], whole, atol=1e-5)
    split = BlendedScoreDistillation(den, GuidanceConfig(max_batch=3)).predict(  # calls that cut branches apart
        x_t, 500, targets, [0.3, 0.4], adapters=[adapter.name, None])
    for a, b in ((split.plain, with_lora.plain), (split.blend, with_lora.blend), (split.targets[0], with_lora.targets[0])):
        assert torch.allclose(a, b, atol=1e-5)
    # at weight 1 every blended activation is the target's, adapter included
    full = guidance.predict(x_t, 500, targets[:1], [1.0], adapters=[adapter.name])
    assert torch.allclose(full.blend, full.targets[0], atol=1e-5)
    with pytest.raises(ValueError, match="one \\(or None\\) per target"):
        guidance.predict(x_t, 500, targets, [0.3, 0.4], adapters=[adapter.name])
    with pytest.raises(ValueError, match="not attached"):
        guidance.predict(x_t, 500, targets, [0.3, 0.4], adapters=["mesh_nothing", None])


def test_mesh_concept_enters_the_blending_branch_linearly_in_its_weight(target):
    """The first attention layer sees the same input in every branch, so its blended output must be
    exactly w * target + (1 - w) * plain: the adapter's share enters at the concept's weight once,
    not again through an adapter of its own on the blending branch."""
    den = _tiny()
    adapter = fit_mesh_lora(den, target, config=_config(iterations=3, lr=5e-2), progress=False)
    first = next(name for name in dict(den.unet.named_modules()) if name.endswith("attn1"))
    outputs = []
    handle = den.unet.get_submodule(first).register_forward_hook(lambda m, a, out: outputs.append(out.detach()))
    x_t = torch.randn(2, 3, 32, 32, generator=torch.Generator().manual_seed(1))
    try:
        BlendedScoreDistillation(den, GuidanceConfig()).predict(
            x_t, 500, [den.encode([adapter.prompt])], [0.4], adapters=[adapter.name])
    finally:
        handle.remove()
    (rows,) = outputs  # one call: [target | blend | plain], two images each
    tgt, blend, plain = rows.chunk(3)
    assert not torch.allclose(tgt, plain, atol=1e-4)  # the adapter acts on the target branch
    assert torch.allclose(blend, 0.4 * tgt + 0.6 * plain, atol=1e-5)


def _deform_config(**kw) -> DeformConfig:
    return DeformConfig(**{"iterations": 3, "views": 2, "raster_res": 64, **kw})


def test_deformer_uses_a_mesh_concept_only_during_its_steps(target):
    den = _tiny()
    concept = mesh_concept(den, target, name="stretched", config=_config(), progress=False)
    assert concept.kind == "mesh" and concept.extras["lora"].token in concept.prompt
    base = _probe(den)
    source = icosphere(2)
    with_lora = Deformer(source, [concept], [0.7], denoiser=den, config=_deform_config()).run(progress=False)
    assert torch.equal(_probe(den), base)
    plain = Deformer(source, [Concept(concept.prompt)], [0.7], denoiser=den, config=_deform_config()).run(progress=False)
    assert not np.allclose(with_lora.vertices, plain.vertices)


def test_source_lora_feeds_the_roi_capture():
    den = _tiny()
    source = icosphere(2)
    src = fit_source_lora(den, source, config=LoRAConfig.source(iterations=2, views=2, raster_res=32, lr=1e-2),
                          progress=False)
    assert src.kind == "source" and src.name.startswith("source_")
    control = {0: np.arange(12)}
    runs = [Deformer(source, ["a cube"], [1.0], control=control, denoiser=den, config=_deform_config(),
                     source_lora=lora).run(progress=False) for lora in (src, None)]
    assert all(int(r.roi.updates[0]) > 0 for r in runs)
    assert not np.allclose(runs[0].roi_map(0), runs[1].roi_map(0))
    remove_adapters(den)
    assert _peft_layers(den.unet) == 0
