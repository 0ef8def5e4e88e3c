"""ROI accumulator: normalisation, threshold, and concentration on a synthetic attention field."""
import numpy as np
import pytest
import torch

from meshup_nb.mesh import icosphere
from meshup_nb.render import ring_cameras, vertex_pixel_map
from meshup_nb.roi import ROIAccumulator, ROIConfig, roi_from_attention_rows


@pytest.fixture(scope="module")
def sphere():
    m = icosphere(3)
    return torch.tensor(m.vertices, dtype=torch.float32), torch.tensor(m.faces)


def _synthetic_rows(V, F, cameras, control, res=16):
    """Self-attention rows that peak around each control pixel (a Gaussian blob per row)."""
    P = vertex_pixel_map(V, F, cameras, res)[:, control]  # (B,K)
    yy, xx = torch.meshgrid(torch.arange(res), torch.arange(res), indexing="ij")
    rows = torch.zeros(len(cameras), len(control), res, res)
    for b in range(len(cameras)):
        for k, p in enumerate(P[b].tolist()):
            if p < 0:
                continue
            r, c = divmod(p, res)
            blob = torch.exp(-((yy - r) ** 2 + (xx - c) ** 2) / 4.0)
            rows[b, k] = blob / blob.sum()
    return rows, P


def test_rows_are_averaged_into_a_map_per_view():
    rows = torch.rand(3, 5, 64).softmax(-1)
    maps = roi_from_attention_rows({"a": rows, "b": torch.rand(3, 5, 256).softmax(-1)}, 32)
    assert maps.shape == (3, 32, 32) and bool((maps >= 0).all())
    with pytest.raises(ValueError, match="square"):
        roi_from_attention_rows({"a": torch.rand(1, 1, 10)}, 8)


@pytest.mark.parametrize("reduction", ["sum", "mean"])
def test_roi_concentrates_near_control_vertices(sphere, reduction):
    V, F = sphere
    control = torch.nonzero(V[:, 1] > 0.85).flatten()
    acc = ROIAccumulator(len(V), 1, ROIConfig(reduction=reduction))
    for seed in range(3):
        cams = ring_cameras(6, V, elevation=30.0 + 10 * seed, distance=3.0)
        rows, _ = _synthetic_rows(V, F, cams, control)
        maps = roi_from_attention_rows({"layer": rows.flatten(2)}, 32)
        acc.add(0, maps, V, F, cams)
    roi = acc.normalized(0)
    assert float(roi.min()) == 0.0 and float(roi.max()) == 1.0
    mask = acc.vertex_mask(0)
    assert mask.any() and mask.float().mean() < 0.3
    assert bool((V[mask, 1] > 0.5).all())  # the mask sits at the top, where the attention was
    assert roi[control].mean() > 5 * roi[V[:, 1] < 0].mean()


def test_mask_is_rasterised_consistently_into_views(sphere):
    V, F = sphere
    acc = ROIAccumulator(len(V), 1)
    acc.sums[0] = (V[:, 1] > 0.5).double()
    acc.counts[0] = 1
    acc.updates[0] = 1
    cams = ring_cameras(4, V, elevation=20.0)
    masks = acc.view_masks(0, V, F, cams, 16)
    assert masks.shape == (4, 16, 16) and float(masks.min()) >= 0 and float(masks.max()) <= 1
    assert masks[:, :6].mean() > masks[:, 10:].mean()  # the top of the sphere is at the top of each view


def test_empty_roi_refuses_to_make_a_mask(sphere):
    V, F = sphere
    acc = ROIAccumulator(len(V), 2)
    assert float(acc.normalized(1).abs().sum()) == 0.0
    with pytest.raises(RuntimeError, match="no updates"):
        acc.vertex_mask(1)
    with pytest.raises(IndexError):
        acc.raw(2)


def test_state_round_trip_and_shape_check(sphere):
    V, _ = sphere
    a = ROIAccumulator(len(V), 1)
    a.sums += 1
    b = ROIAccumulator(len(V), 1)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.sums, b.sums)
    with pytest.raises(ValueError, match="another mesh"):
        ROIAccumulator(10, 1).load_state_dict(a.state_dict())


