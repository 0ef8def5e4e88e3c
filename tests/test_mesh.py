"""Mesh: load/save round trips (geometry, UVs + texture, colours), repair, normalisation, errors."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from meshup_nb.mesh import FORMATS, Mesh, MeshError, icosphere

# float32 storage in PLY/GLB/GLTF/STL; text with 12 digits in OBJ/OFF
POSITION_TOL = {".obj": 1e-10, ".off": 1e-6, ".ply": 1e-6, ".stl": 1e-6, ".glb": 1e-6, ".gltf": 1e-6}


# ---------------------------------------------------------------------- round trips
@pytest.mark.parametrize("ext", FORMATS)
def test_geometry_round_trip_with_vertices_override(tmp_path, ext):
    mesh = icosphere(2)
    moved = mesh.vertices * np.array([1.5, 1.0, 0.5]) + 0.25
    loaded = Mesh.load(mesh.save(tmp_path / f"out{ext}", vertices=moved))
    assert loaded.n_vertices == mesh.n_vertices and loaded.n_faces == mesh.n_faces
    if ext == ".stl":  # a triangle soup on disk: welded back to the same geometry
        assert loaded.report.merged_vertices == 3 * mesh.n_faces - mesh.n_vertices
        distance = np.linalg.norm(loaded.vertices[:, None] - moved[None], axis=2)
        match = distance.argmin(axis=1)
        assert distance.min(axis=1).max() < POSITION_TOL[ext]
        np.testing.assert_array_equal(match[loaded.faces], mesh.faces)
    else:
        np.testing.assert_array_equal(loaded.faces, mesh.faces)
        np.testing.assert_allclose(loaded.vertices, moved, atol=POSITION_TOL[ext])


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb", ".gltf"])
def test_uv_and_texture_survive_round_trip_across_seams(tmp_path, ext, seamed_cube):
    V, F, uv, texture = seamed_cube
    mesh = Mesh.from_arrays(V, F, uv=uv, texture=texture)
    assert mesh.n_vertices == 8 and len(mesh.index_map) == 24  # welded geometry, seams kept in the layout
    deformed = mesh.vertices * np.array([2.0, 1.0, 1.0])
    loaded = Mesh.load(mesh.save(tmp_path / f"cube{ext}", vertices=deformed))

    assert loaded.n_vertices == 8 and len(loaded.index_map) == 24
    np.testing.assert_array_equal(loaded.faces, mesh.faces)
    np.testing.assert_allclose(loaded.vertices, deformed, atol=POSITION_TOL[ext])
    np.testing.assert_allclose(loaded.corner_uv(), uv[F], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(loaded.texture.convert("RGB")), np.asarray(texture))


@pytest.mark.parametrize("first, second", [(".glb", ".obj"), (".obj", ".glb"), (".ply", ".gltf")])
def test_texture_survives_a_change_of_format(tmp_path, seamed_cube, first, second):
    V, F, uv, texture = seamed_cube
    loaded = Mesh.load(Mesh.from_arrays(V, F, uv=uv, texture=texture).save(tmp_path / f"a{first}"))
    again = Mesh.load(loaded.save(tmp_path / f"b{second}"))
    np.testing.assert_allclose(again.corner_uv(), uv[F], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(again.texture.convert("RGB")), np.asarray(texture))


@pytest.mark.parametrize("ext", [".obj", ".ply", ".glb", ".gltf"])
def test_vertex_colors_survive_round_trip(tmp_path, ext):
    mesh = icosphere(1)
    colors = np.random.default_rng(1).integers(0, 256, (mesh.n_vertices, 4), dtype=np.uint8)
    colors[:, 3] = 255  # OBJ stores RGB only
    coloured = Mesh.from_arrays(mesh.vertices, mesh.faces, vertex_colors=colors)
    loaded = Mesh.load(coloured.save(tmp_path / f"c{ext}"))
    np.testing.assert_array_equal(loaded.vertex_colors, colors)


def test_glb_scene_transform_is_applied(tmp_path):
    box = trimesh.creation.box()
    scene = trimesh.Scene()
    scene.add_geometry(box, transform=trimesh.transformations.translation_matrix([5.0, 0.0, 0.0]))
    path = tmp_path / "moved.glb"
    path.write_bytes(scene.export(file_type="glb"))
    loaded = Mesh.load(path)
    np.testing.assert_allclose(loaded.vertices.mean(axis=0), [5.0, 0.0, 0.0], atol=1e-6)


def test_real_multi_component_file(ant_ply_path):
    ant = Mesh.load(ant_ply_path)
    assert (ant.n_vertices, ant.n_faces) == (486, 912)
    assert ant.report.n_components == 15
    assert ant.components().max() == 14 and len(np.unique(ant.components())) == 15


# ---------------------------------------------------------------------- never overwrite the input
def test_save_refuses_to_overwrite_the_source(tmp_path):
    path = icosphere(1).save(tmp_path / "in.ply")
    before = path.read_bytes()
    mesh = Mesh.load(path)
    with pytest.raises(MeshError, match="refusing to write over the input"):
        mesh.save(path, vertices=mesh.vertices * 2)
    assert path.read_bytes() == before
    mesh.save(path, vertices=mesh.vertices * 2, overwrite=True)
    assert path.read_bytes() != before


def test_save_refuses_to_overwrite_the_source_texture(tmp_path, seamed_cube):
    V, F, uv, texture = seamed_cube
    obj_path = Mesh.from_arrays(V, F, uv=uv, texture=texture).save(tmp_path / "cube.obj")
    assert (tmp_path / "cube.png").is_file() and (tmp_path / "cube.mtl").is_file()
    mesh = Mesh.load(obj_path)
    before = (tmp_path / "cube.png").read_bytes()
    with pytest.raises(MeshError, match="cube.png"):
        mesh.save(tmp_path / "cube.ply")  # would write its texture as cube.png
    assert (tmp_path / "cube.png").read_bytes() == before
    assert not (tmp_path / "cube.ply").exists()
    mesh.save(tmp_path / "cube_out.ply")


# ---------------------------------------------------------------------- repair
def test_duplicate_merge_keeps_index_map(seamed_cube):
    V, F, uv, _ = seamed_cube
    mesh = Mesh.from_arrays(V, F, uv=uv)
    assert mesh.report.merged_vertices == 16
    np.testing.assert_array_equal(mesh.vertices[mesh.index_map], V)  # every file vertex -> its welded twin
    np.testing.assert_array_equal(mesh.faces, mesh.index_map[F])
    np.testing.assert_array_equal(mesh.to_geometry_ids([0, 23]), mesh.index_map[[0, 23]])
    assert mesh.vertices.shape == (8, 3) and len(np.unique(mesh.vertices, axis=0)) == 8
    # the seams: one welded corner carries three different UVs
    corner_uvs = mesh.uv[mesh.index_map == 0]
    assert len(corner_uvs) == 3 and len(np.unique(corner_uvs, axis=0)) == 3
    assert mesh.report.n_components == 1 and mesh.report.n_boundary_edges == 0


def test_repair_false_keeps_the_layout(seamed_cube):
    V, F, _, _ = seamed_cube
    raw = Mesh.from_arrays(V, F, repair=False)
    assert raw.n_vertices == 24 and raw.report.merged_vertices == 0
    assert raw.report.n_components == 6  # unwelded sides fall apart


def test_degenerate_faces_dropped_and_reported():
    tm = trimesh.creation.icosphere(1)
    V = np.vstack([tm.vertices, [[0.0, 0.0, 0.0], [0.1, 0.0, 0.0], [0.2, 0.0, 0.0]]])
    n = len(tm.vertices)
    F = np.vstack([tm.faces, [[0, 0, 1], [n, n + 1, n + 2]]])  # repeated index; collinear (zero area)
    mesh = Mesh.from_arrays(V, F)
    np.testing.assert_array_equal(mesh.report.degenerate_faces, [len(tm.faces), len(tm.faces) + 1])
    assert mesh.n_faces == len(tm.faces)
    np.testing.assert_array_equal(mesh.face_map, np.arange(len(tm.faces)))
    np.testing.assert_array_equal(mesh.report.isolated_vertices, [n, n + 1, n + 2])
    assert len(mesh.file_faces) == len(F)  # written back with every face of the input
    unrepaired = Mesh.from_arrays(V, F, repair=False)
    assert unrepaired.n_faces == len(F) and len(unrepaired.report.degenerate_faces) == 2


def test_non_manifold_edge_detected():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1]], float)
    F = np.array([[0, 1, 2], [1, 0, 3], [0, 1, 4]])  # edge (0,1) is shared by three faces
    report = Mesh.from_arrays(V, F).report
    np.testing.assert_array_equal(report.non_manifold_edges, [[0, 1]])
    assert report.n_components == 1


def test_components_labels(multi_component_arrays):
    V, F = multi_component_arrays
    mesh = Mesh.from_arrays(V, F)
    labels = mesh.components()
    assert labels.shape == (len(F),) and mesh.report.n_components == 3
    assert len(mesh.report.isolated_vertices) == 1
    counts = np.bincount(labels)
    np.testing.assert_array_equal(np.sort(counts), [20, 80, 320])


# ---------------------------------------------------------------------- normalisation
def test_normalise_and_undo_round_trip():
    mesh = Mesh.from_arrays(icosphere(2).vertices * np.array([3.0, 1.0, 0.5]) + np.array([10.0, -2.0, 4.0]),
                            icosphere(2).faces)
    unit, norm = mesh.normalized()
    lo, hi = unit.vertices.min(axis=0), unit.vertices.max(axis=0)
    np.testing.assert_allclose((lo + hi) / 2, 0.0, atol=1e-12)
    assert np.isclose((hi - lo).max(), 1.0)
    np.testing.assert_allclose(norm.undo(unit.vertices), mesh.vertices, atol=1e-12)
    np.testing.assert_allclose(norm.apply(mesh.vertices), unit.vertices, atol=1e-15)
    assert unit.faces is mesh.faces and mesh.vertices is not unit.vertices


# ---------------------------------------------------------------------- errors
def test_icosphere_face_count():
    assert icosphere(3).n_faces == 20 * 4**3
    assert np.allclose(np.linalg.norm(icosphere(1, radius=2.0).vertices, axis=1), 2.0)


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


PLY_HEADER = "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize(
    "name, text, message",
    [
        ("empty.obj", "", "empty mesh"),
        ("nan.obj", "v nan 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "NaN/inf"),
        ("inf.obj", "v inf 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", "NaN/inf"),
        ("cloud.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\n", "point cloud"),
        ("cloud.ply", PLY_HEADER + "end_header\n0 0 0\n1 0 0\n0 1 0\n", "point cloud"),
        ("index.ply", PLY_HEADER + "element face 1\nproperty list uchar int vertex_indices\nend_header\n"
                      "0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "missing vertices"),
        ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "reference a vertex"),
        ("index.off", "OFF\n3 1 0\n0 0 0\n1 0 0\n0 1 0\n3 0 1 5\n", "outside the range"),
        ("garbage.ply", "this is not a ply file\n", "unreadable"),
        ("flat.obj", "v 0 0 0\nv 1 0 0\nv 2 0 0\nf 1 2 3\n", "degenerate"),
    ],
)
def test_bad_files_get_clear_errors(tmp_path, name, text, message):
    path = _write(tmp_path, name, text)
    with pytest.raises(MeshError, match=message) as info:
        Mesh.load(path)
    assert name in str(info.value)


def test_missing_and_unsupported_files(tmp_path):
    with pytest.raises(MeshError, match="no such file"):
        Mesh.load(tmp_path / "nothing.obj")
    with pytest.raises(MeshError, match="unsupported file type"):
        Mesh.load(_write(tmp_path, "mesh.xyz", "0 0 0\n"))
    with pytest.raises(MeshError, match="cannot save"):
        icosphere(0).save(tmp_path / "out.xyz")


@pytest.mark.parametrize(
    "vertices, faces, message",
    [
        (np.zeros((0, 3)), np.zeros((0, 3), int), "empty mesh"),
        (np.array([[0, 0, 0], [1, 0, 0], [np.nan, 1, 0]]), [[0, 1, 2]], "NaN/inf"),
        (np.eye(3), [[0, 1, 3]], "missing vertices"),
        (np.eye(3), np.zeros((0, 3), int), "point cloud"),
        (np.eye(3), [[0, 1, 2, 0]], "triangles"),
        (np.eye(3)[:, :2], [[0, 1, 2]], r"\(N,3\)"),
    ],
)
def test_bad_arrays_get_clear_errors(vertices, faces, message):
    with pytest.raises(MeshError, match=message):
        Mesh.from_arrays(vertices, faces)


def test_vertices_override_is_checked(tmp_path):
    mesh = icosphere(0)
    with pytest.raises(MeshError, match="expected"):
        mesh.save(tmp_path / "x.obj", vertices=mesh.vertices[:-1])
    with pytest.raises(MeshError, match="NaN/inf"):
        mesh.save(tmp_path / "x.obj", vertices=np.full_like(mesh.vertices, np.nan))
    solved = torch.tensor(mesh.vertices * 2, requires_grad=True)  # the solver's output, as is
    np.testing.assert_allclose(Mesh.load(mesh.save(tmp_path / "x.obj", vertices=solved)).vertices, mesh.vertices * 2)
