"""Painted blend weights in a run: per-vertex maps w_j(v), checked against the mesh and the
concepts, and rasterised into a step's views as the per-pixel weights BSD blends with
(``guidance.bsd.split_weights``).

A run's maps are one (N, n_concepts) array: column j is concept j's weight at every vertex; a
concept without a map of its own has its number from ``weights`` in every row (a number is the
constant map). Every row sums to at most 1 (+1e-6), as the numbers do.

Into the views (``view_weights``): each map is interpolated over the faces like the ROI mask R'_m
(the step's own fragments, no second raster pass), at the UNet input grid. Pixels the surface
covers in part take the rest of their weight, and background pixels all of it, from the surface
around them (push-pull: the coverage-weighted mean of the map over the finest coarser cell that
holds any surface), so the silhouette's outside reads the weight of the surface next to it and a
constant map gives its value at every pixel; a view with no surface at all takes each map's mean.

With a blend field (config field.degree >= 1) a map says where its concept may act and the step's
drawn w says how much: concept j's weight at pixel p of a step at w is w_j m_j(p) (m_j from
``view_weights``). Maps are then each in [0, 1] with no bound on a row's sum (sum_j w_j m_j <=
sum_j w_j <= 1), a concept a dict leaves out has the map 1, and ``weights`` is the field's default
w as without maps. Maps that are 1 everywhere are the plain field; other constant maps c are the
field with the numbers w_j c_j at every step (c as the float32 maps hold it), bit for bit. What
reads numbers, not maps (the localisation's inverse-mask term and its passes), reads w_j mean(m_j).

In a localised run, once a localised concept has a 3D ROI mask (past the warm-up, a V_R with an
update: roi.Localizer.map_masks), its per-vertex map is multiplied by that 0/1 mask before it is
rasterised: outside its ROI it has weight 0. Before that its map alone applies.
"""
from __future__ import annotations

from collections.abc import Mapping, Sequence

import numpy as np
import torch
import torch.nn.functional as F

from meshup_nb.deform_checks import default_weights
from meshup_nb.guidance.bsd import cfg_weights, resolve_cfg, validate_weights
from meshup_nb.render import Cameras, Fragments, rasterize_vertex_field

__all__ = ["WEIGHT_SUM_TOLERANCE", "vertex_weight_maps", "constant_columns", "view_weights", "run_weights", "run_cfg",
           "maps_digest", "maps_record", "maps_mismatch", "MAPS_FILE"]

WEIGHT_SUM_TOLERANCE = 1e-6  # as guidance.bsd's for numbers


def vertex_weight_maps(weight_maps, weights: Sequence[float] | None, n_vertices: int, n_concepts: int, *,
                       field: bool = False) -> np.ndarray:
    """``weight_maps`` — an (N, n_concepts) array, or {concept index: (N,) array} with the other
    concepts at their number in ``weights`` — as one checked (N, n_concepts) float64 array.
    ValueError, one line naming the concept, for a wrong length, NaN, a value outside [0, 1] or a
    row summing above 1; a full array with ``weights`` too is ambiguous and refused. With
    ``field`` (module docstring) ``weights`` is not read: a dict's other concepts get the map 1,
    and rows may sum above 1."""
    if field:
        weights = [1.0] * n_concepts
    if isinstance(weight_maps, Mapping):
        if weights is None:
            raise ValueError(f"weight_maps gives maps for concepts {sorted(weight_maps)} only: give weights= for "
                             f"the others (a number is the constant map), or a full (N={n_vertices}, "
                             f"{n_concepts}) array")
        out = np.repeat(np.asarray(weights, dtype=np.float64)[None], n_vertices, axis=0)
        for j, column in weight_maps.items():
            if isinstance(j, bool) or not isinstance(j, (int, np.integer)) or not 0 <= j < n_concepts:
                raise ValueError(f"weight_maps key {j!r} is not a concept index 0..{n_concepts - 1}")
            out[:, int(j)] = _column(column, f"the weight map of concept {j}", n_vertices)
    else:
        if weights is not None and not field:
            raise ValueError("give weights= or a full weight_maps array, not both (with maps for some concepts "
                             "only, pass {concept index: map} and weights= for the rest)")
        out = _float_array(weight_maps, "weight_maps")
        if out.shape != (n_vertices, n_concepts):
            hint = "; it looks transposed, pass its .T" if out.shape == (n_concepts, n_vertices) else ""
            raise ValueError(f"weight_maps has shape {out.shape}; expected (N={n_vertices} vertices, "
                             f"{n_concepts} concepts){hint}")
        for j in range(n_concepts):
            _column(out[:, j], f"the weight map of concept {j}", n_vertices)
    if field:
        return out  # each map scales its concept's drawn w_j, whose sum is already at most 1
    total = out.sum(axis=1)
    worst = int(np.argmax(total))
    if total[worst] > 1.0 + WEIGHT_SUM_TOLERANCE:
        raise ValueError(f"weight maps sum to {total[worst]:.6g} > 1 at vertex {worst} (concepts' values "
                         f"{np.round(out[worst], 6).tolist()}): keep every vertex's total at most 1")
    return out


