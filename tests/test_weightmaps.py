"""Painted weight maps: strokes as undoable edits, each brush mode and falloff, the X-mirror, surface
against straight-line distance, fill, grow, normalisation with a lock, never painted against painted 0,
every refusal of bad input, and the .npy/.npz/PLY files."""
import re

import numpy as np
import pytest

from meshup_nb.mesh import Mesh, icosphere
from meshup_nb.weightmaps import Brush, WeightMapError, WeightMaps, geometry_hash, load_weight_map


def _grid(n=21, size=1.0):
    """An n x n grid on [0, size]^2 at z = 0, each quad split along the same diagonal."""
    xs = np.linspace(0.0, size, n)
    V = np.array([[x, y, 0.0] for y in xs for x in xs])
    F = []
    for j in range(n - 1):
        for i in range(n - 1):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i, (j + 1) * n + i + 1
            F += [[a, b, d], [a, d, c]]
    return V, np.array(F)


def _folded_sheet(gap=0.05, step=0.05):
    """Two parallel unit sheets ``gap`` apart (y = 0 and y = gap), joined only along x = 1: a U whose
    sheets are close in space but 2 units apart along the surface from the open end."""
    run = np.arange(0.0, 1.0 + 1e-9, step)
    section = np.concatenate([np.stack([run, np.zeros_like(run)], 1), [[1.0, gap]],
                              np.stack([run[::-1], np.full_like(run, gap)], 1)])
    zs = np.arange(0.0, 1.0 + 1e-9, step)
    V = np.array([[x, y, z] for z in zs for x, y in section])
    m = len(section)
    F = []
    for k in range(len(zs) - 1):
        for i in range(m - 1):
            a, b, c, d = k * m + i, k * m + i + 1, (k + 1) * m + i, (k + 1) * m + i + 1
            F += [[a, b, d], [a, d, c]]
    return V, np.array(F)


def _two_maps(mesh, **kwargs):
    n = len(mesh.vertices)
    rng = np.random.default_rng(0)
    a = rng.uniform(0.0, 0.5, n)
    return WeightMaps.from_arrays(mesh, {"cube": a, "cone": rng.uniform(0.0, 0.5, n)}, **kwargs)


# ---------------------------------------------------------------------- undo and redo
def test_fifty_strokes_then_fifty_undos_restore_the_maps_exactly_and_redo_replays_them():
    mesh = icosphere(3)
    maps = _two_maps(mesh)
    start = (maps.values.copy(), maps.painted.copy())
    rng = np.random.default_rng(1)
    brushes = [Brush(0.4, 0.7, 0.9), Brush(0.3, 1.0, 0.2, mode="add", falloff="linear"),
               Brush(0.5, 0.5, 0.5, mode="subtract", distance="euclidean"), Brush(0.4, 0.8, mode="smooth"),
               Brush(0.3, 0.6, 0.0, mirror_x=True, falloff=[1.0, 0.5, 0.0])]
    for k in range(50):
        points = mesh.vertices[rng.integers(0, mesh.n_vertices, size=1 + k % 3)]  # clicks and drags
        assert maps.stroke(k % 2, brushes[k % len(brushes)], points) > 0
    end = (maps.values.copy(), maps.painted.copy())
    assert not np.array_equal(end[0], start[0])
    assert sum(maps.undo() for _ in range(50)) == 50 and not maps.can_undo and not maps.undo()
    assert np.array_equal(maps.values, start[0]) and np.array_equal(maps.painted, start[1])
    assert sum(maps.redo() for _ in range(50)) == 50 and not maps.redo()
    assert np.array_equal(maps.values, end[0]) and np.array_equal(maps.painted, end[1])


def test_a_new_stroke_clears_what_could_be_redone():
    mesh = icosphere(2)
    maps = WeightMaps.constant(mesh, [0.2, 0.3])
    maps.stroke(0, Brush(0.5), 0)
    maps.undo()
    assert maps.can_redo
    maps.stroke(1, Brush(0.5, value=0.0), 3)
    assert not maps.can_redo and not maps.redo()


