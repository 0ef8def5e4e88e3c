"""The Deformer with a blend field J(w) (config.field): one step per drawn w, localisation at that w,
snapshot / checkpoint bit-identity, evaluation, bake, field files and exports (tiny random model).

What is exact by construction, and so compared with torch.equal against a plain run: at a corner
e_j the Bernstein basis is one 1 and zeros, so J(e_j) is the corner's control set and the gradient
reaches it times 1 and every other control set times 0. A field whose schedule only ever draws one
corner (one concept, corner_share 1: w = 1 each step) therefore trains that control set exactly as
a plain run trains J, and Adam never moves the others (zero gradient from the start: zero moments,
zero update). With two concepts that holds for the first step only: from then on the corner not
drawn has non-zero Adam moments and moves on a zero gradient, as Adam does."""
import numpy as np
import pytest
import torch
from small_runs import small_config as _config
from tiny_random import random_tiny_denoiser

from meshup_nb.blendfield import BernsteinField, BlendFieldError, ConstantJacobians, FieldConfig, FixedWeights
from meshup_nb.concepts import Concept
from meshup_nb.deform import CheckpointError, DeformConfig, Deformer
from meshup_nb.deform_config import apply_settings
from meshup_nb.extreme_weights import GAP_TOLERANCE, INVERSE_MASK_GAP
from meshup_nb.field_export import export_field_samples
from meshup_nb.inversion import LearnedEmbedding
from meshup_nb.keyframes import simplex_grid
from meshup_nb.mesh import Mesh, icosphere
from meshup_nb.roi import Localizer
from meshup_nb.tokens import model_fingerprint


def _top(sphere):
    return np.flatnonzero(sphere.vertices[:, 1] > 0.3)


def _assert_same_state(a: Deformer, b: Deformer):
    assert a.schedule.generator is a.rngs["weights"]  # restoring the generators kept the schedule's own
    assert torch.equal(a.param.control, b.param.control)
    (pa,), (pb,) = a.optimizer.state.values(), b.optimizer.state.values()
    assert all(torch.equal(pa[k], pb[k]) for k in ("exp_avg", "exp_avg_sq", "step"))
    assert a.schedule.state_dict()["steps"] == b.schedule.state_dict()["steps"]
    assert torch.equal(a.schedule.generator.get_state(), b.schedule.generator.get_state())
    assert torch.equal(a.rngs.primary.get_state(), b.rngs.primary.get_state())
    assert all(torch.equal(x, y) for x, y in zip(a.localizer.state_dict().values(), b.localizer.state_dict().values()))
    assert [h["weights"] for h in a.history] == [h["weights"] for h in b.history]


# ------------------------------------------------------------------------ the constant case
def test_a_plain_run_is_the_constant_parameterisation_at_its_weights(sphere, den):
    d = Deformer(sphere, ["a cube", "a cone"], [0.6, 0.4], denoiser=den, config=_config(degree=0))
    assert isinstance(d.param, ConstantJacobians) and isinstance(d.schedule, FixedWeights)
    assert d.J is d.param.J and d.optimizer.param_groups[0]["params"] == [d.J]  # one tensor, as before
    d.run(2, progress=False)
    assert [h["weights"] for h in d.history] == [[0.6, 0.4]] * 2
    np.testing.assert_array_equal(d.vertices, d.solver.solve(d.J.detach()).numpy())


def test_a_field_draws_its_weights_from_a_stream_of_its_own(sphere, den):
    plain = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(degree=0)).run(progress=False)
    field = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config()).run(progress=False)
    # cameras, timesteps and noise come from the primary stream in the same order either way
    assert torch.equal(plain.rngs.primary.get_state(), field.rngs.primary.get_state())
    assert [h["t"] for h in plain.history] == [h["t"] for h in field.history]
    drawn = [h["weights"] for h in field.history]
    assert len({tuple(w) for w in drawn}) == 4 and drawn[0] in ([1.0, 0.0], [0.0, 1.0])  # the first step is a corner
    assert all(abs(sum(w) - 1) < 1e-12 and min(w) >= 0 for w in drawn)
    with pytest.raises(AttributeError, match="no single J"):
        field.J.detach()


