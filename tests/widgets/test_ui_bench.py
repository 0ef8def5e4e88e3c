"""`meshup-nb bench ui` runs and reports its figures (times are measured, not asserted)."""
import pytest


@pytest.mark.slow
def test_ui_bench_quick_reports_the_issue_keys():
    from meshup_nb.bench import run_benchmark

    result = run_benchmark("ui", quick=True)
    assert {"slider_to_viewer_s", "roi_refresh_s"} <= set(result)
    assert result["vertices"] == 30_000 and result["paint_vertices"] == 20_000
    assert result["paint_stroke_s"] > 0 and result["paint_stroke_render_s"] > 0
    assert result["field_faces"] == 20_000 and result["slider_to_pixels_field_s"] > 0 and result["field_mesh_s"] > 0
    assert all(result[k] > 0 for k in ("slider_to_viewer_s", "pad_to_viewer_s", "roi_refresh_s", "slider_to_render_s"))
    # the browser figure comes from full runs only (tests/notebooks/test_browser.py drives that page)
    assert result["slider_to_frame_s"] is None and "quick" in result["slider_to_frame_note"]
