"""Weight maps on disk (:meth:`WeightMaps.save`, :meth:`WeightMaps.load`, :func:`load_weight_map`):

- ``.npy``: the (N, n) float64 ``values`` alone (any tool reads it; ``--weight-map j=FILE`` takes an
  (N,) one or a column of an (N, n) one);
- ``.npz``: everything: ``values``, ``painted``, ``names`` and ``geometry`` (checked on load);
- ``.ply``: the mesh with one ``property float weight_<name>`` per concept and the active concept's
  map again as ``quality`` (MeshLab's per-vertex scalar); Blender 4.1+ imports each as a float
  attribute. A ``comment meshup_nb geometry <hash>`` line lets a load check the mesh.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from meshup_nb.weightmaps.checks import WeightMapError, checked_map, geometry_hash, geometry_of

if TYPE_CHECKING:
    from meshup_nb.weightmaps.maps import WeightMaps

__all__ = ["MapFiles", "load_weight_map"]

_PLY_PREFIX = "weight_"
_PLY_COMMENT = "meshup_nb geometry "


class MapFiles:
    """Saving and loading of :class:`~meshup_nb.weightmaps.WeightMaps`."""

    @classmethod
    def load(cls, path, mesh, names: Sequence[str] | None = None, *, normalize: bool = False,
             **kwargs) -> WeightMaps:
        """Maps saved by :meth:`save` (.npz with everything, .npy values, .ply weight_<name>
        attributes) for ``mesh``; another mesh (vertex count, or the geometry hash the file stores)
        is refused."""
        path = Path(path)
        n = len(geometry_of(mesh)[0])
        suffix = path.suffix.lower()
        painted, stored = None, None
        if suffix == ".npz":
            with np.load(path, allow_pickle=False) as data:
                values, painted = data["values"], data["painted"]
                names = names or [str(x) for x in data["names"]]
                stored = str(data["geometry"])
        elif suffix == ".npy":
            values = np.load(path, allow_pickle=False)
            values = values[:, None] if values.ndim == 1 else values
        elif suffix == ".ply":
            columns, stored = _read_ply_vertices(path)
            found = [c for c in columns if c.startswith(_PLY_PREFIX)]
            if not found:
                raise WeightMapError(f"{path}: no {_PLY_PREFIX}<name> vertex attribute (it has {list(columns)}); read "
                                     "one attribute with load_weight_map(path, attribute=...)")
            values = np.stack([columns[c] for c in found], axis=1)
            names = names or [c[len(_PLY_PREFIX):] for c in found]
        else:
            raise WeightMapError(f"{path}: weight maps are read from .npz, .npy or .ply, not {suffix!r}")
        values = np.asarray(values)
        if (values.dtype == np.float32 or suffix == ".ply") and values.ndim == 2:  # PLY attributes: float32
            values = _float32_rounding_undone(values)
        if values.ndim != 2 or len(values) != n:
            raise WeightMapError(f"{path}: holds maps of shape {values.shape} but the mesh has {n} vertices; load maps "
                                 "saved for this mesh")
        made = cls.from_arrays(mesh, values, names, normalize=normalize, **kwargs)
        if stored is not None and stored != made.geometry:
            raise WeightMapError(f"{path}: painted on another mesh (geometry {stored}, this mesh {made.geometry}); "
                                 "load maps saved for this mesh")
        if painted is not None:
            made._painted = np.asarray(painted, dtype=bool).reshape(made._values.shape)
        return made

    def save(self, path, *, active=0) -> Path:
        """Write the maps: ``.npy`` (values), ``.npz`` (values, painted, names, geometry) or ``.ply``
        (the mesh with weight_<name> attributes and ``active``'s map as ``quality``). Returns the path."""
        path = Path(path)
        suffix = path.suffix.lower()
        path.parent.mkdir(parents=True, exist_ok=True)
        if suffix == ".npy":
            np.save(path, self._values)
        elif suffix == ".npz":
            np.savez(path, values=self._values, painted=self._painted, names=np.array(self.names),
                     geometry=np.array(self.geometry))
        elif suffix == ".ply":
            _write_ply(path, self, self.index(active))
        else:
            raise WeightMapError(f"{path}: weight maps are saved as .npy, .npz or .ply, not {suffix!r}")
        return path


# float32 rounds each concept's value on its own, so maps summing to 1 come back up to a few ulps
# over it per concept (PLY attributes are float32, and so may an .npy be)
FLOAT32_SUM_SLACK = 1e-6


def _float32_rounding_undone(values: np.ndarray) -> np.ndarray:
    """(N, n) float64 ``values`` with the rows that sum above 1 by float32 rounding only scaled
    back to 1; larger excesses are left for the sum check to refuse."""
    out = values.astype(np.float64)
    total = out.sum(axis=1)
    rounded = (total > 1.0) & (total <= 1.0 + FLOAT32_SUM_SLACK)
    out[rounded] /= total[rounded, None]
    return out


def load_weight_map(path, attribute=None, mesh=None) -> np.ndarray:
    """(N,) float64 weight map from a file, for ``--weight-map j=FILE``.

    ``.npy``: an (N,) array, or a column (``attribute`` an int) of an (N, n) one. ``.npz`` (saved by
    :meth:`WeightMaps.save`): the concept named or indexed by ``attribute``. ``.ply``: the vertex
    attribute ``attribute`` (``weight_<name>``, ``<name>`` or ``quality``); with none named, the
    file's only weight_<name> attribute. With ``mesh``, a map in the mesh file's own vertex
    numbering (``mesh.file_vertex_map``: a PLY from Blender or MeshLab) is taken to the welded
    vertices, and any other length is refused, as is a .npz or .ply whose stored geometry hash is
    another mesh's. Values are checked (finite, in [0, 1])."""
    path = Path(path)
    suffix = path.suffix.lower()
    if not path.is_file():
        raise WeightMapError(f"weight map file {path} does not exist")
    label = f"{path}" if attribute is None else f"{path}:{attribute}"
    stored = None
    if suffix in (".npy", ".npz"):
        if suffix == ".npy":
            data = np.load(path, allow_pickle=False)
            columns = {str(i): c for i, c in enumerate(data.T)} if data.ndim == 2 else {"0": data}
        else:
            with np.load(path, allow_pickle=False) as z:
                columns = dict(zip((str(x) for x in z["names"]), z["values"].T))
                stored = str(z["geometry"])
        values = _pick_column(columns, attribute, path, "column")
    elif suffix == ".ply":
        columns, stored = _read_ply_vertices(path)
        values = _pick_column(columns, attribute, path, "vertex attribute")
    else:
        raise WeightMapError(f"{path}: a weight map is read from .npy, .npz or .ply, not {suffix!r}")
    values = np.asarray(values, dtype=np.float64)
    if mesh is not None:
        n = len(geometry_of(mesh)[0])
        file_map = getattr(mesh, "file_vertex_map", None)
        renumbered = file_map is not None and not np.array_equal(file_map, np.arange(n))
        if renumbered and len(values) == len(file_map):
            kept = file_map >= 0
            total = np.bincount(file_map[kept], weights=values[kept], minlength=n)
            values = total / np.maximum(np.bincount(file_map[kept], minlength=n), 1)
        if len(values) != n:
            raise WeightMapError(f"{label} has {len(values)} values but the mesh has {n} vertices"
                                 + (f" ({len(file_map)} in its file)" if file_map is not None else "")
                                 + "; give one value per vertex of this mesh")
        here = geometry_hash(*geometry_of(mesh))
        if stored is not None and stored != here:
            raise WeightMapError(f"{label} was painted on another mesh (geometry {stored}, this mesh {here}); give a "
                                 "map painted on this mesh")
    return checked_map(values, len(values), label)


def _pick_column(columns: dict, attribute, path: Path, what: str) -> np.ndarray:
    weights = [c for c in columns if c.startswith(_PLY_PREFIX)]
    if attribute is None:
        if len(columns) == 1:
            return next(iter(columns.values()))
        if len(weights) == 1:
            return columns[weights[0]]
        if not weights and "quality" in columns:
            return columns["quality"]  # MeshLab's per-vertex scalar
        raise WeightMapError(f"{path} holds several maps {list(columns)}; name the {what} (FILE:NAME)")
    key = str(attribute)
    for candidate in (key, _PLY_PREFIX + key):
        if candidate in columns:
            return columns[candidate]
    pool = weights or list(columns)
    if key.isdigit() and int(key) < len(pool):
        return columns[pool[int(key)]]
    raise WeightMapError(f"{path} has no {what} {key!r}; it has {list(columns)}")


def _read_ply_vertices(path: Path) -> tuple[dict[str, np.ndarray], str | None]:
    """({scalar vertex property: (K,) float64}, the meshup_nb geometry comment or None), read through
    trimesh's PLY parser, which keeps every property of the vertex element."""
    import trimesh

    with open(path, "rb") as f:
        header = f.read(65536).split(b"end_header", 1)[0].decode("ascii", "replace")
    stored = next((line.split(_PLY_COMMENT, 1)[1].strip() for line in header.splitlines()
                   if line.startswith("comment " + _PLY_COMMENT)), None)
    try:
        loaded = trimesh.load(str(path), file_type="ply", process=False)
        data = loaded.metadata["_ply_raw"]["vertex"]["data"]
    except Exception as exc:  # trimesh raises many types for a broken PLY
        raise WeightMapError(f"{path}: cannot read it as PLY ({exc}); give a PLY file with a vertex element") from None
    columns = {name: np.asarray(data[name], dtype=np.float64).reshape(-1) for name in data.dtype.names
               if data.dtype[name].shape == () and name not in ("x", "y", "z")}
    return columns, stored


def _write_ply(path: Path, maps: WeightMaps, active: int) -> None:
    props = [f"{_PLY_PREFIX}{name}" for name in maps.names] + ["quality"]
    header = ["ply", "format binary_little_endian 1.0", f"comment {_PLY_COMMENT}{maps.geometry}",
              f"element vertex {maps.n_vertices}", "property float x", "property float y", "property float z",
              *(f"property float {p}" for p in props), f"element face {len(maps.faces)}",
              "property list uchar int vertex_indices", "end_header"]
    vertex = np.empty(maps.n_vertices, dtype=[(c, "<f4") for c in ("x", "y", "z", *props)])
    for axis, c in enumerate("xyz"):
        vertex[c] = maps.vertices[:, axis]
    for j, p in enumerate(props[:-1]):
        vertex[p] = maps._values[:, j]
    vertex["quality"] = maps._values[:, active]
    face = np.empty(len(maps.faces), dtype=[("n", "u1"), ("ids", "<i4", (3,))])
    face["n"], face["ids"] = 3, maps.faces
    path.write_bytes(("\n".join(header) + "\n").encode("ascii") + vertex.tobytes() + face.tobytes())
