"""Painted weight maps in a Deformer run: constant maps are the scalar run, maps reach the views
from the step's own fragments, bad maps are refused, and exports and checkpoints keep them."""
import hashlib
import json

import numpy as np
import pytest
import torch

from meshup_nb.deform import CheckpointError, DeformConfig, Deformer
from meshup_nb.painted import view_weights
from meshup_nb.render import rasterize, ring_cameras


def _config():
    return DeformConfig(iterations=4, views=2, raster_res=64, checkpoint_every=2)


def _ramp(d):
    z = d.mesh.vertices[:, 2]
    r = (z - z.min()) / (z.max() - z.min())
    return np.stack([r, 1.0 - r], axis=1)


def test_constant_maps_are_the_scalar_run_bit_for_bit(sphere, den):
    scalar = Deformer(sphere, ["a cube", "a cone"], [0.3, 0.5], denoiser=den, config=_config()).run(2, progress=False)
    n = sphere.n_vertices
    full = Deformer(sphere, ["a cube", "a cone"], weight_maps=np.tile([0.3, 0.5], (n, 1)), denoiser=den,
                    config=_config()).run(2, progress=False)
    some = Deformer(sphere, ["a cube", "a cone"], [0.3, 0.5], weight_maps={1: np.full(n, 0.5)}, denoiser=den,
                    config=_config()).run(2, progress=False)
    for d in (full, some):
        assert d.weight_maps is None and d.weights == [0.3, 0.5]
        assert torch.equal(d.J, scalar.J)


def test_a_painted_run_blends_per_pixel_and_differs_from_its_mean_weights(sphere, den):
    d = Deformer(sphere, ["a cube", "a cone"], weight_maps=_ramp(Deformer(sphere, ["a cube"], denoiser=den,
                 config=_config())), denoiser=den, config=_config())
    assert d.weight_maps is not None and d.weights == pytest.approx([0.5, 0.5], abs=0.05)
    scalar = Deformer(sphere, ["a cube", "a cone"], d.weights, denoiser=den, config=_config())
    d.run(2, progress=False)
    scalar.run(2, progress=False)
    assert not torch.allclose(d.J, scalar.J, rtol=0, atol=1e-7)


def test_view_weights_reuse_the_fragments_and_fill_the_background_from_the_surface(sphere, den, monkeypatch):
    V = torch.as_tensor(sphere.normalized()[0].vertices, dtype=torch.float32)
    F = torch.as_tensor(sphere.faces)
    cams = ring_cameras(2, V, elevation=0.0)
    frags = rasterize(V, F, cams, 64)
    side = (V[:, 0] > 0).float()  # 1 on the +x half, 0 on the other
    maps = torch.stack([side, torch.full_like(side, 0.25)], dim=1)

    def no_raster(*args, **kwargs):
        raise AssertionError("a second raster pass")

    monkeypatch.setattr("meshup_nb.render.pixelmap.rasterize", no_raster)
    w_side, w_const = view_weights(maps, V, F, cams, 16, frags)
    torch.testing.assert_close(w_const, torch.full_like(w_const, 0.25), rtol=0, atol=1e-6)  # background too
    background = ~(frags.face_id >= 0).reshape(2, 16, 4, 16, 4).any(4).any(2)
    for b in range(2):
        left, right = w_side[b, :, :4][background[b, :, :4]], w_side[b, :, 12:][background[b, :, 12:]]
        surface_left, surface_right = w_side[b, :, 4:8].mean(), w_side[b, :, 8:12].mean()
        # the side whose surface is painted reads high outside the silhouette too
        assert (left.mean() > right.mean()) == (surface_left > surface_right)
        assert abs(float(left.mean() - right.mean())) > 0.5


@pytest.mark.parametrize("kwargs, match", [
    (dict(weight_maps=np.zeros((5, 2))), r"shape \(5, 2\); expected \(N=42 vertices, 2 concepts\)"),
    (dict(weight_maps=np.zeros((2, 42))), "looks transposed"),
    (dict(weights=[0.5, 0.5], weight_maps={0: np.zeros(41)}), r"concept 0 has shape \(41,\).*another mesh"),
    (dict(weights=[0.5, 0.5], weight_maps={0: np.full(42, np.nan)}), "NaN at 42 vertices"),
    (dict(weights=[0.0, 0.5], weight_maps={0: np.full(42, 1.5)}), r"values in \[1.5, 1.5\]"),
    (dict(weights=[0.0, 0.5], weight_maps={0: np.linspace(0, 1, 42)}), "sum to 1.5 > 1 at vertex 41"),
    (dict(weights=[0.5, 0.5], weight_maps=np.zeros((42, 2))), "not both"),
    (dict(weight_maps={0: np.zeros(42)}), "give weights= for the others"),
    (dict(weights=[0.5, 0.5], weight_maps={2: np.zeros(42)}), "not a concept index 0..1"),
])
def test_bad_maps_are_refused_in_one_line(sphere, den, kwargs, match):
    with pytest.raises(ValueError, match=match) as info:
        Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(), **kwargs)
    assert "\n" not in str(info.value)


def test_sums_within_the_tolerance_pass(sphere, den):
    ramp = np.linspace(0, 1, 42)
    maps = np.stack([0.5 * ramp + 5e-7, 1 - 0.5 * ramp], axis=1)  # totals 1 + 5e-7
    d = Deformer(sphere, ["a cube", "a cone"], weight_maps=maps, denoiser=den, config=_config())
    assert d.weight_maps.shape == (42, 2)


def test_export_records_the_maps_and_a_resume_continues_them_and_refuses_others(sphere, den, tmp_path):
    maps = _ramp(Deformer(sphere, ["a cube"], denoiser=den, config=_config()))
    path = tmp_path / "run.ckpt"
    whole = Deformer(sphere, ["a cube", "a cone"], weight_maps=maps, denoiser=den, config=_config()).run(
        4, progress=False)
    half = Deformer(sphere, ["a cube", "a cone"], weight_maps=maps, denoiser=den, config=_config(), checkpoint=path)
    half.run(2, progress=False)
    resumed = Deformer.resume(path, denoiser=den, weight_maps=maps).run(progress=False)
    assert torch.equal(resumed.J, whole.J)
    with pytest.raises(CheckpointError, match="other weight maps: weight maps: sha256"):
        Deformer.resume(path, denoiser=den, weight_maps=maps[:, ::-1].copy())
    with pytest.raises(CheckpointError, match=r"weight maps: none \(checkpoint: sha256"):
        Deformer.resume(path, denoiser=den, weight_maps=np.tile([0.5, 0.5], (42, 1)))
    record = json.loads(whole.export(tmp_path / "out")["config"].read_text())["weight_maps"]
    saved = np.load(tmp_path / "out" / record["file"])
    assert record["shape"] == [42, 2] and saved.dtype == np.float32
    np.testing.assert_array_equal(saved, maps.astype(np.float32))
    assert record["sha256"] == hashlib.sha256(saved.tobytes()).hexdigest()
