"""The second model's training (narrowed architecture, a handful of steps), its exact resume, and
the latent Denoiser over its trained parts."""
import numpy as np
import pytest
import torch

from meshup_nb.guidance import BlendedScoreDistillation, GuidanceConfig
from meshup_nb.models.tiny.evaluate import ddim_sample
from meshup_nb.models.tiny2 import Tiny2Config, load_checkpoint_denoiser
from meshup_nb.models.tiny2.train import main


def small_config() -> Tiny2Config:
    return Tiny2Config(resolution=32, vae_block_out_channels=(8, 16, 16), vae_norm_num_groups=8,
                       unet_block_out_channels=(16, 32, 32), cross_attention_dim=32)


COMMON = ["--meshes", "6", "--views-per-mesh", "2", "--vae-batch", "4", "--batch", "4", "--ckpt-every", "1",
          "--warmup", "2", "--vae-warmup", "2", "--threads", "1"]


@pytest.fixture(scope="module")
def straight(tmp_path_factory):
    """3 autoencoder steps then 3 UNet steps in one go."""
    out = tmp_path_factory.mktemp("straight")
    return main(["--out", str(out), "--vae-steps", "3", "--steps", "3"] + COMMON, config=small_config())


def _same(a, b) -> bool:
    sa, sb = a.state_dict(), b.state_dict()
    return sa.keys() == sb.keys() and all(torch.equal(sa[k], sb[k]) for k in sa)


def test_training_moves_every_part_and_writes_a_latent_scale(straight):
    fresh = small_config()
    assert straight.stage == "unet" and straight.vae_step == 3 and straight.step == 3
    assert len(straight.losses["vae"]) == 3 and len(straight.losses["unet"]) == 3
    assert np.isfinite(straight.losses["unet"]).all()
    assert straight.config.scaling_factor != fresh.scaling_factor
    assert straight.vae.config.scaling_factor == straight.config.scaling_factor
    # the cached latents are the scaled posterior means, of unit spread
    assert straight.latents.std().item() == pytest.approx(1.0, rel=1e-4)
    torch.manual_seed(0)
    from meshup_nb.models.tiny2 import build_unet
    assert not _same(build_unet(fresh), straight.unet)


def test_resume_continues_exactly_across_both_stages(straight, tmp_path):
    # stopped inside the autoencoder stage, then inside the UNet stage; resumed with --resume alone
    main(["--out", str(tmp_path), "--vae-steps", "2", "--steps", "0"] + COMMON, config=small_config())
    main(["--out", str(tmp_path), "--resume", "--vae-steps", "3", "--steps", "1"])
    resumed = main(["--out", str(tmp_path), "--resume", "--steps", "3"])
    for name in ("vae", "unet", "text", "ema_unet", "ema_text"):
        assert _same(getattr(straight, name), getattr(resumed, name)), name
    assert resumed.losses == straight.losses
    assert torch.equal(resumed.latents, straight.latents)


def test_resume_refuses_another_data_set(straight, tmp_path, capsys):
    main(["--out", str(tmp_path), "--vae-steps", "1", "--steps", "0"] + COMMON, config=small_config())
    with pytest.raises(SystemExit):
        main(["--out", str(tmp_path), "--resume", "--meshes", "7"])
    assert "--meshes 7" in capsys.readouterr().err


def test_a_checkpoint_before_the_unet_stage_has_no_denoiser(tmp_path):
    main(["--out", str(tmp_path), "--vae-steps", "1", "--steps", "0"] + COMMON, config=small_config())
    with pytest.raises(ValueError, match="still training"):
        load_checkpoint_denoiser(tmp_path / "checkpoint.pt")


