"""Surface distances: the heat method against exact great-circle distances, triangulation
independence, components, and the edge-path method's overestimate."""
import numpy as np
import pytest

from meshup_nb.geodesic import SurfaceDistance
from meshup_nb.mesh import icosphere


def _great_circle(V, source):
    unit = V / np.linalg.norm(V, axis=1, keepdims=True)
    return np.arccos(np.clip(unit @ unit[source], -1, 1))


@pytest.mark.parametrize("method, tolerance", [("heat", 0.03), ("exact", 0.005)])
def test_distances_on_the_sphere_match_great_circles(method, tolerance):
    m = icosphere(3)
    d = SurfaceDistance(m.vertices, m.faces, method)(0)
    assert d[0] == 0
    assert np.abs(d - _great_circle(m.vertices, 0)).mean() < tolerance


def test_heat_is_far_closer_to_the_surface_distance_than_edge_paths():
    m = icosphere(3)
    truth = SurfaceDistance(m.vertices, m.faces, "exact")(0)  # on the polyhedron itself
    heat = np.abs(SurfaceDistance(m.vertices, m.faces, "heat")(0) - truth).mean()
    edges = SurfaceDistance(m.vertices, m.faces, "edges")(0) - truth
    assert edges.min() > -1e-9  # an edge path is never shorter than the surface distance
    assert heat < 0.25 * edges.mean()


def _plane(n, flip):
    """An n x n grid on the unit square, each quad split along one diagonal or the other."""
    xs = np.linspace(0, 1, n)
    V = np.array([[x, y, 0.0] for y in xs for x in xs])
    F = []
    for j in range(n - 1):
        for i in range(n - 1):
            a, b, c, d = j * n + i, j * n + i + 1, (j + 1) * n + i, (j + 1) * n + i + 1
            F += [[a, b, d], [a, d, c]] if flip else [[a, b, c], [b, d, c]]
    return V, np.array(F)


def test_heat_distances_barely_depend_on_the_triangulation_where_edge_paths_do():
    (V, F1), (_, F2) = _plane(21, False), _plane(21, True)
    corner, far = 0, len(V) - 1  # opposite corners: the diagonal is sqrt(2)
    heat = [SurfaceDistance(V, F, "heat")(corner)[far] for F in (F1, F2)]
    edges = [SurfaceDistance(V, F, "edges")(corner)[far] for F in (F1, F2)]
    assert abs(heat[0] - heat[1]) < 0.05 and abs(np.mean(heat) - np.sqrt(2)) < 0.1
    assert abs(edges[0] - edges[1]) > 0.5  # one grid has the diagonal as edges, the other zig-zags


def test_other_components_and_unused_vertices_are_unreachable():
    a, b = icosphere(1), icosphere(1)
    V = np.vstack([a.vertices, b.vertices + [3, 0, 0], [[9, 9, 9]]])
    F = np.vstack([a.faces, b.faces + len(a.vertices)])
    n = len(a.vertices)
    for method in ("heat", "exact", "edges"):
        d = SurfaceDistance(V, F, method)(0)
        assert np.isfinite(d[:n]).all() and np.isinf(d[n:]).all(), method
    both = SurfaceDistance(V, F)([0, n])
    assert np.isfinite(both[:-1]).all() and both[n] == 0 and np.isinf(both[-1])


def test_a_lone_triangle_is_measured_exactly():
    V = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0.0]])
    np.testing.assert_allclose(SurfaceDistance(V, np.array([[0, 1, 2]]))(0), [0, 1, 1])


def test_bad_sources_and_methods_are_refused():
    m = icosphere(1)
    with pytest.raises(ValueError, match="0..41"):
        SurfaceDistance(m.vertices, m.faces)([42])
    with pytest.raises(ValueError, match="at least one source"):
        SurfaceDistance(m.vertices, m.faces)([])
    with pytest.raises(ValueError, match="'dijkstra'"):
        SurfaceDistance(m.vertices, m.faces, "dijkstra")
