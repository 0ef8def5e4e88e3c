"""Mesh: load/save round trips (geometry, UVs + texture, colours), repair, normalisation, errors."""
from __future__ import annotations

import struct

import numpy as np
import pytest
import torch
import trimesh

from meshup_nb.mesh import (
    FORMATS,
    Mesh,
    MeshError,
    double_areas_and_normals,
    edge_length_graph,
    face_defects,
    icosphere,
    squared_edge_lengths,
    unit_box,
)
from meshup_nb.solver import PoissonSolver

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
    # the vertex no face uses is dropped by repair, kept (isolated) without
    assert len(mesh.report.isolated_vertices) == 0 and mesh.report.dropped_vertices.tolist() == [len(V) - 1]
    assert len(Mesh.from_arrays(V, F, repair=False).report.isolated_vertices) == 1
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
    box = unit_box(mesh.vertices)  # the one unit box the metrics, animations and viewer use too
    assert np.array_equal(box.center, norm.center) and box.scale == norm.scale
    with pytest.raises(MeshError, match="^previews: all vertices coincide; cannot normalise$"):
        unit_box(np.full((4, 3), 2.0), "previews")


def test_face_geometry_of_a_triangle_and_a_collapsed_one():
    V = np.array([[0, 0, 0], [2, 0, 0], [0, 1, 0], [1, 0, 0]], float)
    F = np.array([[0, 1, 2], [0, 3, 1]])  # the second face's corners lie on one line
    double_areas, normals = double_areas_and_normals(V, F)
    np.testing.assert_array_equal(double_areas, [2.0, 0.0])
    np.testing.assert_array_equal(normals, [[0, 0, 1], [0, 0, 0]])  # counter-clockwise; no NaN for zero area
    np.testing.assert_array_equal(squared_edge_lengths(V, F), [[4, 5, 1], [1, 1, 4]])  # edge k: corner k -> k+1
    graph = edge_length_graph(V, F)
    assert graph.nnz == 5  # each edge once, the shared edge 0-1 too
    lengths = {tuple(sorted(e)): graph[e] or graph[e[::-1]] for e in [(0, 1), (1, 2), (2, 0), (0, 3), (3, 1)]}
    assert lengths == {(0, 1): 2.0, (1, 2): np.sqrt(5.0), (0, 2): 1.0, (0, 3): 1.0, (1, 3): 1.0}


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
        ("index.obj", "v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 7\n", "line 4 .*vertex index 7"),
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
    with pytest.raises(MeshError, match=r"unsupported file type '.xyz'; a mesh file ends in one of .obj, .ply"):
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


def test_a_directory_is_named_as_such(tmp_path):
    (tmp_path / "x.obj").mkdir()
    for path in (tmp_path / "x.obj", tmp_path):
        with pytest.raises(MeshError, match="is a directory"):
            Mesh.load(path)


V3 = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"


@pytest.mark.parametrize(
    "text, message",
    [
        (V3 + "f 0 1 2\n", r"line 4 'f 0 1 2': vertex index 0; OBJ indices start at 1"),
        (V3 + "f 1 2\nf 1 2 3\n", r"line 4 'f 1 2': a face needs at least 3 vertices, got 2"),
        (V3 + "f 1\nf 1 2 3\n", r"line 4 'f 1': a face needs at least 3 vertices, got 1"),
        (V3 + "f 1 2 8\n", r"line 4 'f 1 2 8': vertex index 8 but the file has 3 v line\(s\) \(valid 1..3\)"),
        (V3 + "f -1 -2 -4\n", r"line 4 .*index -4"),
        (V3 + "vt 0 0\nf 1/1 2/1 3/2\n", r"line 5 .*texture coordinate index 2"),
        ("v 0,5 0 0\n" + V3 + "f 1 2 3\n", r"line 1 'v 0,5 0 0': '0,5' is not a number \(a decimal comma"),
        ("v 0 0 0 x\n" + V3 + "f 1 2 3\n", r"line 1 'v 0 0 0 x': 'x' is not a number"),
        (V3 + "v 1 2\nf 1 2 3\n", r"line 4 'v 1 2': a 'v' line needs 3..7 numbers, got 2"),
        (V3 + "v 1 2 3 1\nf 1 2 3\n", r"line 4 .*4 numbers where the earlier vertex lines have 3"),
        (V3 + "vt 0 0\nf 1/1 2 3/1\n", r"line 5 .*mix index forms"),
        (V3 + "f 1 2 a\n", r"line 4 .*'a' is not an integer index"),
    ],
)
def test_malformed_obj_lines_are_named(tmp_path, text, message):
    # today's code reads index 0 as the last vertex, drops 1-2 index faces and mixed corners silently,
    # and names no line for the others
    with pytest.raises(MeshError, match=message):
        Mesh.load(_write(tmp_path, "bad.obj", text))


