"""Localisation against the paper, second audit: the inverse-mask condition, binary masks at every
layer, the source LoRA's passes (the step's t and noise, skipped where they cannot matter, chunked
by max_batch), the 2D-ROI ablation's grid and its capture branch."""
import dataclasses

import numpy as np
import pytest
import torch

from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.guidance import AttentionControl, BlendedScoreDistillation, GuidanceConfig
from meshup_nb.keyframes import simplex_grid
from meshup_nb.localize_passes import source_attention_rows, source_cross_attention
from meshup_nb.lora import LoRAConfig, fit_source_lora, remove_adapters
from meshup_nb.mesh import icosphere
from meshup_nb.render import ring_cameras
from meshup_nb.roi import CaptureTargets, Localizer, ROIConfig


@pytest.fixture(scope="module")
def sphere():
    return icosphere(2)


@pytest.fixture(scope="module")
def source_lora(den, sphere):
    adapter = fit_source_lora(den, sphere, progress=False,
                              config=LoRAConfig.source(iterations=2, views=2, raster_res=32, lr=1e-2))
    yield adapter
    remove_adapters(den)


def _ends(sphere):
    return np.flatnonzero(sphere.vertices[:, 1] > 0.5), np.flatnonzero(sphere.vertices[:, 1] < -0.5)


def _localizer(weights, controls=None, resolution=16, **roi):
    mesh = icosphere(1)
    faces = torch.as_tensor(mesh.faces, dtype=torch.long)
    controls = controls if controls is not None else [np.array([0, 1])] * len(weights)
    config = ROIConfig(**{"proximity": 0.0, "reduction": "mean", **roi})
    return mesh, faces, Localizer(mesh.vertices, faces, controls, weights, config, resolution=resolution)


def _unet_batches(den):
    """Batch sizes of the UNet's calls, in order, while the returned hook handle lives."""
    sizes = []
    handle = den.unet.register_forward_pre_hook(lambda module, args: sizes.append(int(args[0].shape[0])))
    return sizes, handle


# ---- 4.1: the paper's strict 1 - max(w) < 0.2 -------------------------------------------------------
@pytest.mark.parametrize("weights, extreme", [
    ((0.8, 0.2), False),  # 1 - 0.8 = 0.19999999999999996 in floats: still not below 0.2
    ((0.2, 0.8), False),
    ((0.8, 0.1, 0.1), False),
    ((0.79, 0.21), False),
    ((0.81, 0.19), True),
    ((0.8000001, 0.1999999), True),
    ((0.9, 0.1), True),
    ((1.0, 0.0), True),
])
def test_the_inverse_mask_condition_is_strict(weights, extreme):
    assert _localizer(list(weights))[2].uses_inverse_mask is extreme


def test_the_inverse_mask_condition_over_the_papers_weight_grid():
    grid = simplex_grid(2, 5)
    extreme = [_localizer(list(w))[2].uses_inverse_mask for w in grid]
    # only the ends (1, 0) and (0, 1) are extreme; (0.8, 0.2) and (0.2, 0.8) are not (the paper's Table 2)
    assert extreme == [bool(max(w) == 1.0) for w in grid] and sum(extreme) == 2


# ---- 4.7: roi.mask_edges="binary" at every attention layer -------------------------------------------
def _control_masks(den, sphere, mask_edges, monkeypatch):
    """{layer grid: [the masks the attention layers got]} over a 2-step masked run."""
    top, bottom = _ends(sphere)
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: top, 1: bottom}, denoiser=den,
                 config=DeformConfig(iterations=2, views=2, raster_res=64,
                                     roi=ROIConfig(warmup=0.0, mask_edges=mask_edges)))
    seen = {}
    layer_mask = AttentionControl._layer_mask

    def spy(self, j, hw):
        m = layer_mask(self, j, hw)
        seen.setdefault(tuple(hw), []).append(m)
        return m

    monkeypatch.setattr(AttentionControl, "_layer_mask", spy)
    d.run(progress=False)
    monkeypatch.undo()
    return seen


def test_binary_mask_edges_stay_binary_at_every_attention_layer(den, sphere, monkeypatch):
    binary = _control_masks(den, sphere, "binary", monkeypatch)
    res = den.model_resolution
    coarser = [hw for hw in binary if hw[0] < res]
    assert coarser, "no coarser attention layer was masked: the test would not see the pooling"
    for hw, masks in binary.items():
        for m in masks:
            assert set(m.unique().tolist()) <= {0.0, 1.0}, hw
    # the same run with soft edges gives in-between values at the coarser layers (what binary removes)
    soft = _control_masks(den, sphere, "soft", monkeypatch)
    assert any(not set(m.unique().tolist()) <= {0.0, 1.0} for hw in coarser for m in soft[hw])


