"""The 3D ROI map as a colour overlay on the mesh, refreshed while it accumulates.

Modes: "contour" draws the normalised map (0..1, fixed colour range so successive refreshes are
comparable) with the threshold iso-line on it; "mask" draws only the thresholded 3D mask (the
vertices the localisation keeps); "off" removes the overlay. Values come from
``Deformer.roi_map(c)`` (min-max normalised V_R), the threshold from ``Deformer.config.roi``.
"""
from __future__ import annotations

import numpy as np

from meshup_nb.widgets.viewer import Viewer

__all__ = ["ROIOverlay", "MODES"]

MODES = ("contour", "mask", "off")
MASK_COLORS = ("lightgrey", "gold")  # outside / inside the 3D mask


class ROIOverlay:
    """Show an ROI map on ``viewer``.

    threshold : the mask threshold (paper: 0.8; pass ``deformer.config.roi.threshold``).
    every : while a run is going, refresh at most every ``every`` steps (``update(..., step=)``);
        accumulating V_R changes slowly, and a refresh costs a scalar upload plus a contour.
    """

    def __init__(self, viewer: Viewer, *, threshold: float = 0.8, mode: str = "contour", every: int = 5,
                 cmap: str = "viridis", contour_color: str = "magenta"):
        if not 0.0 < threshold < 1.0:
            raise ValueError(f"ROI threshold must be in (0, 1), got {threshold}")
        if every < 1:
            raise ValueError(f"every must be >= 1 step, got {every}")
        self.viewer = viewer
        self.threshold = float(threshold)
        self.mode = self._check_mode(mode)
        self.every = int(every)
        self.cmap = cmap
        self.contour_color = contour_color
        self.values: np.ndarray | None = None
        self.last_step: int | None = None
        # another overlay has the viewer (the paint tool's map): values are kept, nothing is drawn
        self.hidden = False
        self.refreshes = 0
        self._widget = None

    @staticmethod
    def _check_mode(mode: str) -> str:
        if mode not in MODES:
            raise ValueError(f"overlay mode must be one of {MODES}, got {mode!r}")
        return mode

    @property
    def mask(self) -> np.ndarray | None:
        """(N,) bool: vertices at or above the threshold (None before the first update)."""
        return None if self.values is None else self.values >= self.threshold

    def due(self, step: int) -> bool:
        """Whether an update at ``step`` would refresh (the throttle)."""
        return self.last_step is None or step - self.last_step >= self.every or step < self.last_step

    def update(self, values: np.ndarray, *, step: int | None = None, force: bool = False, refresh: bool = True) -> bool:
        """Set new ROI values (N,) in [0,1]; returns whether the view was refreshed.

        With ``step`` the update is throttled to every ``self.every`` steps unless ``force``.
        ``refresh=False`` changes the scene without rendering (a caller that renders once for
        several changes).
        """
        if step is not None and not force and not self.due(step):
            return False
        values = np.asarray(values, dtype=np.float64).ravel()
        if not np.all(np.isfinite(values)):
            raise ValueError("ROI values must be finite; got NaN or inf")
        self.values = values
        if step is not None:
            self.last_step = int(step)
        self._apply(refresh)
        return True

    def set_mode(self, mode: str) -> None:
        self.mode = self._check_mode(mode)
        if self._widget is not None and self._widget.value != mode:
            self._widget.value = mode
        if self.values is not None or mode == "off":
            self._apply(True)

    def clear(self) -> None:
        self.values, self.last_step = None, None
        self._apply(True)

    def _apply(self, refresh: bool) -> None:
        if self.hidden:
            return
        v = self.viewer
        if self.values is None or self.mode == "off":
            v.set_scalars(None)
            v.set_contour(None)
        elif self.mode == "contour":
            v.set_scalars(self.values, clim=(0.0, 1.0), cmap=self.cmap)
            v.set_contour(self.values, self.threshold, color=self.contour_color)
        else:
            v.set_scalars(self.mask.astype(np.float64), clim=(0.0, 1.0), cmap=list(MASK_COLORS))
            v.set_contour(None)
        self.refreshes += 1
        if refresh:
            v.refresh()

    @property
    def widget(self):
        """A toggle between the map with its threshold contour, the mask, and no overlay."""
        if self._widget is None:
            import ipywidgets as w

            self._widget = w.ToggleButtons(
                options=[(f"map + {self.threshold:g} contour", "contour"), ("mask", "mask"), ("off", "off")],
                value=self.mode, description="ROI",
            )
            self._widget.observe(lambda ch: self.set_mode(ch["new"]), names="value")
        return self._widget

    def _ipython_display_(self) -> None:
        from IPython.display import display

        display(self.widget)