# ---------------------------------------------------------------------- mirror
def test_the_mirror_is_an_involution_and_the_mirror_brush_exact_on_a_symmetric_mesh():
    mesh = icosphere(3)
    ids, error = WeightMaps.constant(mesh, [0.0]).mirror_map()
    assert np.array_equal(ids[ids], np.arange(mesh.n_vertices))  # a true involution
    assert error < 1e-12
    assert np.allclose(mesh.vertices[ids], mesh.vertices * [-1, 1, 1], atol=1e-12)
    off_centre = int(np.argmax(mesh.vertices[:, 0]))  # far from the mirror plane
    for brush in (Brush(0.6, 0.8, 0.9, mirror_x=True), Brush(0.6, 0.5, 0.4, mode="add", mirror_x=True),
                  Brush(0.6, 0.5, 0.3, mode="subtract", falloff="linear", mirror_x=True, distance="euclidean")):
        maps = WeightMaps.constant(mesh, [0.5, 0.2], names=["cube", "cone"])
        maps.stroke("cube", brush, [off_centre, (off_centre + 7) % mesh.n_vertices])
        w = maps.values
        assert np.array_equal(w, w[ids]) and np.array_equal(maps.painted, maps.painted[ids])
        assert w[off_centre, 0] != 0.5 and w[ids[off_centre], 0] == w[off_centre, 0]
    noisy = WeightMaps.from_arrays(mesh, [np.abs(mesh.vertices[:, 1])])  # X-symmetric, varying
    noisy.stroke(0, Brush(0.6, 1.0, mode="smooth", mirror_x=True), off_centre)
    assert np.allclose(noisy.values, noisy.values[ids], atol=1e-12)
    assert not np.allclose(noisy.values[:, 0], np.abs(mesh.vertices[:, 1]))


# ---------------------------------------------------------------------- modes and falloff
def test_each_mode_moves_the_weights_as_it_says():
    V, F = _grid()
    centre = 220  # (0.5, 0.5)
    touched = np.linalg.norm(V - V[centre], axis=1) <= 0.2
    start = np.full(len(V), 0.4)

    def painted(brush):
        maps = WeightMaps.from_arrays((V, F), [start])
        maps.stroke(0, brush, centre)
        return maps.values[:, 0]

    flat = dict(radius=0.2, strength=0.5, falloff="constant")
    assert np.allclose(painted(Brush(**flat, value=1.0))[touched], 0.4 + 0.5 * 0.6)  # mix: half way to 1
    assert np.allclose(painted(Brush(**flat, value=0.8, mode="add"))[touched], 0.8)
    assert np.allclose(painted(Brush(**flat, value=0.2, mode="subtract"))[touched], 0.3)
    assert np.array_equal(painted(Brush(**flat, value=1.0))[~touched], start[~touched])
    assert painted(Brush(radius=0.2, value=1.0, mode="add")).max() == 1.0  # clipped
    assert painted(Brush(radius=0.2, value=1.0, mode="subtract")).min() == 0.0
    ramp = V[:, 0] ** 2  # curved, so a neighbour mean differs from the value
    maps = WeightMaps.from_arrays((V, F), [ramp])
    maps.stroke(0, Brush(radius=0.2, strength=1.0, falloff="constant", mode="smooth"), centre)
    neighbours = np.unique(F[(F == centre).any(axis=1)])
    neighbours = neighbours[neighbours != centre]
    assert np.isclose(maps.values[centre, 0], ramp[neighbours].mean())
    assert np.array_equal(maps.values[~touched, 0], ramp[~touched])


