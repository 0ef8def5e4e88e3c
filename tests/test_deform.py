"""Deformer mechanics on a tiny randomly initialised model (fast, deterministic), and the few
behaviours that need the bundled model's real guidance."""
import numpy as np
import pytest
import torch
from tiny_random import random_tiny2_denoiser, random_tiny_denoiser

from meshup_nb.backend import IF_PROFILE
from meshup_nb.config import replace_path
from meshup_nb.deform import CheckpointError, DeformConfig, Deformer
from meshup_nb.mesh import icosphere
from meshup_nb.render import ring_cameras
from meshup_nb.roi import ROIConfig


@pytest.fixture(scope="module")
def random_denoiser():
    return random_tiny_denoiser(0)


@pytest.fixture(scope="module")
def sphere():
    return icosphere(2)


def _config(**kw):
    """A small run's config; keyword names may be dotted paths given with "__" (roi__warmup=0.3)."""
    config = DeformConfig(iterations=6, views=2, raster_res=64, checkpoint_every=2)
    for key, value in kw.items():
        config = replace_path(config, key.replace("__", "."), value)
    return config


def test_starts_exactly_at_the_source(sphere, random_denoiser):
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config())
    np.testing.assert_allclose(d.result_vertices(), sphere.vertices, atol=1e-6)


def test_step_records_losses_and_moves_vertices(sphere, random_denoiser):
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], denoiser=random_denoiser, config=_config())
    record = d.step()
    assert set(record) >= {"loss", "sds", "reg", "t", "grad_norm", "seconds"}
    assert record["reg"] == 0.0  # J starts at I: the regulariser is exactly zero at step 0
    d.step()
    assert np.abs(d.vertices - sphere.normalized()[0].vertices).max() > 0
    assert d.history[-1]["reg"] > 0


def test_vertices_follow_the_jacobians_after_every_step_and_phases_add_up(sphere, random_denoiser):
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: [0, 1, 2]}, denoiser=random_denoiser,
                 config=_config(roi__warmup=0.0))
    for _ in range(2):
        record = d.step()
        # solved on demand: exactly the solve of the J the optimiser left
        np.testing.assert_array_equal(d.vertices, d.solver.solve(d.J.detach()).numpy())
        assert set(record["phases"]) == {"solve", "render", "roi", "unet", "backward", "other"}
        assert all(v >= 0 for v in record["phases"].values())
        assert sum(record["phases"].values()) == pytest.approx(record["seconds"], rel=1e-6)
        assert record["phases"]["unet"] > 0 and record["phases"]["roi"] > 0


def test_single_target_below_one_uses_modified_cfg(sphere, random_denoiser):
    assert Deformer(sphere, ["a cube"], [0.4], denoiser=random_denoiser, config=_config()).guidance.config.cfg == "modified"
    assert Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config()).guidance.config.cfg == "standard"
    sweep = _config(guidance__cfg="modified")  # a self-blending sweep keeps one CFG up to weight 1
    assert Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=sweep).guidance.config.cfg == "modified"
    with pytest.raises(ValueError, match="guidance.cfg='plain': allowed values are 'auto' | 'standard' | 'modified'"):
        _config(guidance__cfg="plain")


def test_weight_zero_self_blending_leaves_the_mesh_alone(sphere, random_denoiser):
    d = Deformer(sphere, ["a cube"], [0.0], denoiser=random_denoiser, config=_config())
    d.run(3, progress=False)
    np.testing.assert_allclose(d.result_vertices(), sphere.vertices, atol=1e-6)


def test_same_seed_same_result(sphere, random_denoiser):
    runs = [Deformer(sphere, ["a star"], [1.0], denoiser=random_denoiser, config=_config(seed=3)).run(3, progress=False)
            for _ in range(2)]
    np.testing.assert_array_equal(runs[0].vertices, runs[1].vertices)


