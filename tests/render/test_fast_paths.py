"""The renderer's fast paths against the formulas they replace.

tests/data/render_reference.npz holds images, masks and vertex gradients of a weighted loss written
by the renderer before its CPU fast paths (commit b73da3b: per-pixel autograd for the headlight,
barycentrics recorded on every rasterisation, advanced indexing, avg_pool2d), for four cases: face
and vertex normals, batched vertices with one-sided lighting, and an open mesh seen from random
cameras (boundary silhouettes, back faces on screen). The cameras, vertices and faces are stored
with them, so the comparison does not depend on camera sampling.
"""
from pathlib import Path

import numpy as np
import pytest
import torch
import torch.nn.functional as Fn

from meshup_nb.render import Cameras, RenderCache, RenderConfig, rasterize, render, ring_cameras
from meshup_nb.render import raster as raster_mod
from meshup_nb.render import shading as shading_mod

D = torch.float64
REFERENCE = Path(__file__).parents[1] / "data" / "render_reference.npz"


def _case(ref, name):
    t = {k.split("/", 1)[1]: torch.from_numpy(ref[k]) for k in ref.files if k.startswith(name + "/")}
    cams = Cameras(t["cam_view"], t["cam_proj"], t["cam_eye"], t["cam_fov_deg"])
    raster_res, out_res, vertex, two_sided, seed = (int(v) for v in t["config"])
    cfg = RenderConfig(raster_res=raster_res, out_res=out_res, normals="vertex" if vertex else "face",
                       two_sided=bool(two_sided))
    return t, cams, cfg, seed


def _loss_and_grad(V, F, cams, cfg, seed):
    g = torch.Generator().manual_seed(seed)
    B, r = len(cams), cfg.out_res
    wi = torch.rand(B, 3, r, r, generator=g, dtype=D)
    wm = torch.rand(B, 1, r, r, generator=g, dtype=D)
    Vr = V.clone().requires_grad_(True)
    out = render(Vr, F, cams, cfg)
    ((out.images * wi).sum() + (out.mask * wm).sum()).backward()
    return out, Vr.grad


@pytest.mark.parametrize("name", ["face", "vertex", "batched_one_sided", "open_random"])
def test_render_matches_the_renderer_before_the_fast_paths(name):
    ref = np.load(REFERENCE)
    t, cams, cfg, seed = _case(ref, name)
    out, grad = _loss_and_grad(t["vertices"], t["faces"], cams, cfg, seed)
    # same pixels, same faces, same silhouette crossings: the images agree to rounding
    assert torch.allclose(out.images, t["images"], rtol=0, atol=1e-12)
    assert torch.allclose(out.mask, t["mask"], rtol=0, atol=1e-12)
    # the headlight's direction no longer carries a derivative; it is zero when the eye is the
    # centre of projection, and these float32 cameras cast to float64 put it ~1e-7 off
    scale = t["grad"].abs().max()
    assert scale > 1.0
    assert (grad - t["grad"]).abs().max() <= 1e-8 * scale