def test_binary_masks_are_the_area_average_thresholded_and_keep_the_inverse_mask_floor():
    g = torch.Generator().manual_seed(0)
    region = (torch.rand(2, 16, 16, generator=g) > 0.6).float()
    floor = 0.8 * torch.rand(2, 16, 16, generator=g)  # the inverse-mask term with a source map
    composite = region + floor * (1 - region)
    control = AttentionControl(n_images=2, masks={0: region, 1: composite}, binary_masks=True)
    soft = AttentionControl(n_images=2, masks={0: region}, binary_masks=False)
    for hw in ((8, 8), (4, 4), (3, 3)):
        pooled = torch.nn.functional.adaptive_avg_pool2d(region[:, None], hw).flatten(1)
        inside = pooled >= 0.5
        assert torch.equal(control._layer_mask(0, hw), inside.float())
        torch.testing.assert_close(soft._layer_mask(0, hw), pooled)
        m = control._layer_mask(1, hw)
        assert torch.equal(m[inside], torch.ones(int(inside.sum())))
        # outside the region: the mean floor of the region's outside pixels under the layer pixel
        num = torch.nn.functional.adaptive_avg_pool2d((floor * (1 - region))[:, None], hw).flatten(1)
        den_ = torch.nn.functional.adaptive_avg_pool2d((1 - region)[:, None], hw).flatten(1)
        torch.testing.assert_close(m[~inside], (num / den_)[~inside])
        assert float(m[~inside].max()) <= 0.8
    # at the mask's own grid it is the mask itself
    assert torch.equal(control._layer_mask(1, (16, 16)), composite.flatten(1))


# ---- 4.8: the source LoRA's map: the step's t and noise, and only where it can matter ----------------
def test_source_lora_passes_share_the_guidance_steps_t_and_noise(den, sphere, source_lora, monkeypatch):
    top, bottom = _ends(sphere)
    d = Deformer(sphere, ["a cube", "a cone"], [0.9, 0.1], control={0: top, 1: bottom}, denoiser=den,
                 config=DeformConfig(iterations=3, views=2, raster_res=64, roi=ROIConfig(warmup=0.0)),
                 source_lora=source_lora)
    seen = []
    add_noise = den.add_noise

    def spy(x0, noise, t):
        seen.append((x0.clone(), noise.clone(), t))
        return add_noise(x0, noise, t)

    monkeypatch.setattr(den, "add_noise", spy)
    for expected in (2, 3):  # step 0: guidance + source rows; step 1 (a V_R): + the source map
        seen.clear()
        d.step()
        assert len(seen) == expected
        x0, noise, t = seen[0]
        for other_x0, other_noise, other_t in seen[1:]:
            assert torch.equal(other_noise, noise) and other_t == t
            torch.testing.assert_close(other_x0, x0, rtol=0, atol=0)  # the same renders, prepared alike


@pytest.mark.parametrize("case", ["both localised", "low weight not localised", "low weight zero"])
def test_the_source_map_pass_runs_only_where_it_can_matter(den, sphere, source_lora, case):
    top, bottom = _ends(sphere)
    weights, control = {"both localised": ([0.9, 0.1], {0: top, 1: bottom}),
                        "low weight not localised": ([0.9, 0.1], {0: top}),
                        "low weight zero": ([1.0, 0.0], {0: top, 1: bottom})}[case]
    d = Deformer(sphere, ["a cube", "a cone"], weights, control=control, denoiser=den,
                 config=DeformConfig(iterations=3, views=2, raster_res=64, roi=ROIConfig(warmup=0.0)),
                 source_lora=source_lora)
    assert d.uses_inverse_mask
    sizes, handle = _unet_batches(den)
    try:
        calls = []
        for _ in range(2):
            sizes.clear()
            d.step()
            calls.append(len(sizes))
    finally:
        handle.remove()
    # every step: the guidance call and the source LoRA's rows; the map pass only from step 1 (V_R)
    # and only for a localised target of weight in (0, max)
    assert calls == ([2, 3] if case == "both localised" else [2, 2])


def test_needs_source_maps_follows_the_masks_the_step_will_have():
    mesh, faces, loc = _localizer([0.9, 0.1], warmup=0.5)
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(2, V)
    assert not loc.needs_source_maps(9, 10)  # no V_R for the low-weight target yet
    loc.roi.add(0, torch.rand(2, 8, 8), V, faces, cams)
    assert not loc.needs_source_maps(9, 10)  # the dominant target's V_R alone: its mask has no term
    loc.roi.add(1, torch.rand(2, 8, 8), V, faces, cams)
    assert loc.needs_source_maps(9, 10) and not loc.needs_source_maps(4, 10)  # warm-up: no masks
    assert not _localizer([0.6, 0.4])[2].needs_source_maps(9, 10)  # not extreme: no term at all
    _, _, two_d = _localizer([0.9, 0.1], mask_source="2d", warmup=0.0)
    capture = CaptureTargets(torch.zeros(2, 4, dtype=torch.long), {0: slice(0, 2), 1: slice(2, 4)})
    assert two_d.needs_source_maps(0, 10, capture) and not two_d.needs_source_maps(0, 10, None)


