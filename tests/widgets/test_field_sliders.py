"""The field explorer: sliders show the blend field's own mesh at their weights, a drag previews and
the release solves exactly, Bake, Mute, even steps with the raw weights they stand for, the scrub
bar, and even keyframe grids (a tiny BlendField built from control sets, no model)."""
import asyncio

import numpy as np
import pytest
import torch

from meshup_nb.blendfield import BernsteinField, BlendField, BlendFieldError, even_grid, field_path
from meshup_nb.mesh import icosphere
from meshup_nb.widgets import FieldExplorer


def _field(n: int = 2, scales=None) -> BlendField:
    """A degree-3 field on icosphere(1) whose control sets are uniform scalings s I: its mesh is the
    source scaled by sum_alpha B_alpha(w) s_alpha. The default (two concepts) is 2 - w_1^3: the
    shape changes little until w_1 nears 1, so equal steps in w are far from equal shape steps."""
    mesh = icosphere(1)
    field = BernsteinField(n, 3, mesh.n_faces)
    scales = [2.0, 2.0, 2.0, 1.0] if scales is None else scales
    with torch.no_grad():
        for k, s in enumerate(scales):
            field.control[k] = s * torch.eye(3)
    return BlendField(field, mesh, names=[f"c{j}" for j in range(n)])


@pytest.fixture
def field2():
    return _field()


@pytest.fixture
def field3():
    # ten control sets over three concepts: corners 2, 1 and 0.5 times the source, the rest 1.5
    scales = [1.5] * 10
    f = _field(3, scales)
    with torch.no_grad():
        for j, s in enumerate((2.0, 1.0, 0.5)):
            f.field.control[f.field.corner_index(j)] = s * torch.eye(3)
    return f


def test_a_slider_shows_the_field_mesh_at_its_weights_not_an_interpolation(recorder, field2):
    ex = FieldExplorer(recorder, field2)
    np.testing.assert_array_equal(recorder.vertices, field2.vertices([0.5, 0.5]))  # the field's default weights
    ex.sliders.sliders[0].value = 0.3  # a user's drag; the other slider gives way (the field's simplex)
    assert ex.weights == ex.shown_weights == [0.3, 0.7]
    np.testing.assert_array_equal(recorder.vertices, field2.vertices([0.3, 0.7]))
    corners = 0.3 * field2.vertices([1.0, 0.0]) + 0.7 * field2.vertices([0.0, 1.0])
    assert np.abs(recorder.vertices - corners).max() > 0.1  # what interpolated keyframes would show
    assert not recorder.previewing  # no event loop here: every move is drawn exact and in full


def test_a_drag_previews_and_the_release_solves_exactly(recorder, field2):
    ex = FieldExplorer(recorder, field2, settle_after_s=0.01, preview_every_s=3600.0)
    before = ex.solves

    async def drag():
        for v in (0.4, 0.3, 0.2):
            ex.sliders.sliders[0].value = v
        # the first move was solved and drawn coarse; the throttle dropped the others
        assert recorder.previewing and ex.solves == before + 1
        assert ex.shown_weights == [0.4, 0.6] and ex.weights == [0.2, 0.8]
        np.testing.assert_array_equal(recorder.vertices, field2.vertices([0.4, 0.6]))
        await asyncio.sleep(0.05)

    asyncio.run(drag())
    assert ex.solves == before + 2 and not recorder.previewing  # the release: one exact solve, in full
    assert ex.shown_weights == [0.2, 0.8]
    np.testing.assert_array_equal(recorder.vertices, field2.vertices([0.2, 0.8]))
    assert "exact" in ex.status.value


def test_calls_from_a_cell_show_the_exact_mesh_even_while_a_loop_runs(recorder, field2):
    ex = FieldExplorer(recorder, field2, settle_after_s=3600.0, preview_every_s=3600.0)

    async def cell():
        ex.sliders.sliders[0].value = 0.4  # a drag's move...
        assert recorder.previewing
        ex.set([0.7, 0.3])  # ...and a cell's call, which is exact at once however soon it comes
        assert not recorder.previewing and ex.shown_weights == [0.7, 0.3] and "exact" in ex.status.value
        ex.mode.value = "even"  # the mode's toggle is a control like a drag
        ex.goto(2)
        assert ex.position.value == 2 and not recorder.previewing
        np.testing.assert_array_equal(recorder.vertices, field2.vertices(ex.even_weights()[2]))

    asyncio.run(cell())