def test_a_render_cache_changes_nothing_and_follows_the_faces(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(3, V, elevation=20.0, fov=40.0).to(dtype=D)
    cfg = RenderConfig(raster_res=32, out_res=16)
    cache = RenderCache()

    def image_and_grad(F, cache=None):
        Vr = V.clone().requires_grad_(True)
        images = render(Vr, F, cams, cfg, cache=cache).images
        (images * torch.linspace(0, 1, images.numel(), dtype=D).reshape(images.shape)).sum().backward()
        return images.detach(), Vr.grad

    for a, b in zip(image_and_grad(F), image_and_grad(F, cache)):
        assert torch.equal(a, b)
    topology = cache.topology(F)
    image_and_grad(F.clone(), cache)  # the same faces in a new tensor: the topology is kept
    assert cache.topology(F) is topology
    reordered = F.flip(0)  # other face ids: a stale adjacency would walk the wrong faces
    for a, b in zip(image_and_grad(reordered), image_and_grad(reordered, cache)):
        assert torch.equal(a, b)
    assert torch.equal(cache.topology(reordered).faces, reordered)


def test_headlight_fast_path_equals_the_general_formula(bumpy_sphere, monkeypatch):
    V, F = bumpy_sphere
    # float64 cameras: float32 ones cast up put the eye ~1e-7 off the centre of projection, and
    # the general formula's light term is then that small, not zero
    cams = ring_cameras(3, V, elevation=20.0, fov=40.0, dtype=D)
    assert shading_mod._lights_on_pixel_rays(cams, V)
    cfg = RenderConfig(raster_res=48, out_res=24)
    w = torch.rand(3, 3, 24, 24, generator=torch.Generator().manual_seed(5), dtype=D)

    def run():
        Vr = V.clone().requires_grad_(True)
        out = render(Vr, F, cams, cfg)
        (out.images * w).sum().backward()
        return out.images.detach(), Vr.grad

    fast_img, fast_grad = run()
    monkeypatch.setattr(shading_mod, "_lights_on_pixel_rays", lambda cameras, V: False)
    slow_img, slow_grad = run()
    assert torch.allclose(fast_img, slow_img, rtol=0, atol=1e-14)
    assert torch.count_nonzero(fast_grad) > 0
    assert (fast_grad - slow_grad).abs().max() <= 1e-12 * slow_grad.abs().max()


def test_an_eye_off_the_centre_of_projection_takes_the_general_formula(bumpy_sphere):
    V, _ = bumpy_sphere
    cams = ring_cameras(2, V, elevation=20.0, fov=40.0).to(dtype=D)
    moved = Cameras(cams.view, cams.proj, cams.eye + torch.tensor([0.0, 0.05, 0.0], dtype=D), cams.fov_deg)
    assert shading_mod._lights_on_pixel_rays(cams, V)
    assert not shading_mod._lights_on_pixel_rays(moved, V)


def test_barycentrics_are_recorded_on_first_use_and_keep_their_gradient(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(2, V, elevation=20.0, fov=40.0).to(dtype=D)
    Vr = V.clone().requires_grad_(True)
    out = render(Vr, F, cams, RenderConfig(raster_res=32, out_res=16))
    fr = out.fragments
    bary, depth = fr.detached_bary_depth()
    assert not bary.requires_grad and not depth.requires_grad
    assert fr.pix_bary.requires_grad and fr.pix_depth.requires_grad
    assert torch.equal(fr.pix_bary.detach(), bary) and torch.equal(fr.pix_depth.detach(), depth)
    # the same values as a plain rasterisation, and gradients reach the vertices through them
    plain = rasterize(V, F, cams, 32)
    assert torch.equal(plain.pix_bary, bary)
    fr.pix_depth.sum().backward()
    assert torch.count_nonzero(Vr.grad) > 0
    with torch.no_grad():
        late = render(Vr, F, cams, RenderConfig(raster_res=32, out_res=16)).fragments
        assert not late.pix_bary.requires_grad


def test_rasterising_views_in_chunks_equals_one_batch(bumpy_sphere, monkeypatch):
    V, F = bumpy_sphere
    cams = ring_cameras(5, V, elevation=20.0, fov=40.0).to(dtype=D)
    whole = rasterize(V, F, cams, 40)
    monkeypatch.setattr(raster_mod, "_CHUNK_VIEW_FACES", 2 * F.shape[0])  # 2 views a chunk: 2 + 2 + 1
    chunked = rasterize(V, F, cams, 40)
    for name in ("face_id", "pix", "pix_face", "pix_bary", "pix_depth"):
        assert torch.equal(getattr(whole, name), getattr(chunked, name)), name
    for a, b in zip(whole.screen, chunked.screen):
        assert torch.equal(a, b)


def test_antialias_reading_covered_rows_equals_the_dense_gather(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(3, V, elevation=20.0, fov=40.0).to(dtype=D)
    fr = rasterize(V, F, cams, 48)
    K = fr.pix.numel()
    rgba = torch.rand(K, 4, generator=torch.Generator().manual_seed(2), dtype=D)

    def run(covered):
        rows = rgba.clone().requires_grad_(True)
        img = torch.ones(3 * 48 * 48, 4, dtype=D).index_copy(0, fr.pix, rows)
        out = shading_mod.antialias(img, fr, fr.clip, F, covered=rows if covered else None)
        (out * torch.linspace(0, 1, out.numel(), dtype=D).reshape(out.shape)).sum().backward()
        return out.detach(), rows.grad

    dense, dense_grad = run(False)
    rows, rows_grad = run(True)
    assert not torch.equal(dense, torch.ones(3 * 48 * 48, 4, dtype=D).index_copy(0, fr.pix, rgba))  # it blended
    assert torch.equal(dense, rows)
    assert torch.allclose(dense_grad, rows_grad, rtol=0, atol=1e-14)


@pytest.mark.parametrize("size, out", [(32, 16), (48, 12), (30, 20), (16, 16)])
@pytest.mark.parametrize("clamp", [False, True])
def test_downsample_is_the_clamped_area_average_with_its_gradient(size, out, clamp):
    g = torch.Generator().manual_seed(3)
    img = (torch.rand(2, size, size, 4, generator=g, dtype=D) * 1.4 - 0.2)  # some values outside [0, 1]
    img[0, 0, :3] = torch.tensor([0.0, 1.0, 0.5], dtype=D)[:, None]  # on the clamp's bounds
    weight = torch.rand(2, out, out, 4, generator=g, dtype=D)
    a, b = img.clone().requires_grad_(True), img.clone().requires_grad_(True)
    got = shading_mod._downsample(a, out, clamp=clamp)
    nchw = (b.clamp(0.0, 1.0) if clamp else b).permute(0, 3, 1, 2)
    if size % out == 0:
        want = Fn.avg_pool2d(nchw, size // out)
    else:
        want = Fn.interpolate(nchw, size=(out, out), mode="bilinear", antialias=True, align_corners=False)
    want = want.permute(0, 2, 3, 1)
    assert torch.allclose(got, want, rtol=0, atol=1e-14)
    (got * weight).sum().backward()
    (want * weight).sum().backward()
    assert torch.allclose(a.grad, b.grad, rtol=0, atol=1e-14)
    assert (a.grad == 0).any() == clamp
