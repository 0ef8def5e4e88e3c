"""Painted weight maps with a blend field, and the 3D ROI mask multiplying a localised concept's map
(tiny random model): with a field concept j's per-pixel weight at a step drawn at w is w_j m_j(p);
maps 1 everywhere are the plain field, constant maps c the field at the numbers w_j c_j; resume is
bit for bit; past the warm-up a localised concept's map is 0 outside its 3D ROI."""
import numpy as np
import pytest
import torch
from small_runs import small_config as _config
from tiny_random import random_tiny_denoiser

from meshup_nb.checkpoint import CheckpointError
from meshup_nb.deform import Deformer
from meshup_nb.guidance import BlendedScoreDistillation
from meshup_nb.mesh import icosphere
from meshup_nb.painted import view_weights
from meshup_nb.render import rasterize_vertex_field


def _ramp(sphere):
    """(N,) in [0, 1] along z: a map that is not constant."""
    z = sphere.normalized()[0].vertices[:, 2]
    return (z - z.min()) / (z.max() - z.min())


def _spy_guidance(monkeypatch, scale=None):
    """Record every guidance call's (instance, weights); with ``scale`` {instance id: c} multiply
    that instance's numbers by c before the call (a field run at the numbers w_j c_j)."""
    calls, call = [], BlendedScoreDistillation.__call__
    scale = {} if scale is None else scale

    def spy(self, images, targets, weights, **kw):
        if id(self) in scale:
            weights = [float(w) * c for w, c in zip(weights, scale[id(self)])]
        calls.append((self, list(weights)))
        return call(self, images, targets, weights, **kw)

    monkeypatch.setattr(BlendedScoreDistillation, "__call__", spy)
    return calls


def _spy_view_weights(monkeypatch):
    """Record every view_weights call of a step: (its arguments, what it returned)."""
    calls = []

    def spy(*args):
        out = view_weights(*args)
        calls.append((args, out))
        return out

    monkeypatch.setattr("meshup_nb.deform.view_weights", spy)
    return calls


def test_maps_of_ones_are_the_plain_field(sphere, den):
    n = sphere.n_vertices
    plain = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config()).run(3, progress=False)
    for maps in (np.ones((n, 2)), {0: np.ones(n)}):
        d = Deformer(sphere, ["a cube", "a cone"], weight_maps=maps, denoiser=den, config=_config())
        assert d.weight_maps is None and d.weights == [0.5, 0.5]  # the field's default w, as without maps
        d.run(3, progress=False)
        assert [h["weights"] for h in d.history] == [h["weights"] for h in plain.history]
        assert torch.equal(d.param.control, plain.param.control)


def test_constant_maps_are_the_field_at_the_scaled_numbers(sphere, den, monkeypatch):
    c = [0.5, 0.25]  # float32-exact: what the kept maps hold
    painted = Deformer(sphere, ["a cube", "a cone"], weight_maps=np.tile(c, (sphere.n_vertices, 1)), denoiser=den,
                       config=_config())
    assert painted.weight_maps is not None  # kept: the checkpoint records them
    plain = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config())
    calls = _spy_guidance(monkeypatch, {id(plain.guidance): c})
    for _ in range(3):
        painted.step(), plain.step()
    assert torch.equal(painted.param.control, plain.param.control)
    mine = [w for g, w in calls if g is painted.guidance]
    assert mine == [[h["weights"][j] * c[j] for j in range(2)] for h in painted.history]
    assert all(isinstance(x, float) for w in mine for x in w)  # numbers: no map was rasterised


def test_a_painted_field_blends_w_times_the_rasterised_map(sphere, den, monkeypatch):
    r = _ramp(sphere)
    d = Deformer(sphere, ["a cube", "a cone"], weight_maps=np.stack([r, np.ones_like(r)], axis=1), denoiser=den,
                 config=_config())
    assert d.weights == [0.5, 0.5] and d.weight_maps.shape == (sphere.n_vertices, 2)  # rows sum above 1: allowed
    views, guided = _spy_view_weights(monkeypatch), _spy_guidance(monkeypatch)
    d.run(progress=False)
    drawn = [h["weights"] for h in d.history]
    assert len(views) == len(guided) == 4 and any(0 < w[0] < 1 for w in drawn)
    for w, (args, maps), (_, weights) in zip(drawn, views, guided):
        assert torch.equal(args[0], d.weight_maps)  # no control vertices: the maps as painted
        for j in range(2):
            assert torch.equal(weights[j], w[j] * maps[j])
        assert float(maps[0].max() - maps[0].min()) > 0.5  # a map, not a number


