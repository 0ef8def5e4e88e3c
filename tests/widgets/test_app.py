"""MeshUpApp: background runs that keep the caller free, Run/Pause/Stop, resumability."""
import asyncio
import threading

import numpy as np
import pytest

from meshup_nb.deform import Deformer
from meshup_nb.widgets import MeshUpApp


@pytest.fixture
def make_app(recorder, sphere, random_denoiser, small_config):
    def make(**kw):
        kw.setdefault("config", small_config)
        return MeshUpApp(sphere, ["a cube", "a cone"], [0.6, 0.4], denoiser=random_denoiser, viewer=recorder,
                         refresh_every=2, min_refresh_s=0.0, **kw)
    return make


def test_a_full_run_shows_the_final_result(make_app, recorder):
    app = make_app()
    app.run(block=True)
    assert app.state == "finished" and app.deformer.step_count == 6
    np.testing.assert_array_equal(recorder.vertices, app.deformer.result_vertices(source_units=False).astype(np.float32))
    names = recorder.names()
    last_move = len(names) - 1 - names[::-1].index("set_positions")
    assert names[last_move + 1] == "reset_camera"  # the result is framed, whatever its new size
    assert "showing the result" in (app.widget and app._ui["status"].value)


def test_run_returns_at_once_and_the_caller_stays_free(make_app):
    app = make_app()
    app.run(50)
    assert app.running and app.state == "running"
    assert threading.current_thread() is threading.main_thread()  # this thread carries on
    app.stop()
    app.wait()
    assert app.state == "stopped" and 1 <= app.deformer.step_count < 50


def test_pause_then_continue_equals_one_uninterrupted_run(make_app, sphere, random_denoiser, small_config):
    app = make_app()
    app.run()
    app.pause()
    app.wait()
    assert app.state == "paused" and 1 <= app.deformer.step_count < 6
    paused_deformer = app.deformer
    app.run(block=True)  # Continue
    assert app.deformer is paused_deformer and app.state == "finished"
    straight = Deformer(app.mesh, ["a cube", "a cone"], [0.6, 0.4], denoiser=random_denoiser, config=small_config)
    straight.run(progress=False)
    np.testing.assert_allclose(app.deformer.vertices, straight.vertices, atol=1e-6)


def test_stop_leaves_a_resumable_deformer_and_the_next_run_is_new(make_app):
    app = make_app()
    app.run(2, block=True)
    assert app.state == "paused"
    app.stop()
    assert app.state == "stopped"
    d = app.deformer
    d.run(progress=False)  # resumable as it is
    assert d.step_count == 6
    app.sliders.set(0, 0.2)
    app.run(1, block=True)
    assert app.deformer is not d and app.deformer.weights == [0.2, 0.4]


def test_changed_weights_while_paused_start_a_new_run(make_app):
    app = make_app()
    app.run(1, block=True)
    first = app.deformer
    app.sliders.set(1, 0.1)
    assert "Run starts a new run" in (app.widget and app._ui["status"].value)
    app.run(1, block=True)
    assert app.deformer is not first and app.deformer.weights == [0.6, 0.1]


def test_picks_localise_the_run_and_the_roi_overlay_follows(make_app, recorder):
    app = make_app()
    app.picker.brush(0, app.picker.nearest([0, 0.5, 0]), radius=0.3)
    picked = app.picker.ids(0)
    app.run(block=True)
    d = app.deformer
    np.testing.assert_array_equal(d.concepts[0].control, picked)
    assert d.concepts[1].control is None
    assert app.overlay_concept == 0 and app.overlay.refreshes >= 2
    np.testing.assert_allclose(recorder.scalars, d.roi_map(0))  # the final map is on the mesh
    assert recorder.contour[1] == d.config.roi.threshold


def test_refreshes_run_on_the_event_loop_thread_while_the_run_goes_on(make_app, recorder):
    app = make_app()
    threads = []
    original = app.refresh

    def spy():
        threads.append((threading.current_thread(), app.running))
        original()

    app.refresh = spy

    async def main():
        app.run()  # from inside a running loop, as from a notebook cell
        ticks = 0
        while app.running:
            ticks += 1
            await asyncio.sleep(0.005)
        await app.wait_async()
        return ticks

    ticks = asyncio.run(main())
    assert ticks > 1  # the loop kept turning during the run
    assert any(running for _, running in threads)  # scheduled by the worker, not only by wait_async
    assert all(t is threading.main_thread() for t, _ in threads)
    assert app.state == "finished"


def test_buttons_drive_the_run(make_app):
    app = make_app()
    ui = app.widget and app._ui
    assert not ui["run"].disabled and ui["pause"].disabled and ui["stop"].disabled
    ui["run"].click()
    assert ui["run"].disabled and not ui["pause"].disabled
    ui["pause"].click()
    app.wait()
    assert app.state == "paused" and ui["run"].description == "Continue"
    ui["stop"].click()
    assert app.state == "stopped" and ui["stop"].disabled
    assert ui["progress"].value == app.deformer.step_count
    assert ui["plot"].value[:4] == b"\x89PNG"


