"""Blend fields J(w): Bernstein identities, the weight schedule, field files and even steps (no denoiser)."""
import io
import math

import numpy as np
import pytest
import torch

from meshup_nb.blendfield import (
    BernsteinField,
    BlendFieldError,
    ConstantJacobians,
    JacobianParameterisation,
    ShapePath,
    WeightSchedule,
    check_weights,
    geometry_hash,
    load_field,
    multi_indices,
    path_weights,
    save_field,
    step_ratio,
)
from meshup_nb.mesh import icosphere
from meshup_nb.solver import PoissonSolver


def _random_field(n, degree, F=7, full=True, seed=0, dtype=torch.float64):
    field = BernsteinField(n, degree, F, full=full, dtype=dtype)
    with torch.no_grad():
        field.control.copy_(torch.randn(field.control.shape, generator=torch.Generator().manual_seed(seed), dtype=dtype))
    return field


def _simplex_points(n, count, seed=0):
    return torch.from_numpy(np.random.default_rng(seed).dirichlet(np.ones(n), count))


# ------------------------------------------------------------------------------ the field
@pytest.mark.parametrize("n, degree, full", [(2, 1, True), (2, 3, True), (3, 2, True), (3, 4, True), (1, 3, False),
                                             (2, 2, False)])
def test_the_corners_reproduce_their_control_sets_exactly(n, degree, full):
    field = _random_field(n, degree, full=full, dtype=torch.float32)
    for j in range(n):
        e = torch.zeros(n, dtype=torch.float64)
        e[j] = 1.0
        # exact by construction: the basis there is one 1 and zeros, so no rounding enters
        assert torch.equal(field.jacobians(e), field.corner(j))
    if not full:  # the source corner, all weights 0, is the last coordinate's corner
        last = (field.alphas[:, -1] == degree).nonzero()[0, 0]
        assert torch.equal(field.jacobians(torch.zeros(n)), field.control[last])


@pytest.mark.parametrize("n, degree, full", [(2, 1, True), (2, 5, True), (3, 3, True), (4, 2, True), (1, 4, False),
                                             (3, 2, False)])
def test_the_bernstein_basis_is_a_non_negative_partition_of_unity(n, degree, full):
    field = BernsteinField(n, degree, 3, full=full)
    w = _simplex_points(n + (0 if full else 1), 50)[:, :n]
    basis = field.basis(w)
    assert basis.shape == (50, math.comb(degree + field.alphas.shape[1] - 1, field.alphas.shape[1] - 1))
    assert (basis >= 0).all()
    torch.testing.assert_close(basis.sum(-1), torch.ones(50, dtype=torch.float64), rtol=0, atol=1e-12)


def test_a_field_whose_control_sets_are_equal_is_constant_in_w():
    J = torch.randn(5, 3, 3, generator=torch.Generator().manual_seed(3))
    field = BernsteinField(3, 3, 5, init=J)
    for w in _simplex_points(3, 20):
        torch.testing.assert_close(field.jacobians(w), J)


def test_a_new_field_is_the_identity_everywhere_and_solves_to_the_source():
    mesh = icosphere(1)
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    field = BernsteinField(2, 3, mesh.faces)
    for w in ([1.0, 0.0], [0.3, 0.7]):
        assert torch.equal(field.jacobians(w), torch.eye(3).expand(len(mesh.faces), 3, 3))
        torch.testing.assert_close(solver.solve(field.jacobians(w)).double(), torch.as_tensor(mesh.vertices),
                                   atol=1e-5, rtol=0)


@pytest.mark.parametrize("n", [2, 3])
def test_degree_one_is_linear_interpolation_between_the_corners(n):
    field = _random_field(n, 1)
    corners = torch.stack([field.corner(j) for j in range(n)])
    for w in _simplex_points(n, 10):
        torch.testing.assert_close(field.jacobians(w), torch.einsum("j,jfab->fab", w, corners))


def test_two_concepts_give_the_bernstein_polynomial_in_w():
    degree = 4
    field = _random_field(2, degree)
    for t in (0.0, 0.13, 0.5, 0.91):
        expected = sum(math.comb(degree, i) * t ** i * (1 - t) ** (degree - i) * field.control[
            int(((field.alphas[:, 0] == i)).nonzero()[0, 0])] for i in range(degree + 1))
        torch.testing.assert_close(field.jacobians([t, 1 - t]), expected)


