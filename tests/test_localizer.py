"""Localisation (roi.Localizer) inside short seeded runs: the refactor into its own object must
reproduce the runs recorded before it (tests/data/localized_reference.npz, written by the Deformer
of commit 80c326b with 1 thread; other thread counts change the float sums in the last bits)."""
from pathlib import Path

import numpy as np
import pytest
import torch
from tiny_random import random_tiny_denoiser

from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.render import ring_cameras
from meshup_nb.roi import ROIConfig

REFERENCE = Path(__file__).parent / "data" / "localized_reference.npz"


@pytest.fixture(scope="module")
def random_denoiser():
    return random_tiny_denoiser(0)


@pytest.fixture(scope="module")
def sphere():
    return icosphere(2)


def _assert_close(actual, expected):
    np.testing.assert_allclose(actual, expected, rtol=1e-5, atol=1e-5)


def _threshold_margin(margins):
    """A callback appending, after each step, how far the V_R that the next masks (and the final
    masked solve) threshold sits from the threshold: its seen vertices and its faces' means."""
    def record(d, _record):
        for ci in range(d.roi.n_concepts):
            if int(d.roi.updates[ci]):
                v, th = d.roi.normalized(ci), d.roi.config.threshold
                margins.append(min(float((v[d.roi.counts[ci] > 0] - th).abs().min()),
                                   float((v[d.faces].mean(1) - th).abs().min())))
    return record


def test_localised_runs_reproduce_the_recorded_reference(sphere, random_denoiser):
    ref = np.load(REFERENCE)
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    # the masks threshold V_R: a last-bit difference may not flip one, so every vertex and face mean
    # of these runs sits far from the threshold, against the 1e-5 the float sums are compared to
    # (measured: >= 0.029)
    margins = []
    # two localised targets, one weight extreme: attention masks after the warm-up, inverse-mask term
    d = Deformer(sphere, ["a cube", "a cone"], [0.9, 0.1], control={0: top, 1: bottom}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=4, views=2, raster_res=64))
    d.run(progress=False, callbacks=[_threshold_margin(margins)])
    np.testing.assert_array_equal([h["masked"] for h in d.history], ref["multi_masked"])
    np.testing.assert_array_equal(d.roi.counts.numpy(), ref["multi_counts"])
    np.testing.assert_array_equal(d.roi.updates.numpy(), ref["multi_updates"])
    _assert_close(d.roi.sums.numpy(), ref["multi_sums"])
    _assert_close(d.vertices, ref["multi_vertices"])
    _assert_close(d.result_vertices(source_units=False), ref["multi_result"])
    # one localised target: the final masked solve (and the bundled model's proximity prior, measured
    # along edges as when the reference was recorded)
    d = Deformer(sphere, ["a cube"], [1.0], control={0: top}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=3, views=2, raster_res=64,
                                     roi=ROIConfig(proximity_geodesic="edges")))
    d.run(progress=False, callbacks=[_threshold_margin(margins)])
    assert len(margins) == 11 and min(margins) > 1e-2
    for key in ("counts", "updates"):  # visibility counts and update counts: integers, exact
        np.testing.assert_array_equal(getattr(d.roi, key).numpy(), ref[f"single_{key}"])
    # the float64 geodesic prior (exp of distances): the CPU's vector math moves its last bit (1.1e-16
    # measured on an AVX2-only CPU against the recording one), so 1e-12 relative
    np.testing.assert_allclose(d.roi.priors.numpy(), ref["single_priors"], rtol=1e-12, atol=0)
    _assert_close(d.roi.sums.numpy(), ref["single_sums"])
    _assert_close(d.vertices, ref["single_vertices"])
    _assert_close(d.result_vertices(source_units=False), ref["single_result"])


