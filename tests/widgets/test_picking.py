"""Control-vertex selection: picks, brush, per-concept colours, and the id files the CLI reads."""
import json

import numpy as np
import pytest

from meshup_nb.mesh import Mesh
from meshup_nb.widgets import ControlPicker, PickingUnavailableError, RecordingViewer, read_vertex_ids


@pytest.fixture
def picker(recorder, unit_sphere):
    recorder.set_mesh(unit_sphere.vertices, unit_sphere.faces)
    return ControlPicker(recorder, unit_sphere.vertices, unit_sphere.faces, ["a cube", "a cone"])


def test_clicks_add_to_the_active_concept_and_draw_its_colour(picker, recorder):
    recorder.simulate_pick(5)
    recorder.simulate_pick(7)
    picker.active = 1
    recorder.simulate_pick(9)
    assert picker.ids(0).tolist() == [5, 7] and picker.ids(1).tolist() == [9]
    ids, color = recorder.markers["concept0"]
    assert ids.tolist() == [5, 7] and color == picker.colors[0]
    assert recorder.markers["concept1"][1] == picker.colors[1] != picker.colors[0]
    assert recorder.names()[-2:] == ["set_markers", "refresh"]  # every change is drawn at once
    assert {c: v.tolist() for c, v in picker.control().items()} == {0: [5, 7], 1: [9]}


def test_remove_mode_and_clear(picker, recorder):
    picker.add(0, [1, 2, 3])
    picker.mode = "remove"
    recorder.simulate_pick(2)
    assert picker.ids(0).tolist() == [1, 3]
    picker.add(1, [4])
    picker.clear(0)
    assert picker.ids(0).size == 0 and "concept0" not in recorder.markers
    assert picker.control().keys() == {1}
    picker.clear()
    assert picker.control() == {}


def test_brush_radius_zero_is_the_vertex_and_euclidean_is_a_ball(picker, unit_sphere):
    V = unit_sphere.vertices
    assert picker.within(11, 0.0).tolist() == [11]
    ball = np.flatnonzero(np.linalg.norm(V - V[11], axis=1) <= 0.3)
    np.testing.assert_array_equal(picker.within(11, 0.3, "euclidean"), ball)


def test_geodesic_brush_stays_inside_the_ball_and_grows_with_the_radius(picker):
    # an edge path is never shorter than the straight line: geodesic region within the ball
    for r in (0.1, 0.25, 0.5):
        geo, ball = picker.within(0, r, "geodesic"), picker.within(0, r, "euclidean")
        assert set(geo) <= set(ball) and 0 in geo
    assert set(picker.within(0, 0.1)) < set(picker.within(0, 0.25))


def test_geodesic_brush_does_not_jump_a_gap_but_euclidean_does(recorder):
    # two parallel triangles strips 0.05 apart: one brush must not cross to the other strip
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 0.05], [1, 0, 0.05], [0, 1, 0.05]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    recorder.set_mesh(V, F)
    p = ControlPicker(recorder, V, F, ["a cube"])
    assert p.within(0, 0.2, "geodesic").tolist() == [0]
    assert p.within(0, 0.2, "euclidean").tolist() == [0, 3]


def test_click_brushes_with_the_current_radius(picker):
    picker.radius, picker.metric = 0.3, "euclidean"
    picker.handle_pick(4)
    np.testing.assert_array_equal(picker.ids(0), picker.within(4, 0.3, "euclidean"))


def test_nearest_vertex_of_a_point(picker, unit_sphere):
    top = picker.nearest([0, 1, 0])
    assert top == int(np.argmax(unit_sphere.vertices[:, 1]))


@pytest.mark.parametrize("suffix", [".txt", ".json", ".npy"])
def test_save_and_load_round_trip_in_the_cli_formats(picker, tmp_path, suffix, unit_sphere):
    from meshup_nb.cli import _read_ids

    picker.add(1, [3, 14, 15, 92])
    path = picker.save(tmp_path / f"ids{suffix}", concept=1)
    # what `--control 1:FILE` reads, whatever the default numbering: the file states its own
    for default in ("file", "geometry"):
        np.testing.assert_array_equal(_read_ids(str(path), unit_sphere, default), [3, 14, 15, 92])
    picker.load(path, concept=0)
    np.testing.assert_array_equal(picker.ids(0), [3, 14, 15, 92])