def test_interrupted_and_resumed_equals_uninterrupted(sphere, random_denoiser, tmp_path):
    control = {0: np.arange(10)}
    full = Deformer(sphere, ["a cube", "a cone"], [0.6, 0.4], control=control, denoiser=random_denoiser,
                    config=_config(roi__warmup=0.3))
    full.run(progress=False)
    half = Deformer(sphere, ["a cube", "a cone"], [0.6, 0.4], control=control, denoiser=random_denoiser,
                    config=_config(roi__warmup=0.3), checkpoint=tmp_path / "ck.pt")
    half.run(3, progress=False)
    resumed = Deformer.resume(tmp_path / "ck.pt", source=sphere, denoiser=random_denoiser)
    assert resumed.step_count == 3
    resumed.run(progress=False)
    np.testing.assert_allclose(resumed.vertices, full.vertices, atol=1e-6)
    np.testing.assert_allclose(resumed.roi_map(0), full.roi_map(0), atol=1e-6)
    assert any(h["masked"] for h in full.history)  # the masks were really used after the warm-up


def test_keyboard_interrupt_saves_a_resumable_checkpoint(sphere, random_denoiser, tmp_path):
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config(checkpoint_every=100),
                 checkpoint=tmp_path / "ck.pt")

    def interrupt(deformer, record):
        if record["step"] == 2:
            raise KeyboardInterrupt

    with pytest.warns(RuntimeWarning, match="interrupted at step 2"):
        d.run(callbacks=[interrupt], progress=False)
    assert d.interrupted
    assert Deformer.read_checkpoint(tmp_path / "ck.pt")["step"] == 2


def test_corrupt_checkpoint_gives_a_clear_error(tmp_path):
    bad = tmp_path / "ck.pt"
    bad.write_bytes(b"not a checkpoint")
    with pytest.raises(CheckpointError, match="corrupt or truncated"):
        Deformer.resume(bad)
    with pytest.raises(CheckpointError, match="no checkpoint"):
        Deformer.resume(tmp_path / "missing.pt")


def test_checkpoint_for_another_mesh_is_refused(sphere, random_denoiser, tmp_path):
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config(), checkpoint=tmp_path / "ck.pt")
    d.run(2, progress=False)
    with pytest.raises(CheckpointError, match="another mesh|not this one"):
        Deformer.resume(tmp_path / "ck.pt", source=icosphere(1), denoiser=random_denoiser)


def test_localised_single_target_masked_final_solve(sphere, random_denoiser):
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.8)
    d = Deformer(sphere, ["a cube"], [1.0], control={0: top}, denoiser=random_denoiser, config=_config(iterations=4))
    d.run(progress=False)
    assert d.uses_final_masked_solve and not d.uses_attention_masks
    roi = d.roi_map(0)
    assert roi.min() == 0.0 and roi.max() == 1.0
    keep = d.roi.face_mask(0, d.faces).numpy()
    final = d.result_vertices(source_units=False)
    free = d.solve().numpy()
    # outside the mask the final solve puts J back to I: those faces keep their source shape
    outside = np.unique(d.mesh.faces[~keep])
    src = d.mesh.vertices
    moved_final = np.linalg.norm((final - final[outside].mean(0)) - (src - src[outside].mean(0)), axis=1)[outside]
    moved_free = np.linalg.norm((free - free[outside].mean(0)) - (src - src[outside].mean(0)), axis=1)[outside]
    assert moved_final.mean() < moved_free.mean()


def test_bad_inputs_are_named(sphere, random_denoiser):
    with pytest.raises(ValueError, match="giraffe"):
        Deformer(sphere, ["a giraffe"], [1.0], denoiser=random_denoiser, config=_config())
    with pytest.raises(ValueError, match="one weight per target"):
        Deformer(sphere, ["a cube", "a cone"], [1.0], denoiser=random_denoiser, config=_config())
    with pytest.raises(ValueError, match="sum to"):
        Deformer(sphere, ["a cube", "a cone"], [0.8, 0.8], denoiser=random_denoiser, config=_config())
    with pytest.raises(ValueError, match="out of range"):
        Deformer(sphere, ["a cube"], [1.0], control={0: [0, 10_000]}, denoiser=random_denoiser, config=_config())


def test_export_writes_mesh_with_source_connectivity(sphere, random_denoiser, tmp_path):
    from meshup_nb.mesh import Mesh

    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config())
    d.run(2, progress=False)
    paths = d.export(tmp_path / "out")
    back = Mesh.load(paths["mesh"])
    np.testing.assert_array_equal(back.faces, sphere.faces)
    np.testing.assert_allclose(back.vertices, d.result_vertices(), atol=1e-5)
    for key in ("preview", "metrics", "config", "correspondence"):
        assert paths[key].is_file()