def test_a_step_plans_localisation_in_one_call_that_asks_the_warm_up_once(sphere, random_denoiser, monkeypatch):
    from meshup_nb.roi import Localizer

    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    asked, plans = [], []
    masks_active, before = Localizer.masks_active, Localizer.before_guidance
    monkeypatch.setattr(Localizer, "masks_active", lambda self, *a: asked.append(a) or masks_active(self, *a))
    monkeypatch.setattr(Localizer, "before_guidance", lambda self, *a, **k: plans.append(before(self, *a, **k)) or plans[-1])
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: top}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=2, views=2, raster_res=64, roi=ROIConfig(warmup=0.5)))
    d.run(progress=False)
    assert asked == [(0, 2), (1, 2)]
    assert plans[0].masks is None and plans[1].masks[1] is None and plans[1].masks[0].shape == (2, 32, 32)
    assert all(p.capture_pixels is p.capture.pixels for p in plans)  # no source LoRA: the guidance call captures
    assert [h["masked"] for h in d.history] == [False, True] and d.localizer.mapped == [0]
    bare = _localizer([top], [1.0])[2]  # built without the run's passes
    V = torch.as_tensor(sphere.vertices, dtype=torch.float32)
    with pytest.raises(ValueError, match="passes= and iterations="):
        bare.before_guidance(V, ring_cameras(2, V), None, torch.zeros(2, 3, 32, 32), None, 0)


def _localizer(controls, weights, **roi):
    from meshup_nb.roi import Localizer, ROIConfig

    mesh = icosphere(2)
    faces = torch.as_tensor(mesh.faces, dtype=torch.long)
    config = ROIConfig(**{"proximity": 0.0, "reduction": "mean", **roi})
    return mesh, faces, Localizer(mesh.vertices, faces, controls, weights, config, resolution=16)


def test_capture_targets_slice_the_pixel_map_per_concept():
    from meshup_nb.render import vertex_pixel_map

    mesh, faces, loc = _localizer([np.array([3, 5]), None, np.array([7, 8, 9])], [0.4, 0.3, 0.3])
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(3, V)
    capture = loc.capture_targets(V, cams)
    assert capture.slices == {0: slice(0, 2), 2: slice(2, 5)}
    P = vertex_pixel_map(V, faces, cams, 16)
    assert torch.equal(capture.pixels, P[:, [3, 5, 7, 8, 9]])
    assert _localizer([None, None], [0.5, 0.5])[2].capture_targets(V, cams) is None


def test_accumulate_skips_hidden_control_vertices_and_keeps_each_view_total():
    from meshup_nb.roi import ROIAccumulator, ROIConfig, roi_from_attention_rows

    mesh, faces, loc = _localizer([np.array([0, 1, 2, 3])], [1.0])
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(4, V)
    capture = loc.capture_targets(V, cams)
    capture.pixels[1] = -1  # view 1 sees no control vertex: it must not count
    capture.pixels[2, :1] = -1  # view 2 now sees one of its two
    rows = {"layer": torch.rand(4, 4, 8, 8, generator=torch.Generator().manual_seed(0)).flatten(2).softmax(-1).view(4, 4, 8, 8)}
    loc.accumulate(rows, capture, V, cams)
    # by hand: visible rows only, each view's weights summing to the number of rows
    expected = ROIAccumulator(len(V), 1, ROIConfig(proximity=0.0, reduction="mean"))
    visible = capture.pixels >= 0
    w = visible.float() / visible.float().sum(1, keepdim=True).clamp(min=1) * 4
    views = [b for b in range(4) if bool(visible[b].any())]
    assert 1 not in views and 2 in views
    maps = roi_from_attention_rows({"layer": (rows["layer"].flatten(2) * w[:, :, None])[views]}, 32)
    expected.add(0, maps, V, faces, cams[torch.tensor(views)])
    assert torch.equal(loc.roi.sums, expected.sums) and torch.equal(loc.roi.counts, expected.counts)
    assert int(loc.roi.updates[0]) == 1


