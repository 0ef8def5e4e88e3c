"""`meshup-nb deform --weight-map j=FILE`: maps from .npy files (in the mesh file's own vertex
numbering) and PLY vertex attributes reach the run and its config.json; every bad map is one
line and nothing written; --resume refuses other maps."""
import hashlib
import json

import numpy as np
import pytest

from meshup_nb import cli
from meshup_nb.cli import CLIError
from meshup_nb.cli.sources import parse_weight_maps
from meshup_nb.mesh import Mesh, icosphere
from meshup_nb.weightmaps import WeightMaps

RUN = ["--iters", "2", "--set", "views=2", "--no-progress"]


@pytest.fixture
def sphere():
    return icosphere(1)


def _ramp(mesh):
    y = mesh.vertices[:, 1]
    return (y - y.min()) / (y.max() - y.min())


def _deform(tmp_path, *extra):
    out = tmp_path / "out"
    return out, cli.main(["deform", "icosphere:1", "--concept", "a cube", "--concept", "a cone", "--out", str(out),
                          *RUN, *extra])


def test_an_npy_map_in_the_files_own_numbering_reaches_the_welded_vertices(tmp_path, seamed_cube):
    V, F, uv, tex = seamed_cube
    path = Mesh.from_arrays(V, F, uv=uv, texture=tex).save(tmp_path / "cube.obj")
    mesh = Mesh.load(path)
    assert mesh.n_file_vertex_ids == 24 and mesh.n_vertices == 8
    file_y = mesh.vertices[mesh.file_vertex_map, 1]  # every file record of a corner has its height
    np.save(tmp_path / "file.npy", 0.25 * (file_y + 1.0))
    maps = parse_weight_maps([f"0={tmp_path / 'file.npy'}"], 2, mesh, [0.0, 0.3])
    np.testing.assert_allclose(maps[:, 0], 0.25 * (mesh.vertices[:, 1] + 1.0), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(maps[:, 1], np.full(8, 0.3))  # the concept without a map keeps its weight
    # a map of the welded vertices (what the notebook saves) is read as such
    np.save(tmp_path / "welded.npy", np.linspace(0.0, 0.5, 8))
    np.testing.assert_array_equal(parse_weight_maps([f"1={tmp_path / 'welded.npy'}"], 2, mesh, [0.5, 0.0])[:, 1],
                                  np.linspace(0.0, 0.5, 8))


def test_ply_attributes_are_read_by_name_and_a_missing_one_lists_those_there(tmp_path, sphere):
    ramp = _ramp(sphere)
    WeightMaps.from_arrays(sphere, {"cube": ramp, "cone": 1.0 - ramp}).save(tmp_path / "p.ply")
    for spec in ("p.ply:weight_cone", "p.ply:cone"):
        maps = parse_weight_maps([f"0={tmp_path / 'p.ply'}:weight_cube", f"1={tmp_path / spec}"], 2, sphere, None)
        np.testing.assert_allclose(maps, np.stack([ramp, 1.0 - ramp], axis=1), rtol=0, atol=1e-6)  # PLY floats
    with pytest.raises(CLIError, match=r"no vertex attribute 'sphere'; it has \['weight_cube', 'weight_cone', "
                                       r"'quality'\]"):
        parse_weight_maps([f"0={tmp_path / 'p.ply'}:sphere"], 2, sphere, [0.0, 0.0])


def test_normalize_maps_scales_only_the_vertices_summing_above_one(tmp_path, sphere):
    ramp = _ramp(sphere)
    np.save(tmp_path / "ramp.npy", ramp)
    with pytest.raises(CLIError, match="--normalize-maps"):
        parse_weight_maps([f"0={tmp_path / 'ramp.npy'}"], 2, sphere, [0.0, 0.5])
    maps = parse_weight_maps([f"0={tmp_path / 'ramp.npy'}"], 2, sphere, [0.0, 0.5], normalize=True)
    total = ramp + 0.5
    over = total > 1.0
    assert over.any() and (~over).any()
    np.testing.assert_allclose(maps.sum(axis=1)[over], 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(maps[~over], np.stack([ramp, np.full(len(ramp), 0.5)], axis=1)[~over])
    np.testing.assert_allclose(maps[over, 0] / maps[over, 1], ramp[over] / 0.5, rtol=1e-12)  # the ratio is kept


def _bad_inputs(tmp_path, sphere):
    """(flags, a part of the one-line error) for each refused map."""
    n = sphere.n_vertices
    ramp = _ramp(sphere)
    np.save(tmp_path / "ok.npy", 0.5 * ramp)
    np.save(tmp_path / "short.npy", np.full(n - 3, 0.2))
    np.save(tmp_path / "big.npy", 1.5 * ramp)
    nan = 0.5 * ramp
    nan[4] = np.nan
    np.save(tmp_path / "nan.npy", nan)
    np.save(tmp_path / "full.npy", np.ones(n))
    moved = icosphere(1)
    moved = Mesh.from_arrays(moved.vertices * np.array([1.0, 2.0, 1.0]), moved.faces)  # same vertex count
    WeightMaps.from_arrays(moved, {"cube": _ramp(moved)}).save(tmp_path / "other.ply")
    WeightMaps.from_arrays(icosphere(2), {"cube": _ramp(icosphere(2))}).save(tmp_path / "bigger.ply")
    ok = f"0={tmp_path / 'ok.npy'}"
    return [
        (["--weight-map", f"2={tmp_path / 'ok.npy'}"], "concept index 2 out of range for 2 concept(s)"),
        (["--weight-map", f"-1={tmp_path / 'ok.npy'}"], "concept index -1 out of range"),
        (["--weight-map", str(tmp_path / "ok.npy")], "CONCEPT_INDEX=FILE"),
        (["--weight-map", ok, "--weight-map", ok], "concept 0 already has a --weight-map"),
        (["--weight-map", f"0={tmp_path / 'missing.npy'}"], "does not exist"),
        (["--weight-map", f"0={tmp_path / 'short.npy'}"], f"has {n - 3} values but the mesh has {n} vertices"),
        (["--weight-map", f"0={tmp_path / 'bigger.ply'}"], f"but the mesh has {n} vertices"),
        (["--weight-map", f"0={tmp_path / 'other.ply'}:cube"], "painted on another mesh"),
        (["--weight-map", f"0={tmp_path / 'big.npy'}"], "outside [0, 1]"),
        (["--weight-map", f"0={tmp_path / 'nan.npy'}"], "NaN"),
        (["--weight-map", f"0={tmp_path / 'full.npy'}", "--weights", "0.2", "0.3"], "sum to 1.3 > 1"),
        (["--weight-map", f"0={tmp_path / 'full.npy'}"], "--normalize-maps"),
        (["--weight-map", ok, "--weight-map", f"1={tmp_path / 'ok.npy'}", "--weights", "0.5", "0.5"],
         "--weights [0.5, 0.5] has no effect"),
        (["--normalize-maps"], "--normalize-maps scales --weight-map maps and there are none"),
    ]


def test_each_bad_map_is_one_line_and_nothing_is_written(tmp_path, sphere, capsys):
    for flags, message in _bad_inputs(tmp_path, sphere):
        out, code = _deform(tmp_path, *flags)
        err = capsys.readouterr().err
        assert code == 2 and message in err, (flags, err)
        assert err.count("\n") == 1 and "Traceback" not in err
        assert not out.exists()


def test_a_painted_run_records_its_maps_and_resume_refuses_others(tmp_path, sphere, capsys):
    ramp = _ramp(sphere)
    np.save(tmp_path / "top.npy", ramp)
    WeightMaps.from_arrays(sphere, {"cube": ramp, "cone": 1.0 - ramp}).save(tmp_path / "paint.ply")
    maps = ["--weight-map", f"0={tmp_path / 'top.npy'}", "--weight-map", f"1={tmp_path / 'paint.ply'}:weight_cone"]
    out, code = _deform(tmp_path, *maps)
    assert code == 0, capsys.readouterr().err
    config = json.loads((out / "config.json").read_text())
    record = config["weight_maps"]
    saved = np.load(out / record["file"])
    assert record["shape"] == [sphere.n_vertices, 2] and saved.dtype == np.float32
    np.testing.assert_allclose(saved, np.stack([ramp, 1.0 - ramp], axis=1), rtol=0, atol=1e-6)
    assert record["sha256"] == hashlib.sha256(np.ascontiguousarray(saved).tobytes()).hexdigest()
    assert config["weights"] == pytest.approx([ramp.mean(), 1.0 - ramp.mean()], abs=1e-6)
    capsys.readouterr()

    np.save(tmp_path / "half.npy", 0.5 * ramp)
    for other in (["--weight-map", f"0={tmp_path / 'half.npy'}", *maps[2:]], [], ["--weights", "0.5", "0.5"]):
        _, code = _deform(tmp_path, "--resume", *other)
        err = capsys.readouterr().err
        assert code == 2 and "--resume" in err and "weight maps:" in err and "checkpoint: sha256" in err, err
        assert "weights: [" not in err  # a painted run is told apart by its maps, not by their means
    _, code = _deform(tmp_path, "--resume", *maps)
    assert code == 0, capsys.readouterr().err
    assert json.loads((out / "config.json").read_text())["weight_maps"] == record