def test_falloff_curves_and_the_footprint_follow_distance_over_radius():
    t = np.array([0.0, 0.25, 0.5, 1.0])
    assert np.allclose(Brush(1.0).curve(t), [1.0, 1 - (3 * 0.0625 - 2 * 0.015625), 0.5, 0.0])
    assert np.allclose(Brush(1.0, falloff="linear").curve(t), 1 - t)
    assert np.allclose(Brush(1.0, falloff="constant").curve(t), 1.0)
    assert np.allclose(Brush(1.0, falloff=[1.0, 0.0, 1.0]).curve(t), [1.0, 0.5, 0.0, 1.0])
    assert np.allclose(Brush(1.0, falloff=lambda s: (1 - s) ** 2).curve(t), (1 - t) ** 2)
    V, F = _grid()
    maps = WeightMaps.constant((V, F), [0.0])
    d = np.linalg.norm(V - V[220], axis=1)
    for distance in ("euclidean", "geodesic"):  # on a plane the surface distance is the straight line
        for falloff in ("smooth", "linear"):
            brush = Brush(0.3, 0.7, falloff=falloff, distance=distance)
            expected = np.where(d <= 0.3, 0.7 * brush.curve(np.minimum(d / 0.3, 1.0)), 0.0)
            assert np.allclose(maps.footprint(brush, V[220]), expected, atol=1e-12), (distance, falloff)


def test_a_drag_paints_the_band_along_its_polyline_whatever_the_sampling():
    V, F = _grid()
    maps = WeightMaps.constant((V, F), [0.0])
    brush = Brush(0.11, falloff="constant", distance="euclidean")  # no grid vertex on the band's edge
    ends = np.array([[0.2, 0.5, 0.0], [0.8, 0.5, 0.0]])
    band = maps.footprint(brush, ends) > 0
    to_segment = np.hypot(np.maximum(np.abs(V[:, 0] - 0.5) - 0.3, 0.0), V[:, 1] - 0.5)
    assert np.array_equal(band, to_segment <= 0.11)
    dense = np.stack([np.linspace(0.2, 0.8, 37), np.full(37, 0.5), np.zeros(37)], 1)
    assert np.array_equal(maps.footprint(brush, dense) > 0, band)
    maps.stroke(0, brush, ends)
    assert maps.can_undo and maps.undo() and not maps.can_undo  # the drag was one edit


def test_a_drag_painted_live_equals_the_whole_stroke_and_stays_one_edit():
    mesh = icosphere(3)
    path = mesh.vertices[[0, 5, 17, 40, 41]]
    for brush in (Brush(0.3, 0.6, 0.9, mirror_x=True), Brush(0.3, 0.8, mode="smooth", falloff="linear")):
        whole, live = _two_maps(mesh), _two_maps(mesh)
        start = live.values.copy()
        live.stroke("cube", Brush(0.2, value=0.0), 100)  # an earlier, separate stroke
        whole.stroke("cube", Brush(0.2, value=0.0), 100)
        whole.stroke("cube", brush, path)
        live.stroke("cube", brush, path[0])
        for point in path[1:]:
            live.stroke("cube", brush, point, extend=True)
        assert np.array_equal(live.values, whole.values)  # the same operations on the same numbers
        assert np.array_equal(live.painted, whole.painted)
        assert live.undo() and live.undo() and not live.can_undo  # the drag, then the earlier stroke
        assert np.array_equal(live.values, start)
    with pytest.raises(WeightMapError, match="extend=True continues the last stroke"):
        live.stroke("cube", brush, path[0], extend=True)  # an undo ended the drag
    live.stroke("cube", brush, path[0])
    with pytest.raises(WeightMapError, match="with this brush"):
        live.stroke("cube", Brush(0.5), path[1], extend=True)