def test_weights_off_the_field_simplex_are_refused(recorder, field2):
    ex = FieldExplorer(recorder, field2)
    with pytest.raises(BlendFieldError, match="sum to 0.9"):
        ex.show([0.5, 0.4])
    with pytest.raises(TypeError, match="BlendExplorer"):
        FieldExplorer(recorder, object())


def test_bake_adds_a_gallery_keyframe_with_the_current_weights(recorder, field2):
    ex = FieldExplorer(recorder, field2)
    ex.set([0.25, 0.75])
    box = ex.widget
    assert "0 BSD steps" in box.children[-3].value and ex.refine.disabled  # a loaded field: k = 0 only, said so
    ex.bake_button.click()
    assert len(ex.gallery) == 1 and ex.baked == {0: None}
    np.testing.assert_array_equal(ex.gallery.weights[0], [0.25, 0.75])
    np.testing.assert_allclose(ex.gallery.vertices[0], field2.vertices([0.25, 0.75]), rtol=0, atol=1e-6)
    assert ex.gallery.captions[0] == "c0 0.25 · c1 0.75"
    ex.set([0.9, 0.1])
    ex.gallery.select(0)  # the baked keyframe's thumbnail, clicked
    np.testing.assert_allclose(recorder.vertices, field2.vertices([0.25, 0.75]), rtol=0, atol=1e-6)
    with pytest.raises(BlendFieldError, match="needs the Deformer"):
        ex.bake(3)
    assert len(ex.gallery) == 1


def test_bake_refines_by_bsd_steps_with_the_deformer(recorder, random_denoiser):
    from meshup_nb.blendfield import FieldConfig
    from meshup_nb.deform import DeformConfig, Deformer

    config = DeformConfig(iterations=2, views=2, raster_res=64, field=FieldConfig(degree=2))
    d = Deformer(icosphere(1), ["a cube", "a cone"], denoiser=random_denoiser, config=config).run(progress=False)
    ex = FieldExplorer(recorder, d)
    assert not ex.refine.disabled
    ex.set([0.6, 0.4])
    k = ex.bake(1)
    run = ex.baked[k]
    assert run.step_count == 1 and run.weights == [0.6, 0.4]
    np.testing.assert_allclose(ex.gallery.vertices[k], run.result_vertices(), rtol=0, atol=1e-6)
    assert ex.gallery.captions[k].endswith("+1 steps")
    assert np.abs(run.result_vertices() - d.field_mesh([0.6, 0.4])).max() > 0  # the step changed the field's mesh


def test_mute_holds_a_concept_at_zero_and_renormalises_the_others(recorder, field3):
    ex = FieldExplorer(recorder, field3)
    ex.set([0.2, 0.5, 0.3])
    assert ex.mute(1) == [0.4, 0.0, 0.6]
    assert ex.sliders.sliders[1].disabled and ex.sliders.mute_buttons[1].value
    np.testing.assert_array_equal(recorder.vertices, field3.vertices([0.4, 0.0, 0.6]))
    ex.sliders.sliders[0].value = 0.7  # the muted one takes no share of what the others give way
    assert ex.weights == [0.7, 0.0, 0.3]
    with pytest.raises(ValueError, match="c1 is muted"):
        ex.sliders.set(1, 0.2)
    ex.sliders.mute_buttons[0].value = True  # the toggle
    assert ex.weights == [0.0, 0.0, 1.0]
    ex.sliders.mute_buttons[2].value = True  # the last one cannot be muted: the toggle springs back
    assert not ex.sliders.mute_buttons[2].value and "cannot mute c2" in ex.sliders.remainder_label.value
    ex.mute(1, False)
    assert not ex.sliders.sliders[1].disabled and ex.weights == [0.0, 0.0, 1.0]
    ex.sliders.sliders[1].value = 0.25
    assert ex.weights == [0.0, 0.25, 0.75]