def test_cfg_auto_reads_the_effective_weights(sphere, den, monkeypatch):
    seen, resolve = [], __import__("meshup_nb.guidance.bsd", fromlist=["resolve_cfg"]).resolve_cfg

    def spy(cfg, weights):
        seen.append(resolve(cfg, weights))
        return seen[-1]

    monkeypatch.setattr("meshup_nb.guidance.bsd.resolve_cfg", spy)
    zeros = np.zeros((sphere.n_vertices, 2))  # every step's effective weights are 0: the source corner
    Deformer(sphere, ["a cube", "a cone"], weight_maps=zeros, denoiser=den,
             config=_config(guidance__cfg="auto")).run(2, progress=False)
    Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(guidance__cfg="auto")).run(2, progress=False)
    assert seen == ["modified", "modified", "standard", "standard"]


def test_a_painted_field_resumes_bit_for_bit(sphere, den, tmp_path):
    r = _ramp(sphere)
    top = np.flatnonzero(sphere.normalized()[0].vertices[:, 1] > 0.3)
    maps = np.stack([r, 1.0 - 0.5 * r], axis=1)  # rows sum above 1: a field's maps need not sum to 1
    kw = dict(weight_maps=maps, control={0: top}, denoiser=den,
              config=_config(roi__warmup=0.5))  # the ROI multiplies the map from step 2, after the checkpoint
    whole = Deformer(sphere, ["a cube", "a cone"], [0.3, 0.7], **kw).run(progress=False)
    half = Deformer(sphere, ["a cube", "a cone"], [0.3, 0.7], **kw, checkpoint=tmp_path / "ck.pt")
    half.run(2, progress=False)
    resumed = Deformer.resume(tmp_path / "ck.pt", source=sphere, denoiser=den, weight_maps=maps)
    assert resumed.is_field and resumed.step_count == 2
    assert resumed.weights == pytest.approx([0.3, 0.7])  # the field's own default w, not the maps' means
    with pytest.raises(CheckpointError, match="other weight maps"):
        Deformer.resume(tmp_path / "ck.pt", source=sphere, denoiser=den, weight_maps=maps[::-1].copy())
    assert torch.equal(resumed.weight_maps, whole.weight_maps)
    resumed.run(progress=False)
    assert torch.equal(resumed.param.control, whole.param.control)
    (pa,), (pb,) = resumed.optimizer.state.values(), whole.optimizer.state.values()
    assert all(torch.equal(pa[k], pb[k]) for k in ("exp_avg", "exp_avg_sq"))
    assert [h["weights"] for h in resumed.history] == [h["weights"] for h in whole.history]
    assert all(torch.equal(a, b) for a, b in zip(resumed.localizer.state_dict().values(),
                                                 whole.localizer.state_dict().values()))


@pytest.mark.parametrize("degree", [0, 2])
def test_the_roi_mask_multiplies_a_localised_concepts_map_after_the_warmup(sphere, den, monkeypatch, degree):
    r = _ramp(sphere)
    top = np.flatnonzero(sphere.normalized()[0].vertices[:, 1] > 0.3)
    maps = np.stack([0.2 + 0.6 * r, 0.2 * (1.0 - r)], axis=1)
    d = Deformer(sphere, ["a cube", "a cone"], weight_maps=maps, control={0: top}, denoiser=den,
                 config=_config(degree=degree, roi__warmup=0.5))  # masks from step 2 of 4
    views, guided = _spy_view_weights(monkeypatch), _spy_guidance(monkeypatch)
    masks = []
    monkeypatch.setattr(d.localizer, "map_masks",
                        lambda step, f=d.localizer.map_masks: masks.append(f(step)) or masks[-1])
    d.run(progress=False)
    assert [sorted(m) for m in masks] == [[], [], [0], [0]]
    inside_total = outside_total = 0
    for step, ((args, out), (_, weights), mask) in enumerate(zip(views, guided, masks)):
        w = d.history[step]["weights"]
        for j in range(2):  # the guidance gets these maps (a field: times w_j)
            assert torch.equal(weights[j], out[j] if degree == 0 else w[j] * out[j])
        if step < 2:
            assert torch.equal(args[0], d.weight_maps)  # the warm-up: the map alone
            continue
        m0 = mask[0]
        assert set(m0.unique().tolist()) == {0.0, 1.0}
        V, faces, cameras, res, fragments = args[1:]
        plain = view_weights(d.weight_maps, V, faces, cameras, res, fragments)[0]
        table = torch.stack([m0, torch.ones_like(m0)], dim=1)
        roi, cover = rasterize_vertex_field(table, V, faces, cameras, res, fragments=fragments).unbind(1)
        outside, inside = (roi == 0) & (cover == 1), (roi > 1 - 1e-6) & (cover == 1)
        assert torch.equal(out[0][outside], torch.zeros_like(out[0][outside]))
        # inside: the map (a pixel counts as inside within 1e-6, so may differ by that much)
        torch.testing.assert_close(out[0][inside], plain[inside], rtol=0, atol=1e-6)
        assert torch.equal(out[1], view_weights(d.weight_maps, V, faces, cameras, res, fragments)[1])  # not localised
        inside_total, outside_total = inside_total + int(inside.sum()), outside_total + int(outside.sum())
    assert inside_total > 0 and outside_total > 0


