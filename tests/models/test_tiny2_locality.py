"""attention_locality: the ratio itself, the recording processors, and the figure on a model."""
import pytest
import torch

from meshup_nb.models.tiny2.evaluate import _ratio, attention_locality, control_masks, record_self_attention
from tests.tiny_random import random_tiny2_denoiser, random_tiny_denoiser


def _grid_masks():
    obj = torch.zeros(1, 4, 4)
    obj[:, :, :] = 1.0
    patch = torch.zeros(1, 4, 4)
    patch[:, :2, :2] = 1.0  # 4 of 16 pixels
    return patch, obj


def test_uniform_attention_has_ratio_one_and_attention_to_the_patch_raises_it():
    patch, obj = _grid_masks()
    uniform = torch.full((1, 16, 16), 1 / 16)
    assert _ratio(uniform, patch, obj) == [pytest.approx(1.0)]
    local = uniform.clone()
    p = patch.flatten().bool()
    local[0][:, p] *= 7  # 7x the weight on each patch pixel, then renormalise
    local = local / local.sum(-1, keepdim=True)
    assert _ratio(local, patch, obj) == [pytest.approx(7.0)]
    away = uniform.clone()
    away[0][:, ~p] *= 2
    away = away / away.sum(-1, keepdim=True)
    assert _ratio(away, patch, obj) == [pytest.approx(0.5)]


def test_no_ratio_where_the_patch_or_the_rest_is_empty():
    patch, obj = _grid_masks()
    probs = torch.full((1, 16, 16), 1 / 16)
    assert _ratio(probs, torch.zeros_like(patch), obj) == [None]
    assert _ratio(probs, patch, patch) == [None]  # the whole object is the patch


def test_recording_leaves_the_unets_output_and_processors_as_they_were():
    den = random_tiny_denoiser()
    x = torch.randn(2, 3, 32, 32, generator=torch.Generator().manual_seed(0))
    emb = den.encode(["a cube", ""])
    before = den.predict_noise(x, 300, emb)
    processors = dict(den.unet.attn_processors)
    with record_self_attention(den.unet) as store:
        during = den.predict_noise(x, 300, emb)
    assert torch.equal(before, during)
    assert dict(den.unet.attn_processors) == processors
    names = [n.removesuffix(".processor") for n in processors if n.endswith("attn1.processor")]
    assert sorted(store) == sorted(names)
    for probs in store.values():
        torch.testing.assert_close(probs.sum(-1), torch.ones(probs.shape[:2]))


def test_control_patches_lie_on_the_object_and_cover_a_part_of_it():
    den = random_tiny_denoiser()
    _, obj, patches = control_masks(6, 32, den.camera_config(), seed=0)
    for patch in patches.values():
        assert (patch <= obj + 1e-5).all()
    top = patches["top"].sum() / obj.sum()
    assert 0.05 < top < 0.5  # 15% of the surface, foreshortened less from above (0-60 degrees)


def test_attention_locality_reports_every_self_attention_layer_and_the_best():
    den = random_tiny_denoiser()
    out = attention_locality(den, timesteps=(500,), n_views=2, prompts=("a cube",))
    by_layer = out["attention_locality_by_layer"]
    assert by_layer and all(v > 0 for v in by_layer.values())
    assert out["attention_locality"] == max(by_layer.values())
    assert by_layer[out["attention_locality_layer"]] == out["attention_locality"]
    assert set(out["attention_locality_by_patch"]) == {"top", "side"}
    by_grid = out["attention_locality_by_grid"]  # 32 px pixel model: 16x16 and 8x8 attention grids
    assert set(by_grid) == {"16", "8"} and max(by_grid.values()) == out["attention_locality"]
    assert all(v in by_layer.values() for v in by_grid.values())


def test_attention_maps_are_the_patch_pixels_mean_rows_at_every_layer_and_draw_as_a_figure():
    from meshup_nb.models.tiny2.card import locality_figure
    from meshup_nb.models.tiny2.evaluate import attention_maps

    den = random_tiny_denoiser()
    result = attention_maps(den, n_views=3)
    layers = [n.removesuffix(".processor") for n in den.unet.attn_processors if n.endswith("attn1.processor")]
    assert sorted(result["maps"]) == sorted(layers)
    assert result["images"].shape == (3, 3, 32, 32) and result["patch"].shape == (3, 32, 32)
    seen = 0
    for maps in result["maps"].values():
        for m in maps:
            if m is not None:  # a mean of attention rows: a distribution over the layer's pixels
                assert m.sum().item() == pytest.approx(1.0, abs=1e-4) and (m >= 0).all()
                seen += 1
    assert seen > 0
    fig = locality_figure(result, {layers[0]: 1.23})
    assert len(fig.axes) % (len(layers) + 1) == 0 and "1.23" in fig.axes[1].get_title()


def test_card_figures_are_written_for_a_latent_denoiser(tmp_path):
    from PIL import Image

    from meshup_nb.models.tiny2.card import make_figures

    paths = make_figures(random_tiny2_denoiser(), tmp_path, sample_guidance=1.5, sds_guidance=10.0, per_word=1,
                         sds_steps=2)
    assert set(paths) == {"samples", "samples_attachments", "sds", "locality"}
    for path in paths.values():
        assert Image.open(path).size[0] > 0
    assert Image.open(paths["samples"]).size[1] == 8 * 32 * 2  # a row per object word, scaled 2x