def test_bundled_model_default_roi_prior_keeps_the_mask_near_the_control_vertices(sphere, random_denoiser):
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.8)
    d = Deformer(sphere, ["a cube"], [1.0], control={0: top}, denoiser=random_denoiser, config=_config(iterations=3))
    assert d.config.roi.proximity > 0  # a "tiny" denoiser: non-local self-attention (roi.py)
    d.run(progress=False)
    mask = d.roi.vertex_mask(0).numpy()
    assert mask[top].all()
    assert not mask[d.mesh.vertices[:, 1] < 0.0].any()  # the lower half is far from the top cap
    off = Deformer(sphere, ["a cube"], [1.0], control={0: top}, denoiser=random_denoiser,
                   config=_config(iterations=1, roi__proximity=0.0))
    assert torch.all(off.roi.priors == 1.0)


def test_inverse_mask_term_only_when_one_weight_is_extreme(sphere, random_denoiser):
    top = np.flatnonzero(sphere.vertices[:, 1] > 0.5)
    bottom = np.flatnonzero(sphere.vertices[:, 1] < -0.5)
    masks = {}
    for weights in ([0.9, 0.1], [0.5, 0.5]):
        d = Deformer(sphere, ["a cube", "a cone"], weights, control={0: top, 1: bottom},
                     denoiser=random_denoiser, config=_config(iterations=2, roi__warmup=0.0))
        d.run(progress=False)
        V = torch.as_tensor(d.vertices)
        cameras = ring_cameras(2, V)
        plain = d.roi.view_masks(1, V, d.faces, cameras, random_denoiser.model_resolution)
        masks[tuple(weights)] = (d.uses_inverse_mask, plain, d.localizer.cross_attention_mask(1, V, cameras),
                                 d.roi.view_masks(0, V, d.faces, cameras, 32), d.localizer.cross_attention_mask(0, V, cameras))
    extreme, plain, low, plain_hi, high = masks[(0.9, 0.1)]
    assert extreme
    assert torch.allclose(low, plain + 0.8 * (1 - plain)) and float(low.min()) >= 0.8 - 1e-6
    assert torch.equal(high, plain_hi)  # the dominant target keeps its plain mask
    balanced, plain, same, _, _ = masks[(0.5, 0.5)]
    assert not balanced and torch.equal(same, plain)
    with pytest.raises(ValueError, match="inverse_mask_weight"):
        ROIConfig(inverse_mask_weight=1.5)


def _elevation_ranges_per_step(monkeypatch, deformer) -> list[tuple]:
    import meshup_nb.deform as deform_module

    seen, real = [], deform_module.sample_cameras

    def recording(n, vertices, config, **kw):
        seen.append(tuple(config.elevation))
        return real(n, vertices, config, **kw)

    monkeypatch.setattr(deform_module, "sample_cameras", recording)
    deformer.run(progress=False)
    return seen


def test_bundled_model_views_come_from_above_after_the_first_third(sphere, random_denoiser, monkeypatch):
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config())
    training = random_denoiser.camera_config().elevation
    assert d.config.late_camera.elevation == (30.0, 60.0) and training != (30.0, 60.0)
    assert _elevation_ranges_per_step(monkeypatch, d) == [training] * 2 + [(30.0, 60.0)] * 4


def test_an_explicit_camera_is_used_throughout(sphere, random_denoiser, monkeypatch):
    from dataclasses import replace

    mine = replace(random_denoiser.camera_config(), elevation=(10.0, 20.0))
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config(camera=mine))
    assert _elevation_ranges_per_step(monkeypatch, d) == [(10.0, 20.0)] * 6
    with pytest.raises(ValueError, match="late_camera_from"):
        _config(late_camera_from=1.5)


