"""Painted blend weights: a per-vertex weight map per concept, and the brush that edits them.

:class:`WeightMaps` holds ``values`` (N, n_concepts) in [0, 1] with sum_j w_j(v) <= 1 (the scalar
weights' rule, per vertex), a ``painted`` mask of the same shape so that "never painted" is told
apart from "painted 0", and the geometry hash of the mesh it belongs to. Every edit (a brush
stroke, a fill, a grow, a normalisation, an assignment) is one undoable step. The viewer's brush
calls these methods and draws the results; the maths lives here.

One module per part: ``maps`` (WeightMaps: construction, queries, the edit record), ``brush``
(Brush and the painting edits: strokes, fill, grow, normalisation, undo), ``distance`` (where a
brush reaches: radius-limited geodesic and Euclidean distances, the X-mirror map), ``files``
(.npy/.npz/PLY save and load, ``load_weight_map``) and ``checks`` (the error type and the
validation every part shares).
"""
from meshup_nb.weightmaps.brush import BRUSH_MODES, DISTANCES, FALLOFFS, Brush
from meshup_nb.weightmaps.checks import SUM_TOLERANCE, WeightMapError, geometry_hash
from meshup_nb.weightmaps.distance import EDGE_PATH_EXCESS
from meshup_nb.weightmaps.files import load_weight_map
from meshup_nb.weightmaps.maps import UNDO_STEPS, WeightMaps

__all__ = ["BRUSH_MODES", "DISTANCES", "EDGE_PATH_EXCESS", "FALLOFFS", "SUM_TOLERANCE", "UNDO_STEPS", "Brush",
           "WeightMapError", "WeightMaps", "geometry_hash", "load_weight_map"]