def test_the_latent_denoiser_sees_renders_as_the_unet_was_trained_on_them(straight):
    den = load_checkpoint_denoiser(straight.ckpt_path)
    assert den.latent and den.resolution == 32 and den.model_resolution == 8 and den.step == 3
    renders = straight.images[:5].float() / 255.0
    x0 = den.prepare(renders)
    # the Denoiser's latent of a training render is the latent the UNet was trained on
    torch.testing.assert_close(x0, straight.latents[:5], atol=2e-3, rtol=0)
    emb = den.encode(["a cube with a spike on top"] * 5)
    eps = den.predict_noise(den.add_noise(x0, torch.randn_like(x0), 500), 500, emb)
    assert eps.shape == (5, 4, 8, 8)


def test_sds_through_the_trained_autoencoder_reaches_the_pixels(straight):
    den = load_checkpoint_denoiser(straight.ckpt_path)
    bsd = BlendedScoreDistillation(den, GuidanceConfig(guidance_scale=5.0))
    images = (straight.images[:2].float() / 255.0).requires_grad_(True)
    out = bsd.sds(images, den.encode(["a cone", "a cone"]), generator=torch.Generator().manual_seed(0), step=0)
    out.loss.backward()
    assert images.grad is not None and images.grad.abs().sum() > 0
    assert torch.isfinite(images.grad).all()


def test_ddim_samples_are_decoded_to_images(straight):
    den = load_checkpoint_denoiser(straight.ckpt_path)
    samples = ddim_sample(den, ["a cube", "a sphere with horns"], guidance=2.0, steps=3)
    assert samples.shape == (2, 3, 32, 32)
    assert samples.min() >= 0 and samples.max() <= 1


def test_a_new_unet_starts_on_another_runs_autoencoder(straight, tmp_path):
    wider = small_config()
    wider.unet_block_out_channels = (16, 32, 48)
    new = main(["--out", str(tmp_path / "new"), "--from-autoencoder", str(straight.out), "--steps", "2"] + COMMON,
               config=wider)
    assert new.stage == "unet" and new.step == 2 and new.vae_step == straight.vae_step
    assert _same(new.vae, straight.vae)
    assert torch.equal(new.latents, straight.latents)
    assert new.config.scaling_factor == straight.config.scaling_factor
    assert new.unet.config.block_out_channels == (16, 32, 48)
    # the new run resumes from its own checkpoint, architecture included
    resumed = main(["--out", str(tmp_path / "new"), "--resume", "--steps", "3"])
    assert resumed.step == 3 and resumed.unet.config.block_out_channels == (16, 32, 48)


def test_unet_channels_and_heads_from_the_command_line(straight, tmp_path):
    new = main(["--out", str(tmp_path), "--from-autoencoder", str(straight.out), "--steps", "1",
                "--unet-channels", "16,32,48", "--unet-heads", "2,4,6"] + COMMON, config=small_config())
    heads = {n: m.heads for n, m in new.unet.named_modules() if n.endswith("attn1")}
    assert heads["down_blocks.0.attentions.0.transformer_blocks.0.attn1"] == 2
    assert heads["mid_block.attentions.0.transformer_blocks.0.attn1"] == 6
    assert new.config.attention_head_dim == (2, 4, 6) and new.config.unet_block_out_channels == (16, 32, 48)


def test_another_runs_autoencoder_must_match_the_data(straight, tmp_path):
    with pytest.raises(ValueError, match="another data set"):
        main(["--out", str(tmp_path), "--from-autoencoder", str(straight.out), "--steps", "1",
              *[v if v != "6" else "8" for v in COMMON]], config=small_config())


