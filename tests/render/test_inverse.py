"""Inverse rendering through the Poisson solver: an icosphere's Jacobians fitted to renders of a cube."""
import pytest
import torch
import trimesh

from meshup_nb.mesh import icosphere
from meshup_nb.render import RenderConfig, orbit_cameras, render
from meshup_nb.solver import PoissonSolver


def _surface_points(V, F, n, seed):
    mesh = trimesh.Trimesh(V.detach().numpy().astype("float64"), F.numpy(), process=False)
    return torch.tensor(trimesh.sample.sample_surface(mesh, n, seed=seed)[0], dtype=torch.float32)


def _chamfer(a, b):
    d = torch.cdist(a, b)
    return (d.min(1).values.mean() + d.min(0).values.mean()).item()


@pytest.mark.slow
def test_jacobians_fit_a_cube_from_eight_views():
    torch.manual_seed(0)
    ico = icosphere(2, radius=0.8)
    V0 = torch.tensor(ico.vertices, dtype=torch.float32)
    F = torch.tensor(ico.faces)
    box = trimesh.creation.box(extents=(1.2, 1.2, 1.2))
    Vc, Fc = torch.tensor(box.vertices, dtype=torch.float32), torch.tensor(box.faces)
    # 8 fixed views: two elevations, four azimuths each, none aligned with a cube face
    cams = orbit_cameras(torch.tensor([30.0, -30.0] * 4), torch.arange(8) * 45.0 + 20.0, 3.0, 40.0)
    cfg = RenderConfig(raster_res=64, out_res=32)
    with torch.no_grad():
        target = render(Vc, Fc, cams, cfg)
    cube_pts = _surface_points(Vc, Fc, 3000, seed=0)
    before = _chamfer(_surface_points(V0, F, 3000, seed=1), cube_pts)

    solver = PoissonSolver(V0, F)
    J = solver.identity_jacobians().requires_grad_(True)
    opt = torch.optim.Adam([J], lr=0.01)
    for _ in range(200):
        out = render(solver.solve(J), F, cams, cfg)
        loss = ((out.images - target.images) ** 2).mean() + ((out.mask - target.mask) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    with torch.no_grad():
        after = _chamfer(_surface_points(solver.solve(J), F, 3000, seed=1), cube_pts)
    assert after <= 0.4 * before, (before, after)