def test_a_batch_of_weights_gives_each_ones_jacobians():
    field = _random_field(3, 2)
    w = _simplex_points(3, 4)
    batch = field.jacobians(w)
    assert batch.shape == (4, 7, 3, 3)
    for b in range(4):
        torch.testing.assert_close(batch[b], field.jacobians(w[b]))


def test_gradients_reach_exactly_the_control_sets_with_nonzero_basis_weight():
    field = _random_field(3, 2, dtype=torch.float32)
    w = torch.tensor([0.6, 0.4, 0.0], dtype=torch.float64)
    R = torch.randn(7, 3, 3, generator=torch.Generator().manual_seed(1))
    (field.jacobians(w) * R).sum().backward()
    basis = field.basis(w)
    reached = field.control.grad.flatten(1).abs().amax(-1) > 0
    assert torch.equal(reached, basis > 0)
    assert torch.equal(reached, field.alphas[:, 2] == 0)  # no share for the third concept, no gradient
    torch.testing.assert_close(field.control.grad, basis.float()[:, None, None, None] * R)


def test_gradients_of_a_solved_mesh_reach_the_field_through_the_poisson_solve():
    mesh = icosphere(1)
    solver = PoissonSolver(mesh.vertices, mesh.faces)
    field = BernsteinField(2, 2, mesh.faces)
    optimiser = torch.optim.Adam(field.parameters(), lr=0.05)
    w = torch.tensor([1.0, 0.0])
    V = solver.solve(field.jacobians(w))
    (V[:, 1] ** 2).sum().backward()
    corner = field.corner_index(0)
    touched = field.control.grad.flatten(1).abs().amax(-1) > 0
    assert touched.tolist() == [k == corner for k in range(field.n_controls)]
    before = field.control.detach().clone()
    optimiser.step()
    moved = (field.control.detach() != before).flatten(1).any(-1)
    assert moved.tolist() == touched.tolist()  # Adam moves the corner's control set only


def test_both_parameterisations_follow_the_protocol_and_the_constant_one_ignores_w():
    J = torch.nn.Parameter(torch.eye(3).repeat(4, 1, 1))
    constant = ConstantJacobians(J)
    assert constant.jacobians([0.2, 0.8]) is J and constant.jacobians() is J
    assert list(constant.parameters()) == [J]
    assert isinstance(constant, JacobianParameterisation)
    assert isinstance(BernsteinField(2, 2, 4), JacobianParameterisation)
    copy = ConstantJacobians(torch.zeros(4, 3, 3))
    copy.load_state_dict(constant.state_dict())
    assert torch.equal(copy.J, J)


def test_a_field_state_dict_round_trips_into_a_fresh_field():
    field = _random_field(3, 3)
    fresh = BernsteinField(3, 3, 7, dtype=torch.float64)
    fresh.load_state_dict(field.state_dict())
    assert list(field.state_dict()) == ["control"]
    assert torch.equal(fresh.jacobians([0.2, 0.3, 0.5]), field.jacobians([0.2, 0.3, 0.5]))


def test_multi_indices_are_every_composition_once():
    alphas = multi_indices(3, 4)
    assert len(alphas) == math.comb(6, 2)
    assert (alphas.sum(-1) == 4).all() and (alphas >= 0).all()
    assert len({tuple(a) for a in alphas.tolist()}) == len(alphas)
    assert alphas[0].tolist() == [4, 0, 0]


@pytest.mark.parametrize("w, match", [
    ([0.5, 0.6, 0.0], r"sum to 1\.1, not 1 .*rescale them to sum to 1"),
    ([0.5, 0.5], r"\[0\.5, 0\.5\] have shape \(2,\); give 3 weights"),
    ([float("nan"), 0.5, 0.5], r"\[nan, 0\.5, 0\.5\] are not all finite"),
    ([-0.1, 0.6, 0.5], r"hold -0\.1 < 0; every weight must be >= 0"),
    ([[0.5, 0.5, 0.0], [0.2, 0.2, 0.2]], r"\[0\.2, 0\.2, 0\.2\] sum to 0\.6"),
    ("abc", r"must be numbers"),
])
def test_weights_off_the_simplex_are_refused_in_one_line(w, match):
    field = BernsteinField(3, 2, 4)
    with pytest.raises(BlendFieldError, match=match) as info:
        field.jacobians(w)
    assert "\n" not in str(info.value)


