"""The PyVista viewer off screen (EGL, no X server): simulated clicks, overlay scalars, contour,
markers, screenshots, and the backend rules for picking."""
import numpy as np
import pytest

from meshup_nb.widgets import (
    ControlPicker,
    PickingUnavailableError,
    PyVistaViewer,
    RecordingViewer,
    ROIOverlay,
    Viewer,
    default_backend,
)


@pytest.fixture
def viewer(unit_sphere):
    v = PyVistaViewer(backend="offscreen", window_size=(320, 320))
    v.set_mesh(unit_sphere.vertices, unit_sphere.faces)
    yield v
    v.close()


def _front_vertices(viewer, unit_sphere, k=5):
    """Vertices facing the camera, well inside the silhouette."""
    cam = np.asarray(viewer.plotter.camera.position)
    n = unit_sphere.vertices / np.linalg.norm(unit_sphere.vertices, axis=1, keepdims=True)
    facing = n @ ((cam - 0) / np.linalg.norm(cam))
    return np.argsort(-facing)[:k]


def test_both_viewers_satisfy_the_protocol(viewer):
    assert isinstance(viewer, Viewer) and isinstance(RecordingViewer(), Viewer)


def test_a_simulated_click_returns_the_vertex_under_the_cursor(viewer, unit_sphere):
    got = []
    viewer.on_pick(got.append)
    viewer.screenshot()  # the first render places the camera
    targets = _front_vertices(viewer, unit_sphere)
    for vid in targets:
        x, y = viewer.display_position(vid)
        viewer.plotter.iren._mouse_left_button_click(x, y)
    assert got == [int(v) for v in targets]


def test_a_click_off_the_mesh_picks_nothing_and_reports_a_miss(viewer):
    got, missed = [], []
    viewer.on_pick(got.append, on_miss=lambda: missed.append(True))
    viewer.screenshot()
    viewer.plotter.iren._mouse_left_button_click(2, 2)
    assert got == [] and missed == [True]
    viewer.plotter.iren._mouse_left_button_click(160, 160)
    assert len(got) == 1 and missed == [True]


def test_clicks_feed_the_picker_and_its_markers(viewer, unit_sphere):
    picker = ControlPicker(viewer, unit_sphere.vertices, unit_sphere.faces, ["a cube", "a cone"])
    assert picker.interactive
    viewer.screenshot()
    vid = int(_front_vertices(viewer, unit_sphere, 1)[0])
    viewer.plotter.iren._mouse_left_button_click(*viewer.display_position(vid))
    assert picker.ids(0).tolist() == [vid]
    markers = viewer.plotter.actors["markers:concept0"].mapper.dataset
    np.testing.assert_allclose(markers.points, unit_sphere.vertices[[vid]], atol=1e-6)


def test_the_roi_overlay_updates_the_mesh_scalars_and_contour(viewer, unit_sphere):
    overlay = ROIOverlay(viewer, threshold=0.8)
    y = unit_sphere.vertices[:, 1]
    roi = (y - y.min()) / np.ptp(y)
    before = viewer.screenshot()
    overlay.update(roi)
    np.testing.assert_allclose(viewer.scalars, roi)
    mesh = viewer.plotter.actors["mesh"].mapper
    assert tuple(mesh.scalar_range) == (0.0, 1.0)
    assert viewer.contour_points > 0
    after = viewer.screenshot()
    assert np.abs(after.astype(int) - before.astype(int)).sum() > 0
    overlay.set_mode("mask")
    np.testing.assert_array_equal(viewer.scalars, (roi >= 0.8).astype(float))
    assert viewer.contour_points == 0
    overlay.set_mode("off")
    assert np.isnan(viewer.scalars).all()


def test_positions_move_the_mesh_and_its_markers(viewer, unit_sphere):
    viewer.set_markers("c", [3, 4], color="red")
    V = unit_sphere.vertices * 0.5
    viewer.set_positions(V)
    np.testing.assert_allclose(viewer.positions, V)
    np.testing.assert_allclose(viewer.plotter.actors["markers:c"].mapper.dataset.points, V[[3, 4]], atol=1e-6)
    viewer.set_markers("c", [], color="red")
    assert not viewer.plotter.actors["markers:c"].visibility