def test_exported_weights_load_as_the_checkpoints_denoiser_in_float16_storage(straight, tmp_path):
    from meshup_nb.models.tiny2 import export_weights, load_exported_denoiser

    paths = export_weights(straight.ckpt_path, tmp_path)
    assert {p.name for p in paths.values()} == {"tiny2.safetensors", "config.json", "training.json"}
    shipped = load_exported_denoiser(tmp_path)
    reference = load_checkpoint_denoiser(straight.ckpt_path)
    assert shipped.latent and shipped.step == reference.step == 3
    assert shipped.vae.config.scaling_factor == pytest.approx(reference.vae.config.scaling_factor)
    images = torch.rand(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    x0, x0_ref = shipped.prepare(images), reference.prepare(images)
    torch.testing.assert_close(x0, x0_ref, rtol=0, atol=2e-2)  # float16 storage
    emb = shipped.encode(["a cube"]).expand(2, -1, -1)
    eps = shipped.predict_noise(x0_ref, 500, emb)
    eps_ref = reference.predict_noise(x0_ref, 500, reference.encode(["a cube"]).expand(2, -1, -1))
    assert (eps - eps_ref).norm() / eps_ref.norm() < 1e-2
    half = load_exported_denoiser(tmp_path, dtype=torch.bfloat16)
    assert half.dtype == torch.bfloat16 and half.vae.dtype == torch.bfloat16
    assert torch.isfinite(half.prepare(images)).all()


def test_exported_weights_errors_name_the_file(straight, tmp_path):
    from meshup_nb.models.tiny2 import export_weights, load_exported_denoiser

    with pytest.raises(FileNotFoundError, match="tiny2 weights"):
        load_exported_denoiser(tmp_path)
    export_weights(straight.ckpt_path, tmp_path)
    weights = tmp_path / "tiny2.safetensors"
    weights.write_bytes(weights.read_bytes()[:1000])
    with pytest.raises(ValueError, match="truncated"):
        load_exported_denoiser(tmp_path)


def test_a_folder_of_exported_weights_loads_by_path_with_its_own_defaults(straight, tmp_path):
    from meshup_nb.deform_config import DeformConfig, denoiser_defaults, resolve_config
    from meshup_nb.models.tiny2 import export_weights, load_exported_denoiser
    from meshup_nb.registry import load_denoiser

    export_weights(straight.ckpt_path, tmp_path)
    by_path = load_denoiser(tmp_path, dtype=torch.bfloat16)
    direct = load_exported_denoiser(tmp_path)
    assert by_path.latent and by_path.bundled == "tiny2" and by_path.name == str(tmp_path)
    assert by_path.dtype == torch.bfloat16
    x = torch.randn(1, 4, by_path.model_resolution, by_path.model_resolution, generator=torch.Generator().manual_seed(1))
    emb = direct.encode(["a cone"])
    torch.testing.assert_close(by_path.predict_noise(x, 300, by_path.encode(["a cone"])).float(),
                               direct.predict_noise(x, 300, emb), rtol=0, atol=0.1)
    # tiny2's own measured table: not the hub models' 2400 iterations, nor tiny-v1's 450
    assert denoiser_defaults(by_path)["iterations"] == 300
    v1 = load_denoiser("tiny-v1")
    assert denoiser_defaults(v1)["iterations"] == 450
    # tiny2 deforms with its training views throughout at guidance 25; tiny-v1 keeps its switch to
    # views from above and the model's own guidance; the image-space default stays the model's
    mine, theirs = resolve_config(DeformConfig(), by_path), resolve_config(DeformConfig(), v1)
    assert mine.late_camera == mine.camera and mine.late_camera_from == 1.0
    assert mine.guidance.guidance_scale == 25.0 and by_path.default_guidance_scale == 10.0
    assert theirs.late_camera.elevation == (30.0, 60.0) and theirs.late_camera_from == pytest.approx(1 / 3)
    assert theirs.guidance.guidance_scale == v1.default_guidance_scale


def test_bench_tiny_model_measures_an_exported_latent_model(straight, tmp_path):
    from meshup_nb.bench.tiny_model import run
    from meshup_nb.models.tiny2 import export_weights

    export_weights(straight.ckpt_path, tmp_path)
    r = run(quick=True, model=str(tmp_path))
    assert r["model"] == str(tmp_path) and r["resolution"] == 32
    for key in ("classifier_acc", "sample_consistency", "sds_image_consistency"):
        assert 0 <= r[key] <= 1
    assert 0 <= r["mesh_sds_own_closest"] <= 3 and r["attention_locality"] > 0
    assert set(r["attention_locality_by_grid"]) <= {"8", "4", "2"}  # a 32 px image's 8x8 latent
