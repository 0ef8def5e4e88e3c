"""Keyframe gallery and blend-space explorer.

The gallery shows one thumbnail per keyframe, captioned with its weights; clicking one shows that
keyframe in the viewer. The explorer moves through the continuous blend space: a slider per
concept (or, for three concepts, a triangle pad whose corners are the concepts) drives
``BlendSpace.interpolate`` and the viewer follows live; Export writes the keyframes as GLB morph
targets and/or a GIF of a path through them (``meshup_nb.keyframes``). A blend field has its own
explorer (``meshup_nb.widgets.field_explorer``): its mesh at the sliders' weights, not an
interpolation, and Bake adds the current weights to a gallery here (``KeyframeGallery.add``).
"""
from __future__ import annotations

import asyncio
import os
from collections.abc import Sequence
from pathlib import Path

import anywidget
import numpy as np
import traitlets

from meshup_nb.widgets.sliders import WeightSliders
from meshup_nb.widgets.viewer import Viewer, png_bytes

__all__ = ["KeyframeGallery", "BlendExplorer", "TrianglePad", "caption", "keyframe_views"]


def caption(names: Sequence[str], weights: Sequence[float]) -> str:
    """'cube 0.50 · cone 0.50' (concepts at weight 0 left out; all zero reads 'source')."""
    parts = [f"{n} {w:.2f}" for n, w in zip(names, weights) if w > 1e-9]
    return " · ".join(parts) if parts else "source"


def restart_timer(handle, delay_s: float | None, callback):
    """Call ``callback`` ``delay_s`` from now on the running event loop (the kernel's), cancelling
    ``handle`` (an earlier timer); the new handle, or None where no loop runs here (scripts,
    tests outside asyncio) or ``delay_s`` is None, and then nothing is cancelled or started."""
    if delay_s is None:
        return None
    try:
        loop = asyncio.get_running_loop()
    except RuntimeError:
        return None
    if handle is not None:
        handle.cancel()
    return loop.call_later(delay_s, callback)


def _thumbnails(vertices: np.ndarray, faces: np.ndarray, size: int) -> list[bytes]:
    """PNG thumbnails of (K,N,3) keyframes from one shared camera, so sizes compare."""
    import torch

    from meshup_nb.export import render_preview
    from meshup_nb.render import RenderCache, ring_cameras

    everything = torch.as_tensor(np.asarray(vertices, dtype=np.float32).reshape(-1, 3))
    camera = ring_cameras(1, everything, elevation=20.0, distance=3.0, fov=45.0)
    cache = RenderCache()
    return [png_bytes(render_preview(V, faces, camera, size, cache=cache)[0]) for V in vertices]


class SettlesAfterDrags:
    """A view that previews while a control is dragged and draws in full once the drag pauses for
    ``settle_after_s``; the class supplies ``settle()`` and keeps ``_settle_handle``."""

    _settle_handle = None
    settle_after_s: float | None = None

    def _schedule_settle(self) -> bool:
        """(Re)start the timer that draws the full mesh once the drag pauses; False when no event
        loop runs here to fire it (outside a kernel), so no preview is drawn."""
        handle = restart_timer(self._settle_handle, self.settle_after_s, self.settle)
        if handle is None:
            return False
        self._settle_handle = handle
        return True


