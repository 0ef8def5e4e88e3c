"""Triangle meshes in and out: load/save through trimesh, validation and repair, normalisation.

Two vertex layouts live side by side in a :class:`Mesh`:

* the *geometry* (``vertices`` (N,3), ``faces`` (F,3)): duplicates welded, degenerate faces dropped.
  This is what the solver, the renderer and every vertex id a user picks refer to.
* the *file layout* (``index_map`` (M,), ``file_faces`` (F0,3)): the vertices as the file (or
  trimesh's reading of it) had them, split at UV seams, with every face of the file. ``uv`` (M,2)
  and ``vertex_colors`` (M,4) are indexed like this, so that a deformed mesh is written back with
  exactly the input's connectivity, UVs and texture (the paper's texture transfer). Without seams or
  duplicates M == N, ``index_map`` is the identity and ``file_faces`` equals ``faces``. Repair drops
  vertices no face uses (stray scan points) from both layouts; ``report.dropped_vertices`` lists them.
* the *file's own numbering* (``file_vertex_map`` (K,)): the OBJ ``v`` lines and PLY vertex records
  in file order (as Blender and MeshLab number them; trimesh's reading for the other formats), each
  mapped to its geometry vertex, -1 where no face uses it. :meth:`Mesh.to_geometry_ids` reads it.

Repair also winds every connected piece one way (the majority winding of the piece kept, faces
reversed in both layouts with their order and corners kept): the renderer's face normals and the
Poisson solve's per-face frames assume it, and one reversed face shades dark and pulls its
Jacobian the other way.

Every threshold (welding, degeneracy, slivers) and the normalisation use the bounding box of the
vertices that faces use, so one stray point far away changes nothing.

One job a module: ``core`` (the :class:`Mesh` type and :func:`icosphere`), ``repair`` (validation,
repair and diagnosis), ``files`` (the OBJ/PLY checks and the file's own vertex numbering),
``trimesh_io`` (reading and writing through trimesh), ``geometry`` (areas, normals, edge lengths,
components, the unit box), ``simplify`` (a coarse stand-in by vertex clustering), ``checks`` (array checks
and :class:`MeshError`).

Nothing here knows about torch.
"""
from meshup_nb.mesh.checks import MeshError
from meshup_nb.mesh.core import Mesh, icosphere
from meshup_nb.mesh.geometry import (
    Normalization,
    double_areas_and_normals,
    edge_length_graph,
    squared_edge_lengths,
    unit_box,
    vertex_components,
)
from meshup_nb.mesh.repair import RepairReport, face_defects
from meshup_nb.mesh.trimesh_io import FORMATS

__all__ = [
    "FORMATS",
    "Mesh",
    "MeshError",
    "Normalization",
    "RepairReport",
    "double_areas_and_normals",
    "edge_length_graph",
    "face_defects",
    "icosphere",
    "squared_edge_lengths",
    "unit_box",
    "vertex_components",
]
