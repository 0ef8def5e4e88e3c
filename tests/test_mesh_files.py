"""Mesh files written by hand: the file's own vertex numbering behind --control, side files
(material libraries, textures) that are missing or damaged, NaN UVs, mixed GLB scenes, faces wound
against their neighbours, and the control-file corners (BOM, suffix case, negative concept index)."""
from __future__ import annotations

import json
import warnings

import numpy as np
import pytest
import trimesh
from PIL import Image

from meshup_nb.cli import CLIError, _parse_control, main
from meshup_nb.concepts import read_control_file
from meshup_nb.mesh import Mesh, MeshError, icosphere

# A unit square split into two triangles plus a third triangle, with a UV seam at file vertex 2
# (0-based; v line 3): it takes texture coordinate 2 in the first face and 5 in the second, so
# trimesh reads it as two vertices. v line 4 (file vertex 3) is a point no face uses.
SEAMED_OBJ = """\
v 0 0 0
v 1 0 0
v 1 1 0
v 9 9 9
v 0 1 0
v 2 1 0
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vt 0.5 0.5
f 1/1 2/2 3/3
f 1/1 3/5 5/4
f 2/2 6/4 3/5
"""
FILE_POSITIONS = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [9, 9, 9], [0, 1, 0], [2, 1, 0]], float)

# the same surface as a PLY with the stray record first, so every other record shifts by one
STRAY_PLY = """\
ply
format ascii 1.0
element vertex 6
property float x
property float y
property float z
element face 3
property list uchar int vertex_indices
end_header
9 9 9
0 0 0
1 0 0
1 1 0
0 1 0
2 1 0
3 1 2 3
3 1 3 4
3 2 5 3
"""
PLY_POSITIONS = np.vstack([FILE_POSITIONS[3:4], np.delete(FILE_POSITIONS, 3, axis=0)])


def _write(tmp_path, name, text):
    path = tmp_path / name
    path.write_text(text)
    return path