def test_screenshots_follow_camera_moves(viewer):
    a = viewer.screenshot()
    viewer.plotter.camera.azimuth += 90
    b = viewer.screenshot()
    assert a.shape == (320, 320, 3) and (a != 255).any()
    assert np.abs(a.astype(int) - b.astype(int)).sum() > 0


@pytest.mark.parametrize("backend", ["client", "static"])
def test_backends_that_cannot_pick_say_how_to_switch(backend):
    v = PyVistaViewer(backend=backend, window_size=(64, 64))
    assert not v.can_pick
    with pytest.raises(PickingUnavailableError, match=r"backend='server'.*MESHUP_NB_VIEWER=server"):
        v.on_pick(print)
    v.close()


def test_default_backend_and_its_override(monkeypatch):
    monkeypatch.delenv("MESHUP_NB_VIEWER", raising=False)
    assert default_backend() == "offscreen"  # not inside a kernel
    monkeypatch.setenv("MESHUP_NB_VIEWER", "server")
    assert default_backend() == "server"
    monkeypatch.setenv("MESHUP_NB_VIEWER", "webgl")
    with pytest.raises(ValueError, match="MESHUP_NB_VIEWER='webgl'"):
        default_backend()


def test_static_widget_is_the_current_image(viewer, unit_sphere):
    v = PyVistaViewer(backend="static", window_size=(64, 64))
    v.set_mesh(unit_sphere.vertices, unit_sphere.faces)
    image = v.widget()
    first = image.value
    v.set_scalars(np.ones(len(unit_sphere.vertices)))
    v.refresh()
    assert image.value[:4] == b"\x89PNG" and image.value != first
    v.close()


def test_a_textured_mesh_shows_its_texture_and_the_toggle_hides_it(seamed_cube):
    from meshup_nb.mesh import Mesh

    V, F, uv, tex = seamed_cube
    mesh = Mesh.from_arrays(V, F, uv=uv, texture=tex)  # 24 file vertices weld to 8 corners
    v = PyVistaViewer(backend="offscreen", window_size=(160, 160))
    try:
        v.set_mesh(mesh.vertices, mesh.faces, corner_uv=mesh.corner_uv(), texture=mesh.texture)
        assert v.n_vertices == 8 and v.texture_shown
        textured = v.screenshot().astype(int)
        v.show_texture(False)
        plain = v.screenshot().astype(int)
        assert not v.texture_shown
        # the random texture gives many colours; the plain grey cube only a few shades
        assert len(np.unique(textured.reshape(-1, 3), axis=0)) > 4 * len(np.unique(plain.reshape(-1, 3), axis=0))
        v.show_texture(True)
        np.testing.assert_array_equal(v.screenshot(), textured)
        # per-vertex data still addresses the 8 welded vertices
        v.set_scalars(np.linspace(0, 1, 8))
        np.testing.assert_allclose(v.scalars, np.linspace(0, 1, 8))
        v.set_positions(mesh.vertices * 2)
        np.testing.assert_allclose(v.positions, mesh.vertices * 2)
        np.testing.assert_allclose(v.plotter.actors["mesh"].mapper.dataset.points, (mesh.vertices * 2)[mesh.faces.ravel()])
    finally:
        v.close()


def test_clicks_on_a_textured_mesh_return_welded_vertex_ids(seamed_cube):
    from meshup_nb.mesh import Mesh

    V, F, uv, tex = seamed_cube
    mesh = Mesh.from_arrays(V, F, uv=uv, texture=tex)
    v = PyVistaViewer(backend="offscreen", window_size=(320, 320))
    try:
        v.set_mesh(mesh.vertices, mesh.faces, corner_uv=mesh.corner_uv(), texture=mesh.texture)
        got = []
        v.on_pick(got.append)
        v.screenshot()
        v.plotter.iren._mouse_left_button_click(160, 160)
        assert len(got) == 1 and 0 <= got[0] < 8
    finally:
        v.close()