class KeyframeGallery:
    """A grid of keyframe thumbnails; clicking one (or ``select(k)``) shows it in the viewer.

    vertices : (K,N,3) keyframe meshes (same connectivity); weights : (K,n); faces : (F,3).
    K may be 0 (a gallery that :meth:`add` fills, e.g. by a field explorer's Bake); the viewer is
    left alone until a keyframe is selected then.
    """

    def __init__(self, viewer: Viewer, vertices: np.ndarray, weights: np.ndarray, faces: np.ndarray,
                 names: Sequence[str], *, columns: int = 4, thumb_size: int = 128):
        self.viewer = viewer
        self.vertices = np.asarray(vertices, dtype=np.float32)
        self.weights = np.atleast_2d(np.asarray(weights, dtype=np.float64))
        self.faces = np.asarray(faces, dtype=np.int64)
        self.names = [str(n) for n in names]
        if self.vertices.ndim != 3 or self.vertices.shape[0] != self.weights.shape[0]:
            raise ValueError(f"need vertices (K,N,3) and weights (K,n) with the same K, got {self.vertices.shape} "
                             f"and {self.weights.shape}")
        if self.weights.shape[1] != len(self.names):
            raise ValueError(f"weights have {self.weights.shape[1]} columns but {len(self.names)} concept names were given")
        self.columns = int(columns)
        self.thumb_size = int(thumb_size)
        self.selected: int | None = None
        self.captions = [caption(self.names, w) for w in self.weights]
        self._widget = None
        self._buttons = []
        if len(self.vertices):
            viewer.set_mesh(self.vertices[0], self.faces)

    @classmethod
    def from_keyframes(cls, keyframes, viewer: Viewer, **kwargs) -> KeyframeGallery:
        """From a finished :class:`meshup_nb.keyframes.KeyframeSet`."""
        return cls(viewer, keyframes.vertices(), keyframes.weights, keyframes.source.faces,
                   [c.name for c in keyframes.concepts], **kwargs)

    def __len__(self) -> int:
        return len(self.weights)

    def select(self, k: int) -> None:
        """Show keyframe k in the viewer."""
        if not 0 <= k < len(self):
            raise IndexError(f"keyframe {k} out of range: the gallery has {len(self)} keyframes")
        self.selected = int(k)
        self.viewer.set_positions(self.vertices[k])
        self.viewer.refresh()
        for i, b in enumerate(self._buttons):
            b.button_style = "info" if i == k else ""

    def add(self, vertices: np.ndarray, weights: Sequence[float], *, label: str | None = None) -> int:
        """Append a keyframe: vertices (N,3) with the gallery's connectivity at ``weights`` (n,),
        captioned by its weights and ``label``; returns its index. The thumbnails are drawn again
        from one camera over all keyframes, so sizes still compare."""
        V = np.asarray(vertices, dtype=np.float32)
        w = np.asarray(weights, dtype=np.float64)
        if V.ndim != 2 or V.shape[1] != 3 or (len(self.vertices) and V.shape != self.vertices.shape[1:]):
            raise ValueError(f"a keyframe must be (N,3) like the gallery's {self.vertices.shape[1:]}, got {V.shape}")
        if w.shape != (len(self.names),):
            raise ValueError(f"a keyframe needs {len(self.names)} weights ({self.names}), got {w.tolist()}")
        self.vertices = np.concatenate([self.vertices.reshape(-1, *V.shape), V[None]])
        self.weights = np.concatenate([self.weights.reshape(-1, len(w)), w[None]])
        self.captions.append(caption(self.names, w) + (f" {label}" if label else ""))
        if self._widget is not None:
            self._widget.children = self._cells()
        return len(self) - 1

    def _cells(self) -> list:
        import ipywidgets as w

        self._buttons = []
        if not len(self):
            return [w.HTML("<i>no keyframes yet</i>")]
        cells = []
        for k, png in enumerate(_thumbnails(self.vertices, self.faces, self.thumb_size)):
            button = w.Button(description=self.captions[k], tooltip=f"show keyframe {k}",
                              button_style="info" if k == self.selected else "",
                              layout=w.Layout(width=f"{self.thumb_size + 8}px"))
            button.on_click(lambda _, k=k: self.select(k))
            self._buttons.append(button)
            image = w.Image(value=png, format="png", width=self.thumb_size, height=self.thumb_size)
            cells.append(w.VBox([image, button]))
        return cells

    @property
    def widget(self):
        if self._widget is None:
            import ipywidgets as w

            self._widget = w.GridBox(self._cells(), layout=w.Layout(
                grid_template_columns=f"repeat({self.columns}, {self.thumb_size + 12}px)"))
        return self._widget

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)