def _load_quietly(path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the stray point's warning is tested elsewhere
        return Mesh.load(path)


@pytest.mark.parametrize("name, text, positions, stray, n_read", [("seamed.obj", SEAMED_OBJ, FILE_POSITIONS, 3, 6),
                                                                  ("stray.ply", STRAY_PLY, PLY_POSITIONS, 0, 5)])
def test_file_ids_count_the_files_own_vertex_records(tmp_path, name, text, positions, stray, n_read):
    mesh = _load_quietly(_write(tmp_path, name, text))
    # trimesh's reading: the OBJ's seam vertex twice and its unused point gone; the PLY's stray dropped
    assert len(mesh.index_map) == n_read and mesh.n_vertices == 5
    assert mesh.n_file_vertex_ids == len(positions)
    used = [k for k in range(len(positions)) if k != stray]
    np.testing.assert_array_equal(mesh.vertices[mesh.to_geometry_ids(used)], positions[used])
    with pytest.raises(MeshError, match=rf"file vertex id\(s\) \[{stray}\] \(0-based\) belong to no face"):
        mesh.to_geometry_ids([stray])
    with pytest.raises(MeshError, match=r"out of range: the file has 6 vertices, 0-based ids 0..5"):
        mesh.to_geometry_ids([6])


def test_control_files_use_the_files_numbering_and_name_a_dropped_vertex(tmp_path):
    mesh = _load_quietly(_write(tmp_path, "stray.ply", STRAY_PLY))
    ids = _write(tmp_path, "ids.txt", "5\n1\n")  # the last record: past len(index_map), yet valid
    chosen = _parse_control([f"0:{ids}"], 1, mesh)[0]
    np.testing.assert_array_equal(np.sort(mesh.vertices[chosen], axis=0), np.sort(PLY_POSITIONS[[1, 5]], axis=0))
    stray = _write(tmp_path, "stray_id.txt", "0 2\n")
    with pytest.raises(CLIError, match=r"^control vertex file .*stray_id.txt: file vertex id\(s\) \[0\] \(0-based\) "
                                       r"belong to no face and were dropped on load"):
        _parse_control([f"0:{stray}"], 1, mesh)
    far = _write(tmp_path, "far.txt", "6\n")
    with pytest.raises(CLIError, match=r"file-numbered ids \[6\] are out of range for 6 vertices"):
        _parse_control([f"0:{far}"], 1, mesh)


def test_the_command_reports_a_dropped_control_vertex_in_one_line(tmp_path, capsys):
    source = _write(tmp_path, "seamed.obj", SEAMED_OBJ)
    ids = _write(tmp_path, "ids.txt", "3\n")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        code = main(["deform", str(source), "--concept", "a cube", "--control", f"0:{ids}", "--out",
                     str(tmp_path / "out")])
    err = capsys.readouterr().err.strip()
    assert code == 2 and "\n" not in err and "Traceback" not in err
    assert "file vertex id(s) [3] (0-based) belong to no face" in err


def test_the_picker_maps_the_files_numbering_and_names_a_dropped_vertex(tmp_path):
    from meshup_nb.concepts import write_vertex_ids
    from meshup_nb.widgets import ControlPicker, RecordingViewer

    mesh = _load_quietly(_write(tmp_path, "seamed.obj", SEAMED_OBJ))
    picker = ControlPicker(RecordingViewer(), mesh.vertices, mesh.faces, ["a cube"],
                           file_index_map=mesh.file_vertex_map)
    picker.load(write_vertex_ids(tmp_path / "blender.json", [4, 5], numbering="file"))
    np.testing.assert_array_equal(np.sort(mesh.vertices[picker.ids(0)], axis=0), FILE_POSITIONS[[4, 5]])
    with pytest.raises(ValueError, match=r"file vertex ids \[3\] belong to no face and were dropped on load"):
        picker.load(write_vertex_ids(tmp_path / "stray.json", [3], numbering="file"))


# ---------------------------------------------------------------------- control files
@pytest.mark.parametrize("name, payload", [("ids.txt", "3\n5\n"), ("ids.json", "[3, 5]")])
def test_a_control_file_with_a_byte_order_mark_is_read(tmp_path, name, payload):
    path = tmp_path / name
    path.write_bytes(b"\xef\xbb\xbf" + payload.encode())
    assert read_control_file(path)[0].tolist() == [3, 5]


def test_upper_case_suffixes_are_read_by_their_format(tmp_path):
    (tmp_path / "IDS.JSON").write_text(json.dumps({"numbering": "geometry", "ids": [4, 2]}))
    assert read_control_file(tmp_path / "IDS.JSON")[0].tolist() == [4, 2]
    with open(tmp_path / "IDS.NPY", "wb") as f:
        np.save(f, np.array([7, 1]))
    ids, numbering = read_control_file(tmp_path / "IDS.NPY")
    assert ids.tolist() == [7, 1] and numbering is None


@pytest.mark.parametrize("index", ["-1", "1"])
def test_a_concept_index_out_of_range_names_control_and_the_range(tmp_path, capsys, index):
    ids = _write(tmp_path, "ids.txt", "0\n")
    code = main(["deform", "icosphere:1", "--concept", "a cube", "--control", f"{index}:{ids}", "--out",
                 str(tmp_path / "out")])
    err = capsys.readouterr().err
    assert code == 2
    assert f"--control '{index}:{ids}': concept index {index} out of range for 1 concept(s): give 0..0" in err
    assert not (tmp_path / "out").exists()


# ---------------------------------------------------------------------- mesh specs
def test_a_built_in_spec_given_as_a_mesh_file_names_the_supported_forms(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(MeshError, match=r"^icosphere:3: unsupported file type '' \(and no such file exists\); "
                                        r"a mesh file ends in one of .obj, .ply, .off, .stl, .glb, .gltf; "
                                        r"icosphere\[:LEVEL\] is the built-in sphere"):
        Mesh.load("icosphere:3")
    with pytest.raises(MeshError, match=r"'.txt' \(and no such file exists\); a mesh file ends in"):
        Mesh.load(tmp_path / "mesh.txt")


# ---------------------------------------------------------------------- textured OBJs
def _textured_obj(tmp_path, name="q"):
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [1, 1, 0]], float)
    texture = Image.fromarray(np.random.default_rng(0).integers(0, 256, (4, 4, 3), dtype=np.uint8))
    mesh = Mesh.from_arrays(V, [[0, 1, 2], [1, 3, 2]], uv=V[:, :2], texture=texture)
    return mesh.save(tmp_path / "in" / f"{name}.obj")