def test_the_simplex_allows_its_tolerance_and_the_bsd_domain_allows_sums_below_one():
    field = BernsteinField(2, 2, 4)
    field.jacobians([0.5 + 5e-7, 0.5])
    field.jacobians([1.0 + 5e-7, -5e-7])
    with pytest.raises(BlendFieldError, match="sum to 1.000002"):
        field.jacobians([0.5 + 2e-6, 0.5])
    assert check_weights([0.3, 0.2], 2, full=False).tolist() == [0.3, 0.2]
    with pytest.raises(BlendFieldError, match=r"sum to 1\.2 > 1"):
        check_weights([0.6, 0.6], 2, full=False)


@pytest.mark.parametrize("make, match", [
    (lambda: BernsteinField(2, 0, 4), "degree must be an integer >= 1, got 0"),
    (lambda: BernsteinField(1, 2, 4), "use full=False to blend one concept with the source"),
    (lambda: BernsteinField(0, 2, 4, full=False), "n_concepts must be a positive integer, got 0"),
    (lambda: BernsteinField(2, 2, 4, init=torch.eye(3).repeat(5, 1, 1)), r"init must be a \(4,3,3\) tensor, got \(5, 3, 3\)"),
    (lambda: BernsteinField(2, 2, np.zeros((4, 2))), "n_faces must be the face count or the"),
    (lambda: ConstantJacobians(torch.zeros(4, 3)), r"J must be a float \(F,3,3\) tensor, got \(4, 3\)"),
    (lambda: WeightSchedule(2, corner_share=1.5), r"corner_share must be a number in \[0, 1\], got 1.5"),
    (lambda: WeightSchedule(2, strata=0), "strata must be a positive integer"),
])
def test_bad_settings_are_refused_in_one_line(make, match):
    with pytest.raises(BlendFieldError, match=match):
        make()


# ------------------------------------------------------------------------------ schedule
def test_the_schedule_is_deterministic_and_resumes_bit_identically():
    a = WeightSchedule(3, seed=5, corner_share=0.3)
    b = WeightSchedule(3, seed=5, corner_share=0.3)
    assert torch.equal(a.take(60), b.take(60))
    assert not torch.equal(WeightSchedule(3, seed=6).take(20), WeightSchedule(3, seed=5).take(20))
    for k in (0, 1, 7, a.cells + 3):  # fresh, mid-round and past a round boundary
        run = WeightSchedule(3, seed=9)
        run.take(k)
        buffer = io.BytesIO()
        torch.save(run.state_dict(), buffer)  # as a checkpoint holds it
        later = run.take(40)
        resumed = WeightSchedule(3, seed=123)
        resumed.load_state_dict(torch.load(io.BytesIO(buffer.getvalue())))
        assert torch.equal(resumed.take(40), later)
        assert resumed.steps == run.steps == k + 40


def test_a_schedule_state_is_refused_by_a_schedule_with_other_settings():
    state = WeightSchedule(3, seed=1).state_dict()
    with pytest.raises(BlendFieldError, match="belongs to a schedule with .*'corner_share': 0.25.*not .*'corner_share': 0.5"):
        WeightSchedule(3, corner_share=0.5).load_state_dict(state)


@pytest.mark.parametrize("n, share", [(2, 0.25), (3, 0.1), (3, 1 / 3), (2, 0.0), (2, 1.0)])
def test_corners_come_at_the_asked_rate_and_in_turn(n, share):
    schedule = WeightSchedule(n, corner_share=share, seed=2)
    w = schedule.take(300)
    corner = (w == 1.0).any(-1)
    assert int(corner.sum()) == math.ceil(300 * share)
    assert corner.tolist() == [schedule.is_corner(k) for k in range(300)]
    if share:
        assert bool(corner[0])  # the first step already trains a corner
        counts = torch.bincount(w[corner].argmax(-1), minlength=n)
        assert int(counts.max() - counts.min()) <= 1  # each concept's corner in turn, once per round
    assert torch.equal(w[corner].sum(-1), torch.ones(int(corner.sum()), dtype=torch.float64))
    interior = w[~corner]
    assert ((interior > 0) & (interior < 1)).all()  # stratified draws away from the corners
    check_weights(w, n)


