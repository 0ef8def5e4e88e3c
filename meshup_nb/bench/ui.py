"""`meshup-nb bench ui`: widget latency on a 30k-vertex mesh, PyVista viewer off screen (EGL).

slider_to_viewer_s : a blend slider's value changes (the traitlet write a frontend drag makes)
    -> weight constraint -> BlendSpace.interpolate -> new positions written into the viewer's VTK
    points (marked modified). State update only: the next render will draw them.
pad_to_viewer_s : the same from the three-concept triangle pad.
roi_refresh_s : ROIOverlay.update with a new ROI map -> overlay scalars written + the 0.8
    threshold contour recomputed. State update only.
paint_stroke_s : one click of the weight brush on a 20k-vertex torus (WeightPainter.paint: the
    stroke's edit of the maps, geodesic smooth falloff, radius 0.1 of the unit box) plus the overlay
    redraw (the active map's scalars and the footprint ring's contour). State update only;
    ``paint_stroke_render_s`` adds one render.
slider_to_pixels_field_s : a concept slider of the blend field explorer changes during a drag ->
    the field's mesh at w (degree 3 over three concepts: the basis sum of its 10 control sets'
    solved meshes, BlendField.vertices) ->
    positions in the viewer -> one off-screen render of the drag's stand-in, on a 20,000-face torus
    (``FieldExplorer`` in a running event loop, its throttle off so every move is solved).
    ``slider_to_full_pixels_field_s`` is the same move drawn with the full mesh (what the release
    draws), ``field_mesh_s`` J(w) plus the solve alone.
*_render_s : the same plus one off-screen render (llvmpipe here, so CPU-bound), i.e. what
    an interactive (trame) view pays before it can push a frame. During a drag the viewer draws a
    vertex-clustered stand-in of the mesh (``PyVistaViewer.preview_faces``) and the full mesh once
    the drag pauses: ``slider_to_render_s`` is a drag step (what the user sees move),
    ``slider_to_full_render_s`` the same move drawn with the full mesh, ``settle_render_s`` the
    full frame after the pause.
Medians over repeats after warm-up; each repeat writes different values, and the results are
checked against the library's own output before any time is trusted.

slider_to_frame_s : the same scene in the real page: JupyterLab in headless chromium, the blend
    sliders beside the trame 'server' view (VTK renders in the kernel, JPEG frames stream to the
    page). From the keydown event on a slider's handle (timestamp taken in the page) to the first
    frame whose pixels differ from the one shown before, loaded into the view's <img> (timestamp
    taken in the view's frame; both on the browser's shared clock). Median over isolated moves;
    ``slider_to_settled_frame_s`` is the time to the full-quality frame after the pause, and
    ``frame_widths`` the pushed image widths (preview, settled) of the last move. Skipped (None,
    with the reason) where no browser can run, and in --quick runs.
"""
from __future__ import annotations

import asyncio
import contextlib
import os
import time

import numpy as np

from meshup_nb.keyframes import BlendSpace, simplex_grid
from meshup_nb.mesh import Mesh
from meshup_nb.weightmaps import Brush, WeightMaps
from meshup_nb.widgets import BlendExplorer, PyVistaViewer, ROIOverlay
from meshup_nb.widgets.paint import WeightPainter


def _torus(major: int, minor: int):
    import trimesh


    tm = trimesh.creation.torus(major_radius=1.0, minor_radius=0.35, major_sections=major, minor_sections=minor)
    return Mesh.from_arrays(tm.vertices, tm.faces, name=f"torus({major}x{minor})")


def _median_time(fn, values, warmup: int = 3) -> float:
    for v in values[:warmup]:
        fn(v)
    times = []
    for v in values[warmup:]:
        t0 = time.perf_counter()
        fn(v)
        times.append(time.perf_counter() - t0)
    return float(np.median(times))


