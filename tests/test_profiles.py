"""Model profiles: per-model defaults in the registry entry, the tokenizer adapters, the loader's
one-argument contract."""
from __future__ import annotations

import dataclasses
import json
import multiprocessing
import pickle
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pytest
import torch
from guidance.guidance_components import (
    SUFFIX,
    alphas_cumprod,
    make_clip,
    make_if_unet,
    make_sd_unet,
    make_t5,
    make_tokenizer,
    make_vae,
)
from tiny_random import random_tiny2_denoiser, random_tiny_denoiser

from meshup_nb import registry
from meshup_nb.backend import (
    GENERIC_PROFILE,
    IF_PROFILE,
    GenericProfileWarning,
    HFTokenizerAdapter,
    LoaderOptions,
    ModelProfile,
    T5TokenizerAdapter,
)
from meshup_nb.config import ConfigError, get_path
from meshup_nb.deform_config import DeformConfig, resolve_config
from meshup_nb.guidance import CLIPTextEncoder, Denoiser, T5TextEncoder
from meshup_nb.inversion import InversionConfig
from meshup_nb.lora import LoRAConfig
from meshup_nb.models.tiny.profile import WordTokenizerAdapter
from meshup_nb.render import CameraConfig


def _resolved(den: Denoiser, paths) -> dict:
    config = resolve_config(DeformConfig(), den)
    lora = LoRAConfig().resolved(den)
    values = {p: get_path(config, p) for p in paths}
    values = {p: dataclasses.asdict(v) if dataclasses.is_dataclass(v) else v for p, v in values.items()}
    return {"deform": json.loads(json.dumps(values)),
            "lora": json.loads(json.dumps({"iterations": lora.iterations, "lr": lora.lr,
                                           "camera": dataclasses.asdict(lora.camera)})),
            "inversion_steps": InversionConfig().resolved(den).steps}


def _save_if(root: Path) -> None:
    from diffusers import DDPMScheduler

    make_if_unet().save_pretrained(root / "unet")
    make_t5().save_pretrained(root / "text_encoder")
    make_tokenizer().save_pretrained(root / "tokenizer")
    DDPMScheduler(num_train_timesteps=1000).save_pretrained(root / "scheduler")
    (root / "model_index.json").write_text(json.dumps({"_class_name": "IFPipeline"}))


def _save_sd(root: Path) -> None:
    from diffusers import DDPMScheduler

    make_sd_unet(in_channels=4, sample_size=8).save_pretrained(root / "unet")
    make_clip().save_pretrained(root / "text_encoder")
    make_tokenizer(True, 8).save_pretrained(root / "tokenizer")
    make_vae().save_pretrained(root / "vae")
    DDPMScheduler(num_train_timesteps=1000).save_pretrained(root / "scheduler")


def test_every_built_in_model_resolves_exactly_as_before_profiles(tmp_path):
    # tests/data/profile_defaults.json: resolve_config(DeformConfig(), den) at these paths, and the
    # LoRA / inversion defaults, written by the code before profiles existed (the tables keyed on
    # Denoiser.bundled), for the shipped weights, the random-weight architectures and IF / SD folders
    reference = json.loads((Path(__file__).parent / "data" / "profile_defaults.json").read_text())
    _save_if(tmp_path / "if")
    _save_sd(tmp_path / "sd")
    models = {"tiny": registry.load_denoiser("tiny"), "tiny-v1": registry.load_denoiser("tiny-v1"),
              "random-tiny-v1": random_tiny_denoiser(), "random-tiny2": random_tiny2_denoiser(),
              "if-folder": registry.load_denoiser(tmp_path / "if"), "sd-folder": registry.load_denoiser(tmp_path / "sd")}
    assert set(models) == set(reference)
    for name, den in models.items():
        assert _resolved(den, reference[name]["deform"]) == reference[name], name
    profiles = {name: den.profile.name for name, den in models.items()}
    assert profiles == {"tiny": "tiny2", "tiny-v1": "tiny-v1", "random-tiny-v1": "tiny-v1", "random-tiny2": "tiny2",
                        "if-folder": "deepfloyd-if", "sd-folder": "stable-diffusion"}
    assert registry.load_denoiser("tiny2").profile == models["tiny"].profile
    assert models["if-folder"].bundled is None and models["tiny"].bundled == "tiny2"
    assert isinstance(models["if-folder"].tokenizer, T5TokenizerAdapter)
    assert type(models["sd-folder"].tokenizer) is HFTokenizerAdapter
    assert isinstance(models["tiny"].tokenizer, WordTokenizerAdapter)