# ---- 4.9: the 2D-ROI ablation forms R_m at the finest captured grid -----------------------------------
def test_two_d_roi_masks_are_formed_at_the_finest_captured_grid():
    _, _, loc = _localizer([0.5, 0.5], resolution=64, mask_source="2d", warmup=0.0)
    capture = CaptureTargets(torch.tensor([[5, 6, 7, 8]]), {0: slice(0, 2), 1: slice(2, 4)})
    rows = torch.full((1, 4, 64, 64), 1e-4)
    rows[:, :, 10, 21] = 1.0  # one cell of a 64x64 layer
    mask = loc.view_roi_masks(0, {"fine": rows, "coarse": torch.full((1, 4, 8, 8), 1 / 64)}, capture)
    assert mask.shape == (1, 64, 64)
    # formed at 32 px the peak would cover a 2x2 block of the 64 px grid
    assert mask.nonzero().tolist() == [[0, 10, 21]]


# ---- 4.10: the source LoRA's passes honour guidance.max_batch ------------------------------------------
def test_source_passes_in_chunks_equal_one_call(den, source_lora):
    g = torch.Generator().manual_seed(3)
    images = torch.rand(5, 3, 32, 32, generator=g)
    t = torch.tensor([100, 300, 500, 700, 900])
    noise = torch.randn(5, 3, 32, 32, generator=g)
    pixels = torch.randint(-1, 32 * 32, (5, 3), generator=g)
    results = {}
    for max_batch in (None, 2):
        sizes, handle = _unet_batches(den)
        try:
            rows = source_attention_rows(den, source_lora, images, t, pixels, noise=noise, max_batch=max_batch)
            maps = source_cross_attention(den, source_lora, images, t, noise=noise, max_batch=max_batch)
        finally:
            handle.remove()
        results[max_batch] = rows, maps
        assert max(sizes) == (5 if max_batch is None else 2) and sum(sizes) == 10
    (rows, maps), (chunked_rows, chunked_maps) = results[None], results[2]
    assert rows.keys() == chunked_rows.keys() and rows
    # float32 UNet passes at other batch sizes may take other kernels: last-bit differences only
    for name in rows:
        torch.testing.assert_close(chunked_rows[name], rows[name], rtol=1e-5, atol=1e-7)
    torch.testing.assert_close(chunked_maps, maps, rtol=1e-5, atol=1e-6)


def test_a_run_with_a_source_lora_keeps_every_unet_call_within_max_batch(den, sphere, source_lora):
    top, bottom = _ends(sphere)
    config = DeformConfig(iterations=2, views=3, raster_res=64, roi=ROIConfig(warmup=0.0),
                          guidance=GuidanceConfig(max_batch=2))
    d = Deformer(sphere, ["a cube", "a cone"], [0.9, 0.1], control={0: top, 1: bottom}, denoiser=den,
                 config=config, source_lora=source_lora)
    sizes, handle = _unet_batches(den)
    try:
        d.run(progress=False)
    finally:
        handle.remove()
    # guidance (4 branches x 3 views), source rows (3), source map at step 1 (3), in calls of 2 or fewer
    assert max(sizes) == 2 and sum(sizes) == 12 + 3 + 12 + 3 + 3


# ---- 4.11: capture_branch with the 2D-ROI ablation reads the branch it names ----------------------------
@pytest.mark.parametrize("branch", [1, 0, "blend"])
def test_two_d_pre_pass_captures_the_configured_branch(den, sphere, monkeypatch, branch):
    top, bottom = _ends(sphere)
    config = DeformConfig(iterations=1, views=2, raster_res=64, roi=ROIConfig(warmup=0.0, mask_source="2d"))
    config = dataclasses.replace(config, guidance=dataclasses.replace(config.guidance, capture_branch=branch))
    d = Deformer(sphere, ["a cube", "a cone"], [0.6, 0.4], control={0: top, 1: bottom}, denoiser=den, config=config)
    seen = []
    predict = BlendedScoreDistillation.predict

    def spy(self, x_t, t, embeddings, weights, **kw):
        out = predict(self, x_t, t, embeddings, weights, **kw)
        seen.append((x_t, t, embeddings, weights, kw, out))
        return out

    monkeypatch.setattr(BlendedScoreDistillation, "predict", spy)
    d.step()
    monkeypatch.undo()
    (x_t, t, embeddings, weights, kw, out), = seen  # the pre-pass, once
    assert torch.equal(embeddings[0], den.encode(["a cube"])) and torch.equal(embeddings[1], den.encode(["a cone"]))
    assert weights == ([0.6, 0.4] if branch == "blend" else [0.0, 0.0])
    null = BlendedScoreDistillation(den, GuidanceConfig(capture_branch="plain")).predict(
        x_t, t, embeddings, [0.0, 0.0], capture_pixels=kw["capture_pixels"])
    assert not all(torch.allclose(out.attention_rows[k], null.attention_rows[k]) for k in null.attention_rows)