def blend_scene() -> tuple[Mesh, BlendSpace]:
    """The bench's scene: a 30,000-vertex (60,000-face) torus and a blend space of 6 keyframes
    over three concepts (each keyframe a random linear map of the torus)."""
    mesh = _torus(200, 150)
    V0 = mesh.vertices.astype(np.float32)
    W = simplex_grid(3, 2)
    rng = np.random.default_rng(0)
    Vk = np.stack([V0 * (1 + 0.3 * w @ rng.uniform(-1, 1, (3, 3))) for w in W]).astype(np.float32)
    return mesh, BlendSpace(W, Vk, source=V0)


def paint_stroke(repeats: int) -> dict:
    """paint_stroke_s and paint_stroke_render_s (see the module docstring)."""
    mesh = _torus(160, 125).normalized()[0]
    V = mesh.vertices
    viewer = PyVistaViewer(backend="offscreen", window_size=(512, 512))
    viewer.set_mesh(V, mesh.faces)
    viewer.screenshot()
    painter = WeightPainter(viewer, WeightMaps.constant(mesh, [0.5, 0.5], ["a", "b"]), brush=Brush(radius=0.1),
                            interactive=False)
    clicks = list(np.random.default_rng(2).choice(len(V), size=repeats + 3, replace=False))
    stroke_s = _median_time(painter.paint, clicks)
    last = int(clicks[-1])
    if not (np.array_equal(viewer.scalars, painter.display_values()) and viewer.scalars[last] == 1.0
            and viewer.contour_points > 0):
        raise RuntimeError("paint bench: the overlay does not show the painted map with the brush's footprint")

    def stroke_render(v):
        painter.paint(v)
        viewer.plotter.render()

    render_s = _median_time(stroke_render, clicks[::-1])
    viewer.close()
    return dict(paint_stroke_s=round(stroke_s, 5), paint_stroke_render_s=round(render_s, 5), paint_vertices=len(V))


def field_slider(repeats: int) -> dict:
    """slider_to_pixels_field_s and field_mesh_s (see the module docstring)."""
    import torch

    from meshup_nb.blendfield import BernsteinField, BlendField
    from meshup_nb.widgets import FieldExplorer

    mesh = _torus(100, 100)
    field = BernsteinField(3, 3, mesh.n_faces)
    with torch.no_grad():  # control sets near I, seeded: a field whose mesh moves with every weight
        noise = torch.randn(field.control.shape, generator=torch.Generator().manual_seed(3))
        field.control.add_(0.05 * noise)
    blend = BlendField(field, mesh, names=["a", "b", "c"])
    viewer = PyVistaViewer(backend="offscreen", window_size=(512, 512))
    ex = FieldExplorer(viewer, blend, settle_after_s=None)
    before = viewer.screenshot()
    slider = ex.sliders.sliders[0]
    values = list(np.round(np.linspace(0.05, 0.95, repeats + 3), 2))

    def move_render(v):
        slider.value = float(v)
        viewer.plotter.render()

    def shows_the_field(what: str) -> None:
        if not np.array_equal(viewer.positions, blend.vertices(ex.weights)) or np.array_equal(viewer.screenshot(), before):
            raise RuntimeError(f"field slider bench ({what}): the viewer does not show the field's mesh at the "
                               f"sliders' weights")

    full_s = _median_time(move_render, values)
    shows_the_field("full")

    async def drag():
        ex.settle_after_s, ex.preview_every_s = 3600.0, 0.0
        drag_s = _median_time(move_render, values[::-1])
        if not viewer.previewing:
            raise RuntimeError("field slider bench: a drag did not draw the preview")
        return drag_s

    drag_s = asyncio.run(drag())
    shows_the_field("drag")
    mesh_s = _median_time(blend.vertices, [ex.sliders.weights] * (repeats + 3))
    viewer.close()
    return dict(slider_to_pixels_field_s=round(drag_s, 5), slider_to_full_pixels_field_s=round(full_s, 5),
                field_mesh_s=round(mesh_s, 5), field_faces=mesh.n_faces)