# -------------------------------------------------------------------------------- triangle pad
_PAD_ESM = r"""
function render({ model, el }) {
  const W = 240, H = 214, M = 22;
  const canvas = document.createElement("canvas");
  canvas.width = W; canvas.height = H; canvas.style.cursor = "crosshair"; canvas.style.touchAction = "none";
  el.appendChild(canvas);
  const ctx = canvas.getContext("2d");
  const P = [[W / 2, M], [M, H - M], [W - M, H - M]];
  const xy = (w) => [w[0] * P[0][0] + w[1] * P[1][0] + w[2] * P[2][0], w[0] * P[0][1] + w[1] * P[1][1] + w[2] * P[2][1]];
  function bary(x, y) {
    const [a, b, c] = P;
    const det = (b[1] - c[1]) * (a[0] - c[0]) + (c[0] - b[0]) * (a[1] - c[1]);
    let l0 = ((b[1] - c[1]) * (x - c[0]) + (c[0] - b[0]) * (y - c[1])) / det;
    let l1 = ((c[1] - a[1]) * (x - c[0]) + (a[0] - c[0]) * (y - c[1])) / det;
    let l = [l0, l1, 1 - l0 - l1].map((v) => Math.max(0, v));
    const s = l[0] + l[1] + l[2];
    return l.map((v) => v / s);
  }
  function draw() {
    ctx.clearRect(0, 0, W, H);
    ctx.beginPath(); ctx.moveTo(...P[0]); ctx.lineTo(...P[1]); ctx.lineTo(...P[2]); ctx.closePath();
    ctx.fillStyle = "#f4f4f4"; ctx.fill(); ctx.strokeStyle = "#777"; ctx.stroke();
    ctx.fillStyle = "#333"; ctx.font = "12px sans-serif"; ctx.textAlign = "center";
    const labels = model.get("labels");
    ctx.fillText(labels[0] || "", P[0][0], P[0][1] - 8);
    ctx.fillText(labels[1] || "", P[1][0] + 10, P[1][1] + 16);
    ctx.fillText(labels[2] || "", P[2][0] - 10, P[2][1] + 16);
    ctx.fillStyle = "#1f77b4";
    for (const k of model.get("keyframes")) { const [x, y] = xy(k); ctx.beginPath(); ctx.arc(x, y, 3.5, 0, 7); ctx.fill(); }
    const [x, y] = xy(model.get("weights"));
    ctx.beginPath(); ctx.arc(x, y, 7, 0, 7); ctx.strokeStyle = "#d62728"; ctx.lineWidth = 3; ctx.stroke(); ctx.lineWidth = 1;
  }
  let dragging = false, last = 0;
  function pick(e, force) {
    const now = Date.now();
    if (!force && now - last < 40) return;  // ~25 updates a second while dragging
    last = now;
    const r = canvas.getBoundingClientRect();
    model.set("weights", bary(e.clientX - r.left, e.clientY - r.top));
    model.save_changes();
  }
  canvas.addEventListener("pointerdown", (e) => { dragging = true; canvas.setPointerCapture(e.pointerId); pick(e, true); });
  canvas.addEventListener("pointermove", (e) => { if (dragging) pick(e, false); });
  canvas.addEventListener("pointerup", (e) => { dragging = false; pick(e, true); });
  model.on("change:weights", draw); model.on("change:keyframes", draw); model.on("change:labels", draw);
  draw();
}
export default { render };
"""


class TrianglePad(anywidget.AnyWidget):
    """A 2D pad over the weight triangle of three concepts (corners = one concept at weight 1).

    ``weights`` (3 floats summing to 1) follows the pointer; set it from Python to move the
    marker. Values off the triangle are projected back (negatives clipped, renormalised).
    """

    _esm = _PAD_ESM
    weights = traitlets.List(traitlets.Float(), default_value=[1 / 3, 1 / 3, 1 / 3]).tag(sync=True)
    labels = traitlets.List(traitlets.Unicode(), default_value=["", "", ""]).tag(sync=True)
    keyframes = traitlets.List(traitlets.List(traitlets.Float()), default_value=[]).tag(sync=True)

    @traitlets.validate("weights")
    def _valid_weights(self, proposal):
        w = np.asarray(proposal["value"], dtype=np.float64)
        if w.shape != (3,) or not np.all(np.isfinite(w)):
            raise traitlets.TraitError(f"the triangle pad holds 3 finite weights, got {proposal['value']}")
        w = np.clip(w, 0.0, None)
        if w.sum() <= 0:
            raise traitlets.TraitError(f"the triangle pad's weights must not all be zero, got {proposal['value']}")
        return (w / w.sum()).tolist()


