"""Notebook widgets: a 3D viewer with picking, the live ROI overlay, weight sliders, the keyframe
gallery and blend explorer, the blend field explorer, the weight-map brush, and MeshUpApp composing them around a Deformer.

These modules hold no maths: they call the library (deform, roi, keyframes, render) and show
the results. pyvista/VTK is imported only when a PyVistaViewer is made.
"""
from meshup_nb.widgets.app import MeshUpApp
from meshup_nb.widgets.field_explorer import FieldExplorer
from meshup_nb.widgets.gallery import BlendExplorer, KeyframeGallery, TrianglePad, caption, keyframe_views
from meshup_nb.widgets.overlay import ROIOverlay
from meshup_nb.widgets.paint import WeightPainter
from meshup_nb.widgets.picking import CONCEPT_COLORS, ControlPicker, read_vertex_ids, write_vertex_ids
from meshup_nb.widgets.sliders import WeightSliders
from meshup_nb.widgets.viewer import (
    BACKENDS,
    PICKING_BACKENDS,
    PickingUnavailableError,
    PyVistaViewer,
    RecordingViewer,
    Viewer,
    default_backend,
    frontend_present,
    png_bytes,
)

__all__ = [
    "BACKENDS", "PICKING_BACKENDS", "CONCEPT_COLORS",
    "BlendExplorer", "ControlPicker", "FieldExplorer", "KeyframeGallery", "MeshUpApp", "PickingUnavailableError",
    "PyVistaViewer", "ROIOverlay", "RecordingViewer", "TrianglePad", "Viewer", "WeightPainter", "WeightSliders",
    "caption", "default_backend", "frontend_present", "keyframe_views", "png_bytes",
    "read_vertex_ids", "write_vertex_ids",
]