def _saved_files(mesh, folder):
    mesh.save(folder / "r.obj")
    return sorted(p.name for p in folder.iterdir())


def test_a_missing_material_library_is_named_and_no_placeholder_is_written(tmp_path):
    path = _textured_obj(tmp_path)
    (path.parent / "q.mtl").unlink()
    with pytest.warns(UserWarning, match=r"q.obj: its material library .*q.mtl \(mtllib\) is missing"):
        mesh = Mesh.load(path)
    assert mesh.texture is None and mesh.uv is not None
    assert _saved_files(mesh, tmp_path / "out") == ["r.mtl", "r.obj"]  # no made-up texture image
    assert "map_Kd" not in (tmp_path / "out" / "r.mtl").read_text()


@pytest.mark.parametrize("damage, problem", [("missing", "is missing"), ("text", "is unreadable"),
                                             ("truncated", "is unreadable")])
def test_a_missing_or_corrupt_texture_is_named(tmp_path, damage, problem):
    path = _textured_obj(tmp_path)
    png = path.parent / "q.png"
    if damage == "missing":
        png.unlink()
    elif damage == "text":
        png.write_text("not an image")
    else:
        png.write_bytes(png.read_bytes()[:60])
    with pytest.warns(UserWarning, match=rf"the texture .*q.png \(map_Kd in q.mtl\) {problem}"):
        mesh = Mesh.load(path)
    assert mesh.texture is None and mesh.uv is not None
    assert _saved_files(mesh, tmp_path / "out") == ["r.mtl", "r.obj"]


