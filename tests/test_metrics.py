"""Shape metrics used by the benchmarks: Chamfer distance and its turn-about-the-vertical form, dihedral angles."""
import numpy as np
import pytest

from meshup_nb.bench.shapes import distances, surface_points
from meshup_nb.mesh import Mesh
from meshup_nb.metrics import chamfer_distance, normalize_to_unit_box, yaw_aligned_chamfer, yaw_aligned_references
from meshup_nb.models.tiny.shapes import shape_mesh


def _turn(V, degrees):
    t = np.deg2rad(degrees)
    R = np.array([[np.cos(t), 0, np.sin(t)], [0, 1, 0], [-np.sin(t), 0, np.cos(t)]])
    return V @ R.T


def test_a_turned_cube_is_near_the_cube_only_when_turns_are_compared():
    V, F = shape_mesh("cube")
    refs = yaw_aligned_references(surface_points(V, F, seed=1), angles=36)
    turned = surface_points(_turn(V, 40.0), F)
    plain = chamfer_distance(turned, refs[0])
    aligned = yaw_aligned_chamfer(turned, refs)
    assert aligned < 0.1 * plain
    # the match is a 40 degree turn or one of the cube's quarter-turn equivalents (130, 220, 310)
    assert aligned == min(chamfer_distance(turned, refs[i]) for i in (4, 13, 22, 31))


def test_points_normalise_to_the_same_size_at_any_turn():
    V, F = shape_mesh("cube")
    P = surface_points(V, F)
    Q = surface_points(_turn(V, 45.0) * 3.0 + 1.0, F)
    assert np.allclose(np.sqrt((P ** 2).sum(1).mean()), 0.5) and np.allclose(Q.mean(0), 0.0)
    assert np.allclose(np.linalg.norm(P, axis=1), np.linalg.norm(Q, axis=1))  # same samples, turned


def test_turns_do_not_make_different_shapes_alike():
    cube, cone = shape_mesh("cube"), shape_mesh("cone")
    refs = {"cube": yaw_aligned_references(surface_points(*cube, seed=1), angles=12),
            "cone": yaw_aligned_references(surface_points(*cone, seed=1), angles=12)}
    d = distances(surface_points(_turn(cube[0], 25.0), cube[1]), refs)
    assert d["cube"] < 0.2 * d["cone"]


def test_surface_samples_lie_on_the_surface_spread_by_area_and_repeat_per_seed():
    from meshup_nb.metrics import sample_surface

    # two unit-height triangles in the z=0 plane; the right one has three times the area
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [2, 0, 0], [5, 0, 0], [2, 1, 0]], float)
    F = np.array([[0, 1, 2], [3, 4, 5]])
    P = sample_surface(V, F, 4000, seed=3)
    assert P.shape == (4000, 3) and np.allclose(P[:, 2], 0)
    right = (P[:, 0] >= 2).mean()
    assert abs(right - 0.75) < 0.03
    np.testing.assert_array_equal(P, sample_surface(V, F, 4000, seed=3))
    assert not np.array_equal(P, sample_surface(V, F, 4000, seed=4))


def test_mean_dihedral_angle_of_a_folded_square_and_a_cube():
    from meshup_nb.metrics import mean_dihedral_angle

    # two triangles sharing the edge (0,0,0)-(1,1,0): flat, then the second folded up by 90 degrees
    V = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0]], float)
    F = np.array([[0, 1, 2], [0, 2, 3]])
    assert mean_dihedral_angle(V, F) == pytest.approx(0.0, abs=1e-9)
    folded = V.copy()
    folded[3] = [0.5, 0.5, np.sqrt(0.5)]  # the second triangle stands upright over the shared edge
    assert mean_dihedral_angle(folded, F) == pytest.approx(90.0)
    import trimesh

    box = trimesh.creation.box()  # 12 triangles, 18 shared edges: 12 cube edges at 90, 6 diagonals at 0
    assert mean_dihedral_angle(box.vertices, box.faces) == pytest.approx(12 * 90 / 18)
    with pytest.raises(ValueError, match="no two faces"):
        mean_dihedral_angle(V, F[:1])


def test_unit_box_normalisation_is_the_deformers():
    V, F = shape_mesh("cube", subdivisions=1)
    V = V * np.array([3.0, 1.0, 0.5]) + np.array([10.0, -2.0, 4.0])
    unit = normalize_to_unit_box(V)
    np.testing.assert_allclose(unit, Mesh.from_arrays(V, F, repair=False).normalized()[0].vertices, rtol=0, atol=1e-15)
    assert np.ptp(unit, axis=0).max() == pytest.approx(1.0)