@pytest.mark.parametrize("n, full", [(2, True), (1, False)])
def test_each_round_puts_one_draw_in_every_interval_of_a_segment(n, full):
    schedule = WeightSchedule(n, corner_share=0.0, strata=8, full=full, seed=4)
    for _ in range(3):
        w0 = schedule.take(8)[:, 0]
        assert sorted(torch.floor(w0 * 8).long().tolist()) == list(range(8))


def _triangle_cell(w, density):
    a, b = density * w[0], density * w[1]
    i, j = math.floor(a), math.floor(b)
    return i, j, (a - i) + (b - j) > 1


def test_the_draws_cover_every_cell_of_a_triangle_grid_within_two_rounds():
    density = 4  # 16 triangles of equal area; independent uniform draws miss one in 2 rounds about 1 time in 6
    cells = {(i, j, False) for i in range(density) for j in range(density - i)} | \
            {(i, j, True) for i in range(density) for j in range(density - 1 - i)}
    assert len(cells) == density ** 2
    for seed in range(5):
        schedule = WeightSchedule(3, corner_share=0.0, seed=seed)
        assert {_triangle_cell(w.tolist(), density) for w in schedule.take(2 * schedule.cells)} == cells


def test_each_round_visits_every_stratum_once_on_the_simplex():
    schedule = WeightSchedule(3, corner_share=0.0, strata=5, seed=3)
    w = schedule.take(schedule.cells)
    # the stick-breaking map inverted: u0 = (1 - w0)^2, u1 = 1 - w1 / (1 - w0)
    u = torch.stack([(1 - w[:, 0]) ** 2, 1 - w[:, 1] / (1 - w[:, 0])], -1)
    strata = torch.floor(u * 5).long()
    assert sorted(map(tuple, strata.tolist())) == [(i, j) for i in range(5) for j in range(5)]


def test_a_fixed_schedule_gives_its_weights_every_step_under_bsds_rule():
    fixed = WeightSchedule.fixed([0.6, 0.3])
    assert torch.equal(fixed.take(3), torch.tensor([[0.6, 0.3]] * 3, dtype=torch.float64))
    assert fixed.next().tolist() == [0.6, 0.3] and fixed.steps == 4
    other = WeightSchedule.fixed([0.6, 0.3])
    other.load_state_dict(fixed.state_dict())
    assert other.steps == 4
    with pytest.raises(BlendFieldError, match=r"fixed weights \[0.6, 0.3\], not \[0.5, 0.5\]"):
        WeightSchedule.fixed([0.5, 0.5]).load_state_dict(fixed.state_dict())
    with pytest.raises(BlendFieldError, match=r"sum to 1.2 > 1"):
        WeightSchedule.fixed([0.6, 0.6])


# ------------------------------------------------------------------------------ files
def _meta(mesh, **over):
    return {**dict(concepts=["a cube", "a cone"], geometry_hash=geometry_hash(mesh.vertices, mesh.faces), model="tiny",
                   model_fingerprint="abc123"), **over}


def test_a_saved_field_loads_back_identical(tmp_path):
    mesh = icosphere(1)
    field = _random_field(2, 3, F=len(mesh.faces), dtype=torch.float32)
    path = save_field(tmp_path / "field.safetensors", field, _meta(mesh, steps=300))
    loaded, meta = load_field(path, n_concepts=2, n_faces=len(mesh.faces),
                              geometry_hash=geometry_hash(mesh.vertices, mesh.faces), model_fingerprint="abc123")
    assert torch.equal(loaded.control, field.control) and loaded.control.dtype == torch.float32
    assert (loaded.degree, loaded.full, loaded.n_concepts) == (3, True, 2)
    assert meta["concepts"] == ["a cube", "a cone"] and meta["steps"] == 300 and meta["degree"] == 3
    assert torch.equal(loaded.jacobians([0.3, 0.7]), field.jacobians([0.3, 0.7]))
    self_blend = _random_field(1, 2, F=len(mesh.faces), full=False)
    save_field(tmp_path / "one.safetensors", self_blend, _meta(mesh, concepts=["a cube"]))
    assert load_field(tmp_path / "one.safetensors")[0].full is False