def test_the_config_section_turns_a_run_into_a_field(sphere, den):
    config = apply_settings(DeformConfig(iterations=2, views=2, raster_res=64), [("field.degree", 3)])
    d = Deformer(sphere, ["a cube"], denoiser=den, config=config)
    assert isinstance(d.param, BernsteinField) and d.param.degree == 3 and not d.param.full  # one concept: w in [0, 1]
    assert DeformConfig.from_dict(d.config.to_dict()).field == d.config.field
    assert DeformConfig.from_dict({}).field == FieldConfig()  # configs written before fields: a plain run
    assert d.guidance.config.cfg == "modified"  # one concept: the whole sweep self-blends
    with pytest.raises(BlendFieldError, match="sum to 0.9"):
        Deformer(sphere, ["a cube", "a cone"], [0.5, 0.4], denoiser=den, config=_config())


# --------------------------------------------------------------------- exact where built so
def test_a_corner_only_field_trains_its_corner_exactly_as_a_plain_run(sphere, den):
    cfg = dict(guidance__cfg="standard")  # the same CFG for both (a one-concept field's "auto" is modified)
    plain = Deformer(sphere, ["a cube"], [1.0], denoiser=den, config=_config(degree=0, **cfg))
    field = Deformer(sphere, ["a cube"], denoiser=den, config=_config(degree=2, field__corner_share=1.0, **cfg))
    for _ in range(3):
        plain.step(), field.step()
        corner = field.param.corner_index(0)
        assert torch.equal(field.param.control[corner], plain.J.detach())
        others = [k for k in range(field.param.n_controls) if k != corner]
        assert torch.equal(field.param.control[others], torch.eye(3).expand(len(others), sphere.n_faces, 3, 3))
    assert [h["weights"] for h in field.history] == [[1.0]] * 3
    np.testing.assert_array_equal(field.field_mesh([1.0]), plain.result_vertices())


def test_a_two_concept_field_equals_a_plain_run_at_its_first_corner(sphere, den):
    field = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(degree=1, field__corner_share=1.0))
    field.step()
    w = field.history[0]["weights"]
    j = w.index(1.0)
    plain = Deformer(sphere, ["a cube", "a cone"], w, denoiser=den, config=_config(degree=0))
    plain.step()
    assert torch.equal(field.param.corner(j), plain.J.detach())
    assert torch.equal(field.param.corner(1 - j), torch.eye(3).expand(sphere.n_faces, 3, 3))


# ------------------------------------------------------------------------------ localisation
def test_localisation_masks_each_step_at_its_own_weights(sphere, den, monkeypatch):
    seen = []
    plan = Localizer.before_guidance

    def record(self, *args, **kwargs):
        out = plan(self, *args, **kwargs)
        seen.append((list(self.weights), self.uses_inverse_mask, list(self.passes.weights)))
        return out

    monkeypatch.setattr(Localizer, "before_guidance", record)
    d = Deformer(sphere, ["a cube", "a cone"], control={0: _top(sphere)}, denoiser=den,
                 config=_config(iterations=6, roi__warmup=0.0))
    d.run(progress=False)
    drawn = [h["weights"] for h in d.history]
    assert [s[0] for s in seen] == drawn and [s[2] for s in seen] == drawn
    # the inverse-mask term where one weight is extreme (a corner), not in the middle of the simplex
    assert [s[1] for s in seen] == [1 - max(w) < INVERSE_MASK_GAP - GAP_TOLERANCE for w in drawn]
    assert any(s[1] for s in seen) and not all(s[1] for s in seen)
    assert all(h["masked"] for h in d.history) and int(d.roi.updates[0]) == 6