def test_an_intact_textured_obj_loads_without_a_warning(tmp_path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mesh = Mesh.load(_textured_obj(tmp_path))
    assert mesh.texture is not None and mesh.texture.size == (4, 4)


def test_nan_uvs_are_counted_and_dropped(tmp_path):
    text = "v 0 0 0\nv 1 0 0\nv 0 1 0\nv 1 1 0\nvt 0 0\nvt nan nan\nvt 0 1\nvt 1 1\nf 1/1 2/2 3/3\nf 2/2 4/4 3/3\n"
    with pytest.warns(UserWarning, match=r"nan.obj: 1 of 4 texture coordinates are NaN/inf .*loads untextured"):
        mesh = Mesh.load(_write(tmp_path, "nan.obj", text))
    assert mesh.uv is None and mesh.texture is None
    assert "vt " not in mesh.save(tmp_path / "out.obj").read_text()
    with pytest.raises(MeshError, match=r"1 of 4 uv rows are NaN/inf \(first ids \[1\]\)"):
        Mesh.from_arrays(mesh.vertices, mesh.faces, uv=[[0, 0], [np.nan, 0], [0, 1], [1, 1]])


# ---------------------------------------------------------------------- GLB scenes
def test_a_glb_of_a_textured_and_an_untextured_mesh_says_what_is_dropped(tmp_path):
    box = trimesh.creation.box()
    image = Image.fromarray(np.full((4, 4, 3), 200, np.uint8))
    box.visual = trimesh.visual.TextureVisuals(uv=np.random.default_rng(0).random((len(box.vertices), 2)), image=image)
    ball = trimesh.creation.icosphere(1)
    ball.apply_translation([3.0, 0.0, 0.0])
    scene = trimesh.Scene()
    scene.add_geometry(box, geom_name="crate")
    scene.add_geometry(ball, geom_name="ball")
    path = tmp_path / "mixed.glb"
    path.write_bytes(scene.export(file_type="glb"))
    dropped = r"mixed.glb: 1 of its 2 meshes are textured \('crate'\) and 1 are not \('ball'\); .*textures and UVs"
    with pytest.warns(UserWarning, match=dropped):
        mesh = Mesh.load(path)
    assert mesh.n_faces == len(box.faces) + len(ball.faces) and mesh.uv is None


# ---------------------------------------------------------------------- winding
def test_faces_wound_against_their_neighbours_are_reversed_and_reported(tmp_path):
    sphere = icosphere(2)
    F = sphere.faces.copy()
    F[::3] = F[::3, ::-1]
    with pytest.warns(UserWarning, match=rf"{len(F[::3])} of {len(F)} faces are wound against the rest"):
        mesh = Mesh.from_arrays(sphere.vertices, F)
    # the majority winding back, in the same face order; a reversed face keeps its first corner
    np.testing.assert_array_equal(mesh.faces[1::3], sphere.faces[1::3])
    np.testing.assert_array_equal(mesh.faces[::3], F[::3][:, [0, 2, 1]])
    np.testing.assert_array_equal(mesh.file_faces, mesh.faces)
    assert trimesh.Trimesh(mesh.vertices, mesh.faces, process=False).is_winding_consistent
    np.testing.assert_array_equal(mesh.report.flipped_faces, np.arange(0, len(F), 3))
    assert f"{len(F[::3])} faces wound against their neighbours reversed" in repr(mesh)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # written back consistently: nothing to report on reading it
        again = Mesh.load(mesh.save(tmp_path / "fixed.ply"))
    np.testing.assert_array_equal(again.faces, mesh.faces)
    with pytest.warns(UserWarning, match="kept as given"):
        kept = Mesh.from_arrays(sphere.vertices, F, repair=False)
    np.testing.assert_array_equal(kept.faces, F)


def test_winding_is_settled_per_connected_piece(multi_component_arrays):
    V, F = multi_component_arrays
    F = F.copy()
    F[:320] = F[:320, ::-1]  # the first sphere wound inwards throughout: consistent on its own
    F[325] = F[325, ::-1]  # one face of the second sphere against its neighbours
    with pytest.warns(UserWarning, match="1 of 420 faces"):
        mesh = Mesh.from_arrays(V, F)
    assert mesh.report.flipped_faces.tolist() == [325]
    for piece in np.unique(mesh.components()):
        tm = trimesh.Trimesh(mesh.vertices, mesh.faces[mesh.components() == piece], process=False)
        assert tm.is_winding_consistent


def test_a_moebius_strip_is_left_as_it_is():
    n = 12
    t = np.linspace(0, 2 * np.pi, n, endpoint=False)
    rings = []
    for side in (1.0, -1.0):  # the strip's two edges; at t = 2 pi the upper edge meets the lower one
        radius = 1 + 0.3 * side * np.cos(t / 2)
        rings.append(np.stack([np.cos(t) * radius, np.sin(t) * radius, 0.3 * side * np.sin(t / 2)], axis=1))
    V = np.vstack(rings)
    F = []
    for k in range(n):
        a, c = k, n + k
        b, d = (k + 1, n + k + 1) if k < n - 1 else (n, 0)  # the half twist swaps the edges
        F += [[a, b, d], [a, d, c]]
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        mesh = Mesh.from_arrays(V, np.array(F))
    assert mesh.report.flipped_faces.size == 0 and mesh.report.n_boundary_edges == 2 * n
    np.testing.assert_array_equal(mesh.faces, F)