def _float_array(values, what: str) -> np.ndarray:
    if isinstance(values, torch.Tensor):
        values = values.detach().cpu().numpy()
    try:
        return np.asarray(values, dtype=np.float64)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{what} must be numbers, got {type(values).__name__} ({exc})") from exc


def _column(values, what: str, n_vertices: int) -> np.ndarray:
    column = _float_array(values, what)
    if column.shape != (n_vertices,):
        raise ValueError(f"{what} has shape {column.shape}; expected ({n_vertices},), one value per vertex of the "
                         f"mesh (was it painted on another mesh?)")
    nan = np.flatnonzero(np.isnan(column))
    if nan.size:
        raise ValueError(f"{what} has NaN at {nan.size} vertices (first: {int(nan[0])}); give every vertex a weight")
    if column.min() < 0.0 or column.max() > 1.0:
        raise ValueError(f"{what} has values in [{column.min():.10g}, {column.max():.10g}]; weights are in [0, 1]")
    return column


def constant_columns(maps: np.ndarray) -> list[float] | None:
    """Each column's value when every column of (N, n) ``maps`` is one value throughout (the run
    is then the scalar-weight run, bit for bit), else None."""
    if np.all(maps == maps[:1]):
        return [float(w) for w in maps[0]]
    return None


def view_weights(maps: torch.Tensor, V: torch.Tensor, faces: torch.Tensor, cameras: Cameras, resolution: int,
                 fragments: Fragments | None = None) -> list[torch.Tensor]:
    """Per concept its per-pixel weight (B, res, res) in the views of ``cameras`` (module
    docstring: the background). maps : (N, n) float; fragments : the step's render (reused where
    its size is a multiple of ``resolution``)."""
    with torch.no_grad():
        table = torch.cat([maps.to(V), torch.ones_like(maps[:, :1], dtype=V.dtype)], dim=1)
        img = rasterize_vertex_field(table, V.detach(), faces, cameras, resolution, fragments=fragments)
        values, cover = img[:, :-1], img[:, -1:].clamp(0.0, 1.0)
        fill = _pulled(values, cover, maps.to(V).mean(0))
        weights = (values + (1.0 - cover) * fill).clamp_(0.0, 1.0)
    return list(weights.float().unbind(1))