@pytest.mark.parametrize("check, match", [
    (dict(n_concepts=3), r"is a field over 2 concepts \(a cube, a cone\), but 3 are given"),
    (dict(n_faces=320), r"trained on another mesh \(80 faces, geometry [0-9a-f]{12}\) than this one \(320 faces"),
    (dict(geometry_hash="f" * 64), r"another mesh .* than this one \(\? faces, geometry ffffffffffff\)"),
    (dict(model="tiny2", model_fingerprint="def456"),
     r"trained with model 'tiny' \(fingerprint abc123\), but this one is 'tiny2' \(fingerprint def456\)"),
])
def test_a_field_file_from_another_mesh_model_or_concept_set_is_refused(tmp_path, check, match):
    mesh = icosphere(1)
    path = save_field(tmp_path / "field.safetensors", BernsteinField(2, 2, len(mesh.faces)), _meta(mesh))
    before = path.read_bytes()
    with pytest.raises(BlendFieldError, match=match) as info:
        load_field(path, **check)
    assert "\n" not in str(info.value)
    assert path.read_bytes() == before


def test_saving_needs_the_identity_to_check_later(tmp_path):
    mesh = icosphere(1)
    field = BernsteinField(2, 2, len(mesh.faces))
    with pytest.raises(BlendFieldError, match=r"meta lacks \['model_fingerprint'\]"):
        save_field(tmp_path / "f.safetensors", field, {k: v for k, v in _meta(mesh).items() if k != "model_fingerprint"})
    with pytest.raises(BlendFieldError, match=r"names 1 concepts \['a cube'\] for a field over 2"):
        save_field(tmp_path / "f.safetensors", field, _meta(mesh, concepts=["a cube"]))
    assert not (tmp_path / "f.safetensors").exists()


def test_a_damaged_or_foreign_file_is_refused(tmp_path):
    mesh = icosphere(1)
    path = save_field(tmp_path / "field.safetensors", BernsteinField(2, 2, len(mesh.faces)), _meta(mesh))
    path.write_bytes(path.read_bytes()[:100])
    with pytest.raises(ValueError, match="not a readable safetensors file"):
        load_field(path)
    from safetensors.torch import save_file
    save_file({"control": torch.zeros(1)}, str(tmp_path / "other.safetensors"), metadata={"format": "something"})
    with pytest.raises(ValueError, match="is not a meshup_nb blend field file"):
        load_field(tmp_path / "other.safetensors")


def test_the_geometry_hash_tells_meshes_apart():
    mesh = icosphere(1)
    moved = mesh.vertices.copy()
    moved[0, 0] += 1e-6
    assert geometry_hash(mesh.vertices, mesh.faces) == geometry_hash(torch.as_tensor(mesh.vertices), mesh.faces)
    assert geometry_hash(moved, mesh.faces) != geometry_hash(mesh.vertices, mesh.faces)
    assert geometry_hash(mesh.vertices, mesh.faces[:, [1, 2, 0]]) != geometry_hash(mesh.vertices, mesh.faces)


# ------------------------------------------------------------------------------ even steps
SPHERE = np.asarray(icosphere(2).vertices, dtype=np.float64)


def _snapping_shape(w):
    """A sphere whose radius switches from 1 to 2 around w_0 = 0.3: between two spheres of radii r
    and r' every point's nearest neighbour is radial, so the root Chamfer is sqrt(2) |r - r'|."""
    return SPHERE * (1.0 + 1.0 / (1.0 + math.exp(-(float(w[0]) - 0.3) / 0.03)))


def test_even_steps_give_equal_shape_change_where_the_raw_weights_snap():
    path = ShapePath(_snapping_shape, [[0.0, 1.0], [1.0, 0.0]])
    ratios = path.step_ratios(10)
    assert ratios["even"] <= 1.25
    assert ratios["raw"] > 20 * ratios["even"]
    even = path.even_weights(10)
    assert np.all(np.diff(even[:, 0]) > 0)  # the mapping back is monotone
    assert even[0].tolist() == [0.0, 1.0] and even[-1].tolist() == [1.0, 0.0]
    assert np.sum(np.abs(even[:, 0] - 0.3) < 0.1) >= 7  # the raw weights bunch up where the shape snaps
    torch.testing.assert_close(torch.tensor(path.length), torch.tensor(math.sqrt(2) * (_radius(1.0) - _radius(0.0))),
                               rtol=1e-3, atol=0)


