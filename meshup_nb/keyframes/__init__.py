"""Keyframes and the continuous blend space (paper, "continuous concept space").

A few BSD runs at chosen weight vectors (keyframes) give meshes that share the source's
connectivity, so any weight vector inside their hull is reached by interpolating vertices:
barycentric within the Delaunay cell of the keyframe weights that contains it. Exact at
keyframes, continuous across cells, and cheap enough for a slider (a weighted sum of <= N+1 arrays).

One job a module: ``blend`` (the simplex grid and :class:`BlendSpace`), ``keyframe_set``
(:class:`KeyframeSet`: a grid's runs in one folder), ``manifest`` (the folder's manifest.json and
keyframe files), ``workers`` (running keyframes on a pool, Ctrl-C included), ``morph`` (GLB morph
targets, GIF/MP4 of a blend path).
"""
from meshup_nb.keyframes.blend import SIMPLEX_GRID_LIMIT, BlendSpace, closed_path, simplex_grid, simplex_grid_size
from meshup_nb.keyframes.keyframe_set import KeyframeSet
from meshup_nb.keyframes.manifest import MANIFEST, read_manifest
from meshup_nb.keyframes.morph import export_glb_morph, render_morph_animation
from meshup_nb.keyframes.workers import run_keyframe

__all__ = ["MANIFEST", "SIMPLEX_GRID_LIMIT", "BlendSpace", "KeyframeSet", "closed_path", "export_glb_morph",
           "read_manifest", "render_morph_animation", "run_keyframe", "simplex_grid", "simplex_grid_size"]
