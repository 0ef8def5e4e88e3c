"""A JupyterLab server on localhost and Debian's chromium driven by Playwright: the real page a
notebook user sees, for the browser end-to-end tests and ``bench ui``'s ``slider_to_frame_s``.

Needs /usr/bin/chromium (``apt-get install -y chromium``) and the playwright Python package; no
browser download (``playwright install`` is never run).
"""
from __future__ import annotations

import contextlib
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator, Sequence
from pathlib import Path

__all__ = ["CHROMIUM", "CHROMIUM_FLAGS", "browser_missing", "jupyterlab", "chromium_page", "run_all_cells",
           "KERNEL_IDLE", "ALL_RUN", "ERRORS"]

CHROMIUM = "/usr/bin/chromium"
CHROMIUM_FLAGS = ["--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync"]

KERNEL_IDLE = """() => { const w = window.jupyterapp && window.jupyterapp.shell.currentWidget;
  const k = w && w.sessionContext && w.sessionContext.session && w.sessionContext.session.kernel;
  return !!k && k.status === 'idle'; }"""
ALL_RUN = """() => { const w = window.jupyterapp.shell.currentWidget;
  const cells = w.content.widgets.filter(c => c.model.type === 'code');
  return cells.every(c => c.model.executionCount) && w.sessionContext.session.kernel.status === 'idle'; }"""
ERRORS = """() => window.jupyterapp.shell.currentWidget.content.widgets.filter(c => c.model.type === 'code')
  .map(c => c.model.outputs.toJSON().filter(o => o.output_type === 'error').map(o => o.ename + ': ' + o.evalue)).flat()"""


def browser_missing() -> str | None:
    """Why the browser checks cannot run here (None: they can)."""
    import importlib.util

    if not os.path.exists(CHROMIUM):
        return f"{CHROMIUM} is missing: apt-get install -y chromium"
    for module in ("playwright", "jupyterlab", "trame_pyvista"):
        if importlib.util.find_spec(module) is None:
            return f"the {module} package is missing: pip install {module.replace('_', '-')}"
    return None


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@contextlib.contextmanager
def jupyterlab(notebooks: Sequence[str | os.PathLike], workdir: str | os.PathLike, *,
               env: dict[str, str] | None = None) -> Iterator[str]:
    """A JupyterLab server on a free localhost port, no token, serving copies of ``notebooks``
    from ``workdir``/lab; yields its URL. ``env`` is added to the server's (and kernels')
    environment; the kernels pick their default viewer (the interactive 'server' view)."""
    workdir = Path(workdir)
    root = workdir / "lab"
    root.mkdir(parents=True, exist_ok=True)
    for notebook in notebooks:
        shutil.copy(notebook, root)
    config = workdir / "jupyter_config"
    (config / "labconfig").mkdir(parents=True, exist_ok=True)
    # no "would you like news?" popup over the page
    (config / "labconfig" / "page_config.json").write_text(
        json.dumps({"disabledExtensions": {"@jupyterlab/apputils-extension:announcements": True}}))
    full_env = dict(os.environ, VTK_DEFAULT_OPENGL_WINDOW="vtkEGLRenderWindow", JUPYTER_CONFIG_DIR=str(config),
                    JUPYTER_RUNTIME_DIR=str(workdir / "runtime"), OMP_NUM_THREADS=os.environ.get("OMP_NUM_THREADS", "1"))
    full_env.pop("MESHUP_NB_VIEWER", None)
    full_env.update(env or {})
    port = _free_port()
    command = [sys.executable, "-m", "jupyterlab", "--no-browser", f"--port={port}", "--ServerApp.ip=127.0.0.1",
               "--IdentityProvider.token=", "--ServerApp.password=", f"--ServerApp.root_dir={root}",
               "--LabApp.expose_app_in_browser=True", f"--LabApp.workspaces_dir={workdir / 'workspaces'}"]
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        command.append("--allow-root")
    log_path = workdir / "jupyterlab.log"
    log = open(log_path, "w")
    proc = subprocess.Popen(command, env=full_env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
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
                    raise RuntimeError(f"JupyterLab did not start: {log_path.read_text()[-2000:]}") from None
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


@contextlib.contextmanager
def chromium_page(profile: str | os.PathLike, viewport=(1500, 1100)):
    """A Playwright page in headless Debian chromium (a fresh profile folder)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        context = p.chromium.launch_persistent_context(
            str(profile), executable_path=CHROMIUM, headless=True, args=CHROMIUM_FLAGS,
            viewport={"width": viewport[0], "height": viewport[1]})
        try:
            yield context.new_page()
        finally:
            context.close()


def run_all_cells(page, url: str, notebook: str, *, timeout_s: float = 400) -> list[str]:
    """Open ``notebook`` in the lab at ``url``, run all its cells and wait for the kernel to
    finish; returns the errors the cells raised ("Name: message")."""
    page.goto(f"{url}/lab/tree/{notebook}")
    page.wait_for_function(KERNEL_IDLE, timeout=120_000, polling=500)
    page.evaluate("window.jupyterapp.commands.execute('notebook:run-all-cells')")
    page.wait_for_function(ALL_RUN, timeout=timeout_s * 1000, polling=1000)
    return page.evaluate(ERRORS)