def _pulled(values: torch.Tensor, cover: torch.Tensor, fallback: torch.Tensor) -> torch.Tensor:
    """(B,n,h,w) the surface's mean weight at each pixel, from the finest level of a 2x pyramid
    whose cell there holds surface. values : coverage-premultiplied (B,n,h,w); cover (B,1,h,w)."""
    levels = [(values, cover)]
    while max(levels[-1][1].shape[-2:]) > 1:
        v, c = levels[-1]
        hw = ((v.shape[-2] + 1) // 2, (v.shape[-1] + 1) // 2)
        levels.append((F.adaptive_avg_pool2d(v, hw), F.adaptive_avg_pool2d(c, hw)))
    estimate = fallback.reshape(1, -1, 1, 1).expand_as(levels[-1][0])
    for v, c in reversed(levels):
        estimate = F.interpolate(estimate, size=v.shape[-2:], mode="nearest")
        estimate = torch.where(c > 0, v / c.clamp(min=1e-12), estimate)
    return estimate


def run_weights(weights, weight_maps, n_vertices: int, n_concepts: int, device=None, *, field: bool = False):
    """A run's (numbers, maps): without maps, or with maps that are each one value throughout, the
    checked numbers and None (the scalar run, bit for bit); else each concept's mean weight over
    the vertices (a point of the blend simplex, what config.json and the checkpoint's ``weights``
    name) and the (N, n) float32 maps on ``device``. With ``field`` (module docstring) the numbers
    are ``weights`` (default: equal shares), the field's default w, and the maps are None only
    when they are 1 everywhere (the plain field); other constant maps are kept, as the scale of
    each step's w and what a checkpoint records."""
    if weight_maps is None or field:
        numbers = validate_weights(default_weights(weights, n_concepts), n_concepts)
        if weight_maps is None:
            return numbers, None
        maps = vertex_weight_maps(weight_maps, None, n_vertices, n_concepts, field=True)
        return numbers, None if np.all(maps == 1.0) else torch.as_tensor(maps.astype(np.float32), device=device)
    given = None if weights is None else validate_weights(weights, n_concepts)
    maps = vertex_weight_maps(weight_maps, given, n_vertices, n_concepts)
    constant = constant_columns(maps)
    if constant is not None:
        return validate_weights(constant, n_concepts), None
    maps = maps.astype(np.float32)  # what steps blend with and checkpoints keep: a resume's means are these
    means = [min(1.0, float(m)) for m in maps.astype(np.float64).mean(axis=0)]
    return means, torch.as_tensor(maps, device=device)


def run_cfg(cfg: str, numbers: Sequence[float], maps: torch.Tensor | None) -> str:
    """The run's CFG formula (``resolve_cfg``); with maps, by ``cfg_weights``'s rule over them."""
    columns = {} if maps is None else dict(enumerate(maps.unbind(1)))
    return resolve_cfg(cfg, cfg_weights([float(c.max()) for c in columns.values()] or numbers, columns))


def maps_digest(maps: torch.Tensor | np.ndarray) -> str:
    """sha256 of (N, n) maps as float32 (what config.json and a resume compare)."""
    import hashlib

    array = maps.detach().cpu().numpy() if isinstance(maps, torch.Tensor) else np.asarray(maps)
    return hashlib.sha256(np.ascontiguousarray(array, dtype=np.float32).tobytes()).hexdigest()


MAPS_FILE = "weight_maps.npy"


def maps_record(maps: torch.Tensor | None, folder=None) -> dict | None:
    """What config.json records of a run's maps: None without any, else their shape and sha256
    (maps_digest), and with ``folder`` the file they are written to there (``weight_maps.npy``,
    (N, n) float32, atomically)."""
    if maps is None:
        return None
    record = {"shape": list(maps.shape), "sha256": maps_digest(maps)}
    if folder is not None:
        from pathlib import Path

        from meshup_nb.fileio import atomic_path

        with atomic_path(Path(folder) / MAPS_FILE) as tmp:
            np.save(tmp, maps.detach().cpu().numpy().astype(np.float32))
        record["file"] = MAPS_FILE
    return record


def maps_mismatch(asked, stored: np.ndarray | None, weights: Sequence[float], n_vertices: int, *,
                  field: bool = False) -> str | None:
    """Why ``asked`` (weight_maps as the Deformer takes them; a dict's other concepts at
    ``weights``, or with ``field`` at 1) are not a checkpoint's ``stored`` maps (None: a scalar
    run, or a plain field), or None when they are."""
    n = len(weights)
    _, mine = run_weights(weights if isinstance(asked, Mapping) or field else None, asked, n_vertices, n, field=field)
    if mine is None and stored is None:
        return None
    if mine is not None and stored is not None and maps_digest(mine) == maps_digest(stored):
        return None
    shown = [("none" if m is None else f"sha256 {maps_digest(m)[:12]}...") for m in (mine, stored)]
    return f"weight maps: {shown[0]} (checkpoint: {shown[1]})"