def test_an_image_concept_trains_in_a_field():
    den = random_tiny_denoiser(0)  # its own: the learned token goes into this text encoder
    vector = torch.randn(den.text_encoder.embedding.embedding_dim, generator=torch.Generator().manual_seed(0))
    emb = LearnedEmbedding(token="<concept0>", vector=vector, model=den.name, fingerprint=model_fingerprint(den),
                           name="mug")
    mug = Concept(emb.prompt, kind="image", name="mug", extras={"embedding": emb})
    d = Deformer(icosphere(1), [mug, "a cone"], denoiser=den, config=_config(iterations=2))
    d.run(progress=False)
    assert not torch.equal(d.param.control, torch.eye(3).expand_as(d.param.control))


# ------------------------------------------------------------------------ snapshot and resume
def test_a_field_run_resumes_bit_for_bit_after_an_error_and_from_a_checkpoint(sphere, den, tmp_path, monkeypatch):
    args = (sphere, ["a cube", "a cone"])
    kw = dict(control={0: _top(sphere)}, denoiser=den, config=_config(iterations=5, roi__warmup=0.3))
    full = Deformer(*args, **kw).run(progress=False)
    assert any(h["masked"] for h in full.history) and not all(h["masked"] for h in full.history)

    failing = Deformer(*args, **kw)
    failing.run(2, progress=False)
    calls = []
    after = Localizer.after_guidance

    def fail_once(self, plan, result):
        calls.append(1)
        if len(calls) == 1:
            raise RuntimeError("out of memory (simulated)")
        return after(self, plan, result)

    monkeypatch.setattr(Localizer, "after_guidance", fail_once)
    with pytest.raises(RuntimeError, match="simulated"):
        failing.step()  # fails after its draws, guidance and backward: undone
    assert failing.step_count == 2 and failing.schedule.steps == 2
    failing.run(progress=False)
    _assert_same_state(failing, full)

    monkeypatch.setattr(Localizer, "after_guidance", after)
    half = Deformer(*args, **kw, checkpoint=tmp_path / "ck.pt")
    half.run(3, progress=False)
    resumed = Deformer.resume(tmp_path / "ck.pt", source=sphere, denoiser=den)
    assert resumed.is_field and resumed.step_count == 3
    resumed.run(progress=False)
    _assert_same_state(resumed, full)
    np.testing.assert_array_equal(resumed.field_mesh([0.3, 0.7]), full.field_mesh([0.3, 0.7]))


def test_a_checkpoint_of_one_parameterisation_does_not_load_into_the_other(sphere, den, tmp_path):
    plain = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(degree=0))
    field = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config())
    with pytest.raises(CheckpointError, match="holds a plain run, this Deformer is a blend field"):
        field.load_state_dict(plain.state_dict())
    other = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(degree=3))
    with pytest.raises(CheckpointError, match="another field degree"):
        other.load_state_dict(field.state_dict())


# ---------------------------------------------------------------------- evaluation and bake
def test_field_mesh_checks_its_weights(sphere, den):
    d = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(iterations=2)).run(progress=False)
    for bad, message in (([0.5, 0.6], "sum to 1.1"), ([1.2, -0.2], "-0.2 < 0"), ([1.0], r"have shape \(1,\)"),
                         ([[0.5, 0.5]] * 2, "one weight vector")):
        with pytest.raises(BlendFieldError, match=message):
            d.field_mesh(bad)
    np.testing.assert_array_equal(d.field_mesh(), d.result_vertices())  # the default: the run's weights
    plain = Deformer(sphere, ["a cube", "a cone"], [0.6, 0.4], denoiser=den, config=_config(degree=0))
    np.testing.assert_array_equal(plain.field_mesh([0.6, 0.4]), plain.result_vertices())
    with pytest.raises(BlendFieldError, match=r"plain run at weights \[0.6, 0.4\].*field.degree"):
        plain.field_mesh([0.5, 0.5])
    with pytest.raises(BlendFieldError, match="it has one mesh, not a field"):
        plain.blend_field()