def test_checkpoint_with_the_old_flat_config_resumes(sphere, random_denoiser, tmp_path):
    d = Deformer(sphere, ["a cube"], [0.5], denoiser=random_denoiser, config=_config(), checkpoint=tmp_path / "ck.pt")
    d.run(2, progress=False)
    state = torch.load(tmp_path / "ck.pt", weights_only=False)
    new = state["config"]
    g, r = new.pop("guidance"), new.pop("roi")
    state["config"] = dict(new, guidance_scale=g["guidance_scale"], cfg="auto", t_range=[g["t_min"], g["t_max"]],
                           roi=dict(threshold=r["threshold"], reduction=r["reduction"], roi_resolution=r["roi_resolution"]),
                           roi_proximity=r["proximity"], roi_warmup=r["warmup"], inverse_mask_weight=r["inverse_mask_weight"],
                           final_masked_solve=r["final_masked_solve"], masked_solve_outside=r["masked_solve_outside"],
                           snapshot_every=0)  # as written before the config had sections
    state["version"] = 1
    torch.save(state, tmp_path / "old.pt")
    resumed = Deformer.resume(tmp_path / "old.pt", source=sphere, denoiser=random_denoiser)
    assert resumed.config == d.config and resumed.step_count == 2
    state["config"]["roi"]["nope"] = 1
    torch.save(state, tmp_path / "bad.pt")
    with pytest.raises(CheckpointError, match="roi.nope: not a setting of ROIConfig"):
        Deformer.resume(tmp_path / "bad.pt", source=sphere, denoiser=random_denoiser)
    state["version"] = 99
    torch.save(state, tmp_path / "future.pt")
    with pytest.raises(CheckpointError, match="has checkpoint version 99, this meshup_nb reads versions 1, 2"):
        Deformer.resume(tmp_path / "future.pt", source=sphere, denoiser=random_denoiser)


def test_atomic_writes_leave_the_old_file_on_error(tmp_path):
    from meshup_nb.fileio import atomic_path, atomic_write_text

    target = atomic_write_text(tmp_path / "sub" / "a.json", "old")
    with pytest.raises(RuntimeError), atomic_path(target) as tmp:
        tmp.write_text("half")
        raise RuntimeError("the writer failed")
    assert target.read_text() == "old" and sorted(p.name for p in target.parent.iterdir()) == ["a.json"]
    with atomic_path(tmp_path / "v.npy") as tmp:
        np.save(tmp, np.arange(3))  # np.save keeps a name ending in .npy as it is
    np.testing.assert_array_equal(np.load(tmp_path / "v.npy"), np.arange(3))


def test_weights_are_validated_once_per_step(sphere, random_denoiser, monkeypatch):
    import meshup_nb.guidance.bsd as bsd

    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], control={0: np.arange(5)}, denoiser=random_denoiser,
                 config=_config())
    calls, real = [], bsd.validate_weights
    monkeypatch.setattr(bsd, "validate_weights", lambda *a: calls.append(a) or real(*a))
    d.step()
    assert len(calls) == 1  # at BSD's public boundary; predict's inner path trusts it


def test_roi_reduction_defaults_per_denoiser_and_old_checkpoints_keep_theirs(random_denoiser):
    from meshup_nb.deform_config import resolve_config

    assert resolve_config(DeformConfig(), random_denoiser).roi.reduction == "mean"  # bundled model: measured
    hub = type(random_denoiser).__new__(type(random_denoiser))
    hub.__dict__.update(random_denoiser.__dict__, name="if-xl", profile=IF_PROFILE)
    assert resolve_config(DeformConfig(), hub).roi.reduction == "sum"  # IF/SD: the paper's V_R = sum_m P^-1(R_m)
    old = DeformConfig().to_dict()
    old["roi"]["reduction"] = "mean"
    del old["roi"]["mask_source"]  # written before the field existed
    assert DeformConfig.from_dict(old).roi == replace_path(DeformConfig(), "roi.reduction", "mean").roi


def test_each_bundled_generation_and_the_hub_models_get_their_own_measured_defaults(random_denoiser):
    from meshup_nb.deform_config import resolve_config

    def settings(den, config=None):
        c = resolve_config(config or DeformConfig(), den)
        return c.lr, c.iterations, c.reg_weight, c.roi.proximity

    assert settings(random_denoiser) == (0.0025, 450, 500.0, 0.15)
    second = random_tiny2_denoiser()
    assert second.bundled == "tiny2"
    assert settings(second) == (0.0075, 300, 2000.0, 0.0)  # its local self-attention: the paper's ROI
    hub = type(random_denoiser).__new__(type(random_denoiser))
    hub.__dict__.update(random_denoiser.__dict__, name="if-xl", profile=IF_PROFILE)
    assert settings(hub) == (0.0025, 2400, 500.0, 0.0)
    assert settings(second, DeformConfig(lr=0.001, iterations=20))[:2] == (0.001, 20)  # the user's values win
    old = DeformConfig().to_dict()
    old["lr"] = 0.0025  # every config written before lr had a per-model default kept its value
    assert settings(second, DeformConfig.from_dict(old))[0] == 0.0025