def test_a_painted_fields_keyframe_is_painted_with_w_times_its_maps(sphere, den):
    r = _ramp(sphere)
    maps = np.stack([r, np.full_like(r, 0.5)], axis=1)
    d = Deformer(sphere, ["a cube", "a cone"], weight_maps=maps, denoiser=den, config=_config()).run(2, progress=False)
    w = [0.25, 0.75]
    baked = d.bake(w)
    assert not baked.is_field and torch.equal(baked.J.detach(), d.jacobians(w).detach())
    assert torch.equal(baked.weight_maps, torch.as_tensor((d.weight_maps.double() * torch.tensor(w)).float()))
    constant = Deformer(sphere, ["a cube", "a cone"], weight_maps=np.tile([0.5, 0.25], (sphere.n_vertices, 1)),
                        denoiser=den, config=_config())
    scalar = constant.bake(w)
    assert scalar.weight_maps is None and scalar.weights == [0.125, 0.1875]  # the numbers w_j c_j


def test_a_painted_step_hands_its_per_pixel_weights_to_the_localiser(sphere, den, monkeypatch):
    from meshup_nb.roi import Localizer

    seen = []
    plan = Localizer.before_guidance

    def record(self, *args, pixel_weights=None):
        seen.append(pixel_weights)
        return plan(self, *args, pixel_weights=pixel_weights)

    monkeypatch.setattr(Localizer, "before_guidance", record)
    r = _ramp(sphere)
    top = np.flatnonzero(sphere.normalized()[0].vertices[:, 1] > 0.3)
    Deformer(sphere, ["a cube", "a cone"], weight_maps=np.stack([r, 1.0 - r], axis=1), control={0: top},
             denoiser=den, config=_config(degree=0, iterations=2)).run(progress=False)
    Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: top}, denoiser=den,
             config=_config(degree=0, iterations=2)).run(progress=False)
    assert [p is None for p in seen] == [False, False, True, True]  # maps: the inverse-mask rule per pixel
    assert all(len(p) == 2 and p[0].shape[1:] == (den.model_resolution,) * 2 for p in seen[:2])


@pytest.mark.parametrize("degree", [0, 2])
def test_image_and_mesh_concepts_take_painted_maps(degree):
    from meshup_nb.concepts import Concept, mesh_concept
    from meshup_nb.inversion import LearnedEmbedding
    from meshup_nb.lora import LoRAConfig
    from meshup_nb.mesh import Mesh
    from meshup_nb.tokens import model_fingerprint

    den = random_tiny_denoiser(0)  # its own: the learned token and the adapter go into this model
    vector = torch.randn(den.text_encoder.embedding.embedding_dim, generator=torch.Generator().manual_seed(0))
    emb = LearnedEmbedding(token="<concept0>", vector=vector, model=den.name, fingerprint=model_fingerprint(den),
                           name="mug")
    mug = Concept(emb.prompt, kind="image", name="mug", extras={"embedding": emb})
    sphere = icosphere(1)
    tall = Mesh.from_arrays(sphere.vertices * np.array([0.6, 1.6, 0.6]), sphere.faces)
    chair = mesh_concept(den, tall, name="chair", config=LoRAConfig(iterations=1, views=2, raster_res=32),
                         token="<concept1>", progress=False)
    r = _ramp(sphere)
    seen = []
    blend = BlendedScoreDistillation.__call__

    def spy(self, images, prompts, weights, **kw):
        seen.append((list(prompts), weights))
        return blend(self, images, prompts, weights, **kw)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(BlendedScoreDistillation, "__call__", spy)
        d = Deformer(sphere, [mug, chair], weight_maps=np.stack([r, 1.0 - r], axis=1), denoiser=den,
                     config=_config(degree=degree, iterations=2))
        d.run(progress=False)
    assert d.step_count == 2 and [p for p, _ in seen] == [[mug.prompt, chair.prompt]] * 2
    for (_, weights), h in zip(seen, d.history):  # per-pixel maps reached the guidance for both learned concepts
        assert len(weights) == 2 and all(isinstance(m, torch.Tensor) and m.ndim == 3 for m in weights)
        w = h["weights"] if degree else [1.0, 1.0]  # a field's draw scales each map (a corner zeroes one)
        assert [float(m.std()) > 0 for m in weights] == [wj > 0 for wj in w]