# ---------------------------------------------------------------------- distance
def test_a_geodesic_brush_stays_on_its_sheet_where_a_euclidean_one_leaks_across_the_gap():
    V, F = _folded_sheet()
    near_end = np.flatnonzero(np.isclose(V[:, 0], 0.1) & np.isclose(V[:, 1], 0.0) & np.isclose(V[:, 2], 0.5))[0]
    other_sheet = np.isclose(V[:, 1], 0.05) & (V[:, 0] < 0.99)
    for distance, leaks in (("geodesic", False), ("euclidean", True)):
        maps = WeightMaps.constant((V, F), [0.0])
        maps.stroke(0, Brush(0.2, distance=distance), near_end)
        assert maps.values[near_end, 0] == 1.0
        assert bool((maps.values[other_sheet, 0] > 0).any()) is leaks, distance


# ---------------------------------------------------------------------- fill and grow
def test_fill_sets_the_clicked_component_only():
    a, b = icosphere(1), icosphere(1)
    V = np.vstack([a.vertices, b.vertices + [3.0, 0.0, 0.0]])
    F = np.vstack([a.faces, b.faces + a.n_vertices])
    maps = WeightMaps.constant((V, F), [0.1, 0.2])
    assert maps.fill_component(0, a.n_vertices + 5, 0.7) == b.n_vertices
    assert np.all(maps.values[a.n_vertices:, 0] == 0.7) and np.all(maps.values[:a.n_vertices, 0] == 0.1)
    assert maps.painted[a.n_vertices:, 0].all() and not maps.painted[:a.n_vertices].any()
    assert np.array_equal(maps.values[:, 1], np.full(len(V), 0.2))  # 0.7 + 0.2 <= 1: nothing to scale
    maps.fill_component(0, 0, 0.9, mirror_x=True)  # the mirror of sphere one lies on sphere two
    assert np.all(maps.values[:, 0] == 0.9)


def test_grow_by_rings_and_by_distance():
    V, F = _grid()
    centre = 220
    maps = WeightMaps.constant((V, F), [0.0])
    ring = np.unique(F[(F == centre).any(axis=1)])
    assert maps.grow(0, centre, 1, 0.5) == len(ring)
    assert np.array_equal(np.flatnonzero(maps.values[:, 0]), ring)
    maps.undo()
    assert maps.grow(0, centre, 0.26, 1.0) > len(ring)  # no grid vertex at that distance
    within = np.linalg.norm(V - V[centre], axis=1) <= 0.26
    assert np.array_equal(maps.values[:, 0] == 1.0, within)
    with pytest.raises(WeightMapError, match="reach"):
        maps.grow(0, centre, -1, 1.0)


# ---------------------------------------------------------------------- normalisation
def test_normalize_with_a_lock_keeps_the_sum_at_most_one_and_the_locked_map_unchanged():
    mesh = icosphere(2)
    maps = _two_maps(mesh, auto_normalize=False)
    maps.stroke("cube", Brush(0.8, 1.0, 1.0, falloff="constant"), 0)
    assert (maps.values.sum(axis=1) > 1).any()
    with pytest.raises(WeightMapError, match=r"sum above 1 at \d+ of 162 vertices.*normalize\(locked="):
        maps.checked_values()
    cube, cone = maps.map("cube"), maps.map("cone")
    over = cube + cone > 1
    assert maps.normalize(locked="cube") == over.sum()
    assert np.array_equal(maps.map("cube"), cube)
    assert (maps.values.sum(axis=1) <= 1 + 1e-12).all()
    assert np.allclose(maps.map("cone")[over], 1 - cube[over]) and np.array_equal(maps.map("cone")[~over], cone[~over])
    maps.undo()
    assert np.array_equal(maps.map("cone"), cone)
    maps.normalize()  # nothing locked: both scale alike
    assert np.allclose((maps.map("cube") / maps.map("cone"))[over], (cube / cone)[over])