def test_txt_file_is_one_id_per_line_and_whitespace_files_load(picker, tmp_path):
    picker.add(0, [2, 10])
    assert picker.save(tmp_path / "a.txt", 0).read_text() == "# meshup-nb control vertices, numbering: geometry\n2\n10\n"
    (tmp_path / "b.txt").write_text("4 5\n6,7\n")
    assert read_vertex_ids(tmp_path / "b.txt").tolist() == [4, 5, 6, 7]
    (tmp_path / "c.json").write_text(json.dumps([1, 2]))
    assert read_vertex_ids(tmp_path / "c.json").tolist() == [1, 2]


def test_bad_ids_and_concepts_are_refused_with_the_valid_range(picker, tmp_path):
    with pytest.raises(ValueError, match=r"out of range .* 0\.\.161"):
        picker.add(0, [162])
    with pytest.raises(IndexError, match="2 concepts"):
        picker.add(2, [0])
    with pytest.raises(ValueError, match="no control vertices"):
        picker.save(tmp_path / "empty.txt", 0)
    (tmp_path / "bad.txt").write_text("1 two 3")
    with pytest.raises(ValueError, match="integer vertex ids"):
        picker.load(tmp_path / "bad.txt")


def test_a_viewer_that_cannot_pick_gets_a_clear_message(unit_sphere):
    viewer = RecordingViewer(can_pick=False, backend="client")
    p = ControlPicker(viewer, unit_sphere.vertices, unit_sphere.faces, ["a cube"])
    assert not p.interactive and "'server'" in p.status and "client" in p.status
    with pytest.raises(PickingUnavailableError, match="backend='server'"):
        ControlPicker(viewer, unit_sphere.vertices, unit_sphere.faces, ["a cube"], interactive=True)
    p.add(0, [1])  # code picks still work
    assert viewer.markers["concept0"][0].tolist() == [1]


def test_widget_controls_drive_the_state(picker, recorder, tmp_path):
    ui = picker.widget and picker._ui
    ui["concept"].value = 1
    ui["mode"].value = "add"
    ui["radius"].value = 0.0
    recorder.simulate_pick(8)
    assert picker.ids(1).tolist() == [8]
    ui["path"].value = str(tmp_path / "c1.npy")
    ui["save"].click()
    assert np.load(tmp_path / "c1.npy")["geometry"].tolist() == [8]
    ui["clear"].click()
    assert picker.ids(1).size == 0
    ui["load"].click()
    assert picker.ids(1).tolist() == [8] and "loaded 1" in ui["status"].value


def test_picks_on_a_loaded_mesh_are_geometry_ids(recorder, tmp_path, seamed_cube):
    V, F, uv, tex = seamed_cube
    mesh = Mesh.from_arrays(V, F, uv=uv, texture=tex)  # 24 file vertices weld to 8 corners
    p = ControlPicker(recorder, mesh.vertices, mesh.faces, ["a cube"])
    p.add(0, mesh.to_geometry_ids([0, 5, 23]))
    assert p.ids(0).max() < 8


def test_a_missed_click_says_so_and_a_hit_reports_the_brush(picker, recorder):
    recorder.simulate_miss()
    assert picker.control() == {} and "missed the mesh" in picker.status
    picker.radius = 0.0
    recorder.simulate_pick(4)
    assert "vertex 4" in picker.status and "+1" in picker.status


def test_brush_preview_shows_what_a_click_would_cover_without_selecting(picker, recorder, unit_sphere):
    assert picker.preview_brush().size == 0  # nothing clicked yet: nothing to preview
    recorder.simulate_pick(0)
    picker.radius = 0.4
    region = picker.preview_brush()
    np.testing.assert_array_equal(region, picker.within(0, 0.4))
    assert recorder.markers["brush"][0].tolist() == region.tolist() and len(region) > 1
    assert picker.ids(0).tolist() == [0] and f"covers {len(region)} vertices" in picker.status


def test_the_radius_slider_previews_the_brush(picker, recorder):
    ui = picker.widget and picker._ui
    recorder.simulate_pick(3)
    ui["radius"].value = 0.3
    assert len(recorder.markers["brush"][0]) == len(picker.within(3, 0.3)) > 1
    assert f"(of {picker.n_vertices})" in ui["counts"].value
