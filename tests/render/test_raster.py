import numpy as np
import pytest
import torch
from matplotlib.path import Path
from scipy.spatial import ConvexHull

from meshup_nb.render import (
    face_adjacency,
    orbit_cameras,
    project,
    rasterize,
    ring_cameras,
)
from meshup_nb.render.raster import screen_coords


def _pixel_centres(R):
    j, i = np.meshgrid(np.arange(R) + 0.5, np.arange(R) + 0.5)
    return np.stack([j.ravel(), i.ravel()], 1)


def test_cube_large_triangles_cover_exactly_the_projected_hull(cube):
    # 12 triangles each spanning thousands of pixels; a convex solid covers exactly the pixel centres
    # inside the convex hull of its projected corners
    V, F = cube
    R = 128
    cams = orbit_cameras([30.0, -20.0, 80.0], [20.0, 135.0, 250.0], 2.2, 50.0, dtype=torch.float64)
    frags = rasterize(V, F, cams, R)
    x, y, _, _ = screen_coords(project(V, cams), R, R)
    centres = _pixel_centres(R)
    for b in range(len(cams)):
        pts = np.stack([x[b].numpy(), y[b].numpy()], 1)
        hull = Path(pts[ConvexHull(pts).vertices])
        inside = hull.contains_points(centres, radius=-1e-3).reshape(R, R)  # shrunk hull
        near = hull.contains_points(centres, radius=1e-3).reshape(R, R)  # grown hull
        cov = frags.mask[b].numpy()
        assert inside.sum() > 3000
        assert cov[inside].all() and not cov[~near].any()