def test_strokes_auto_normalise_the_other_concepts_with_the_painted_one_locked():
    mesh = icosphere(2)
    maps = WeightMaps.constant(mesh, {"cube": 0.5, "cone": 0.5})
    maps.stroke("cube", Brush(0.6, 1.0, 1.0, falloff="constant"), 0)
    touched = maps.painted[:, 0]
    assert (maps.values.sum(axis=1) <= 1.0).all() and np.all(maps.values[touched, 0] == 1.0)
    assert np.all(maps.values[touched, 1] == 0.0) and np.array_equal(maps.painted[:, 1], touched)


# ---------------------------------------------------------------------- painted and constant
def test_never_painted_is_told_apart_from_painted_zero():
    mesh = icosphere(2)
    maps = WeightMaps.constant(mesh, [0.0, 0.0])
    assert not maps.painted.any() and maps.is_constant() and maps.constant_weights() == (0.0, 0.0)
    brush = Brush(0.5, 1.0, 0.0)
    maps.stroke(0, brush, 10)
    reached = maps.footprint(brush, 10) > 0
    assert np.array_equal(maps.painted[:, 0], reached) and reached.sum() > 1
    assert np.all(maps.values == 0.0) and not maps.painted[:, 1].any()
    assert WeightMaps.from_arrays(mesh, [np.zeros(162)]).painted.all()


def test_constant_maps_report_their_scalars_and_varying_ones_refuse():
    mesh = icosphere(2)
    maps = WeightMaps.constant(mesh, [0.7, 0.2, 0.1])  # sums a few ulps above 1 in floats
    assert maps.constant_weights() == (0.7, 0.2, 0.1)
    maps.stroke(1, Brush(0.3, value=0.0), 0)
    assert not maps.is_constant()
    with pytest.raises(WeightMapError, match=r"maps of \['concept1'\] vary"):
        maps.constant_weights()
    maps.undo()
    assert maps.constant_weights() == (0.7, 0.2, 0.1)


# ---------------------------------------------------------------------- bad input
def test_bad_maps_are_refused_in_one_line_naming_the_concept_the_count_and_the_fix():
    mesh = icosphere(2)
    n = mesh.n_vertices
    cases = [
        ({"cube": np.zeros(n + 3)}, r"'cube' has shape \(165,\) but the mesh has 162 vertices; give one value"),
        ({"cube": np.r_[np.full(3, np.nan), np.zeros(n - 3)]}, r"'cube' is NaN/inf at 3 of 162 vertices.*finite"),
        ({"cube": np.r_[[1.5, -0.1], np.zeros(n - 2)]}, r"'cube' lies outside \[0, 1\] at 2 of 162.*clip or rescale"),
        ({"cube": np.full(n, 0.6), "cone": np.r_[np.full(4, 0.6), np.zeros(n - 4)]},
         r"\['cube', 'cone'\] sum above 1 at 4 of 162 vertices.*normalize=True"),
    ]
    for maps, message in cases:
        with pytest.raises(WeightMapError, match=message) as info:
            WeightMaps.from_arrays(mesh, maps)
        assert "\n" not in str(info.value)
    fixed = WeightMaps.from_arrays(mesh, cases[-1][0], normalize=True)
    assert np.allclose(fixed.values[:4], 0.5) and np.all(fixed.values[4:, 0] == 0.6) and not fixed.can_undo
    with pytest.raises(WeightMapError, match="sum to 1.2, above 1"):
        WeightMaps.constant(mesh, [0.6, 0.6])
    with pytest.raises(WeightMapError, match="not plain names"):
        WeightMaps.constant(mesh, {"a cube": 0.5})


def test_assign_checks_the_map_and_the_sum_and_is_undoable():
    mesh = icosphere(2)
    maps = WeightMaps.constant(mesh, {"cube": 0.5, "cone": 0.5})
    with pytest.raises(WeightMapError, match=r"map 'cube' would make the weights sum above 1 at 162 of 162"):
        maps.assign("cube", np.full(162, 0.8))
    with pytest.raises(WeightMapError, match="'cone' has shape"):
        maps.assign("cone", np.zeros(10))
    assert maps.constant_weights() == (0.5, 0.5)  # nothing lost
    maps.assign("cube", np.full(162, 0.8), normalize=True)
    assert np.allclose(maps.map("cone"), 0.2) and np.all(maps.map("cube") == 0.8)
    maps.undo()
    assert maps.constant_weights() == (0.5, 0.5)


