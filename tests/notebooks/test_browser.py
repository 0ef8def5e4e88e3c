"""End to end in a real browser: JupyterLab on localhost, Debian's chromium driven by Playwright.

Opens notebooks/03_local_control.ipynb, runs all cells (small settings; the model's defaults when
refreshing the screenshots), and checks in the page
that the 3D viewer (pyvista's trame 'server' view, rendered by VTK in the kernel) shows the mesh
with the ROI overlay; that the overlay toggle, clicked in the page, takes the colours away; and
that a click on the mesh picks a control vertex. Screenshots go to $MESHUP_NB_DOC_SCREENSHOTS when set.
And on `bench ui`'s page (blend sliders beside the trame view of a 30k-vertex mesh): a slider moved
with the keyboard shows a lower-resolution preview frame first, then the full-size frame, and that
frame is the one the non-drag path draws for the same positions.

Needs /usr/bin/chromium (`apt-get install -y chromium`) and the playwright Python package; no
browser download (`playwright install` is never run).
"""
from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import pytest

from meshup_nb.bench import jupyterlab as lab

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK = ROOT / "notebooks" / "03_local_control.ipynb"
# screenshots are written only where asked, so a test run never changes tracked files; refresh
# the ones in the repository with MESHUP_NB_DOC_SCREENSHOTS=docs/screenshots python -m pytest tests/notebooks
SCREENSHOTS = Path(os.environ["MESHUP_NB_DOC_SCREENSHOTS"]) if os.environ.get("MESHUP_NB_DOC_SCREENSHOTS") else None


def _overlay_fraction(png: bytes) -> tuple[float, float]:
    """(fraction of pixels that are not the white background, fraction in overlay colours:
    saturated, and not the red of the control-vertex markers)."""
    import io

    from PIL import Image

    px = np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int)
    drawn = np.abs(px - 255).sum(axis=2) > 30
    r, g, b = px[..., 0], px[..., 1], px[..., 2]
    saturated = px.max(axis=2) - px.min(axis=2) > 50
    marker_red = (r > 120) & (g < 90) & (b < 90)
    return float(drawn.mean()), float((saturated & ~marker_red).mean())


@pytest.fixture
def jupyterlab(tmp_path):
    """A JupyterLab server on a free localhost port, no token, serving a copy of notebook 03."""
    # small settings, except when refreshing the screenshots people look at (real results)
    env = dict(MESHUP_NB_SMALL="1") if SCREENSHOTS is None else {}
    with lab.jupyterlab([NOTEBOOK], tmp_path, env=env) as url:
        yield url


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_03_in_jupyterlab_shows_the_viewer_and_the_roi_overlay(jupyterlab, tmp_path):
    assert lab.browser_missing() is None, lab.browser_missing()
    t0 = time.monotonic()
    with lab.chromium_page(tmp_path / "chromium-profile") as page:
        assert lab.run_all_cells(page, jupyterlab, NOTEBOOK.name, timeout_s=400 if SCREENSHOTS is None else 1800) == []

        frame = page.locator("iframe").first  # the trame view inside the app panel
        frame.scroll_into_view_if_needed()
        page.wait_for_timeout(2000)
        box = frame.bounding_box()
        assert box["width"] >= 500 and box["height"] >= 440  # the requested 520 x 460 view, not squeezed
        drawn, overlay = 0.0, 0.0
        for _ in range(20):  # the first frames may still be on their way
            shot = frame.screenshot()
            drawn, overlay = _overlay_fraction(shot)
            if drawn > 0.1 and overlay > 0.05:
                break
            page.wait_for_timeout(1000)
        assert drawn > 0.1, f"the viewer shows almost nothing ({drawn:.3f} of its pixels drawn)"
        assert overlay > 0.05, f"no ROI overlay colours in the viewer ({overlay:.3f})"
        if SCREENSHOTS is not None:
            SCREENSHOTS.mkdir(parents=True, exist_ok=True)
            (SCREENSHOTS / "03_local_control_viewer.png").write_bytes(shot)
            page.screenshot(path=str(SCREENSHOTS / "03_local_control_jupyterlab.png"))

        # the overlay toggle, clicked in the page, reaches the kernel and the view
        page.get_by_role("button", name="off", exact=True).click()
        for _ in range(20):
            page.wait_for_timeout(500)
            off_drawn, off_overlay = _overlay_fraction(frame.screenshot())
            if off_overlay < 0.01:
                break
        assert off_overlay < 0.01 and off_drawn > 0.1, (off_drawn, off_overlay)
        page.get_by_role("button", name="map + 0.8 contour").click()

        # a click on the mesh picks a control vertex (server-side rendering: VTK gets the click)
        counts = page.locator("text=control vertices ●").first
        picked = page.locator("text=/vertex [0-9]+: brush of/").first  # the picker's status line
        before = counts.inner_text()
        frame.scroll_into_view_if_needed()
        box = frame.bounding_box()  # where the view is now: the panel's layout may have moved it
        page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.6)
        for _ in range(20):
            page.wait_for_timeout(500)
            if picked.count():
                break
        assert picked.count(), f"the click reached no picker: {page.locator('text=/click|missed/').all_inner_texts()}"
        status = picked.inner_text()  # "vertex 57: brush of 1 vertices, +1 for 'cube'"
        change = int(status.split(", ")[1].split()[0])
        n_before = int(before.split("cube: ")[1].split()[0])
        n_after = int(counts.inner_text().split("cube: ")[1].split()[0])
        assert change in (0, 1) and n_after == n_before + change, (before, status, counts.inner_text())
    print(f"browser end-to-end: {time.monotonic() - t0:.1f} s")


KERNEL_RUN = """(code) => new Promise((resolve, reject) => {
  const kernel = window.jupyterapp.shell.currentWidget.sessionContext.session.kernel;
  const future = kernel.requestExecute({ code });
  future.onIOPub = (msg) => { if (msg.header.msg_type === 'error') reject(msg.content.evalue); };
  future.done.then(() => resolve(true), reject);
})"""


@pytest.mark.browser
@pytest.mark.slow
def test_a_blend_slider_move_previews_at_low_resolution_then_settles_to_the_full_frame(tmp_path):
    assert lab.browser_missing() is None, lab.browser_missing()
    from meshup_nb.bench.ui import FRAME_LOG, drive_slider, slider_page

    with slider_page(tmp_path, kernel_path=str(ROOT)) as page:
        moves = drive_slider(page, 2)
        for move in moves:
            assert move["first_width"] < move["settled_width"], move["frames"]  # the preview: a smaller image
        settled = moves[-1]
        view = next(f for f in page.frames if "index.html" in f.url)
        assert settled["settled_width"] == view.evaluate("document.querySelector('img').clientWidth")
        # the same positions drawn without a drag: the picture the settled drag frame showed
        count = view.evaluate(FRAME_LOG)
        page.evaluate(KERNEL_RUN, "viewer.set_positions(viewer.positions); viewer.refresh()")
        view.wait_for_function("(n) => window.__frames.length > n", arg=count, timeout=30_000)
        page.wait_for_timeout(1000)  # a frame still being encoded follows the first push
        last = view.evaluate("window.__frames[window.__frames.length - 1]")
        assert last["w"] == settled["settled_width"] and last["h"] == settled["settled_hash"]
