import numpy as np
import pytest
import torch
import torch.nn.functional as Fn

from meshup_nb.render import (
    orbit_cameras,
    project,
    rasterize,
    rasterize_vertex_field,
    ring_cameras,
    splat_to_vertices,
    vertex_normals,
    vertex_pixel_map,
)
from meshup_nb.render.raster import screen_coords

D = torch.float64


def _grid(n, z, half):
    t = torch.linspace(-half, half, n, dtype=D)
    y, x = torch.meshgrid(t, t, indexing="ij")
    V = torch.stack([x.ravel(), y.ravel(), torch.full((n * n,), z, dtype=D)], 1)
    i = torch.arange(n - 1)
    a = (i[:, None] * n + i[None, :]).ravel()
    F = torch.cat([torch.stack([a, a + 1, a + n + 1], 1), torch.stack([a, a + n + 1, a + n], 1)])
    return V, F


@pytest.mark.parametrize("res", [8, 16, 32, 128])
def test_vertex_behind_a_surface_is_not_in_P(res):
    # a fine back plane at z = -0.5 and a small square in front of it at z = 0.5, camera on +z
    back, Fb = _grid(21, -0.5, 1.0)
    front, Ff = _grid(3, 0.5, 0.3)
    V = torch.cat([back, front])
    F = torch.cat([Fb, Ff + back.shape[0]])
    cams = orbit_cameras(0.0, 0.0, 4.0, 45.0, dtype=D)
    P = vertex_pixel_map(V, F, cams, res)[0]
    # which back vertices does the front square hide? compare projected positions
    clip = project(V, cams)[0]
    ndc = clip[:, :2] / clip[:, 3:]
    lo, hi = ndc[back.shape[0]:].min(0).values, ndc[back.shape[0]:].max(0).values
    nb = back.shape[0]
    hidden = ((ndc[:nb] > lo + 1e-3) & (ndc[:nb] < hi - 1e-3)).all(1)
    clear = ~((ndc[:nb] > lo - 1e-3) & (ndc[:nb] < hi + 1e-3)).all(1)
    assert hidden.sum() >= 9 and clear.sum() > 300
    assert (P[:nb][hidden] == -1).all()
    assert (P[:nb][clear] >= 0).all()
    assert (P[nb:] >= 0).all()  # the occluder's own vertices are visible