def test_cluster_vertices_keeps_a_subset_within_the_face_budget():
    from meshup_nb.mesh import icosphere
    from meshup_nb.mesh.simplify import cluster_vertices

    m = icosphere(4)  # 5120 faces
    keep, faces = cluster_vertices(m.vertices, m.faces, 600)
    assert 200 < len(faces) <= 600 and faces.max() == len(keep) - 1
    assert len(np.unique(keep)) == len(keep) and keep.max() < len(m.vertices)
    assert (faces[:, 0] != faces[:, 1]).all() and (faces[:, 1] != faces[:, 2]).all()


def test_a_preview_draws_a_coarse_stand_in_until_settle(unit_sphere):
    v = PyVistaViewer(backend="offscreen", window_size=(96, 96), preview_faces=100)
    try:
        v.set_mesh(unit_sphere.vertices, unit_sphere.faces)
        full = v.screenshot()
        moved = unit_sphere.vertices * [1.0, 0.6, 1.0]
        v.set_positions(moved, preview=True)
        assert v.previewing and not v.plotter.actors["mesh"].visibility
        preview_points = v.plotter.actors["preview"].mapper.dataset.points
        assert len(preview_points) < len(moved)
        # the stand-in's vertices are mesh vertices at their new positions
        assert np.isin(np.round(preview_points, 5), np.round(moved, 5)).all()
        assert v.settle() and not v.previewing and v.plotter.actors["mesh"].visibility
        assert not v.plotter.actors["preview"].visibility and not v.settle()
        np.testing.assert_allclose(v.positions, moved)
        v.set_positions(unit_sphere.vertices)  # a plain move shows the full mesh at once
        np.testing.assert_array_equal(v.screenshot(), full)
    finally:
        v.close()


def test_a_drag_draws_a_cheaper_frame_and_settling_restores_the_full_quality_frame(unit_sphere):
    v = PyVistaViewer(backend="offscreen", window_size=(96, 96), preview_faces=100)
    still = PyVistaViewer(backend="offscreen", window_size=(96, 96), preview_faces=100)
    try:
        v.set_mesh(unit_sphere.vertices, unit_sphere.faces)
        still.set_mesh(unit_sphere.vertices, unit_sphere.faces)
        full = v.render_quality
        assert full["faces"] == len(unit_sphere.faces) and full["multisamples"] > 0 and full["image_ratio"] == 1.0
        moved = unit_sphere.vertices * [1.0, 0.6, 1.0]
        for scale in (0.9, 0.8, 0.7):  # a drag: several preview moves
            v.set_positions(unit_sphere.vertices * [1.0, scale, 1.0], preview=True)
            drag = v.render_quality
            assert drag["faces"] <= 100 and drag["multisamples"] == 0
        v.set_positions(moved, preview=True)
        v.screenshot()
        assert v.settle()
        assert v.render_quality == full  # the mesh, multisampling as before the drag
        still.set_positions(moved)  # the same positions without a drag
        np.testing.assert_array_equal(v.screenshot(), still.screenshot())
    finally:
        v.close()
        still.close()


def test_a_new_mesh_during_a_drag_gets_the_full_quality_back(unit_sphere):
    v = PyVistaViewer(backend="offscreen", window_size=(64, 64), preview_faces=100)
    try:
        v.set_mesh(unit_sphere.vertices, unit_sphere.faces)
        samples = v.render_quality["multisamples"]
        v.set_positions(unit_sphere.vertices * 0.9, preview=True)
        assert v.previewing and v.render_quality["multisamples"] == 0
        v.set_mesh(unit_sphere.vertices, unit_sphere.faces)
        assert not v.previewing and v.render_quality["multisamples"] == samples
    finally:
        v.close()


def test_preview_settings_out_of_range_are_refused():
    with pytest.raises(ValueError, match="preview_ratio"):
        PyVistaViewer(backend="offscreen", preview_ratio=0.0)
    with pytest.raises(ValueError, match="preview_quality"):
        PyVistaViewer(backend="offscreen", preview_quality=101)