def test_bake_starts_a_plain_run_from_the_fields_jacobians_and_roi(sphere, den):
    d = Deformer(sphere, ["a cube", "a cone"], control={0: _top(sphere)}, denoiser=den,
                 config=_config(roi__warmup=0.5)).run(progress=False)  # masks from step 2 of 4
    w = [0.3, 0.7]
    baked = d.bake(w)
    assert isinstance(baked.param, ConstantJacobians) and baked.weights == w and baked.step_count == 0
    assert torch.equal(baked.J.detach(), d.jacobians(w).detach())
    assert all(torch.equal(a, b) for a, b in zip(baked.localizer.state_dict().values(),
                                                 d.localizer.state_dict().values()))
    np.testing.assert_allclose(baked.result_vertices(), d.field_mesh(w), rtol=0, atol=1e-6)
    refined = d.bake(w, steps=2)
    assert refined.step_count == 2 and [h["weights"] for h in refined.history] == [w, w]
    assert refined.history[0]["masked"]  # the field's V_R is warm: no second warm-up
    assert not torch.equal(refined.J.detach(), baked.J.detach())
    assert d.step_count == 4  # the field run itself is untouched


# ------------------------------------------------------------------------------ files, export
def test_a_saved_field_evaluates_without_a_model_and_refuses_another_setup(sphere, den, tmp_path):
    d = Deformer(sphere, ["a cube"], control={0: _top(sphere)}, denoiser=den,
                 config=_config(iterations=2)).run(progress=False)
    assert d.uses_final_masked_solve and d.localizer.final_face_mask() is not None
    path = d.save_field(tmp_path / "f.safetensors")
    loaded = Deformer.load_field(path, sphere, denoiser=den, concepts=["a cube"])
    for w in ([0.0], [0.35], [1.0]):
        np.testing.assert_allclose(loaded.vertices(w), d.field_mesh(w), rtol=0, atol=1e-6)
    assert torch.equal(loaded.keep, d.localizer.final_face_mask())
    assert loaded.names == ["cube"] and loaded.vertices(np.array([[0.0], [1.0]])).shape == (2, sphere.n_vertices, 3)
    moved = Mesh.from_arrays(sphere.vertices * 1.01, sphere.faces, repair=False)
    with pytest.raises(BlendFieldError, match="trained on another mesh"):
        Deformer.load_field(path, moved)
    with pytest.raises(BlendFieldError, match="trained with model"):
        Deformer.load_field(path, sphere, denoiser=random_tiny_denoiser(1))
    with pytest.raises(BlendFieldError, match="is a field over 1 concepts .* but 2 are given"):
        Deformer.load_field(path, sphere, concepts=["a cube", "a cone"])
    with pytest.raises(BlendFieldError, match="sum to 1.5 > 1"):
        loaded.vertices([1.5])


def test_export_writes_the_field_its_morph_targets_and_a_path_animation(sphere, den, tmp_path):
    import imageio.v2 as imageio
    import pygltflib

    d = Deformer(sphere, ["a cube", "a cone"], denoiser=den, config=_config(iterations=2)).run(progress=False)
    paths = d.export(tmp_path / "run")
    assert Deformer.load_field(paths["field"], sphere).field.degree == 2
    out = export_field_samples(d.blend_field(), tmp_path / "samples", density=2, frames_per_leg=2)
    glb = pygltflib.GLTF2().load(str(out["glb"]))
    weights = simplex_grid(2, 2)
    assert len(glb.meshes[0].primitives[0].targets) == len(weights) == 3
    assert glb.meshes[0].extras["targetNames"] == ["cube 1.00", "cube 0.50 + cone 0.50", "cone 1.00"]
    assert len(imageio.mimread(out["gif"])) == 4  # corner to corner and back, two frames a leg
    with pytest.raises(BlendFieldError, match="sum to 2"):
        export_field_samples(d.blend_field(), tmp_path / "bad", path=[[1.0, 1.0], [0.0, 1.0]])
    assert not (tmp_path / "bad").exists()