def test_obj_comments_and_indentation_are_read(tmp_path):
    text = "# a cube corner\nv 0 0 0 # origin\n  v 1 0 0\nv 0 1 0\n\tf 1 2 3 # the face\nf -3 -1 -2\n"
    mesh = Mesh.load(_write(tmp_path, "tidy.obj", text))
    np.testing.assert_array_equal(mesh.file_faces, [[0, 1, 2], [0, 2, 1]])


def _ply(n_vertices, n_faces, body):
    return (f"ply\nformat ascii 1.0\nelement vertex {n_vertices}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {n_faces}\nproperty list uchar int vertex_indices\nend_header\n{body}")


SQUARE = "0 0 0\n1 0 0\n0 1 0\n1 1 0\n3 0 1 2\n3 1 3 2\n"


@pytest.mark.parametrize(
    "text, message",
    [
        (_ply(5, 2, SQUARE), r"truncated.*vertex 5, face 2 \(7 data lines\) but the file has 6"),
        (_ply(3, 2, SQUARE), r"counts disagree.*vertex 3, face 2 \(5 data lines\) but the file has 6"),
        (_ply(4, 2, SQUARE[:-8]), r"truncated.*vertex 4, face 2 \(6 data lines\) but the file has 5"),
        (_ply(4, 2, SQUARE.replace("1 1 0", "1 1")), r"line 13 \(vertex 4 of 4\) has 2 values where its element takes 3"),
        (_ply(4, 2, SQUARE.replace("3 1 3 2", "3 1 3")), r"line 15 \(face 2 of 2\) has 3 values where its element takes 4"),
        (_ply(4, 2, SQUARE.replace("3 1 3 2", "2 1 3")), r"line 15 \(face 2 of 2\) has 2 corner\(s\), a face needs at least 3"),
        ("ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
         "element edge 2\nproperty int vertex1\nproperty int vertex2\nend_header\n0 0 0\n1 0 0\n0 1 0\n0 1\n1 2\n",
         "holds 2 edges and no faces"),
    ],
)
def test_ply_whose_header_disagrees_with_its_data_is_refused(tmp_path, text, message):
    # today the first two load as a different mesh (a face line read as a vertex, or the reverse)
    with pytest.raises(MeshError, match=message):
        Mesh.load(_write(tmp_path, "bad.ply", text))


@pytest.mark.parametrize("cut, message", [(-5, "truncated"), (-40, "truncated"), (+7, "bytes are left"),
                                         (+1, "bytes are left")])
def test_binary_ply_of_the_wrong_length_is_refused(tmp_path, cut, message):
    good = icosphere(1).save(tmp_path / "ok.ply").read_bytes()
    data = good[:cut] if cut < 0 else good + b"\x01" * cut
    path = tmp_path / "bad.ply"
    path.write_bytes(data)
    with pytest.raises(MeshError, match=message):
        Mesh.load(path)


def test_binary_ply_declaring_one_vertex_too_many_is_refused(tmp_path):
    # A tetrahedron whose header declares 5 vertices: the first face's bytes become the fifth vertex
    # except its last byte (0), which reads as an empty face, and the rest still fits the declared
    # sizes. Today that loads as a different mesh (found by the fuzz).
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], np.float32)
    faces = [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
              "property float z\nelement face 4\nproperty list uchar int vertex_indices\nend_header\n")
    path = tmp_path / "tetra.ply"
    path.write_bytes(header.encode() + V.tobytes() + b"".join(struct.pack("<B3i", 3, *f) for f in faces))
    with pytest.raises(MeshError, match=r"face 1 of 4 has 0 corner\(s\), a face needs at least 3: the header's "
                                        r"element counts vertex 5, face 4 disagree"):
        Mesh.load(path)