def test_maps_from_another_mesh_are_refused(tmp_path):
    mesh = icosphere(2)
    moved = Mesh.from_arrays(mesh.vertices * [1.0, 1.0, 0.9], mesh.faces)  # same count, other shape
    maps = WeightMaps.constant(mesh, [0.3])
    maps.check_mesh((mesh.vertices * 3 + 1, mesh.faces))  # the same mesh in another frame
    with pytest.raises(WeightMapError, match=r"another mesh \(geometry 162:"):
        maps.check_mesh(moved)
    maps.save(tmp_path / "w.npz")
    with pytest.raises(WeightMapError, match="painted on another mesh"):
        WeightMaps.load(tmp_path / "w.npz", moved)
    with pytest.raises(WeightMapError, match="shape .* but the mesh has 642 vertices"):
        WeightMaps.load(tmp_path / "w.npz", icosphere(3))
    assert geometry_hash(mesh.vertices, mesh.faces) == geometry_hash(mesh.normalized()[0].vertices, mesh.faces)
    assert geometry_hash(mesh.vertices, mesh.faces) != geometry_hash(mesh.vertices, mesh.faces[:, [0, 2, 1]])


def test_bad_brushes_concepts_and_points_are_refused():
    for kwargs, message in [(dict(radius=0.0), "radius must be a positive"), (dict(radius=1, strength=2), "strength"),
                            (dict(radius=1, value=-1), "value"), (dict(radius=1, mode="blur"), "mode must be one of"),
                            (dict(radius=1, distance="heat"), "distance must be one of"),
                            (dict(radius=1, falloff="sharp"), "falloff must be one of"),
                            (dict(radius=1, falloff=[2.0, 0.0]), "samples in"),
                            (dict(radius=1, falloff=lambda t: t * 3), "callable must map")]:
        with pytest.raises(WeightMapError, match=message):
            Brush(**kwargs)
    maps = WeightMaps.constant(icosphere(1), {"cube": 0.5})
    with pytest.raises(WeightMapError, match=r"no concept 'cone': the maps have \['cube'\]"):
        maps.stroke("cone", Brush(0.2), 0)
    with pytest.raises(WeightMapError, match="out of range"):
        maps.stroke(3, Brush(0.2), 0)
    with pytest.raises(WeightMapError, match=r"integers in 0..41"):
        maps.stroke(0, Brush(0.2), 42)
    with pytest.raises(WeightMapError, match="finite surface points"):
        maps.stroke(0, Brush(0.2), [0.0, np.nan, 1.0])


# ---------------------------------------------------------------------- files
def test_npz_and_npy_round_trips(tmp_path):
    mesh = icosphere(2)
    maps = _two_maps(mesh)
    maps.stroke("cone", Brush(0.4, value=0.0), 3)
    constant = WeightMaps.constant(mesh, {"cube": 0.25})
    for made in (maps, constant):
        back = WeightMaps.load(made.save(tmp_path / f"{len(made.names)}.npz"), mesh)
        assert back.names == made.names
        assert np.array_equal(back.values, made.values) and np.array_equal(back.painted, made.painted)
    plain = WeightMaps.load(maps.save(tmp_path / "maps.npy"), mesh, names=["cube", "cone"])
    assert np.array_equal(plain.values, maps.values) and plain.painted.all()
    assert np.array_equal(np.load(tmp_path / "maps.npy"), maps.values)
    assert np.array_equal(load_weight_map(tmp_path / "maps.npy", 1), maps.map("cone"))
    assert np.array_equal(load_weight_map(tmp_path / "2.npz", "cone"), maps.map("cone"))
    np.save(tmp_path / "one.npy", maps.map("cube"))
    assert np.array_equal(load_weight_map(tmp_path / "one.npy", mesh=mesh), maps.map("cube"))
    with pytest.raises(WeightMapError, match=r"several maps \['0', '1'\]; name the column"):
        load_weight_map(tmp_path / "maps.npy")
    with pytest.raises(WeightMapError, match=r"has 162 values but the mesh has 642 vertices"):
        load_weight_map(tmp_path / "one.npy", mesh=icosphere(3))