def test_P_is_the_projected_pixel_at_any_resolution(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(4, V, elevation=30.0).to(dtype=D)
    fine = rasterize(V, F, cams, 128)
    vis = None
    for res in (8, 16, 32, 128):
        P = vertex_pixel_map(V, F, cams, res, fragments=fine)
        x, y, _, _ = screen_coords(project(V, cams), res, res)
        expect = torch.floor(y).long() * res + torch.floor(x).long()
        assert torch.equal(P[P >= 0], expect[P >= 0])
        if vis is None:
            vis = P >= 0
        assert torch.equal(P >= 0, vis)  # visibility does not depend on the grid
    assert torch.equal(vertex_pixel_map(V, F, cams, 16) >= 0, vis)  # own rasterisation agrees


def test_sphere_visibility_follows_the_horizon():
    import trimesh

    tm = trimesh.creation.icosphere(subdivisions=3)
    V, F = torch.tensor(tm.vertices, dtype=D), torch.tensor(tm.faces)
    cams = ring_cameras(5, V, elevation=35.0).to(dtype=D)
    P = vertex_pixel_map(V, F, cams, 16)
    to_cam = cams.eye[:, None, :] - V[None]
    cos = (to_cam * V[None]).sum(-1) / to_cam.norm(dim=-1)  # > 0: in front of the tangent plane
    assert (P[cos > 0.2] >= 0).all()
    assert (P[cos < -0.2] == -1).all()


def test_splat_counts_and_linearity(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(3, V).to(dtype=D)
    P = vertex_pixel_map(V, F, cams, 16)
    ones = torch.ones(3, 16, 16, dtype=D)
    sums, counts = splat_to_vertices(ones, V, F, cams)
    assert torch.equal(counts, (P >= 0).sum(0))
    assert torch.equal(sums, counts.to(D))
    vals = torch.rand(3, 16, 16, dtype=D, generator=torch.Generator().manual_seed(0)).requires_grad_(True)
    s1, _ = splat_to_vertices(vals, V, F, cams)
    s2, _ = splat_to_vertices(2 * vals + 1, V, F, cams)
    assert torch.allclose(s2, 2 * s1 + counts)
    s1.sum().backward()  # each pixel's gradient is the number of vertices it fed
    expect = torch.zeros(3 * 256, dtype=D)
    b = torch.arange(3)[:, None].expand_as(P)
    expect.index_add_(0, (b * 256 + P)[P >= 0], torch.ones(int((P >= 0).sum()), dtype=D))
    assert torch.equal(vals.grad.reshape(-1), expect)


@pytest.mark.parametrize("mode", ["nearest", "bilinear"])
def test_splat_then_rasterise_round_trips_a_smooth_field(bumpy_sphere, mode):
    V, F = bumpy_sphere
    cams = ring_cameras(6, V, elevation=20.0).to(dtype=D)
    field = V[:, 0] + 0.5 * V[:, 1] ** 2 - 0.3 * V[:, 2]
    res = 32
    maps = rasterize_vertex_field(field, V, F, cams, res, supersample=1)
    # where a vertex is seen face-on, its pixel holds its own value (up to the field's change
    # across a pixel); near the outline pixel centres fall off the surface, so look only face-on
    P = vertex_pixel_map(V, F, cams, res)
    to_cam = cams.eye[:, None, :] - V[None]
    cos = (to_cam * vertex_normals(V, F)[None]).sum(-1) / to_cam.norm(dim=-1)
    face_on = (P >= 0) & (cos > 0.5)
    got = torch.gather(maps.reshape(len(cams), -1), 1, P.clamp(min=0))
    assert face_on.sum() > 100
    assert (got - field[None]).abs()[face_on].mean() < 0.03
    # vertices -> pixels -> vertices, averaged over views
    sums, counts = splat_to_vertices(maps, V, F, cams, mode=mode)
    seen = counts > 0
    assert seen.float().mean() > 0.85  # the bottom cap is below every camera
    back = sums[seen] / counts[seen]
    assert np.corrcoef(back.numpy(), field[seen].numpy())[0, 1] > 0.93
    # pixels -> vertices -> pixels, on covered pixels
    avg = torch.where(seen, sums / counts.clamp(min=1), torch.zeros_like(sums))
    again = rasterize_vertex_field(avg, V, F, cams, res, supersample=1)
    cov = rasterize(V, F, cams, res).mask
    assert np.corrcoef(again[cov].numpy(), maps[cov].numpy())[0, 1] > 0.98
    assert (again[cov] - maps[cov]).abs().mean() / maps[cov].abs().mean() < 0.25


def test_rasterised_field_of_ones_is_the_coverage(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(2, V).to(dtype=D)
    ones = torch.ones(V.shape[0], dtype=D)
    m = rasterize_vertex_field(ones, V, F, cams, 32, supersample=1)
    assert torch.allclose(m, rasterize(V, F, cams, 32).mask.to(D), atol=1e-12, rtol=0)
    m4 = rasterize_vertex_field(ones, V, F, cams, 16, supersample=4)
    fine = rasterize(V, F, cams, 64).mask.to(D)
    assert torch.allclose(m4, Fn.avg_pool2d(fine[:, None], 4)[:, 0])
    field = torch.rand(V.shape[0], dtype=D, generator=torch.Generator().manual_seed(0))
    a = rasterize_vertex_field(field, V, F, cams, 8)
    assert a.shape == (2, 8, 8) and a.min() >= 0 and a.max() <= 1


def test_pixelmap_errors():
    V, F = _grid(3, 0.0, 1.0)
    cams = ring_cameras(2, V, elevation=10.0)
    with pytest.raises(ValueError, match=r"values must be \(B,h,w\)"):
        splat_to_vertices(torch.ones(3, 8, 8), V.float(), F, cams)
    with pytest.raises(ValueError, match="mode must be"):
        splat_to_vertices(torch.ones(2, 8, 8), V.float(), F, cams, mode="cubic")
    with pytest.raises(ValueError, match="field must be"):
        rasterize_vertex_field(torch.ones(5), V.float(), F, cams, 8)
