"""End to end in a real browser: JupyterLab on localhost, Debian's chromium driven by Playwright.

Opens notebooks/03_local_control.ipynb, runs all cells (small settings; the model's defaults when
refreshing the screenshots), and checks in the page
that the 3D viewer (pyvista's trame 'server' view, rendered by VTK in the kernel) shows the mesh
with the ROI overlay; that the overlay toggle, clicked in the page, takes the colours away; and
that a click on the mesh picks a control vertex. Screenshots go to $MESHUP_NB_DOC_SCREENSHOTS when set.
And on `bench ui`'s page (blend sliders beside the trame view of a 30k-vertex mesh): a slider moved
with the keyboard shows a lower-resolution preview frame first, then the full-size frame, and that
frame is the one the non-drag path draws for the same positions. And notebooks/06_painted_weights.ipynb:
the "click to" toggle switches the painted-map overlay off and on, a click on the mesh paints where
the pointer is (and nowhere far from it), and the page's Run button runs with those maps (the run's
config.json records them).

Needs /usr/bin/chromium (`apt-get install -y chromium`) and the playwright Python package; no
browser download (`playwright install` is never run).
"""
from __future__ import annotations

import os
import re
import time
from pathlib import Path

import numpy as np
import pytest

from meshup_nb.bench import jupyterlab as lab

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK = ROOT / "notebooks" / "03_local_control.ipynb"
PAINT_NOTEBOOK = ROOT / "notebooks" / "06_painted_weights.ipynb"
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
        page.wait_for_timeout(1500)  # the contour's frame is still streaming in: a click during it can be dropped
        box = frame.bounding_box()  # where the view is now: the panel's layout may have moved it
        for _attempt in range(2):  # one more click if the server dropped the first one mid-frame
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.6)
            for _ in range(20):
                page.wait_for_timeout(500)
                if picked.count():
                    break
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


def _crop_change(before: bytes, after: bytes, centre: tuple[float, float], half: int = 18) -> tuple[float, float]:
    """(mean absolute RGB change (0..255) of the square crop around ``centre`` (fractions of the
    width and height) between two screenshots of the same view, fraction of it that was not the
    white background before)."""
    import io

    from PIL import Image

    a, b = (np.asarray(Image.open(io.BytesIO(png)).convert("RGB")).astype(int) for png in (before, after))
    x, y = int(centre[0] * a.shape[1]), int(centre[1] * a.shape[0])
    window = (slice(y - half, y + half), slice(x - half, x + half))
    return float(np.abs(a[window] - b[window]).mean()), float((np.abs(a[window] - 255).sum(axis=2) > 30).mean())


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_06_paints_by_clicking_the_mesh_and_runs_with_the_painted_maps(tmp_path):
    assert lab.browser_missing() is None, lab.browser_missing()
    import hashlib
    import json

    env = dict(MESHUP_NB_SMALL="1") if SCREENSHOTS is None else {}
    with lab.jupyterlab([PAINT_NOTEBOOK], tmp_path, env=env) as url, \
            lab.chromium_page(tmp_path / "chromium-profile") as page:
        errors = lab.run_all_cells(page, url, PAINT_NOTEBOOK.name, timeout_s=400 if SCREENSHOTS is None else 1800)
        assert errors == []
        frame = page.locator("iframe").first  # the trame view inside the app panel
        frame.scroll_into_view_if_needed()
        page.wait_for_timeout(2000)

        def overlay_after(click_label: str, wanted) -> tuple[float, float]:
            page.get_by_role("button", name=click_label, exact=True).click()
            for _ in range(20):
                page.wait_for_timeout(500)
                drawn, overlay = _overlay_fraction(frame.screenshot())
                if wanted(overlay):
                    break
            return drawn, overlay

        # the "click to" toggle, clicked in the page: picking shows no painted map, painting shows it
        off = overlay_after("pick control vertices", lambda overlay: overlay < 0.01)
        assert off[0] > 0.1 and off[1] < 0.01, f"the pick tool still shows the painted map: {off}"
        on = overlay_after("paint weights", lambda overlay: overlay > 0.05)
        assert on[0] > 0.1 and on[1] > 0.05, f"the paint tool shows no painted map: {on}"

        # a click paints where the pointer is: the notebook's brush (value 1, radius 0.2) on "cube";
        # its last stroke was at the lower left, so the far crop (low in the middle) keeps its colours
        click, far = (0.62, 0.40), (0.55, 0.66)
        frame.scroll_into_view_if_needed()
        box = frame.bounding_box()  # where the view is now: the panel's layout may have moved it
        before = frame.screenshot()
        page.mouse.click(box["x"] + box["width"] * click[0], box["y"] + box["height"] * click[1])
        near_change = 0.0
        for _ in range(20):
            page.wait_for_timeout(500)
            after = frame.screenshot()
            near_change = _crop_change(before, after, click)[0]
            if near_change > 20:
                break
        far_change, far_on_mesh = _crop_change(before, after, far)
        if SCREENSHOTS is not None:
            SCREENSHOTS.mkdir(parents=True, exist_ok=True)
            (SCREENSHOTS / "06_painted_weights_viewer.png").write_bytes(after)
        print(f"paint click: change {near_change:.1f} at the pointer, {far_change:.1f} far away")
        assert far_on_mesh > 0.9, f"the far crop misses the mesh ({far_on_mesh:.2f} of it drawn): move it"
        assert near_change > 20 and far_change < 5, \
            f"the click did not paint where the pointer was: change {near_change:.1f} there, {far_change:.1f} far away"

        # the page's Run button runs with the painted maps, click included
        # the button's accessible name carries its icon's glyph: match the text it shows
        run = page.locator("button.widget-button", has_text=re.compile(r"^\s*Run\s*$"))
        run.click()
        for _ in range(60):  # the run has started in the kernel (the button greys out) before code is sent there
            if run.is_disabled():
                break
            page.wait_for_timeout(250)
        page.evaluate(KERNEL_RUN, "assert app.deformer is not d, 'the Run click started no new run'\n"
                                  "app.wait()\n"
                                  "app.deformer.export('outputs/browser_run')")
    outputs = tmp_path / "lab" / "outputs"
    record = json.loads((outputs / "browser_run" / "config.json").read_text())["weight_maps"]
    assert record is not None and record["file"] == "weight_maps.npy", record
    clicked = np.load(outputs / "browser_run" / record["file"])
    assert record["sha256"] == hashlib.sha256(np.ascontiguousarray(clicked, dtype=np.float32).tobytes()).hexdigest()
    notebook_maps = np.load(outputs / "painted" / "weight_maps.npy")  # the notebook's own run, before the click
    assert clicked.shape == notebook_maps.shape == tuple(record["shape"])
    raised = clicked[:, 0] - notebook_maps[:, 0]
    assert raised.max() > 0.05 and raised.min() >= -1e-6, "the run's cube map is not the notebook's plus the click"