# ------------------------------------------------------------------------------------ explorer
class BlendExplorer(SettlesAfterDrags):
    """Explore a :class:`meshup_nb.keyframes.BlendSpace` live in a viewer.

    names : concept labels; faces : (F,3); source : the source Mesh (needed for Export).
    control : "auto" (the triangle pad for three concepts whose keyframes sum to 1, sliders
        otherwise) | "pad" | "sliders".
    out_dir : where Export writes ``blend_space.glb`` and ``blend_path.gif``.
    settle_after_s : during a drag, the viewer may draw a coarse stand-in of a large mesh; the
        full mesh is drawn this long after the last move (None: always the full mesh).
    """

    def __init__(self, viewer: Viewer, space, names: Sequence[str], faces: np.ndarray, *, source=None,
                 control: str = "auto", out_dir: str | os.PathLike = "blend_export", frames_per_leg: int = 8,
                 settle_after_s: float | None = 0.25):
        self.viewer = viewer
        self.settle_after_s = settle_after_s
        self._settle_handle = None
        self.space = space
        self.names = [str(n) for n in names]
        if len(self.names) != space.n_concepts:
            raise ValueError(f"{len(self.names)} names for a blend space of {space.n_concepts} concepts")
        self.faces = np.asarray(faces, dtype=np.int64)
        self.source = source
        self.out_dir = Path(out_dir)
        self.frames_per_leg = int(frames_per_leg)
        on_plane = bool(np.allclose(space.weights.sum(axis=1), 1.0))
        if control == "auto":
            control = "pad" if space.n_concepts == 3 and on_plane else "sliders"
        if control not in ("pad", "sliders"):
            raise ValueError(f"control must be 'auto', 'pad' or 'sliders', got {control!r}")
        if control == "pad" and (space.n_concepts != 3 or not on_plane):
            raise ValueError("the triangle pad needs three concepts whose keyframe weights sum to 1; use control='sliders'")
        self.control = control
        self.exports: dict[str, Path] = {}
        self._buffer = np.empty_like(space.vertices[0])
        start = space.weights.mean(axis=0)
        self.weights = start.tolist()
        self.shown_weights = start.tolist()
        self.updates = 0
        if control == "pad":
            self.pad = TrianglePad(weights=self.weights, labels=self.names, keyframes=space.weights.tolist())
            self.pad.observe(lambda ch: self.show(ch["new"], preview=True), names="weights")
            self.sliders = None
        else:
            self.pad = None
            self.sliders = WeightSliders(self.names, start, total="one" if on_plane else "at_most_one",
                                         on_change=lambda w: self.show(w, preview=True))
        self._status = None
        self._widget = None
        viewer.set_mesh(space.vertices[0], self.faces)
        self.show(self.weights)

    @classmethod
    def from_keyframes(cls, keyframes, viewer: Viewer, **kwargs) -> BlendExplorer:
        """From a finished :class:`meshup_nb.keyframes.KeyframeSet` (exports go to its folder)."""
        kwargs.setdefault("out_dir", keyframes.folder / "export")
        return cls(viewer, keyframes.blend_space(), [c.name for c in keyframes.concepts], keyframes.source.faces,
                   source=keyframes.source, **kwargs)

    # ------------------------------------------------------------------ live view
    def show(self, weights: Sequence[float], *, preview: bool = False) -> np.ndarray:
        """Interpolate at ``weights`` (projected onto the keyframes' hull when outside it) and show
        the result; returns the (N,3) positions now in the viewer. preview=True (what a drag of the
        pad or sliders does) lets the viewer draw a coarse stand-in first; the full mesh follows
        ``settle_after_s`` after the last move (or at :meth:`settle`)."""
        w = np.asarray(weights, dtype=np.float64)
        V = self.space.interpolate(w, clamp=True, out=self._buffer)
        preview = preview and self._schedule_settle()
        self.viewer.set_positions(V, preview=preview)
        self.weights = w.tolist()
        self.shown_weights = self.space.reached(w).tolist()
        self.updates += 1
        self.viewer.refresh()
        self._update_status()
        return V

    def settle(self) -> None:
        """Draw the full mesh after a drag's coarse previews."""
        self._settle_handle = None
        if self.viewer.settle():
            self.viewer.refresh()

    def set(self, weights: Sequence[float]) -> np.ndarray:
        """Move the control (pad or sliders) to ``weights``, as a user would."""
        if self.pad is not None:
            self.pad.weights = [float(x) for x in weights]
        else:
            self.sliders.set_weights(weights)
        return self._buffer

    # ------------------------------------------------------------------ export
    def path(self) -> np.ndarray:
        """A closed path of weight vectors through the keyframes, in their order (for the GIF)."""
        from meshup_nb.keyframes import closed_path

        return closed_path(self.space.weights, self.frames_per_leg)

    def export(self, kinds: Sequence[str] = ("glb", "gif"), out_dir: str | os.PathLike | None = None) -> dict[str, Path]:
        """Write ``blend_space.glb`` (keyframes as morph targets) and/or ``blend_path.gif``."""
        from meshup_nb.keyframes import export_glb_morph, render_morph_animation

        if self.source is None:
            raise ValueError("export needs the source Mesh (its UVs and file layout): pass source= to BlendExplorer")
        unknown = set(kinds) - {"glb", "gif"}
        if unknown:
            raise ValueError(f"unknown export kinds {sorted(unknown)}; choose from 'glb' and 'gif'")
        out = Path(out_dir) if out_dir is not None else self.out_dir
        paths = {}
        if "glb" in kinds:
            names = [caption(self.names, w) for w in self.space.weights]
            paths["glb"] = export_glb_morph(self.source, self.space.vertices, out / "blend_space.glb", target_names=names)
        if "gif" in kinds:
            paths["gif"] = render_morph_animation(self.source, self.space, self.path(), out / "blend_path.gif",
                                                  labels=self.names)
        self.exports.update(paths)
        self._update_status()
        return paths

    # ------------------------------------------------------------------ widget
    def _update_status(self) -> None:
        if self._status is None:
            return
        shown = caption(self.names, self.shown_weights)
        files = "".join(f"<br>{k}: <code>{p}</code>" for k, p in self.exports.items())
        self._status.value = f"showing <b>{shown}</b>{files}"

    @property
    def widget(self):
        if self._widget is None:
            import ipywidgets as w

            kind = w.Dropdown(options=[("GLB + GIF", ("glb", "gif")), ("GLB", ("glb",)), ("GIF", ("gif",))],
                              value=("glb", "gif"), description="export")
            button = w.Button(description="Export", icon="download", disabled=self.source is None)
            self._status = w.HTML()

            def on_export(_):
                button.disabled = True
                try:
                    self.export(kind.value)
                except (ValueError, OSError) as exc:
                    self._status.value = f"export failed: {exc}"
                finally:
                    button.disabled = False

            button.on_click(on_export)
            control = self.pad if self.pad is not None else self.sliders.widget
            self._update_status()
            self._widget = w.VBox([control, w.HBox([kind, button]), self._status])
        return self._widget

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)


def keyframe_views(keyframes, viewer: Viewer | None = None, **explorer_kwargs):
    """(gallery, explorer) over one viewer for a finished KeyframeSet."""
    if viewer is None:
        from meshup_nb.widgets.viewer import PyVistaViewer

        viewer = PyVistaViewer()
    gallery = KeyframeGallery.from_keyframes(keyframes, viewer)
    explorer = BlendExplorer.from_keyframes(keyframes, viewer, **explorer_kwargs)
    return gallery, explorer