def test_face_l2_regulariser_is_the_papers_unsquared_per_face_norm(sphere, random_denoiser):
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config(reg_norm="face_l2"))
    delta = torch.zeros_like(d.J)
    delta[3] = torch.tensor([[0.3, 0.0, 0.0], [0.0, 0.0, 0.4], [0.0, 0.0, 0.0]])  # ||.||_F = 0.5
    delta[7, 1, 1] = 0.01
    with torch.no_grad():
        d.J.add_(delta)
    reg = d.regularizer()
    assert abs(reg.item() - 0.51) < 1e-6  # sum_i ||J_i - I||_F, not a mean of squares
    reg.backward()
    # the same pull on every face that moved, however little; none on the ones at I
    assert abs(d.J.grad[3].norm().item() - 1.0) < 1e-6 and abs(d.J.grad[7].norm().item() - 1.0) < 1e-6
    assert d.J.grad[0].abs().max().item() == 0.0
    squared = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser, config=_config())
    assert squared.config.reg_norm == "squared_mean"  # the official code's, and the default
    with torch.no_grad():
        squared.J.add_(delta)
    assert abs(squared.regularizer().item() - (0.25 + 1e-4) / delta.numel()) < 1e-9


def test_grad_accum_sums_several_passes_of_views_into_one_adam_step(sphere, random_denoiser, monkeypatch):
    import meshup_nb.deform as deform_module

    renders = []
    real = deform_module.render

    def counting(V, faces, cameras, config, **kwargs):
        renders.append(len(cameras))
        return real(V, faces, cameras, config, **kwargs)

    monkeypatch.setattr(deform_module, "render", counting)
    d = Deformer(sphere, ["a cube", "a cone"], [0.5, 0.5], denoiser=random_denoiser, config=_config(grad_accum=3))
    record = d.step()
    assert renders == [2, 2, 2]  # three passes of `views` renders ...
    assert d.optimizer.state[d.J]["step"] == 1  # ... and one Adam step
    assert len(record["t"]) == 3  # one timestep per pass
    with pytest.raises(ValueError, match="grad_accum=0: must be >= 1"):
        _config(grad_accum=0)


def test_grad_accum_and_timesteps_defaults_per_denoiser_and_for_old_configs(random_denoiser):
    from meshup_nb.deform_config import resolve_config

    tiny = resolve_config(DeformConfig(), random_denoiser)
    assert (tiny.grad_accum, tiny.views, tiny.guidance.timesteps) == (1, 8, "per_step")  # measured defaults
    hub = type(random_denoiser).__new__(type(random_denoiser))
    hub.__dict__.update(random_denoiser.__dict__, name="if-xl", profile=IF_PROFILE)
    paper = resolve_config(DeformConfig(), hub)
    assert paper.grad_accum * paper.views == 16  # the paper's renders per step (official: 8 x 2)
    assert paper.guidance.timesteps == "per_view"  # official code
    old = DeformConfig().to_dict()
    del old["grad_accum"], old["guidance"]["timesteps"]  # written before the fields existed
    restored = resolve_config(DeformConfig.from_dict(old), hub)
    assert (restored.grad_accum, restored.guidance.timesteps) == (1, "per_step")  # the behaviour of then


# ---- a step that fails half-way is undone (issue: exceptions inside a step) -----------------------
def _fault(monkeypatch, d, where: str, step: int, exc: type[BaseException]):
    """Make step ``step`` of ``d`` raise ``exc`` once, at ``where``: before the render or the
    guidance call, before the second pass's solve (grad_accum=2), or after the ROI accumulation or
    Adam have already changed the state."""
    from meshup_nb import deform as deform_module

    fired, calls = [], []

    def wrap(real, after: bool = False, nth: int = 1):
        def faulty(*args, **kwargs):
            if d.step_count == step - 1:
                calls.append(where)
            due = d.step_count == step - 1 and len(calls) == nth and not fired
            if due and not after:
                fired.append(where)
                raise exc(f"injected at {where}")
            result = real(*args, **kwargs)
            if due:
                fired.append(where)
                raise exc(f"injected after {where}")
            return result
        return faulty

    if where == "render":
        monkeypatch.setattr(deform_module, "render", wrap(deform_module.render))
    elif where == "solve":
        d.solver.solve = wrap(d.solver.solve, nth=2)
    elif where == "guidance":
        d._distill = wrap(d._distill)
    elif where == "accumulate":
        d.localizer.accumulate = wrap(d.localizer.accumulate, after=True)
    elif where == "adam":
        d.optimizer.step = wrap(d.optimizer.step, after=True)
    return fired