def test_binary_ply_with_mixed_polygons_loads(tmp_path):
    # today: "PLY is unexpected length!" (trimesh's binary reader assumes faces of one length)
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0.5, 0.5, 1]], np.float32)
    polys = [[0, 3, 2, 1], [0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4]]
    header = ("ply\nformat binary_little_endian 1.0\nelement vertex 5\nproperty float x\nproperty float y\n"
              "property float z\nelement face 5\nproperty list uchar int vertex_indices\nend_header\n")
    body = V.tobytes() + b"".join(struct.pack(f"<B{len(p)}i", len(p), *p) for p in polys)
    path = tmp_path / "pyramid.ply"
    path.write_bytes(header.encode() + body)
    mesh = Mesh.load(path)
    np.testing.assert_array_equal(mesh.vertices, V)
    oriented = sorted(tuple(np.roll(f, -int(np.argmin(f)))) for f in mesh.faces.tolist())  # corners rotated, not flipped
    assert oriented == sorted([(0, 3, 2), (0, 2, 1), (0, 1, 4), (1, 2, 4), (2, 3, 4), (0, 4, 3)])


def _stray_scene(far: float):
    """A unit sphere, a small sphere beside it and one point no face uses at (far, 0, 0)."""
    big, small = trimesh.creation.icosphere(3), trimesh.creation.icosphere(2, radius=0.3)
    V = np.vstack([big.vertices, small.vertices + [3.0, 0.0, 0.0], [[far, 0.0, 0.0]]])
    F = np.vstack([big.faces, small.faces + len(big.vertices)])
    return V, F


@pytest.mark.parametrize("far", [1e5, 1e7, 1e12])
def test_a_stray_far_vertex_changes_nothing(tmp_path, far):
    # today: 1e5 keeps 1280 of 2560 faces (welded by a tolerance of the stray's box), 1e7 "all faces
    # are degenerate"
    V, F = _stray_scene(far)
    path = tmp_path / "stray.ply"
    path.write_bytes(trimesh.Trimesh(V, F, process=False).export(file_type="ply", encoding="ascii"))
    with pytest.warns(UserWarning, match="far outside the surface"):
        mesh = Mesh.load(path)
    assert mesh.n_faces == len(F) and mesh.n_vertices == len(V) - 1
    assert mesh.report.dropped_vertices.tolist() == mesh.report.far_vertices.tolist() == [len(V) - 1]
    assert "1 vertices no face uses dropped, 1 of them far away" in repr(mesh)
    unit, _ = mesh.normalized()
    assert np.isclose(np.ptp(unit.vertices, axis=0).max(), 1.0)  # the surface fills the unit box
    with pytest.raises(MeshError, match="dropped on load"):
        mesh.to_geometry_ids([len(V) - 1])
    with pytest.warns(UserWarning, match="kept as isolated"):
        kept = Mesh.from_arrays(V, F, repair=False)
    assert kept.report.isolated_vertices.tolist() == [len(V) - 1]
    unit, _ = kept.normalized()
    assert np.isclose(np.ptp(unit.vertices[:-1], axis=0).max(), 1.0)


def test_vertex_ids_as_read_skip_the_dropped_ones():
    V, F = _stray_scene(1.5)  # not far: dropped without a warning
    V = np.vstack([V[-1:], V[:-1]])  # the stray point first, so every other id shifts by one
    mesh = Mesh.from_arrays(V, F + 1)
    assert mesh.report.far_vertices.size == 0 and mesh.report.dropped_vertices.tolist() == [0]
    np.testing.assert_array_equal(mesh.vertices[mesh.to_geometry_ids([1, 5, len(V) - 1])], V[[1, 5, len(V) - 1]])


@pytest.mark.parametrize("scale", [1e-100, 1e-60, 1e60, 1e200])
def test_extreme_scales_are_named(tmp_path, scale):
    mesh = icosphere(1)
    text = "".join(f"v {x * scale!r} {y * scale!r} {z * scale!r}\n" for x, y, z in mesh.vertices.tolist())
    text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in mesh.faces.tolist())
    with pytest.raises(MeshError, match=r"the surface spans .* units .* rescale"):
        Mesh.load(_write(tmp_path, "scaled.obj", text))
    loaded = Mesh.from_arrays(mesh.vertices * 1e-40, mesh.faces)  # odd units inside the range still work
    assert loaded.n_faces == mesh.n_faces and loaded.report.repairs() == "nothing"


