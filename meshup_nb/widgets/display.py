"""Where a view is shown: the viewer backends and which of them can pick, the check for a notebook
frontend, PNG frames for still images, and what the panels share (controls built on first use,
clicks attached where the backend can pick).

Backends (``PyVistaViewer(backend=...)``, default :func:`default_backend`):
  "server" / "trame"  interactive in Jupyter, rendered by VTK in the kernel: clicks reach VTK, so
                      picking works (pyvista's trame backends; needs ``pip install "pyvista[jupyter]"``).
                      "server" is the default: "trame" adds a client-rendering toggle whose first use
                      downloads VTK's WebAssembly bundle from the internet.
  "client"            interactive, rendered by vtk.js in the browser: VTK never sees a click, so no
                      picking.
  "static"            a PNG image in the notebook, re-rendered on refresh (headless runs).
  "offscreen"         no notebook display (scripts, tests, benchmarks); clicks can be simulated.
"""
from __future__ import annotations

import io
import os

import numpy as np

__all__ = ["BACKENDS", "ENV_BACKEND", "NOTEBOOK_BACKENDS", "PICKING_BACKENDS", "LazyWidget", "PickingUnavailableError",
           "attach_picking", "default_backend", "frontend_present", "png_bytes"]

BACKENDS = ("trame", "server", "client", "static", "offscreen")
PICKING_BACKENDS = ("trame", "server", "offscreen")  # VTK renders and receives the mouse events
NOTEBOOK_BACKENDS = ("trame", "server", "client")  # shown through pyvista's trame Jupyter support
ENV_BACKEND = "MESHUP_NB_VIEWER"


class PickingUnavailableError(RuntimeError):
    """Picking was asked for under a backend whose clicks never reach VTK."""

    @classmethod
    def for_backend(cls, backend: str) -> PickingUnavailableError:
        return cls(_picking_message(backend))


def _picking_message(backend: str) -> str:
    why = {
        "client": "the 'client' backend renders with vtk.js in the browser, so VTK never sees the click",
        "static": "the 'static' backend shows still images",
    }.get(backend, f"backend {backend!r} cannot pick")
    return (
        f"picking is not available: {why}. Use a server-side backend: PyVistaViewer(backend='server') "
        f"(or 'trame'), or set the environment variable {ENV_BACKEND}=server before starting the kernel. "
        f"Meanwhile, select vertices in code, e.g. picker.brush(0, picker.nearest([0, 0.5, 0]), radius=0.2)."
    )


def _in_kernel() -> bool:
    try:
        from IPython import get_ipython
    except ImportError:
        return False
    shell = get_ipython()
    return shell is not None and hasattr(shell, "kernel")


def frontend_present() -> bool:
    """True inside a kernel that a Jupyter server started for a notebook session (JupyterLab,
    Notebook: jupyter_server sets JPY_SESSION_NAME), i.e. someone may be looking; False for
    headless runs (nbclient, nbmake, papermill) and plain Python."""
    return _in_kernel() and bool(os.environ.get("JPY_SESSION_NAME"))


def default_backend() -> str:
    """The backend a viewer gets when none is named.

    ``$MESHUP_NB_VIEWER`` if set; otherwise "server" (interactive, picking works) when a Jupyter
    frontend is present and trame-pyvista is installed, "static" in a headless kernel, "offscreen"
    outside one.
    """
    chosen = os.environ.get(ENV_BACKEND)
    if chosen:
        if chosen not in BACKENDS:
            raise ValueError(f"{ENV_BACKEND}={chosen!r} is not a viewer backend; use one of {', '.join(BACKENDS)}")
        return chosen
    if not _in_kernel():
        return "offscreen"
    if frontend_present():
        import importlib.util

        if importlib.util.find_spec("trame_pyvista") is not None:
            return "server"
    return "static"


def png_bytes(image: np.ndarray) -> bytes:
    """(H,W,3|4) uint8 image -> PNG bytes."""
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(np.asarray(image, dtype=np.uint8)).save(buf, format="PNG")
    return buf.getvalue()


class LazyWidget:
    """A panel whose ipywidgets controls are built on first use (its ``_build_widget``), so making
    one, in a script or a test, needs no ipywidgets."""

    _widget = None

    @property
    def widget(self):
        """The panel's controls as one ipywidgets box (``_build_widget`` lists them), built once."""
        if self._widget is None:
            self._widget = self._build_widget()
        return self._widget


def attach_picking(panel, interactive, *, off: str, on: str) -> tuple[bool, str]:
    """Send the clicks on ``panel.viewer`` to its ``handle_pick`` / ``handle_miss`` as ``interactive``
    asks: False never, True always (PickingUnavailableError where the backend cannot pick), "auto"
    where it can. Returns (whether clicks arrive, the status line: ``off``, ``on`` or why not)."""
    if interactive not in ("auto", True, False):
        raise ValueError(f"interactive must be 'auto', True or False, got {interactive!r}")
    if interactive is False:
        return False, off
    try:
        panel.viewer.on_pick(panel.handle_pick, on_miss=panel.handle_miss)
    except PickingUnavailableError as exc:
        if interactive is True:
            raise
        return False, str(exc)
    return True, on