def _tiny_sd(options: LoaderOptions) -> Denoiser:
    """A user's backend, in an importable module, whose loader attaches no profile."""
    torch.manual_seed(0)
    return Denoiser(make_sd_unet(), CLIPTextEncoder(make_clip(), make_tokenizer(True, 8)), alphas_cumprod(),
                    resolution=16, suffix=SUFFIX, default_guidance_scale=7.5, device=options.device)


MINE = ModelProfile("mine", {"iterations": 7, "lr": 0.01, "roi.reduction": "mean", "guidance.timesteps": "per_step"},
                    inversion_steps=11, lora_iterations=13, lora_lr=0.02, camera=CameraConfig(elevation=(10.0, 20.0)),
                    late_elevation=(15.0, 20.0), summary="a test backend")


@pytest.fixture
def own_registry(monkeypatch):
    """register_loader's additions live in this test only."""
    monkeypatch.setattr(registry, "LOADERS", dict(registry.LOADERS))
    monkeypatch.setattr(registry, "_ADDED", {})


def test_a_backend_registered_with_a_profile_gets_its_own_defaults(own_registry):
    registry.register_loader("mine", _tiny_sd, profile=MINE)
    with warnings.catch_warnings():
        warnings.simplefilter("error", GenericProfileWarning)
        den = registry.load_denoiser("mine")
    assert den.profile == MINE
    c = resolve_config(DeformConfig(), den)
    assert (c.iterations, c.lr, c.roi.reduction, c.guidance.timesteps) == (7, 0.01, "mean", "per_step")
    assert c.camera == CameraConfig(elevation=(10.0, 20.0))  # its views, and its curriculum
    assert c.late_camera == CameraConfig(elevation=(15.0, 20.0)) and c.late_camera_from == 1.0
    assert c.guidance.guidance_scale == 7.5  # the Denoiser's own scale where the profile names none
    # what it does not name takes the paper's settings
    assert (c.grad_accum, c.reg_weight, c.roi.proximity) == (2, 500.0, 0.0)
    lora = LoRAConfig().resolved(den)
    assert (lora.iterations, lora.lr, lora.camera) == (13, 0.02, c.camera)
    assert InversionConfig().resolved(den).steps == 11
    with pytest.raises(ValueError, match="'mine' is already registered .*profile 'mine'.*replace=True"):
        registry.register_loader("mine", _tiny_sd, profile=dataclasses.replace(MINE, inversion_steps=12))
    registry.register_loader("mine", _tiny_sd, profile=MINE)  # the same entry again: no conflict


def test_a_backend_registered_without_a_profile_gets_the_generic_one_and_is_told(own_registry):
    registry.register_loader("bare", _tiny_sd)
    with pytest.warns(GenericProfileWarning, match="model 'bare' has no ModelProfile, so it runs with the generic "
                                                   "one: no profile was registered.*register_loader\\('bare'"):
        den = registry.load_denoiser("bare")
    assert den.profile is GENERIC_PROFILE and den.bundled is None
    c = resolve_config(DeformConfig(), den)
    assert {p: get_path(c, p) for p in GENERIC_PROFILE.deform_defaults} == GENERIC_PROFILE.deform_defaults
    assert c.camera == CameraConfig() and c.guidance.guidance_scale == 7.5
    assert GENERIC_PROFILE.name == "generic" and GENERIC_PROFILE != IF_PROFILE
    assert type(den.tokenizer) is HFTokenizerAdapter  # not IF's lower-casing T5 adapter


