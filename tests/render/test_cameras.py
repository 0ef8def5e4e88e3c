import math

import numpy as np
import pytest
import torch

from meshup_nb.render import (
    CameraConfig,
    RenderConfig,
    look_at,
    orbit_cameras,
    perspective,
    project,
    render,
    ring_cameras,
    sample_cameras,
)


def test_look_at_puts_eye_at_origin_and_target_on_minus_z():
    eye = torch.tensor([[1.0, 2.0, 3.0], [0.0, 5.0, 0.0]], dtype=torch.float64)  # second: straight above
    view = look_at(eye, torch.zeros(3, dtype=torch.float64))
    h = torch.cat([eye, torch.ones(2, 1, dtype=torch.float64)], 1)
    assert torch.allclose((view @ h[..., None])[..., 0][:, :3], torch.zeros(2, 3, dtype=torch.float64), atol=1e-12)
    target_cam = view[:, :3, 3]  # the world origin in camera coordinates
    assert torch.allclose(target_cam[:, :2], torch.zeros(2, 2, dtype=torch.float64), atol=1e-12)
    assert torch.allclose(target_cam[:, 2], -eye.norm(dim=1))
    R = view[:, :3, :3]
    assert torch.allclose(R @ R.transpose(1, 2), torch.eye(3, dtype=torch.float64).expand(2, 3, 3), atol=1e-12)


@pytest.mark.parametrize("fov", [31.7, 47.3, 63.9, 88.6])
def test_fov_asked_is_fov_rendered(fov):
    # a camera-facing square of half-size h at distance d covers 2h / (2 d tan(fov/2)) of the image
    # height; measure that fraction on the antialiased mask and turn it back into an angle. The
    # official code's integer matrix would render 31.7 as 36.9, 47.3 as 53.1 and 63.9 as 90 degrees.
    d = 3.0
    h = 0.5 * d * math.tan(math.radians(fov) / 2)
    V = torch.tensor([[-h, -h, 0], [h, -h, 0], [h, h, 0], [-h, h, 0]], dtype=torch.float64)
    F = torch.tensor([[0, 1, 2], [0, 2, 3]])
    cams = orbit_cameras(0.0, 0.0, d, fov, dtype=torch.float64)
    R = 256
    out = render(V, F, cams, RenderConfig(raster_res=R, out_res=R))
    frac = out.mask[0, 0, :, R // 2].sum().item() / R  # covered fraction of the central column
    measured = 2 * math.degrees(math.atan(h / (d * frac)))
    assert abs(measured - fov) < 0.2
    # and the frustum edge: a point at fov/2 above the optical axis lands on the top of the image
    edge = torch.tensor([[0.0, d * math.tan(math.radians(fov) / 2), 0.0]], dtype=torch.float64)
    clip = project(edge, cams)[0, 0]
    assert abs((clip[1] / clip[3]).item() - 1.0) < 1e-12


def test_perspective_is_floating_point():
    P = perspective(torch.tensor([30.0, 31.0, 89.0], dtype=torch.float64), 1.0, 0.1, 10.0)
    f = 1 / torch.tan(torch.deg2rad(torch.tensor([30.0, 31.0, 89.0], dtype=torch.float64)) / 2)
    assert torch.allclose(P[:, 1, 1], f, rtol=0, atol=1e-12)
    with pytest.raises(ValueError, match="fov_deg"):
        perspective(180.0)


def test_sample_cameras_follow_config_and_seed():
    V = torch.tensor([[-2.0, 0.0, 1.0], [2.0, 1.0, 2.0]])  # bbox centre (0, .5, 1.5), half-extent 2
    cfg = CameraConfig()
    a = sample_cameras(256, V, cfg, torch.Generator().manual_seed(3))
    b = sample_cameras(256, V, cfg, torch.Generator().manual_seed(3))
    c = sample_cameras(256, V, cfg, torch.Generator().manual_seed(4))
    assert torch.equal(a.full, b.full) and not torch.equal(a.full, c.full)
    center = torch.tensor([0.0, 0.5, 1.5])
    rel = a.eye - center
    dist = rel.norm(dim=1)
    assert dist.min() >= 2.5 * 2 - 1e-4 and dist.max() <= 3.5 * 2 + 1e-4
    elev = torch.rad2deg(torch.asin(rel[:, 1] / dist))
    assert elev.min() >= -1e-3 and elev.max() <= 60 + 1e-3
    assert a.fov_deg.min() >= 30 and a.fov_deg.max() <= 90
    assert len(torch.unique(a.fov_deg)) == 256  # continuous, not three values
    # every camera looks at the bbox centre: it projects to the image centre
    clip = project(center[None], a)[:, 0]
    assert torch.allclose(clip[:, :2] / clip[:, 3:], torch.zeros(256, 2), atol=1e-5)
    # fov_deg is what the projection encodes
    assert torch.allclose(a.proj[:, 1, 1], 1 / torch.tan(torch.deg2rad(a.fov_deg) / 2), rtol=1e-5)


def test_ring_cameras_and_indexing():
    V = torch.randn(50, 3, generator=torch.Generator().manual_seed(0))
    cams = ring_cameras(6, V, elevation=20.0, distance=3.0, fov=45.0)
    assert len(cams) == 6 and cams.full.shape == (6, 4, 4)
    assert torch.allclose(cams.fov_deg, torch.full((6,), 45.0))
    one = cams[2]
    assert len(one) == 1 and torch.equal(one.full[0], cams.full[2])
    assert len(cams[1:4]) == 3
    heights = cams.eye[:, 1]
    assert torch.allclose(heights, heights[0].expand(6))
    with pytest.raises(ValueError, match="n must be"):
        ring_cameras(0, V)
    with pytest.raises(ValueError, match="single point"):
        sample_cameras(2, np.zeros((4, 3)))