def _sliver_strip(height: float) -> tuple[np.ndarray, np.ndarray]:
    """A strip of 6 near-collinear triangles (height ``height`` over edges of length 1), on its own."""
    x = np.arange(4, dtype=np.float64)
    bottom = np.stack([x, np.zeros(4), np.zeros(4)], axis=1)
    top = np.stack([x + 0.5, np.full(4, height), np.zeros(4)], axis=1)
    V = np.vstack([bottom, top])
    F = [[i, i + 1, 4 + i] for i in range(3)] + [[i + 1, 5 + i, 4 + i] for i in range(3)]
    return V, np.array(F)


def test_float32_ply_with_near_collinear_faces_reproduces_the_source(tmp_path):
    # today: J = I misses the source by 0.14% (SuperLU) and 0.48% (CHOLMOD) of the diagonal here (the
    # issue's fuzz found 7.6% and 16.6%)
    # or, for thinner slivers, the factorisation fails
    sphere = trimesh.creation.icosphere(3)
    strip_V, strip_F = _sliver_strip(1e-7)
    V = np.vstack([sphere.vertices, strip_V + [2.0, 0.0, 0.0]])
    F = np.vstack([sphere.faces, strip_F + len(sphere.vertices)])
    path = tmp_path / "slivers.ply"
    path.write_bytes(trimesh.Trimesh(V, F, process=False).export(file_type="ply"))  # float32 positions
    mesh = Mesh.load(path)
    np.testing.assert_array_equal(np.sort(mesh.report.sliver_faces), len(sphere.faces) + np.arange(6))
    assert mesh.n_faces == len(sphere.faces) and "6 sliver faces dropped" in repr(mesh)
    assert len(mesh.file_faces) == len(F)  # written back whole
    unit, _ = mesh.normalized()
    solver = PoissonSolver(unit.vertices, unit.faces)
    out = solver.solve(solver.identity_jacobians(torch.float64)).numpy()
    np.testing.assert_allclose(out, unit.vertices, atol=1e-9)


def test_a_sliver_inside_a_well_shaped_surface_is_kept():
    tm = trimesh.creation.icosphere(2)
    V, F = np.asarray(tm.vertices), np.asarray(tm.faces)
    a, b, c = F[0]
    apex = (V[a] + V[b]) / 2 + 1e-8 * (V[c] - (V[a] + V[b]) / 2)  # splits face 0 with a sliver on edge ab
    V = np.vstack([V, apex])
    n = len(V) - 1
    F = np.vstack([F[1:], [[a, n, c], [n, b, c], [a, b, n]]])
    degenerate, slivers = face_defects(V, F)
    assert degenerate.size == 0 and slivers.size == 0  # all its corners lie in the sphere's well-shaped faces
    mesh = Mesh.from_arrays(V, F)
    assert mesh.n_faces == len(F)
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    np.testing.assert_allclose(solver.solve(solver.identity_jacobians(torch.float64)).numpy(), V, atol=1e-9)


def test_only_slivers_is_no_surface():
    with pytest.raises(MeshError, match=r"all 6 faces are degenerate \(0 of zero area\) or slivers \(6"):
        Mesh.from_arrays(*_sliver_strip(1e-9))


def test_icosphere_level_is_capped():
    with pytest.raises(MeshError, match=r"subdivisions must be 0..7 .* got 10"):
        icosphere(10)
    with pytest.raises(MeshError, match="got -1"):
        icosphere(-1)


def test_repr_is_short_and_says_what_repair_did(seamed_cube):
    V, F, uv, texture = seamed_cube
    mesh = Mesh.from_arrays(V, F, uv=uv, texture=texture)
    text = repr(mesh)
    assert text == ("Mesh(8 vertices, 12 faces, 1 component, 0 boundary edges, UVs: yes, texture: yes (24x16), "
                    "vertex colours: no, repair: 16 duplicate vertices merged)")
    big = icosphere(5)
    assert len(repr(big)) < 200 and "10,242 vertices, 20,480 faces" in repr(big)
    html = mesh._repr_html_()
    assert "16 duplicate vertices merged" in html and "<table>" in html and "24x16" in html
