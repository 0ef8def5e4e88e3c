"""The source mesh, the --control files localising concepts on it and the --weight-map files
painting their weights on it."""
from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np

from meshup_nb.cli.options import CLIError

if TYPE_CHECKING:
    from meshup_nb.mesh import Mesh


def load_source(spec: str):
    """The mesh of a file, or the built-in icosphere[:LEVEL]."""
    from meshup_nb.mesh import Mesh, MeshError, icosphere

    if spec.startswith("icosphere"):
        _, _, level = spec.partition(":")
        try:
            return icosphere(int(level) if level else 4)
        except MeshError as exc:  # a level out of range
            raise CLIError(f"bad built-in source {spec!r}: {exc}") from exc
        except ValueError as exc:
            raise CLIError(f"bad built-in source {spec!r}: use icosphere or icosphere:LEVEL (e.g. icosphere:3)") from exc
    try:
        return Mesh.load(spec)
    except MeshError as exc:
        raise CLIError(str(exc)) from exc


def read_ids(path: str, source: Mesh, default_numbering: str) -> np.ndarray:
    """Geometry (welded) vertex ids from a control file, mapped from the file's own numbering when
    the file says so or states nothing and ``default_numbering`` is "file"."""
    from meshup_nb.concepts import read_control_file

    try:
        ids, numbering = read_control_file(path)
    except (FileNotFoundError, ValueError) as exc:
        raise CLIError(f"control vertex file: {exc}") from exc
    if ids.size == 0:
        raise CLIError(f"control vertex file {path} holds no vertex ids")
    from meshup_nb.mesh import MeshError

    numbering = numbering or default_numbering
    n = source.n_file_vertex_ids if numbering == "file" else source.n_vertices
    bad = ids[(ids < 0) | (ids >= n)]
    if bad.size:
        raise CLIError(f"control vertex file {path}: {numbering}-numbered ids {bad[:5].tolist()} are out of range "
                       f"for {n} vertices (valid 0-based ids 0..{n - 1})"
                       + (" (--control-numbering geometry reads welded ids)" if numbering == "file" else ""))
    if numbering != "file":
        return ids
    try:
        return np.unique(source.to_geometry_ids(ids))
    except MeshError as exc:  # an id of a vertex no face uses
        raise CLIError(f"control vertex file {path}: {str(exc).partition(': ')[2]}") from exc


def parse_control(items: list[str], n_concepts: int, source: Mesh,
                  default_numbering: str = "file") -> dict[int, np.ndarray]:
    """{concept index: geometry vertex ids} of the --control CONCEPT_INDEX:FILE items."""
    control = {}
    for item in items or []:
        index, sep, path = item.partition(":")
        if not sep or not (index[1:] if index[:1] == "-" else index).isdigit():
            raise CLIError(f"--control takes CONCEPT_INDEX:FILE (e.g. 0:head_ids.txt), got {item!r}")
        if not 0 <= int(index) < n_concepts:
            raise CLIError(f"--control {item!r}: concept index {index} out of range for {n_concepts} concept(s): "
                           f"give 0..{n_concepts - 1}, the 0-based position of the concept on the command line")
        if int(index) in control:
            raise CLIError(f"--control {item!r}: concept {index} already has a --control file; give one file per "
                           f"concept (merge the ids into one file)")
        control[int(index)] = read_ids(path, source, default_numbering)
    return control


def _map_file(spec: str) -> tuple[str, str | None]:
    """(file, attribute) of FILE or FILE:ATTRIBUTE; a FILE that exists as given keeps its colons
    (C:\\maps\\top.npy)."""
    from pathlib import Path

    path, sep, attribute = spec.rpartition(":")
    if Path(spec).is_file() or not sep or not path:
        return spec, None
    return path, attribute or None


def parse_weight_maps(items: list[str], n_concepts: int, source: Mesh, weights: list[float] | None,
                      normalize: bool = False) -> np.ndarray | None:
    """The (N, n_concepts) weight maps of the --weight-map CONCEPT_INDEX=FILE[:ATTRIBUTE] items
    (None without any): each file's map in the mesh file's own vertex numbering (or the welded one
    when its length says so: ``load_weight_map``), the concepts without one at their --weights
    value (default: equal shares) at every vertex. A vertex whose weights sum above 1 is refused,
    or with ``normalize`` scaled down to sum 1."""
    from meshup_nb.painted import WEIGHT_SUM_TOLERANCE
    from meshup_nb.weightmaps import WeightMapError, load_weight_map

    if not items:
        if normalize:
            raise CLIError("--normalize-maps scales --weight-map maps and there are none: give --weight-map "
                           "CONCEPT_INDEX=FILE, or drop --normalize-maps")
        return None
    given = {}
    for item in items:
        index, sep, spec = item.partition("=")
        if not sep or not spec or not (index[1:] if index[:1] == "-" else index).isdigit():
            raise CLIError(f"--weight-map takes CONCEPT_INDEX=FILE or CONCEPT_INDEX=FILE.ply:ATTRIBUTE (e.g. "
                           f"0=top.npy, 1=painted.ply:weight_cone), got {item!r}")
        j = int(index)
        if not 0 <= j < n_concepts:
            raise CLIError(f"--weight-map {item!r}: concept index {j} out of range for {n_concepts} concept(s): give "
                           f"0..{n_concepts - 1}, the 0-based position of the concept on the command line")
        if j in given:
            raise CLIError(f"--weight-map {item!r}: concept {j} already has a --weight-map; give one map per concept")
        path, attribute = _map_file(spec)
        try:
            given[j] = load_weight_map(path, attribute, mesh=source)
        except WeightMapError as exc:
            raise CLIError(f"--weight-map {item!r}: {exc}") from exc
    if weights is not None and len(given) == n_concepts:
        raise CLIError(f"--weights {weights} has no effect: every concept has a --weight-map; drop --weights")
    numbers = [1.0 / n_concepts] * n_concepts if weights is None else weights
    for j, w in enumerate(numbers):
        if j not in given and not 0.0 <= w <= 1.0:
            raise CLIError(f"--weights {weights}: concept {j} has no --weight-map and weight {w:g}; give a weight in "
                           f"[0, 1]")
    maps = np.stack([given[j] if j in given else np.full(source.n_vertices, float(numbers[j]))
                     for j in range(n_concepts)], axis=1)
    total = maps.sum(axis=1)
    if normalize:
        return maps / np.maximum(total, 1.0)[:, None]
    worst = int(np.argmax(total))
    if total[worst] > 1.0 + WEIGHT_SUM_TOLERANCE:
        parts = " + ".join(f"{maps[worst, j]:.4g} (concept {j}{'' if j in given else ', --weights'})"
                           for j in range(n_concepts))
        over = int((total > 1.0 + WEIGHT_SUM_TOLERANCE).sum())
        raise CLIError(f"--weight-map: the weights sum to {total[worst]:.6g} > 1 at {over} of {len(total)} vertices "
                       f"(worst: {_vertex_name(source, worst)}: {parts}); lower the maps or --weights, or pass "
                       f"--normalize-maps to scale each such vertex's weights to sum 1")
    return maps


def _vertex_name(source: Mesh, vertex: int) -> str:
    """A welded vertex as its user numbers it: the file's first vertex record of it where the file's
    numbering differs."""
    own = np.flatnonzero(source.file_vertex_map == vertex)
    if own.size and not np.array_equal(source.file_vertex_map, np.arange(source.n_vertices)):
        return f"file vertex {int(own[0])}"
    return f"vertex {vertex}"
