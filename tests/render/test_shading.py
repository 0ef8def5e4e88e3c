import pytest
import torch
import trimesh
from scipy.spatial import ConvexHull

from meshup_nb.render import (
    RenderConfig,
    orbit_cameras,
    project,
    render,
    ring_cameras,
    sample_cameras,
    vertex_normals,
)

D = torch.float64


def _weighted_loss(cams, F, cfg, seed=0):
    g = torch.Generator().manual_seed(seed)
    B, r = len(cams), cfg.out_res
    wi = torch.rand(B, 3, r, r, generator=g, dtype=D)
    wm = torch.rand(B, 1, r, r, generator=g, dtype=D)

    def loss(V, what="both"):
        out = render(V, F, cams, cfg)
        li = (out.images * wi).sum()
        lm = (out.mask * wm).sum()
        return {"both": li + lm, "mask": lm, "images": li}[what], out
    return loss


def _grad(loss, V, what="both"):
    Vr = V.clone().requires_grad_(True)
    loss(Vr, what)[0].backward()
    return Vr.grad


@pytest.mark.parametrize("normals", ["face", "vertex"])
def test_gradients_match_finite_differences_exactly(bumpy_sphere, normals):
    # With a step too small to move any pixel centre across an edge, the image is a smooth function
    # of the vertices: shading, perspective-correct barycentrics and the antialiased silhouette
    # blend must then agree with central differences to rounding.
    V, F = bumpy_sphere
    cams = ring_cameras(3, V, elevation=25.0, fov=40.0).to(dtype=D)
    loss = _weighted_loss(cams, F, RenderConfig(raster_res=48, out_res=24, normals=normals))
    g = _grad(loss, V)
    h = 1e-6
    gen = torch.Generator().manual_seed(1)
    for i in torch.randperm(V.shape[0], generator=gen)[:12].tolist():
        for j in range(3):
            e = torch.zeros_like(V)
            e[i, j] = h
            lp, op = loss(V + e)
            lm, om = loss(V - e)
            assert torch.equal(op.fragments.face_id, om.fragments.face_id)
            fd = (lp - lm).item() / (2 * h)
            assert abs(fd - g[i, j].item()) <= 1e-5 * max(1.0, abs(fd))


def test_silhouette_gradient_is_the_outline_area_gradient(ellipsoid):
    # For a convex mesh the mask sums to the area inside the outline (the convex hull of the
    # projected vertices); the antialias pass must give that area's derivative.
    V, F = ellipsoid
    R = 64
    cams = orbit_cameras(25.0, 17.0, 3.0, 40.0, dtype=D)
    Vr = V.clone().requires_grad_(True)
    out = render(Vr, F, cams, RenderConfig(raster_res=R, out_res=R))
    out.mask.sum().backward()
    Vh = V.clone().requires_grad_(True)
    clip = project(Vh, cams)[0]
    xy = clip[:, :2] / clip[:, 3:] * (R / 2)
    p = xy[torch.as_tensor(ConvexHull(xy.detach().numpy()).vertices)]
    area = 0.5 * (p[:, 0] * p.roll(-1, 0)[:, 1] - p.roll(-1, 0)[:, 0] * p[:, 1]).sum()
    area.backward()
    assert abs(out.mask.sum().item() - area.item()) < 0.002 * area.item()
    g, ga = Vr.grad, Vh.grad
    cos = (g * ga).sum() / (g.norm() * ga.norm())
    assert cos > 0.99
    assert 0.95 < (g.norm() / ga.norm()).item() < 1.05


def test_silhouette_gradient_matches_finite_differences():
    # steps of ~1/3 pixel move edges across pixel centres: the mask is piecewise smooth, so compare
    # the whole gradient field with central differences of the coverage
    tm = trimesh.creation.icosphere(subdivisions=1)
    V, F = torch.tensor(tm.vertices, dtype=D), torch.tensor(tm.faces)
    V = V * (1 + 0.1 * torch.rand(V.shape[0], 1, generator=torch.Generator().manual_seed(0), dtype=D))
    cams = ring_cameras(3, V, elevation=25.0, fov=40.0).to(dtype=D)
    cfg = RenderConfig(raster_res=64, out_res=32)
    loss = _weighted_loss(cams, F, cfg, seed=2)
    g = _grad(loss, V, "mask")
    h = 0.01
    fd = torch.zeros_like(V)
    for i in range(V.shape[0]):
        for j in range(3):
            e = torch.zeros_like(V)
            e[i, j] = h
            fd[i, j] = (loss(V + e, "mask")[0] - loss(V - e, "mask")[0]) / (2 * h)
    assert (fd.abs() > 0).sum() > 20  # many silhouette vertices really move the outline
    cos = (g * fd).sum() / (g.norm() * fd.norm())
    assert cos > 0.99
    assert ((g - fd).norm() / fd.norm()) < 0.1
    # without the antialias pass coverage carries no gradient at all
    off = _weighted_loss(cams, F, RenderConfig(raster_res=64, out_res=32, antialias=False), seed=2)
    assert torch.count_nonzero(_grad(off, V, "mask")) == 0