def test_barycentrics_and_depth_are_consistent(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(3, V, elevation=15.0, fov=50.0).to(dtype=torch.float64)
    R = 64
    fr = rasterize(V, F, cams, R)
    b = fr.pix // (R * R)
    rem = fr.pix % (R * R)
    # the interpolated world point projects back onto the pixel centre, at the reported depth
    p = fr.interpolate(V)
    clip = torch.einsum("kij,kj->ki", cams.full[b], torch.cat([p, torch.ones_like(p[:, :1])], 1))
    x, y, _, w = screen_coords(clip, R, R)
    assert torch.allclose(x, (rem % R).double() + 0.5, atol=1e-9)
    assert torch.allclose(y, (rem // R).double() + 0.5, atol=1e-9)
    assert torch.allclose(w, fr.pix_depth, atol=1e-9)
    assert torch.allclose(fr.pix_bary.sum(1), torch.ones_like(fr.pix_depth))
    assert (fr.pix_bary > -1e-6).all()
    assert torch.equal(fr.bary.reshape(-1, 3)[fr.pix], fr.pix_bary)
    assert (fr.depth.reshape(-1)[fr.face_id.reshape(-1) < 0] == 0).all()


def test_zbuffer_keeps_the_nearest_face_whatever_the_order():
    # two overlapping squares; the one at z = 0.5 is nearer to a camera on +z
    sq = torch.tensor([[-1, -1, 0], [1, -1, 0], [1, 1, 0], [-1, 1, 0]], dtype=torch.float64) * 0.5
    V = torch.cat([sq + torch.tensor([0.4, 0.3, -0.5], dtype=torch.float64),
                   sq + torch.tensor([0.0, 0.0, 0.5], dtype=torch.float64)])
    cams = orbit_cameras(0.0, 0.0, 4.0, 40.0, dtype=torch.float64)
    for F in (torch.tensor([[0, 1, 2], [0, 2, 3], [4, 5, 6], [4, 6, 7]]),
              torch.tensor([[4, 5, 6], [4, 6, 7], [0, 1, 2], [0, 2, 3]])):
        fr = rasterize(V, F, cams, 64)
        near_faces = torch.nonzero((F >= 4).all(1)).squeeze(1)
        # centre of the image: both squares cover it, the near one wins
        assert int(fr.face_id[0, 32, 32]) in near_faces.tolist()
        covered = fr.face_id[0][fr.face_id[0] >= 0]
        assert set(covered.unique().tolist()) == set(range(4))  # the far square peeks out


def test_face_crossing_the_near_plane_is_dropped_safely(cube):
    V, F = cube
    cams = orbit_cameras(0.0, 0.0, 3.0, 45.0, dtype=torch.float64)
    eye = cams.eye[0]
    # a big triangle through the camera centre
    extra = torch.stack([eye + torch.tensor([-5.0, -5.0, 0.5], dtype=torch.float64),
                         eye + torch.tensor([5.0, -5.0, 0.5], dtype=torch.float64),
                         eye + torch.tensor([0.0, 5.0, -2.0], dtype=torch.float64)])
    V2 = torch.cat([V, extra])
    F2 = torch.cat([F, torch.tensor([[8, 9, 10]])])
    a = rasterize(V, F, cams, 64)
    b = rasterize(V2, F2, cams, 64)
    assert torch.equal(a.face_id, b.face_id)
    assert torch.isfinite(b.pix_bary).all()


def test_batch_equals_per_view_and_batched_vertices(bumpy_sphere):
    V, F = bumpy_sphere
    cams = ring_cameras(4, V, elevation=25.0).to(dtype=torch.float64)
    all_ = rasterize(V, F, cams, 48)
    per = [rasterize(V, F, cams[i], 48) for i in range(4)]
    assert torch.equal(all_.face_id, torch.cat([p.face_id for p in per]))
    assert torch.allclose(all_.bary, torch.cat([p.bary for p in per]))
    assert torch.allclose(all_.depth, torch.cat([p.depth for p in per]))
    batched = rasterize(V.expand(4, -1, -1), F, cams, 48)
    assert torch.equal(batched.face_id, all_.face_id)
    assert torch.allclose(batched.bary, all_.bary)


def test_face_adjacency():
    tet = torch.tensor([[0, 2, 1], [0, 1, 3], [1, 2, 3], [0, 3, 2]])
    adj = face_adjacency(tet)
    for f in range(4):
        assert sorted(adj[f].tolist()) == sorted(set(range(4)) - {f})
        for k in range(3):
            g = int(adj[f, k])
            edge = {int(tet[f, k]), int(tet[f, (k + 1) % 3])}
            assert edge <= set(tet[g].tolist())
    assert (face_adjacency(torch.tensor([[0, 1, 2]])) == -1).all()


def test_input_errors_are_explicit(cube):
    V, F = cube
    cams = ring_cameras(2, V)
    with pytest.raises(RuntimeError, match="CUDA"):
        rasterize(V.float(), F, cams, 32, backend="nvdiffrast")
    with pytest.raises(ValueError, match="backend"):
        rasterize(V.float(), F, cams, 32, backend="opengl")
    with pytest.raises(ValueError, match="F indexes vertices"):
        rasterize(V.float(), F + 100, cams, 32)
    with pytest.raises(ValueError, match="vertex sets"):
        rasterize(V.float().expand(3, -1, -1), F, cams, 32)
    with pytest.raises(ValueError, match=r"\(F,3\) integer"):
        rasterize(V.float(), F.float(), cams, 32)


def test_backface_culling_keeps_the_image_of_a_closed_convex_mesh(ellipsoid):
    V, F = ellipsoid
    cams = ring_cameras(3, V, elevation=40.0).to(dtype=torch.float64)
    full = rasterize(V, F, cams, 64)
    culled = rasterize(V, F, cams, 64, cull_backfaces=True)
    assert torch.equal(full.face_id, culled.face_id)
    # turned inside out, only the far wall faces the camera: same outline, every pixel deeper
    flipped = rasterize(V, F.flip(1), cams, 64, cull_backfaces=True)
    assert torch.equal(flipped.mask, full.mask)
    assert (flipped.depth[full.mask] > full.depth[full.mask]).all()
