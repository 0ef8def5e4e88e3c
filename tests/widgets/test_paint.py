"""WeightPainter: clicks paint the active concept's map, the overlay shows it (never painted apart
from painted 0), undo/redo and the modes act per stroke, and MeshUpApp's Run uses the painted maps."""
import json

import numpy as np
import pytest

from meshup_nb.weightmaps import Brush, WeightMaps
from meshup_nb.widgets import MeshUpApp, RecordingViewer
from meshup_nb.widgets.paint import NEVER_PAINTED_COLOR, WeightPainter


@pytest.fixture
def painter(recorder, unit_sphere):
    maps = WeightMaps.constant(unit_sphere, [0.5, 0.3], ["cube", "cone"])
    return WeightPainter(recorder, maps, brush=Brush(radius=0.3))


def _lut_color(viewer: RecordingViewer, value: float) -> str:
    """The colour a VTK lookup table of len(cmap) colours over clim gives ``value``."""
    lo, hi = viewer.clim
    n = len(viewer.cmap)
    return viewer.cmap[int(np.clip(np.floor((value - lo) / (hi - lo) * n), 0, n - 1))]


def _panel(painter: WeightPainter) -> dict:
    """The panel's controls by name (building the widget)."""
    assert painter.widget is not None
    return painter._ui


def test_a_click_paints_the_overlay_where_the_pointer_was(painter, recorder, unit_sphere):
    V = unit_sphere.vertices
    top = int(np.argmax(V[:, 1]))
    recorder.simulate_pick(top)
    reach = np.linalg.norm(V - V[top], axis=1)
    changed = np.flatnonzero(recorder.scalars != recorder.scalars[int(np.argmin(V[:, 1]))])
    assert top in changed and np.all(reach[changed] <= 0.3 + 1e-9)  # only within the brush, around the click
    assert recorder.scalars[top] == pytest.approx(1.0)  # mix towards value 1 at full strength at the centre
    np.testing.assert_array_equal(recorder.scalars[changed], painter.maps.values[changed, 0])
    far = reach > 0.3
    assert _lut_color(recorder, recorder.scalars[far][0]) == NEVER_PAINTED_COLOR
    # the brush's footprint is the contour drawn on the surface, around the click
    footprint, level = recorder.contour
    np.testing.assert_array_equal(footprint, painter.maps.footprint(painter.brush, top))
    assert footprint[top] > level and np.all(footprint[far] == 0)


def test_painted_zero_and_never_painted_have_their_own_colours(painter, recorder, unit_sphere):
    top = int(np.argmax(unit_sphere.vertices[:, 1]))
    painter.set_brush(mode="subtract", falloff="constant")
    recorder.simulate_pick(top)
    assert painter.maps.values[top, 0] == 0.0 and painter.maps.painted[top, 0]
    bottom = int(np.argmin(unit_sphere.vertices[:, 1]))
    assert _lut_color(recorder, recorder.scalars[top]) != _lut_color(recorder, recorder.scalars[bottom])
    assert _lut_color(recorder, recorder.scalars[bottom]) == NEVER_PAINTED_COLOR


def test_undo_and_redo_step_through_the_strokes_and_the_overlay_follows(painter, recorder):
    ui = _panel(painter)
    assert ui["undo"].disabled and ui["redo"].disabled
    recorder.simulate_pick(0)
    first = recorder.scalars.copy()
    recorder.simulate_pick(5)
    second = recorder.scalars.copy()
    assert not np.array_equal(first, second)
    ui["undo"].click()
    np.testing.assert_array_equal(recorder.scalars, first)
    assert not ui["redo"].disabled
    ui["redo"].click()
    np.testing.assert_array_equal(recorder.scalars, second)
    painter.undo()
    painter.undo()
    assert not painter.maps.painted.any() and ui["undo"].disabled
    assert painter.undo() is False and "nothing to undo" in painter.status


@pytest.mark.parametrize("mode", ["mix", "add", "subtract", "smooth"])
def test_each_mode_set_in_the_panel_makes_the_libraries_stroke(painter, recorder, unit_sphere, mode):
    start = painter.maps.values.copy()
    start[:, 0] = np.linspace(0.0, 0.6, len(start))  # a ramp, so smoothing has something to do
    painter.maps.assign(0, start[:, 0])
    ui = _panel(painter)
    ui["mode"].value = mode
    ui["value"].value = 0.4
    ui["strength"].value = 0.5
    expected = WeightMaps.from_arrays(unit_sphere, start, ["cube", "cone"])
    expected.stroke(0, Brush(radius=0.3, strength=0.5, value=0.4, mode=mode), 7)
    recorder.simulate_pick(7)
    np.testing.assert_array_equal(painter.maps.values, expected.values)
    assert not np.array_equal(painter.maps.values, start)