def test_masks_follow_the_warm_up_and_the_inverse_mask_term():
    mesh, faces, loc = _localizer([np.array([0, 1]), np.array([40, 41]), None], [0.9, 0.05, 0.05], warmup=0.5)
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(2, V)
    assert loc.uses_attention_masks and loc.uses_inverse_mask and not loc.uses_final_masked_solve
    assert loc.attention_masks(4, 10, V, cams) is None  # the warm-up: V_R accumulates, nothing is masked
    assert loc.attention_masks(5, 10, V, cams) == [None, None, None]  # V_R still empty
    loc.roi.add(0, torch.rand(2, 8, 8), V, faces, cams)
    loc.roi.add(1, torch.rand(2, 8, 8), V, faces, cams)
    masks = loc.attention_masks(5, 10, V, cams)
    plain = [loc.roi.view_masks(c, V, faces, cams, 16) for c in (0, 1)]
    assert torch.equal(masks[0], plain[0])  # the dominant target keeps its plain mask
    assert torch.allclose(masks[1], plain[1] + 0.8 * (1 - plain[1])) and masks[2] is None
    assert loc.final_face_mask() is None  # several targets: no final masked solve ("auto")


def test_final_face_mask_is_the_union_of_the_concepts_masks():
    mesh, faces, loc = _localizer([np.array([0, 1])], [1.0])
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(3, V)
    assert loc.uses_final_masked_solve and loc.final_face_mask() is None  # nothing accumulated yet
    loc.roi.add(0, torch.rand(3, 8, 8, generator=torch.Generator().manual_seed(1)), V, faces, cams)
    assert torch.equal(loc.final_face_mask(), loc.roi.face_mask(0, faces))
    _, _, never = _localizer([np.array([0, 1])], [1.0], final_masked_solve="never")
    assert not never.uses_final_masked_solve


def test_an_unresolved_proximity_is_refused():
    from meshup_nb.roi import Localizer, ROIConfig

    mesh = icosphere(1)
    with pytest.raises(ValueError, match="proximity is None"):
        Localizer(mesh.vertices, torch.as_tensor(mesh.faces), [None], [1.0], ROIConfig(), resolution=16)


def test_a_localised_step_rasterises_once(sphere, random_denoiser, monkeypatch):
    """P and every concept's mask reuse the step's render: no second rasterisation."""
    import meshup_nb.render.pixelmap as pixelmap
    from meshup_nb.render import rasterize, rasterize_vertex_field

    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: top, 1: bottom}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=4, views=2, raster_res=128, roi=ROIConfig(warmup=0.0)))
    d.step()  # fills V_R, so the next step masks both concepts

    def no_second_raster(*args, **kwargs):
        raise AssertionError("rasterised again although the step's fragments were given")

    monkeypatch.setattr(pixelmap, "rasterize", no_second_raster)
    assert d.step()["masked"]
    monkeypatch.undo()
    # the reused 128 px fragments give the masks a 4x supersampling at 32 px, exactly as rasterising would
    V = torch.as_tensor(d.vertices)
    cams = ring_cameras(2, V)
    field = d.roi.vertex_mask(0).float()
    reused = rasterize_vertex_field(field, V, d.faces, cams, 32, fragments=rasterize(V, d.faces, cams, 128))
    assert torch.equal(reused, rasterize_vertex_field(field, V, d.faces, cams, 32, supersample=4))
    coarse = rasterize(V, d.faces, cams, 48)  # not a multiple of 32: rasterised anew at the default supersampling
    assert torch.equal(rasterize_vertex_field(field, V, d.faces, cams, 32, fragments=coarse),
                       rasterize_vertex_field(field, V, d.faces, cams, 32))


def test_fragments_select_equals_rasterising_those_views():
    from meshup_nb.render import rasterize

    mesh = icosphere(2)
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    F = torch.as_tensor(mesh.faces)
    cams = ring_cameras(4, V)
    views = torch.tensor([3, 1])
    sub, fresh = rasterize(V, F, cams, 32).select(views), rasterize(V, F, cams[views], 32)
    for name in ("face_id", "pix", "pix_face", "pix_bary", "pix_depth", "clip"):
        assert torch.equal(getattr(sub, name), getattr(fresh, name)), name


