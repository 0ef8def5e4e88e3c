"""`meshup-nb bench ui`: widget latency on a 30k-vertex mesh, PyVista viewer off screen (EGL).

slider_to_viewer_s : a blend slider's value changes (the traitlet write a frontend drag makes)
    -> weight constraint -> BlendSpace.interpolate -> new positions written into the viewer's VTK
    points (marked modified). State update only: the next render will draw them.
pad_to_viewer_s : the same from the three-concept triangle pad.
roi_refresh_s : ROIOverlay.update with a new ROI map -> overlay scalars written + the 0.8
    threshold contour recomputed. State update only.
*_render_s : the same plus one off-screen render (llvmpipe here, so CPU-bound), i.e. what
    an interactive (trame) view pays before it can push a frame. During a drag the viewer draws a
    vertex-clustered stand-in of the mesh (``PyVistaViewer.preview_faces``) and the full mesh once
    the drag pauses: ``slider_to_render_s`` is a drag step (what the user sees move),
    ``slider_to_full_render_s`` the same move drawn with the full mesh, ``settle_render_s`` the
    full frame after the pause.
Medians over repeats after warm-up; each repeat writes different values, and the results are
checked against the library's own output before any time is trusted.
"""
from __future__ import annotations

import asyncio
import os
import time

import numpy as np

from meshup_nb.keyframes import BlendSpace, simplex_grid
from meshup_nb.mesh import Mesh
from meshup_nb.widgets import BlendExplorer, PyVistaViewer, ROIOverlay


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


def run(quick: bool = False) -> dict:
    os.environ.setdefault("VTK_DEFAULT_OPENGL_WINDOW", "vtkEGLRenderWindow")

    repeats = 12 if quick else 60
    mesh = _torus(200, 150)  # 30,000 vertices, 60,000 faces
    V0 = mesh.vertices.astype(np.float32)
    n = len(V0)
    W = simplex_grid(3, 2)  # 6 keyframes over three concepts
    rng = np.random.default_rng(0)
    Vk = np.stack([V0 * (1 + 0.3 * w @ rng.uniform(-1, 1, (3, 3))) for w in W]).astype(np.float32)
    space = BlendSpace(W, Vk, source=V0)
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
    return dict(
        slider_to_viewer_s=round(slider_s, 5),
        pad_to_viewer_s=round(pad_s, 5),
        roi_refresh_s=round(roi_s, 5),
        roi_mask_refresh_s=round(mask_s, 5),
        slider_to_render_s=round(slider_render_s, 5),
        slider_to_full_render_s=round(slider_full_render_s, 5),
        settle_render_s=round(settle_render_s, 5),
        preview_faces=viewer.preview_faces,
        roi_refresh_render_s=round(roi_render_s, 5),
        vertices=n,
        faces=int(mesh.n_faces),
        keyframes=len(W),
        repeats=repeats,
        measured="state update: positions/scalars in the off-screen VTK viewer; *_render_s adds one render",
    )