@pytest.mark.parametrize("where, exc", [("render", KeyboardInterrupt), ("solve", RuntimeError),
                                        ("guidance", MemoryError), ("accumulate", KeyboardInterrupt),
                                        ("adam", RuntimeError), ("callback", KeyboardInterrupt),
                                        ("callback", ValueError)])
def test_an_exception_inside_a_step_undoes_it_and_run_again_equals_the_uninterrupted_run(
        where, exc, monkeypatch, random_denoiser, tmp_path):
    sphere1 = icosphere(1)
    kw = dict(control={0: np.arange(10)}, denoiser=random_denoiser,
              config=_config(iterations=4, roi__warmup=0.0, checkpoint_every=100, grad_accum=2 if where == "solve" else 1))
    full = Deformer(sphere1, ["a cube", "a cone"], [0.6, 0.4], **kw).run(progress=False)
    d = Deformer(sphere1, ["a cube", "a cone"], [0.6, 0.4], checkpoint=tmp_path / "ck.pt", **kw)
    callbacks = []
    if where == "callback":
        def callback(deformer, record):
            if record["step"] == 3 and not callbacks[1:]:
                callbacks.append("fired")
                raise exc("injected in a callback")
        callbacks.append(callback)
        fired = callbacks
    else:
        fired = _fault(monkeypatch, d, where, 3, exc)
    if exc is KeyboardInterrupt:  # run() catches it, saves and returns
        with pytest.warns(RuntimeWarning, match="undone: state at step 2" if where != "callback" else "at step 3"):
            d.run(callbacks=callbacks[:1], progress=False)
        assert d.interrupted
    else:
        with pytest.raises(exc, match="injected"):
            d.run(callbacks=callbacks[:1], progress=False)
    assert fired[-1] in (where, "fired")
    done = 3 if where == "callback" else 2
    assert d.step_count == done == len(d.history)
    runs = [d]
    if exc is KeyboardInterrupt:  # the checkpoint saved at the interrupt resumes exactly too
        resumed = Deformer.resume(tmp_path / "ck.pt", source=sphere1, denoiser=random_denoiser)
        assert resumed.step_count == done
        runs.append(resumed)
    for run in runs:
        run.run(progress=False)
        assert run.step_count == 4
        assert torch.equal(run.J.detach(), full.J.detach())  # bit for bit: the same process, the same ops
        assert torch.equal(run.optimizer.state[run.J]["exp_avg_sq"], full.optimizer.state[full.J]["exp_avg_sq"])
        assert torch.equal(run.roi.sums, full.roi.sums) and torch.equal(run.roi.updates, full.roi.updates)
        assert torch.equal(run.generator.get_state(), full.generator.get_state())
        np.testing.assert_array_equal(run.vertices, full.vertices)
        assert [h["loss"] for h in run.history] == [h["loss"] for h in full.history]


def test_the_render_config_is_resolved_once_and_every_pass_renders_with_it(sphere, random_denoiser, monkeypatch):
    import meshup_nb.deform as deform_module
    from meshup_nb.render import RenderConfig

    configs = []
    real = deform_module.render
    monkeypatch.setattr(deform_module, "render", lambda V, F, cams, config, **kw: configs.append(config) or
                        real(V, F, cams, config, **kw))
    d = Deformer(sphere, ["a cube"], [1.0], denoiser=random_denoiser,
                 config=_config(grad_accum=2, render__raster_res=16, render__normals="vertex"))
    # out_res from the denoiser, the raster raised to it, the user's shading kept
    assert d.config.render == RenderConfig(raster_res=32, out_res=32, normals="vertex")
    d.step()
    d.step()
    assert len(configs) == 4 and all(c is d.config.render for c in configs)