def test_final_masked_solve_always_with_a_concept_never_seen_skips_it_with_a_warning(sphere, random_denoiser,
                                                                                    tmp_path):
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: top, 1: bottom}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=2, views=2, raster_res=64, roi=ROIConfig(final_masked_solve="always")))
    d.run(progress=False)
    assert int(d.roi.updates[0]) > 0
    d.roi.updates[1] = 0  # concept 1's control vertices never seen: it has no V_R
    d.roi.sums[1] = 0
    d.roi.counts[1] = 0
    with pytest.warns(RuntimeWarning, match=r"concepts \[1\] have no ROI yet"):
        keep = d.localizer.final_face_mask()
    assert torch.equal(keep, d.roi.face_mask(0, d.faces))
    with pytest.warns(RuntimeWarning, match="no ROI yet"):
        paths = d.export(tmp_path)  # used to raise: "the ROI map of concept 1 has no updates yet"
    assert paths["mesh"].is_file()


def test_two_d_mask_source_masks_each_view_with_its_own_roi():
    from meshup_nb.roi import CaptureTargets

    mesh, faces, loc = _localizer([np.array([0, 1]), np.array([40, 41])], [0.5, 0.5], warmup=0.0, mask_source="2d")
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(2, V)
    capture = CaptureTargets(torch.tensor([[5, 6, 7, 8], [-1, -1, 7, 8]]), {0: slice(0, 2), 1: slice(2, 4)})
    rows = torch.full((2, 4, 8, 8), 1e-3)
    rows[:, :, 2, 3] = 1.0  # every row peaks at one cell of the 8x8 layer
    assert loc.masks_need_rows
    with pytest.raises(ValueError, match="pass rows= and capture="):
        loc.attention_masks(0, 10, V, cams)
    masks = loc.attention_masks(0, 10, V, cams, rows={"layer": rows}, capture=capture)
    assert int(loc.roi.updates.sum()) == 0  # no V_R needed: the masks are the step's own R_m
    for mask in (masks[1][0], masks[1][1], masks[0][0]):
        on = mask.nonzero()
        # thresholded at 0.8 of the view's range: only the peak cell's area (rows 4-5, cols 6-7 at 16 px)
        assert len(on) > 0 and set(mask.unique().tolist()) == {0.0, 1.0}
        assert bool(((on[:, 0] >= 4) & (on[:, 0] < 6) & (on[:, 1] >= 6) & (on[:, 1] < 8)).all())
    assert torch.equal(masks[0][1], torch.zeros(16, 16))  # view 1 sees no control vertex of concept 0


def test_two_d_mask_source_masks_a_run_from_its_first_step(sphere, random_denoiser, monkeypatch):
    from meshup_nb.guidance import BlendedScoreDistillation

    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    seen = {}
    for source in ("3d", "2d"):
        d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: top, 1: bottom}, denoiser=random_denoiser,
                     config=DeformConfig(iterations=2, views=2, raster_res=64,
                                         roi=ROIConfig(warmup=0.0, mask_source=source)))
        calls = []
        call = BlendedScoreDistillation.__call__

        def spy(self, images, targets, weights, *, masks=None, **kw):
            calls.append((masks, kw["capture_pixels"]))  # noqa: B023 (called within this iteration)
            return call(self, images, targets, weights, masks=masks, **kw)  # noqa: B023

        monkeypatch.setattr(BlendedScoreDistillation, "__call__", spy)
        d.run(progress=False)
        monkeypatch.undo()
        seen[source] = calls
        assert int(d.roi.updates[0]) == 2  # V_R still accumulates (roi_map, metrics)
    assert seen["3d"][0][0] == [None, None]  # 3D: V_R is empty at step 0
    masks, capture = seen["2d"][0]
    assert capture is None  # rows came from the capture pass before the masked call
    assert all(m is not None and set(m.unique().tolist()) <= {0.0, 1.0} for m in masks)


