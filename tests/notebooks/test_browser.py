"""End to end in a real browser: JupyterLab on localhost, Debian's chromium driven by Playwright.

Opens notebooks/03_local_control.ipynb, runs all cells (small settings), and checks in the page
that the 3D viewer (pyvista's trame 'server' view, rendered by VTK in the kernel) shows the mesh
with the ROI overlay; that the overlay toggle, clicked in the page, takes the colours away; and
that a click on the mesh picks a control vertex. Screenshots go to $MESHUP_NB_DOC_SCREENSHOTS when set.

Needs /usr/bin/chromium (`apt-get install -y chromium`) and the playwright Python package; no
browser download (`playwright install` is never run).
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import numpy as np
import pytest

ROOT = Path(__file__).resolve().parents[2]
NOTEBOOK = ROOT / "notebooks" / "03_local_control.ipynb"
# screenshots are written only where asked, so a test run never changes tracked files; refresh
# the ones in the repository with MESHUP_NB_DOC_SCREENSHOTS=docs/screenshots python -m pytest tests/notebooks
SCREENSHOTS = Path(os.environ["MESHUP_NB_DOC_SCREENSHOTS"]) if os.environ.get("MESHUP_NB_DOC_SCREENSHOTS") else None
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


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
    root = tmp_path / "lab"
    root.mkdir()
    shutil.copy(NOTEBOOK, root)
    config = tmp_path / "jupyter_config"
    (config / "labconfig").mkdir(parents=True)
    # no "would you like news?" popup over the page
    (config / "labconfig" / "page_config.json").write_text(
        json.dumps({"disabledExtensions": {"@jupyterlab/apputils-extension:announcements": True}}))
    env = dict(os.environ, MESHUP_NB_SMALL="1", VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow",
               JUPYTER_CONFIG_DIR=str(config), JUPYTER_RUNTIME_DIR=str(tmp_path / "runtime"),
               OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    env.pop("MESHUP_NB_VIEWER", None)  # the kernel picks its default: the interactive 'server' view
    port = _free_port()
    command = [sys.executable, "-m", "jupyterlab", "--no-browser", f"--port={port}", "--ServerApp.ip=127.0.0.1",
               "--IdentityProvider.token=", "--ServerApp.password=", f"--ServerApp.root_dir={root}",
               "--LabApp.expose_app_in_browser=True", f"--LabApp.workspaces_dir={tmp_path / 'workspaces'}"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        command.append("--allow-root")
    log = open(tmp_path / "jupyterlab.log", "w")
    proc = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    url = f"http://127.0.0.1:{port}"
    try:
        deadline = time.monotonic() + 90
        while True:
            try:
                urllib.request.urlopen(f"{url}/api/status", timeout=2)
                break
            except OSError:
                if proc.poll() is not None or time.monotonic() > deadline:
                    log.flush()
                    raise RuntimeError(f"JupyterLab did not start: {(tmp_path / 'jupyterlab.log').read_text()[-2000:]}") from None
                time.sleep(0.5)
        yield url
    finally:
        try:  # shuts the kernels down too (they run in their own process groups)
            urllib.request.urlopen(urllib.request.Request(f"{url}/api/shutdown", method="POST"), timeout=10)
            proc.wait(30)
        except (OSError, subprocess.TimeoutExpired):
            os.killpg(proc.pid, signal.SIGTERM)
            proc.wait(30)
        log.close()


KERNEL_IDLE = """() => { const w = window.jupyterapp && window.jupyterapp.shell.currentWidget;
  const k = w && w.sessionContext && w.sessionContext.session && w.sessionContext.session.kernel;
  return !!k && k.status === 'idle'; }"""
ALL_RUN = """() => { const w = window.jupyterapp.shell.currentWidget;
  const cells = w.content.widgets.filter(c => c.model.type === 'code');
  return cells.every(c => c.model.executionCount) && w.sessionContext.session.kernel.status === 'idle'; }"""
ERRORS = """() => window.jupyterapp.shell.currentWidget.content.widgets.filter(c => c.model.type === 'code')
  .map(c => c.model.outputs.toJSON().filter(o => o.output_type === 'error').map(o => o.ename + ': ' + o.evalue)).flat()"""


@pytest.mark.browser
@pytest.mark.slow
def test_notebook_03_in_jupyterlab_shows_the_viewer_and_the_roi_overlay(jupyterlab, tmp_path):
    assert os.path.exists(CHROMIUM), f"{CHROMIUM} is missing: apt-get install -y chromium"
    from playwright.sync_api import sync_playwright

    t0 = time.monotonic()
    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(tmp_path / "chromium-profile"), executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": 1500, "height": 1100})
        try:
            page = context.new_page()
            page.goto(f"{jupyterlab}/lab/tree/{NOTEBOOK.name}")
            page.wait_for_function(KERNEL_IDLE, timeout=120_000, polling=500)
            page.evaluate("window.jupyterapp.commands.execute('notebook:run-all-cells')")
            page.wait_for_function(ALL_RUN, timeout=400_000, polling=1000)
            assert page.evaluate(ERRORS) == []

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
            before = counts.inner_text()
            page.mouse.click(box["x"] + box["width"] / 2, box["y"] + box["height"] * 0.6)
            for _ in range(20):
                page.wait_for_timeout(500)
                if counts.inner_text() != before:
                    break
            n_before = int(before.split("cube: ")[1].split()[0])
            n_after = int(counts.inner_text().split("cube: ")[1].split()[0])
            assert n_after == n_before + 1, (before, counts.inner_text())
        finally:
            context.close()
    print(f"browser end-to-end: {time.monotonic() - t0:.1f} s")