def test_register_loader_checks_the_loader_contract_and_the_profile(own_registry):
    with pytest.raises(ValueError, match="must take one argument, the LoaderOptions: def load\\(options: LoaderOptions\\)"):
        registry.register_loader("old", lambda **kwargs: None)  # the keyword contract before LoaderOptions
    with pytest.raises(ValueError, match="profile for 'x' must be a ModelProfile"):
        registry.register_loader("x", _tiny_sd, profile={"iterations": 7})
    assert "x" not in registry.LOADERS and "old" not in registry.LOADERS
    # a profile's defaults are checked against the config tree where they are first used
    for deform, message in [({"roi.nope": 1}, "roi.nope: 'nope' is not a setting of ROIConfig"),
                            ({"iterations": 0}, "iterations=0: must be >= 1")]:
        registry.register_loader("x", _tiny_sd, profile=dataclasses.replace(MINE, deform=deform), replace=True)
        with pytest.raises(ConfigError, match=f"model profile 'mine' of 'x': {message}"):
            resolve_config(DeformConfig(), registry.load_denoiser("x"))
    registry.LOADERS["broken"] = lambda options: "not a denoiser"
    with pytest.raises(TypeError, match="the loader of model 'broken' returned a str, not a Denoiser"):
        registry.load_denoiser("broken")
    with pytest.raises(ValueError, match="lora_lr=0 must be > 0"):
        dataclasses.replace(MINE, lora_lr=0)


def _profile_in_worker(name: str) -> tuple[str, int]:
    den = registry.load_denoiser(name)
    return den.profile.name, resolve_config(DeformConfig(), den).iterations


def test_the_profile_travels_to_a_spawned_worker_with_the_loader(own_registry):
    registry.register_loader("mine", "test_profiles:_tiny_sd", profile=MINE)
    added = registry.registered_loaders()
    assert added == {"mine": ("test_profiles:_tiny_sd", MINE)} and pickle.loads(pickle.dumps(added)) == added
    # a spawned process starts with the built-in names only, as the keyframe and bench pools do
    with ProcessPoolExecutor(1, mp_context=multiprocessing.get_context("spawn"), initializer=registry.restore_loaders,
                             initargs=(added,)) as pool:
        assert pool.submit(_profile_in_worker, "mine").result() == ("mine", 7)


def test_the_tokenizer_adapters():
    t5 = T5TokenizerAdapter(T5TextEncoder(make_t5(), make_tokenizer()))
    assert t5.ids("A Dog ") == t5.ids("a dog") and t5.ids("a dog")[-1] == 1  # T5's own lower-casing, and </s>
    assert t5.ids("a dog", special=False) == t5.ids("a dog")[:-1] and t5.reserved is None
    clip = HFTokenizerAdapter(CLIPTextEncoder(make_clip(), make_tokenizer(bos=True, max_length=8)))
    assert clip.ids("a dog")[0] == 3 and clip.ids("a dog", special=False) == clip.ids("a dog")[1:-1]
    rows = clip.encoder.embedding.num_embeddings
    assert not clip.knows("<thing>") and clip.add_token("<thing>") == rows  # a new row: the table grows
    assert clip.knows("<thing>") and clip.encoder.embedding.num_embeddings == rows + 1
    assert clip.add_token("<thing>") == rows  # already added: the same row
    with pytest.raises(ValueError, match="'dog' is a word of the tokenizer's own vocabulary"):
        clip.add_token("dog")
    word = random_tiny_denoiser().tokenizer
    assert word.reserved[0] == "<concept0>" and word.add_token("<concept1>") == word.token_id("<concept1>")
    padded = word.ids("a cube")
    assert len(padded) == word.tokenizer.max_length and word.ids("a cube", special=False) == padded[:2]
    with pytest.raises(ValueError, match="can only learn its reserved tokens <concept0> ... "):
        word.add_token("<mine>")