def test_inverse_mask_term_with_a_source_lora_adds_its_cross_attention_outside_the_mask(sphere, random_denoiser,
                                                                                       monkeypatch):
    import meshup_nb.localize_passes as passes_module
    from meshup_nb.guidance import BlendedScoreDistillation
    from meshup_nb.lora import LoRAConfig, fit_source_lora, remove_adapters
    from meshup_nb.roi import ROIAccumulator

    src = fit_source_lora(random_denoiser, sphere, progress=False,
                          config=LoRAConfig.source(iterations=2, views=2, raster_res=32, lr=1e-2))
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    d = Deformer(sphere, ["a cube", "a cone"], [0.9, 0.1], control={0: top, 1: bottom}, denoiser=random_denoiser,
                 config=DeformConfig(iterations=4, views=3, raster_res=64, roi=ROIConfig(warmup=0.0)), source_lora=src)
    seen = {"masks": [], "plain": [], "source": []}
    call, view_masks = BlendedScoreDistillation.__call__, ROIAccumulator.view_masks
    cross = passes_module.source_cross_attention

    def spy_call(self, images, targets, weights, *, masks=None, **kw):
        seen["masks"].append((masks, list(seen["plain"][-2:]), seen["source"][-1] if seen["source"] else None))
        return call(self, images, targets, weights, masks=masks, **kw)

    monkeypatch.setattr(BlendedScoreDistillation, "__call__", spy_call)
    monkeypatch.setattr(ROIAccumulator, "view_masks", lambda *a, **k: seen["plain"].append(view_masks(*a, **k))
                        or seen["plain"][-1])
    monkeypatch.setattr(passes_module, "source_cross_attention", lambda *a, **k: seen["source"].append(cross(*a, **k))
                        or seen["source"][-1])
    try:
        d.run(progress=False)
    finally:
        monkeypatch.undo()
        remove_adapters(random_denoiser)
    assert seen["masks"][0][0] == [None, None]  # step 0: V_R still empty
    masks, (R0, R1), A = next(m for m in seen["masks"] if m[0] is not None and None not in m[0])
    assert A.shape == R1.shape and float(A.min()) >= 0 and torch.allclose(A.flatten(1).max(1).values, torch.ones(3))
    assert torch.equal(masks[0], R0)  # the dominant target keeps its plain mask
    torch.testing.assert_close(masks[1], R1 + 0.8 * (1 - R1) * A)  # paper: + w_lora (~R'_m) x source cross-attn
    outside = R1 == 0
    # the low-weight target (0.1) stays inside its mask: outside it, far less than the fallback's 0.8
    assert float(masks[1][outside].mean()) < 0.8 * float(A[outside].mean()) + 1e-6 < 0.8


def test_painted_weights_get_the_inverse_mask_term_at_their_extreme_pixels_only():
    from meshup_nb.extreme_weights import any_partial_low_pixels, low_extreme_pixels

    # the left half of every view is extreme (0.9 / 0.1), the right half even (0.5 / 0.5)
    cube = torch.full((2, 16, 16), 0.5)
    cube[..., :8] = 0.9
    pixel_weights = [cube, 1.0 - cube]
    low = low_extreme_pixels(pixel_weights, 1)
    assert low[..., :8].all() and not low[..., 8:].any() and not low_extreme_pixels(pixel_weights, 0).any()
    assert torch.equal(low_extreme_pixels(pixel_weights, 1, (8, 8)), low[:, ::2, ::2])  # to a mask's grid
    assert any_partial_low_pixels(pixel_weights, [1]) and not any_partial_low_pixels(pixel_weights, [0])
    assert not any_partial_low_pixels([cube.clamp(max=0.5), 1.0 - cube.clamp(max=0.5)], [0, 1])  # nowhere extreme

    mesh, faces, loc = _localizer([np.array([0, 1]), np.array([40, 41])], [0.7, 0.3])  # the means: not extreme
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    cams = ring_cameras(2, V)
    loc.roi.add(1, torch.rand(2, 8, 8, generator=torch.Generator().manual_seed(2)), V, faces, cams)
    plain = loc.roi.view_masks(1, V, faces, cams, 16)
    assert not loc.uses_inverse_mask and torch.equal(loc.attention_masks(5, 10, V, cams)[1], plain)
    loc.pixel_weights = pixel_weights  # as before_guidance sets them for a painted step
    assert loc.uses_inverse_mask
    mask = loc.attention_masks(5, 10, V, cams)[1]
    assert torch.allclose(mask[..., :8], (plain + 0.8 * (1 - plain))[..., :8])  # the term where extreme
    assert torch.equal(mask[..., 8:], plain[..., 8:])  # the even half keeps its plain mask
