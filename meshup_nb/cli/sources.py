"""The source mesh and the --control files localising concepts on it."""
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
