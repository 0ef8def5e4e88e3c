"""What a PyVista view shown through pyvista's trame Jupyter support needs from trame: starting the
server without fetching VTK.wasm, and pushing each new frame to the browser as soon as it is
encoded. trame is imported only once such a view exists."""
from __future__ import annotations

import asyncio
import contextlib
import io
import os

__all__ = ["TrameFrames", "no_wasm_download"]


@contextlib.contextmanager
def no_wasm_download():
    """Start pyvista's trame server without fetching VTK.wasm.

    trame-pyvista always loads trame-vtklocal, which downloads VTK's WebAssembly build from
    gitlab.kitware.com when a trame server starts (offline: a traceback in the notebook). Server
    rendering never uses it; an existing, empty VTK_WASM_DIR_OVERRIDE folder skips the download.
    The one line trame-vtklocal prints about that folder is dropped; other output passes through.
    """
    import sys
    import tempfile

    if "VTK_WASM_DIR_OVERRIDE" not in os.environ:
        folder = os.path.join(tempfile.gettempdir(), "meshup_nb_no_vtk_wasm")
        os.makedirs(folder, exist_ok=True)
        os.environ["VTK_WASM_DIR_OVERRIDE"] = folder
    captured = io.StringIO()
    try:
        with contextlib.redirect_stdout(captured):
            yield
    finally:
        rest = [line for line in captured.getvalue().splitlines(keepends=True) if not line.startswith("Using wasm_dir:")]
        sys.stdout.write("".join(rest))


class TrameFrames:
    """The frames of one render window shown in a trame view (``trame_viewer``: the ``viewer`` of
    the widget pyvista's ``Plotter.show(return_viewer=True)`` returns)."""

    def __init__(self, trame_viewer, render_window):
        self._viewer = trame_viewer
        self._window = render_window
        self._generation = 0

    def _helper(self):
        from trame_vtk.modules import vtk as trame_vtk_module

        return trame_vtk_module.get_helper(self._viewer.server)

    def set_image_quality(self, quality: int, ratio: float) -> None:
        """JPEG quality (1-100) and size (a ratio of the view's) of the images pushed from now on."""
        self._helper().set_image_quality(self._window, quality, ratio)

    def push(self) -> None:
        """Push the current frame to the trame view, and keep pushing until the new picture is
        out. VTK's web application encodes JPEGs on a worker thread and answers a push with the
        newest finished image (usually the previous frame); trame-vtk's image publisher retries
        once, 0.5 s later (trame-vtk 2.11), which put the settled frame about 0.9 s after a
        slider move in the browser here. Polling every 5 ms on the kernel's event loop sends
        the new picture as soon as it is encoded."""
        self._viewer.update()
        protocol = self._viewer.server.protocol  # None until the page has connected
        if protocol is None:
            return
        try:
            loop = asyncio.get_running_loop()
        except RuntimeError:  # no event loop (scripts): trame's own retry delivers it
            return
        from trame_vtk.modules.vtk.protocols import vtkWebPublishImageDelivery

        publisher = next((p for p in protocol.getLinkProtocols() if isinstance(p, vtkWebPublishImageDelivery)), None)
        if publisher is None:
            return
        view_id = self._helper().id(self._window)
        self._generation += 1
        generation = self._generation

        def poll(tries: int) -> None:
            # a newer push takes over; the publisher marks an up-to-date answer with last_stale_time 0
            if generation != self._generation or not publisher.last_stale_time.get(view_id) or tries >= 400:
                return
            publisher.push_render(view_id)
            loop.call_later(0.005, poll, tries + 1)

        loop.call_later(0.005, poll, 0)
