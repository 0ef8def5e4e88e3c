"""ROI overlay: values, threshold contour, mask toggle and the refresh throttle."""
import numpy as np
import pytest

from meshup_nb.widgets import ROIOverlay


@pytest.fixture
def roi(unit_sphere):
    return (unit_sphere.vertices[:, 1] - unit_sphere.vertices[:, 1].min()) / np.ptp(unit_sphere.vertices[:, 1])


@pytest.fixture
def overlay(recorder, unit_sphere):
    recorder.set_mesh(unit_sphere.vertices, unit_sphere.faces)
    return ROIOverlay(recorder, threshold=0.8, every=5)


def test_contour_mode_shows_the_map_with_a_fixed_range_and_the_threshold_line(overlay, recorder, roi):
    assert overlay.update(roi)
    np.testing.assert_array_equal(recorder.scalars, roi)
    assert recorder.clim == (0.0, 1.0)
    np.testing.assert_array_equal(recorder.contour[0], roi)
    assert recorder.contour[1] == 0.8
    assert recorder.names()[-1] == "refresh"


def test_mask_mode_shows_exactly_the_thresholded_vertices(overlay, recorder, roi):
    overlay.update(roi)
    overlay.set_mode("mask")
    np.testing.assert_array_equal(recorder.scalars, (roi >= 0.8).astype(float))
    assert recorder.contour is None
    np.testing.assert_array_equal(overlay.mask, roi >= 0.8)
    overlay.widget.value = "off"
    assert recorder.scalars is None and overlay.mode == "off"
    overlay.widget.value = "contour"
    np.testing.assert_array_equal(recorder.scalars, roi)


def test_updates_are_throttled_by_steps(overlay, recorder, roi):
    applied = [overlay.update(roi * (s / 20), step=s) for s in range(1, 13)]
    assert [s for s, a in zip(range(1, 13), applied) if a] == [1, 6, 11]
    np.testing.assert_allclose(recorder.scalars, roi * 11 / 20)
    assert overlay.update(roi, step=12, force=True)
    assert overlay.refreshes == 4


def test_scene_changes_without_a_render_when_asked(overlay, recorder, roi):
    overlay.update(roi, refresh=False)
    assert "refresh" not in recorder.names() and recorder.scalars is not None


def test_bad_values_and_settings_are_refused(overlay, roi):
    with pytest.raises(ValueError, match="finite"):
        overlay.update(np.full_like(roi, np.nan))
    with pytest.raises(ValueError, match="mode"):
        overlay.set_mode("heat")
    with pytest.raises(ValueError, match="threshold"):
        ROIOverlay(overlay.viewer, threshold=1.5)