def test_fill_grow_normalise_mirror_and_files_from_the_panel(painter, recorder, unit_sphere, tmp_path):
    ui = _panel(painter)
    ui["fill"].click()
    assert "click the mesh first" in ui["status"].value and not painter.maps.painted.any()
    recorder.simulate_pick(3)
    ui["value"].value = 0.8
    ui["fill"].click()  # the sphere is one component
    np.testing.assert_allclose(painter.maps.values[:, 0], 0.8)
    untouched = painter.maps.footprint(painter.brush, 3) == 0  # the first click set the cone to 0 under it
    np.testing.assert_allclose(painter.maps.values[untouched, 1], 0.2)  # auto-normalised, the painted concept locked
    painter.undo()
    ui["grow"].click()
    grown = painter.maps.values[:, 0] == 0.8
    assert 1 < grown.sum() < len(grown)
    ui["mirror"].value = True
    x = unit_sphere.vertices[:, 0]
    side = int(np.argmax(x))
    recorder.simulate_pick(side)
    mirror = painter.maps.mirror_map()[0][side]
    assert painter.maps.values[mirror, 0] == painter.maps.values[side, 0] == pytest.approx(0.8)
    painter.maps.auto_normalize = False
    painter.set_active(1)
    ui["value"].value = 1.0
    recorder.simulate_pick(side)
    assert painter.maps.values.sum(axis=1).max() > 1.0
    ui["lock"].value = True
    ui["normalize"].click()
    assert painter.maps.values.sum(axis=1).max() <= 1.0 and painter.maps.values[side, 1] == 1.0
    saved = painter.maps.values.copy()
    ui["path"].value = str(tmp_path / "maps.npz")
    ui["save"].click()
    painter.maps.assign(0, np.zeros(len(saved)), normalize=True)
    ui["load"].click()
    np.testing.assert_array_equal(painter.maps.values, saved)
    np.testing.assert_array_equal(recorder.scalars[painter.maps.painted[:, 1]], saved[painter.maps.painted[:, 1], 1])


def test_a_drag_given_point_by_point_is_one_stroke(painter, unit_sphere):
    path = [0, 5, 9]
    painter.paint(path[0])
    for v in path[1:]:
        painter.paint(v, extend=True)
    whole = WeightMaps.constant(unit_sphere, [0.5, 0.3], ["cube", "cone"])
    whole.stroke(0, painter.brush, np.array(path))
    np.testing.assert_allclose(painter.maps.values, whole.values, atol=1e-12)
    assert painter.undo() and not painter.maps.painted.any()


@pytest.fixture
def make_app(recorder, random_denoiser):
    from meshup_nb.deform import DeformConfig
    from meshup_nb.mesh import icosphere

    return lambda: MeshUpApp(icosphere(1), ["a cube", "a cone"], [0.6, 0.4], denoiser=random_denoiser,
                             viewer=recorder, config=DeformConfig(iterations=2, views=2, raster_res=64),
                             min_refresh_s=0.0)


def test_clicks_go_to_the_chosen_tool(make_app, recorder):
    app = make_app()
    recorder.simulate_pick(4)
    assert app.picker.ids(0).tolist() == [4] and not app.painter.maps.painted.any()
    app.sliders.set(0, 0.3)  # unpainted maps follow the sliders
    np.testing.assert_allclose(app.painter.maps.values[:, 0], 0.3)
    assert app.widget is not None  # builds the panel with its tool toggle
    app._ui["tool"].value = "paint"
    recorder.simulate_pick(9)
    assert app.picker.ids(0).tolist() == [4] and app.painter.maps.painted[9, 0]
    np.testing.assert_array_equal(recorder.scalars, app.painter.display_values())
    app.sliders.set(0, 0.1)  # painted maps no longer follow them
    assert app.painter.maps.values[9, 0] == 1.0


def test_run_uses_the_painted_maps_and_config_json_records_them(make_app, recorder, tmp_path):
    from meshup_nb.export import export
    from meshup_nb.painted import maps_digest

    app = make_app()
    app.run(block=True)
    assert app.deformer.weight_maps is None  # nothing painted: the sliders' scalar run
    app.set_tool("paint")
    recorder.simulate_pick(0)
    painted = app.painter.maps.values.copy()
    app.run(block=True)
    assert app.state == "finished" and app.deformer.step_count == 2
    np.testing.assert_allclose(app.deformer.weight_maps.cpu().numpy(), painted, atol=1e-7)
    config = json.loads(export(app.deformer, tmp_path / "out")["config"].read_text())
    assert config["weight_maps"]["sha256"] == maps_digest(painted)
    np.testing.assert_allclose(np.load(tmp_path / "out" / config["weight_maps"]["file"]), painted, atol=1e-7)
    # the run's ROI overlay stays under the painted map while the paint tool is on, and returns with pick
    np.testing.assert_array_equal(recorder.scalars, app.painter.display_values())
    app.overlay.update(np.linspace(0, 1, app.mesh.n_vertices), force=True)
    np.testing.assert_array_equal(recorder.scalars, app.painter.display_values())
    app.set_tool("pick")
    assert recorder.scalars is not None and not np.array_equal(recorder.scalars, app.painter.display_values())