def _radius(w0):
    return float(np.linalg.norm(_snapping_shape([w0])[0]))


def test_a_shape_that_changes_evenly_in_w_keeps_its_raw_steps():
    path = ShapePath(lambda w: SPHERE * (1.0 + float(w[0])), [[1.0, 0.0], [0.0, 1.0]], samples=9)
    np.testing.assert_allclose(path.even_weights(8), path.raw_weights(8), atol=1e-9)
    assert len(path.t) == 9  # no interval needed refining
    assert step_ratio(path.shape, path.raw_weights(8)) == pytest.approx(1.0, abs=1e-6)


def test_a_path_through_several_waypoints_passes_through_each():
    waypoints = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]]
    w = path_weights(waypoints, [0.0, 0.25, 0.5, 1.0])
    np.testing.assert_array_equal(w[[0, 2, 3]], np.array(waypoints))
    np.testing.assert_allclose(w[1], [0.5, 0.5, 0.0])
    np.testing.assert_array_equal(path_weights(waypoints + waypoints[-1:], [1.0]), [waypoints[-1]])  # a repeated end
    path = ShapePath(lambda w: SPHERE * (1.0 + float(w[2])), waypoints, samples=5)
    assert path.even_weights(4)[0].tolist() == waypoints[0] and path.even_weights(4)[-1].tolist() == waypoints[2]
    assert path.even_t(4)[2] == pytest.approx(0.75)  # the first leg changes nothing, the second everything


def test_a_shape_that_never_changes_has_zero_length_and_raw_steps():
    path = ShapePath(lambda w: SPHERE, [[1.0, 0.0], [0.0, 1.0]], samples=5)
    assert path.length == 0.0
    np.testing.assert_array_equal(path.even_t(4), np.linspace(0, 1, 5))
    assert step_ratio(path.shape, path.raw_weights(4)) == 1.0


def test_bad_paths_are_refused_in_one_line():
    with pytest.raises(BlendFieldError, match="are all one weight vector"):
        ShapePath(_snapping_shape, [[0.5, 0.5], [0.5, 0.5]])
    with pytest.raises(BlendFieldError, match=r"sum to 1.5, not 1"):
        path_weights([[1.0, 0.5], [0.0, 1.0]], [0.5])
    with pytest.raises(BlendFieldError, match=r"must return \(N,3\) vertices, got shape \(5,\)"):
        ShapePath(lambda w: np.zeros(5), [[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(BlendFieldError, match="need a positive number of steps, got 0"):
        ShapePath(lambda w: SPHERE, [[1.0, 0.0], [0.0, 1.0]], samples=3).even_t(0)


@pytest.mark.parametrize("keep", [None, "identity", "fixed"])
def test_the_mesh_at_w_is_the_basis_sum_of_the_control_sets_meshes_which_equals_the_solve_of_J_w(keep):
    from meshup_nb.blendfield import BlendField
    from meshup_nb.mesh import icosphere

    mesh = icosphere(2)
    field = BernsteinField(3, 3, mesh.n_faces)
    with torch.no_grad():
        field.control.add_(0.1 * torch.randn(field.control.shape, generator=torch.Generator().manual_seed(5)))
    mask = None if keep is None else torch.arange(mesh.n_faces) % 3 != 0
    bf = BlendField(field, mesh, names=["a", "b", "c"], keep=mask, outside=keep or "identity")
    rng = np.random.default_rng(0)
    W = np.vstack([np.eye(3), rng.dirichlet(np.ones(3), size=5)])
    scale = np.abs(bf.control_meshes()).max()
    for w in W:  # the solve is affine in J and the basis sums to 1: the two agree to float32 rounding
        np.testing.assert_allclose(bf.vertices(w, source_units=False), bf.solved_vertices(w), rtol=0, atol=2e-6 * scale)
    np.testing.assert_allclose(bf.vertices(W), np.stack([bf.vertices(w) for w in W]), rtol=1e-12, atol=1e-12)
    before = bf.vertices(W[3])
    with torch.no_grad():
        field.control.mul_(1.1)  # the control sets changed in place: their meshes are solved again
    assert not np.allclose(bf.vertices(W[3]), before)
    np.testing.assert_allclose(bf.vertices(W[3], source_units=False), bf.solved_vertices(W[3]), atol=2e-6 * scale * 1.1)