def test_normalisation_ignores_never_seen_vertices():
    # a flat map over the seen vertices plus one never-seen vertex: the unseen one must not set the
    # minimum (that put every seen vertex over the threshold)
    a = ROIAccumulator(5, 1, ROIConfig(reduction="mean"))
    a.sums[0] = torch.tensor([1.0, 1.1, 1.2, 1.05, 0.0], dtype=torch.float64)
    a.counts[0] = torch.tensor([1.0, 1.0, 1.0, 1.0, 0.0], dtype=torch.float64)
    a.updates[0] = 1
    norm = a.normalized(0)
    assert torch.allclose(norm, torch.tensor([0.0, 0.5, 1.0, 0.25, 0.0], dtype=torch.float64))
    assert a.vertex_mask(0).tolist() == [False, False, True, False, False]


def test_proximity_prior_falls_off_geodesically(sphere):
    import numpy as np

    from meshup_nb.roi import proximity_prior

    V, F = sphere
    Vn, Fn = V.numpy().astype(np.float64), F.numpy()
    top = np.flatnonzero(Vn[:, 1] > 0.9)
    prior = proximity_prior(Vn, Fn, top, radius=0.3)
    assert np.allclose(prior[top], 1.0)
    # monotone in height on a sphere: geodesic distance to the top cap grows towards the bottom
    bottom = np.argmin(Vn[:, 1])
    middle = np.argmin(np.abs(Vn[:, 1]))
    assert prior[bottom] < prior[middle] < 1.0
    # a second, disconnected component never gets any ROI
    two_V = np.concatenate([Vn, Vn + 5.0])
    two_F = np.concatenate([Fn, Fn + len(Vn)])
    assert np.all(proximity_prior(two_V, two_F, top, radius=0.3)[len(Vn):] == 0.0)
    with pytest.raises(ValueError, match="radius"):
        proximity_prior(Vn, Fn, top, radius=0.0)


def test_prior_multiplies_the_map_and_survives_a_round_trip(sphere):
    V, _ = sphere
    a = ROIAccumulator(len(V), 1)
    a.sums += 2.0
    a.counts += 1.0
    prior = torch.linspace(0.0, 1.0, len(V))
    a.set_prior(0, prior)
    assert torch.allclose(a.raw(0), 2.0 * prior.double())
    b = ROIAccumulator(len(V), 1)
    b.load_state_dict(a.state_dict())
    assert torch.equal(a.raw(0), b.raw(0))
    with pytest.raises(ValueError, match="one value per vertex"):
        a.set_prior(0, torch.ones(3))


def test_the_proximity_prior_follows_the_surface_distance():
    from meshup_nb.geodesic import SurfaceDistance
    from meshup_nb.mesh import icosphere
    from meshup_nb.roi import proximity_prior

    m = icosphere(3)
    top = [int(np.argmax(m.vertices[:, 1]))]
    for method in ("heat", "edges"):
        d = SurfaceDistance(m.vertices, m.faces, method)(top)
        np.testing.assert_allclose(proximity_prior(m.vertices, m.faces, top, 0.3, method=method),
                                   np.exp(-0.5 * (d / 0.3) ** 2))
    # edge paths overestimate the distance, so their prior falls off faster
    heat, edges = (proximity_prior(m.vertices, m.faces, top, 0.3, method=k).sum() for k in ("heat", "edges"))
    assert heat > edges


def test_binary_mask_edges_round_the_rasterised_mask():
    from meshup_nb.mesh import icosphere
    from meshup_nb.render import ring_cameras
    from meshup_nb.roi import ROIAccumulator, ROIConfig

    mesh = icosphere(2)
    V = torch.as_tensor(mesh.vertices, dtype=torch.float32)
    F = torch.as_tensor(mesh.faces, dtype=torch.long)
    cams = ring_cameras(2, V)
    masks = {}
    for edges in ("soft", "binary"):
        acc = ROIAccumulator(len(V), 1, ROIConfig(reduction="sum", mask_edges=edges))
        acc.add(0, torch.rand(2, 8, 8, generator=torch.Generator().manual_seed(0)), V, F, cams)
        masks[edges] = acc.view_masks(0, V, F, cams, 32)
    soft = masks["soft"]
    assert bool(((soft > 0) & (soft < 1)).any())  # soft: values in between on the mask's border
    assert torch.equal(masks["binary"], (soft >= 0.5).float())  # binary (paper): 0 or 1