def test_even_mode_steps_by_shape_change_and_shows_the_raw_weights(recorder, field2):
    ex = FieldExplorer(recorder, field2, steps=8)
    ex.mode.value = "even"
    shown = []
    for k in range(9):
        ex.position.value = k
        shown.append(ex.shown_weights)
        assert f"step {k}/8" in ex.stands_for.value
    shown = np.array(shown)
    expected = field_path(field2).even_weights(8)
    np.testing.assert_allclose(shown, expected, rtol=0, atol=1e-12)
    assert np.all(np.diff(shown[:, 1]) > 0)  # monotone along the path c0 -> c1
    np.testing.assert_array_equal(shown[[0, -1]], [[1.0, 0.0], [0.0, 1.0]])
    # the scale is 2 - w_1^3: half its change is done at w_1 = 0.5^(1/3), where the even slider's middle is
    assert shown[4, 1] == pytest.approx(0.5 ** (1 / 3), abs=0.03)
    ex.position.value = 7
    assert f"c1 {expected[7, 1]:.3f}" in ex.stands_for.value
    assert ex.sliders.weights[1] == pytest.approx(expected[7, 1], abs=0.006)  # the sliders show it, rounded
    np.testing.assert_array_equal(recorder.vertices, field2.vertices(expected[7]))
    np.testing.assert_allclose(ex.even_weights(), expected, rtol=0, atol=1e-12)
    ex.mode.value = "raw"  # the same position, now an equal step in w
    np.testing.assert_allclose(ex.shown_weights, [1 / 8, 7 / 8], atol=1e-12)


def test_the_scrub_bar_plays_the_path(recorder, field3):
    ex = FieldExplorer(recorder, field3, steps=4)
    raw = ex.path_weights("raw")
    np.testing.assert_allclose(raw[[0, 2, 4]], np.eye(3), atol=1e-12)  # through the corners in order
    for k in (1, 2, 3, 4, 0):
        ex.play.value = k  # what a Play tick does (and its loop back to the start)
        assert ex.position.value == k
        np.testing.assert_allclose(ex.shown_weights, raw[k], atol=1e-12)
        np.testing.assert_array_equal(recorder.vertices, field3.vertices(raw[k]))
    ex.mute(1)
    ex.play.value = 1  # the path now leaves the muted concept out: c0 -> c2
    np.testing.assert_allclose(ex.shown_weights, [0.75, 0.0, 0.25], atol=1e-12)


def test_even_grid_lays_keyframes_out_evenly_in_shape_space(field2, tmp_path):
    from meshup_nb.blendfield import step_ratio
    from meshup_nb.keyframes import KeyframeSet, simplex_grid

    grid = even_grid(field2, k=4)
    np.testing.assert_allclose(grid, field_path(field2).even_weights(4), rtol=0, atol=1e-12)
    shape = lambda w: field2.vertices(w.numpy())  # noqa: E731
    assert step_ratio(shape, grid) < step_ratio(shape, simplex_grid(2, 4)[::-1]) / 3
    keyframes = KeyframeSet(field2.source, ["a cube", "a cone"], grid, tmp_path / "even")
    np.testing.assert_array_equal(keyframes.weights, grid)


def test_the_app_sliders_explore_a_trained_field_without_starting_a_new_run(recorder, sphere, random_denoiser):
    from meshup_nb.blendfield import FieldConfig
    from meshup_nb.deform import DeformConfig
    from meshup_nb.widgets import MeshUpApp

    config = DeformConfig(iterations=4, views=2, raster_res=64, field=FieldConfig(degree=2))
    app = MeshUpApp(sphere, ["a cube", "a cone"], denoiser=random_denoiser, config=config, viewer=recorder,
                    min_refresh_s=0.0)
    assert app.sliders.total == "one"  # the field's simplex
    app.run(2, block=True)
    paused = app.deformer
    app.sliders.set(0, 0.2)
    np.testing.assert_array_equal(recorder.vertices, paused.field_mesh([0.2, 0.8], source_units=False))
    app.run(block=True)  # Continue: the same field, not a new run from the moved sliders
    assert app.deformer is paused and paused.step_count == 4