def test_a_failing_run_is_reported(make_app):
    app = make_app()
    app.new_deformer()

    def broken():
        raise RuntimeError("boom")

    app.deformer.step = broken
    app.run()
    with pytest.raises(RuntimeError, match="boom"):
        app.wait()
    assert app.state == "error" and "boom" in (app.widget and app._ui["status"].value)


def test_running_mean_is_a_trailing_window_mean():
    from meshup_nb.widgets.app import running_mean

    np.testing.assert_allclose(running_mean(np.array([2.0, 4.0, 6.0, 8.0]), 2), [2.0, 3.0, 5.0, 7.0])
    np.testing.assert_allclose(running_mean(np.array([1.0, 3.0]), 10), [1.0, 2.0])


def test_loss_plot_smooths_the_noisy_terms_and_gives_the_regulariser_its_own_axis(make_app):
    app = make_app()
    app.run(block=True)
    fig = app.loss_figure(smoothing=3)
    loss_ax, reg_ax = fig.axes
    raw_sds, smooth_sds = loss_ax.lines[2].get_ydata(), loss_ax.lines[3].get_ydata()
    history = app.deformer.history
    np.testing.assert_allclose(raw_sds, [h["sds"] for h in history])
    assert np.ptp(smooth_sds) <= np.ptp(raw_sds)
    reg = [h["reg"] * app.deformer.config.reg_weight for h in history]
    np.testing.assert_allclose(reg_ax.lines[0].get_ydata(), reg)
    assert "mean of 3" in loss_ax.get_legend().get_texts()[0].get_text()


def test_a_textured_source_is_shown_textured_with_a_toggle(recorder, random_denoiser, small_config, seamed_cube):
    from meshup_nb.mesh import Mesh

    V, F, uv, tex = seamed_cube
    app = MeshUpApp(Mesh.from_arrays(V, F, uv=uv, texture=tex), ["a cube"], [1.0], denoiser=random_denoiser,
                    viewer=recorder, config=small_config)
    ui = app.widget and app._ui
    assert recorder.texture_shown and ui["texture"].value and not ui["texture"].disabled
    ui["texture"].value = False
    assert not recorder.texture_shown


# ---- arguments are checked where they are given (issue: Python API inputs) -------------------------
def test_a_boolean_mask_is_a_mask_and_fractional_ids_are_refused(recorder, sphere, random_denoiser, small_config):
    mask = np.arange(sphere.n_vertices) < 10
    app = MeshUpApp(sphere, ["a cube"], control={0: mask}, denoiser=random_denoiser, viewer=recorder,
                    config=small_config)
    np.testing.assert_array_equal(app.picker.ids(0), np.arange(10))  # not the ids [0, 1] of False/True
    with pytest.raises(ValueError, match=r"control of concept 0: vertex ids must be whole numbers, got \[0.5, 1.7\]"):
        MeshUpApp(sphere, ["a cube"], control={0: [0.5, 1.7]}, denoiser=random_denoiser, viewer=recorder)
    with pytest.raises(ValueError, match=r"boolean mask needs the shape \(162 \(one per vertex\),\), got \(10,\)"):
        MeshUpApp(sphere, ["a cube"], control={0: mask[:10]}, denoiser=random_denoiser, viewer=recorder)


@pytest.mark.parametrize("kw, error, message", [
    (dict(config="fast"), TypeError, "config must be a DeformConfig .* got str 'fast'"),
    (dict(control=[0, 1, 2]), TypeError, r"control must be a dict \{concept index: vertex ids\}, got a list"),
    (dict(control={"0": [1]}), TypeError, "control keys are concept indices .* got '0'"),
    (dict(weights=0.5), TypeError, r"weights must be a list .* for one target write \[0.5\]"),
    (dict(device="cuda:7"), ValueError, "device 'cuda:7'"),
    (dict(denoiser=3), TypeError, "denoiser must be a Denoiser or a model name"),
    (dict(source=None), TypeError, "source must be a Mesh, a mesh file path or a trimesh.Trimesh, got None"),
])
def test_wrong_arguments_are_named_at_construction(recorder, sphere, random_denoiser, kw, error, message,
                                                   monkeypatch):
    import torch

    monkeypatch.setattr(torch.version, "cuda", None)  # a CPU build, whatever this machine has
    args = dict(source=sphere, concepts=["a cube"], weights=None, denoiser=random_denoiser, viewer=recorder) | kw
    with pytest.raises(error, match=message):
        MeshUpApp(args.pop("source"), args.pop("concepts"), args.pop("weights"), **args)


def test_run_with_a_bad_count_is_refused_and_leaves_the_state_alone(make_app):
    app = make_app()
    for bad in (-1, float("nan"), 2.5):
        with pytest.raises(ValueError, match=r"run\(.*\): iterations is the number of further steps"):
            app.run(bad)
        assert app.state == "idle" and not app.running and app.deformer is None
    app.run(1, block=True)
    assert app.state == "paused" and app.deformer.step_count == 1