def run(quick: bool = False, browser: bool | None = None) -> dict:
    """browser : measure slider_to_frame_s in chromium (default: not in quick runs)."""
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

    repeats = 12 if quick else 60
    mesh, space = blend_scene()
    V0 = space.source.astype(np.float32)
    n = len(V0)
    W = space.weights
    rng = np.random.default_rng(1)
    viewer = PyVistaViewer(backend="offscreen", window_size=(512, 512))
    viewer.set_mesh(V0, mesh.faces)
    viewer.screenshot()  # first render: context, buffers

    # ---- blend slider -> positions in the viewer
    ex = BlendExplorer(viewer, space, ["a", "b", "c"], mesh.faces, control="sliders")
    slider = ex.sliders.sliders[0]
    slider_values = list(np.round(np.linspace(0.05, 0.95, repeats + 3), 2))

    def move_slider(v):
        slider.value = float(v)

    slider_s = _median_time(move_slider, slider_values)
    expected = space.interpolate(ex.sliders.weights, clamp=True)
    if not np.allclose(viewer.positions, expected, atol=1e-5):
        raise RuntimeError("slider bench: the viewer does not hold the interpolated positions")

    def move_slider_render(v):
        slider.value = float(v)
        viewer.plotter.render()

    slider_full_render_s = _median_time(move_slider_render, slider_values[::-1])

    async def drag():  # a kernel's event loop runs, as in a notebook: moves preview, a pause settles
        ex.settle_after_s = 3600.0
        drag_s = _median_time(move_slider_render, slider_values)
        if not viewer.previewing:
            raise RuntimeError("slider bench: a drag did not draw the preview")

        def settle_render(_):
            viewer.set_positions(viewer.positions, preview=True)
            ex.settle()
            viewer.plotter.render()

        return drag_s, _median_time(settle_render, slider_values[: repeats // 4 + 3])

    slider_render_s, settle_render_s = asyncio.run(drag())
    if viewer.previewing or not np.allclose(viewer.positions, space.interpolate(ex.sliders.weights, clamp=True), atol=1e-5):
        raise RuntimeError("slider bench: after settling, the viewer does not show the full interpolated mesh")

    pad_ex = BlendExplorer(viewer, space, ["a", "b", "c"], mesh.faces, control="pad")
    pad_points = [list(w) for w in rng.dirichlet(np.ones(3), size=repeats + 3)]

    def move_pad(w):
        pad_ex.pad.weights = w

    pad_s = _median_time(move_pad, pad_points)
    if not np.allclose(viewer.positions, space.interpolate(pad_ex.pad.weights, clamp=True), atol=1e-5):
        raise RuntimeError("pad bench: the viewer does not hold the interpolated positions")

    # ---- ROI map -> overlay
    viewer.set_positions(V0)
    overlay = ROIOverlay(viewer, threshold=0.8)
    centres = V0[rng.choice(n, size=repeats + 3)]
    rois = []
    for c in centres:  # a blob around a moving centre, min-max normalised like Deformer.roi_map
        r = np.exp(-((V0 - c) ** 2).sum(1) / 0.3)
        rois.append((r - r.min()) / (r.max() - r.min()))

    def update_roi(r):
        overlay.update(r, force=True)

    roi_s = _median_time(update_roi, rois)
    if not (np.allclose(viewer.scalars, rois[-1]) and viewer.contour_points > 0):
        raise RuntimeError("ROI bench: the overlay scalars or the contour are not on the mesh")

    def update_roi_render(r):
        overlay.update(r, force=True)
        viewer.plotter.render()

    roi_render_s = _median_time(update_roi_render, rois[::-1])
    overlay.set_mode("mask")
    mask_s = _median_time(update_roi, rois)
    if not np.array_equal(viewer.scalars, (rois[-1] >= 0.8).astype(float)):
        raise RuntimeError("ROI bench: the mask overlay does not match the threshold")
    viewer.close()
    paint = paint_stroke(repeats)
    field = field_slider(repeats)
    browser = not quick if browser is None else browser
    frames = slider_to_frame(moves=9) if browser else dict(slider_to_frame_s=None, slider_to_frame_note="skipped in --quick")
    return dict(
        slider_to_viewer_s=round(slider_s, 5),
        pad_to_viewer_s=round(pad_s, 5),
        roi_refresh_s=round(roi_s, 5),
        roi_mask_refresh_s=round(mask_s, 5),
        slider_to_render_s=round(slider_render_s, 5),
        slider_to_full_render_s=round(slider_full_render_s, 5),
        settle_render_s=round(settle_render_s, 5),
        preview_faces=viewer.preview_faces,
        **frames,
        roi_refresh_render_s=round(roi_render_s, 5),
        **paint,
        **field,
        vertices=n,
        faces=int(mesh.n_faces),
        keyframes=len(W),
        repeats=repeats,
        measured="state update: positions/scalars in the off-screen VTK viewer; *_render_s adds one render",
    )


# ------------------------------------------------------------------------- in the browser
PAGE_CELL = """\
import ipywidgets
from meshup_nb.bench.ui import blend_scene
from meshup_nb.widgets import BlendExplorer, PyVistaViewer

mesh, space = blend_scene()
viewer = PyVistaViewer(backend="server", window_size=(512, 512))
explorer = BlendExplorer(viewer, space, ["a", "b", "c"], mesh.faces, control="sliders")
ipywidgets.HBox([viewer.widget(), explorer.widget])
"""

# In the view's frame: log every image the remote view loads (time on the shared clock, width,
# a hash of its pixels drawn at 64 px), so a frame that shows nothing new is not counted.
FRAME_LOG = """() => {
  if (window.__frames) return window.__frames.length;
  const c = document.createElement('canvas'); c.width = 64; c.height = 64;
  const ctx = c.getContext('2d', { willReadFrequently: true });
  window.__sig = (img) => {
    ctx.drawImage(img, 0, 0, 64, 64);
    const d = ctx.getImageData(0, 0, 64, 64).data;
    let h = 0;
    for (let i = 0; i < d.length; i += 4) h = (Math.imul(h, 31) + d[i] + 7 * d[i + 1] + 13 * d[i + 2]) >>> 0;
    return h;
  };
  window.__frames = [];
  document.addEventListener('load', (e) => {
    if (e.target.tagName !== 'IMG') return;
    const t = performance.timeOrigin + performance.now();
    window.__frames.push({ t, w: e.target.naturalWidth, h: window.__sig(e.target) });
  }, true);
  const img = document.querySelector('img');
  if (img && img.complete && img.naturalWidth) window.__frames.push({ t: 0, w: img.naturalWidth, h: window.__sig(img) });
  return window.__frames.length;
}"""
INPUT_LOG = """() => { window.__inputs = [];
  document.addEventListener('keydown', (e) => window.__inputs.push(performance.timeOrigin + e.timeStamp), true); }"""


def _view_frame(page):
    for frame in page.frames:
        if "index.html" in frame.url and frame is not page.main_frame:
            return frame
    raise RuntimeError(f"no trame view frame in the page; frames: {[f.url for f in page.frames]}")


def drive_slider(page, moves: int, *, settle_wait_s: float = 3.0) -> list[dict]:
    """Move the first blend slider ``moves`` times with the keyboard (PageUp/PageDown in turn),
    each an isolated move followed by a pause. Per move: first_s, first_width (the first frame
    whose pixels changed), settled_s, settled_width, settled_hash (the last frame after the pause,
    timed from when its picture first arrived), frames [(ms, width)]; times after the keydown."""
    frame = _view_frame(page)
    frame.wait_for_function(FRAME_LOG, timeout=60_000)  # returns the count: waits for a first image
    page.evaluate(INPUT_LOG)
    handle = page.locator(".widget-slider .noUi-handle").first
    handle.focus()
    handle.press("PageDown")  # warm-up: the first drag builds the preview mesh (about a second here)
    page.wait_for_timeout(int(2 * settle_wait_s * 1000))
    out = []
    for i in range(moves):
        before = frame.evaluate("() => window.__frames.length ? window.__frames[window.__frames.length - 1].h : null")
        handle.press("PageUp" if i % 2 == 0 else "PageDown")
        page.wait_for_timeout(int(settle_wait_s * 1000))
        t0 = page.evaluate("() => window.__inputs[window.__inputs.length - 1]")
        frames = frame.evaluate("(t0) => window.__frames.filter(f => f.t >= t0)", t0)
        changed = [f for f in frames if f["h"] != before]
        if not changed:
            raise RuntimeError(f"slider move {i}: no changed frame reached the page within {settle_wait_s} s "
                               f"({len(frames)} frames loaded)")
        first, last = changed[0], frames[-1]
        settled = next(f for f in frames if f["h"] == last["h"])  # when the final picture first arrived
        out.append(dict(first_s=(first["t"] - t0) / 1000, first_width=first["w"], settled_s=(settled["t"] - t0) / 1000,
                        settled_width=last["w"], settled_hash=last["h"],
                        frames=[(round(f["t"] - t0), f["w"]) for f in frames]))
    return out


@contextlib.contextmanager
def slider_page(workdir: str | os.PathLike, *, kernel_path: str | None = None):
    """The bench page, open and run: JupyterLab in chromium showing :data:`PAGE_CELL` (the blend
    sliders beside the trame view of :func:`blend_scene`). Yields the Playwright page.
    kernel_path : the folder the kernel imports meshup_nb from (default: this copy)."""
    import json
    from pathlib import Path

    from meshup_nb.bench.jupyterlab import chromium_page, jupyterlab, run_all_cells

    work = Path(workdir)
    work.mkdir(parents=True, exist_ok=True)
    notebook = work / "slider_frames.ipynb"
    notebook.write_text(json.dumps(dict(
        nbformat=4, nbformat_minor=5,
        cells=[dict(cell_type="code", id="bench", metadata={}, execution_count=None, outputs=[], source=PAGE_CELL)],
        metadata=dict(kernelspec=dict(display_name="Python 3", language="python", name="python3"),
                      language_info=dict(name="python")))))
    kernel_path = kernel_path or str(Path(__file__).resolve().parents[2])
    env = dict(PYTHONPATH=os.pathsep.join(filter(None, [kernel_path, os.environ.get("PYTHONPATH")])))
    with jupyterlab([notebook], work, env=env) as url, chromium_page(work / "profile") as page:
        errors = run_all_cells(page, url, notebook.name)
        if errors:
            raise RuntimeError(f"the bench page's cell failed: {errors}")
        yield page


def slider_to_frame(moves: int = 9, *, kernel_path: str | None = None) -> dict:
    """slider_to_frame_s and the settled figures in JupyterLab + chromium (see the module
    docstring); None with the reason where no browser can run here."""
    import tempfile

    from meshup_nb.bench.jupyterlab import browser_missing

    missing = browser_missing()
    if missing is not None:
        return dict(slider_to_frame_s=None, slider_to_frame_note=f"no browser: {missing}")
    with tempfile.TemporaryDirectory(prefix="meshup_nb_ui_bench_") as tmp, \
            slider_page(tmp, kernel_path=kernel_path) as page:
        results = drive_slider(page, moves)
    return dict(
        slider_to_frame_s=round(float(np.median([r["first_s"] for r in results])), 5),
        slider_to_settled_frame_s=round(float(np.median([r["settled_s"] for r in results])), 5),
        frame_widths=[results[-1]["first_width"], results[-1]["settled_width"]],
        frame_moves=len(results),
    )