def test_ply_carries_one_attribute_per_concept_and_quality(tmp_path):
    mesh = icosphere(2)
    maps = _two_maps(mesh)
    path = maps.save(tmp_path / "maps.ply", active="cone")
    header = path.read_bytes().split(b"end_header")[0].decode("ascii")
    assert re.findall(r"property float (\w+)", header) == ["x", "y", "z", "weight_cube", "weight_cone", "quality"]
    assert f"comment meshup_nb geometry {maps.geometry}" in header and "element vertex 162" in header
    for name in ("cube", "weight_cube"):
        assert np.allclose(load_weight_map(path, name), maps.map("cube"), atol=1e-7)  # stored as float32
    assert np.allclose(load_weight_map(path, "quality"), maps.map("cone"), atol=1e-7)
    with pytest.raises(WeightMapError, match=r"no vertex attribute 'cylinder'; it has \['weight_cube', 'weight_cone', "
                                             r"'quality'\]"):
        load_weight_map(path, "cylinder")
    back = WeightMaps.load(path, mesh)
    assert back.names == ["cube", "cone"] and np.allclose(back.values, maps.values, atol=1e-7)
    assert Mesh.load(path).n_vertices == 162  # still an ordinary mesh file
    # maps summing to exactly 1 come back from float32 a few ulps over it: read back, not refused
    h = np.linspace(0.0, 1.0, 162) ** 0.37
    full = WeightMaps.from_arrays(mesh, np.stack([h, 1.0 - h], axis=1), ["cube", "cone"])
    assert (np.stack([h, 1 - h], 1).astype(np.float32).astype(np.float64).sum(1) > 1).any()  # the case is real
    for suffix in (".ply", ".npy"):
        saved = full.save(tmp_path / f"full{suffix}") if suffix == ".ply" else tmp_path / "full.npy"
        if suffix == ".npy":
            np.save(saved, full.values.astype(np.float32))
        again = WeightMaps.load(saved, mesh, names=["cube", "cone"])
        assert np.allclose(again.values, full.values, atol=1e-7) and again.values.sum(1).max() <= 1 + 1e-9
    over = np.stack([0.5 * h, 1.0 - 0.5 * h + 1e-3], axis=1).clip(0, 1).astype(np.float32)  # a real excess: refused
    np.save(tmp_path / "over.npy", over)
    with pytest.raises(WeightMapError, match="sum"):
        WeightMaps.load(tmp_path / "over.npy", mesh, names=["cube", "cone"])


def test_a_map_in_the_mesh_files_own_numbering_is_taken_to_the_welded_vertices(tmp_path):
    sphere = icosphere(1)
    V = np.vstack([sphere.vertices, sphere.vertices[:1]])  # vertex 42 duplicates vertex 0
    F = sphere.faces.copy()
    F[0][F[0] == 0] = 42
    mesh = Mesh.from_arrays(V, F)
    assert mesh.n_vertices == 42 and len(mesh.file_vertex_map) == 43
    per_file_vertex = np.linspace(0.0, 1.0, 43)
    per_file_vertex[42] = per_file_vertex[0]
    np.save(tmp_path / "file.npy", per_file_vertex)
    welded = load_weight_map(tmp_path / "file.npy", mesh=mesh)
    assert welded.shape == (42,)
    assert np.allclose(welded[mesh.file_vertex_map], per_file_vertex)