def test_single_triangle_coverage_gradient():
    V = torch.tensor([[-0.6, -0.5, 0.0], [0.7, -0.4, 0.0], [0.1, 0.6, 0.0]], dtype=D)
    F = torch.tensor([[0, 1, 2]])
    cams = orbit_cameras(0.0, 0.0, 3.0, 40.0, dtype=D)
    R = 64
    Vr = V.clone().requires_grad_(True)
    out = render(Vr, F, cams, RenderConfig(raster_res=R, out_res=R))
    out.mask.sum().backward()
    Vh = V.clone().requires_grad_(True)
    clip = project(Vh, cams)[0]
    xy = clip[:, :2] / clip[:, 3:] * (R / 2)
    area = 0.5 * ((xy[1, 0] - xy[0, 0]) * (xy[2, 1] - xy[0, 1]) - (xy[2, 0] - xy[0, 0]) * (xy[1, 1] - xy[0, 1]))
    area.backward()
    assert abs(out.mask.sum().item() - area.item()) < 1.0
    cos = (Vr.grad * Vh.grad).sum() / (Vr.grad.norm() * Vh.grad.norm())
    assert cos > 0.995


def test_colours_background_and_range(bumpy_sphere):
    V, F = bumpy_sphere
    cams = sample_cameras(4, V, generator=torch.Generator().manual_seed(0), dtype=D)
    out = render(V, F, cams, RenderConfig(raster_res=64, out_res=32))
    assert out.images.shape == (4, 3, 32, 32) and out.mask.shape == (4, 1, 32, 32)
    assert out.images.min() >= 0 and out.images.max() <= 1
    assert out.mask.min() >= 0 and out.mask.max() <= 1
    bg = out.mask[:, 0] == 0
    assert bg.any() and (out.images.permute(0, 2, 3, 1)[bg] == 1).all()  # white background
    assert torch.equal(out.images[:, 0], out.images[:, 1])  # grey
    # per-face and per-vertex colours
    red = torch.tensor([1.0, 0.0, 0.0], dtype=D)
    fc = render(V, F, cams, RenderConfig(raster_res=64, out_res=32), face_colors=red.expand(F.shape[0], 3))
    inside = out.mask[:, 0] == 1
    assert (fc.images[:, 1][inside] == 0).all() and (fc.images[:, 0][inside] > 0).all()
    vc = render(V, F, cams, RenderConfig(raster_res=64, out_res=32), colors=red.expand(V.shape[0], 3))
    assert torch.allclose(vc.images, fc.images)


def test_surface_facing_the_headlight_is_exactly_grey():
    # camera-facing square: at the image centre n.l = 1, so the colour is grey * (ambient + diffuse)
    V = torch.tensor([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=D)
    F = torch.tensor([[0, 1, 2], [0, 2, 3]])
    cams = orbit_cameras(0.0, 0.0, 3.0, 60.0, dtype=D)
    cfg = RenderConfig(raster_res=64, out_res=64, grey=0.5, ambient=0.2, diffuse=0.8)
    out = render(V, F, cams, cfg)
    c = out.images[0, :, 31:33, 31:33]
    assert torch.allclose(c, torch.full_like(c, 0.5), atol=2e-4)


def test_views_differ_and_batch_equals_per_view(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(4, V, elevation=20.0).to(dtype=D)
    cfg = RenderConfig(raster_res=64, out_res=32)
    out = render(V, F, cams, cfg)
    for a in range(4):
        for b in range(a + 1, 4):
            assert (out.images[a] - out.images[b]).abs().mean() > 1e-3
    per = torch.cat([render(V, F, cams[i], cfg).images for i in range(4)])
    assert torch.allclose(out.images, per, atol=1e-12)
    batched = render(V.expand(4, -1, -1), F, cams, cfg)
    assert torch.allclose(batched.images, out.images, atol=1e-12)


def test_vertex_normals_are_unit_and_outward(bumpy_sphere):
    V, F = bumpy_sphere
    n = vertex_normals(V, F)
    assert torch.allclose(n.norm(dim=1), torch.ones(V.shape[0], dtype=D))
    assert ((n * V).sum(1) > 0).all()


def test_render_errors_are_explicit(cube):
    V, F = cube
    cams = ring_cameras(2, V)
    with pytest.raises(ValueError, match="exceeds raster_res"):
        render(V.float(), F, cams, RenderConfig(raster_res=32, out_res=64))
    with pytest.raises(ValueError, match="normals"):
        render(V.float(), F, cams, RenderConfig(normals="smooth"))
    with pytest.raises(ValueError, match="colors must be"):
        render(V.float(), F, cams, RenderConfig(raster_res=32, out_res=32), colors=torch.ones(3, 3))
