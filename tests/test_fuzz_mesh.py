"""Fuzz of the whole input path: generated OBJ/PLY files -> Mesh.load -> PoissonSolver (J = I) -> one
Deformer step.

The oracle, for files that are valid: the loaded faces, mapped back to the generated vertices by
position, equal the fan-triangulated input polygons as a multiset of oriented triangles (each compared
up to a rotation of its corners, never a reflection), less what repair must drop (faces with a
repeated corner, the lone sliver strips) and with duplicate vertices welded; J = I gives the source
back; one optimisation step returns finite vertices. For files damaged in one known way, the load must
raise MeshError (a ValueError) whose message names the file and the problem: never another exception
type, never a mesh.

Seeded (derandomised) and bounded by the hypothesis profile registered in conftest.py: ``ci`` by
default (about a minute on 2 cores), ``--hypothesis-profile=long`` for a longer campaign.
"""
from __future__ import annotations

import collections
import struct
import warnings

import numpy as np
import pytest
import torch
import trimesh
from hypothesis import given
from hypothesis import strategies as st
from tiny_random import random_tiny_denoiser

from meshup_nb.deform import DeformConfig, Deformer
from meshup_nb.mesh import Mesh, MeshError
from meshup_nb.solver import PoissonSolver

TALLY: collections.Counter = collections.Counter()


@pytest.fixture(scope="module", autouse=True)
def tally():
    """Prints the outcome counts of this module's cases (visible with -s)."""
    yield
    print(f"\nfuzz tally: {dict(sorted(TALLY.items()))}")


@pytest.fixture(scope="module")
def denoiser():
    return random_tiny_denoiser(0)


# ---------------------------------------------------------------------- generated surfaces
def _tetra():
    V = [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]]
    return V, [[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]]


def _cube():
    V = [[x, y, z] for x in (0, 1) for y in (0, 1) for z in (0, 1)]
    quads = [[0, 1, 3, 2], [4, 6, 7, 5], [0, 4, 5, 1], [2, 3, 7, 6], [0, 2, 6, 4], [1, 5, 7, 3]]
    return V, quads


def _prism(k: int):
    """A k-gon prism: two k-gon caps and k quads."""
    angles = 2 * np.pi * np.arange(k) / k
    ring = np.stack([np.cos(angles), np.sin(angles)], axis=1)
    V = [[x, y, 0.0] for x, y in ring] + [[x, y, 1.0] for x, y in ring]
    faces = [list(range(k))[::-1], list(range(k, 2 * k))]
    faces += [[i, (i + 1) % k, k + (i + 1) % k, k + i] for i in range(k)]
    return V, faces


def _grid(n: int, m: int, rng):
    """An open n x m patch of quads with a random height field."""
    V = [[i, j, 0.3 * rng.uniform(-1, 1)] for i in range(n + 1) for j in range(m + 1)]
    idx = lambda i, j: i * (m + 1) + j  # noqa: E731
    return V, [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1), idx(i, j + 1)] for i in range(n) for j in range(m)]


def _ico():
    tm = trimesh.creation.icosphere(1)
    return tm.vertices.tolist(), tm.faces.tolist()


def _strip(size: float):
    """Six near-collinear triangles (height 1e-9 of their edges) on their own: repair must drop them."""
    V = [[5 * i * size, 0.0, 0.0] for i in range(4)] + [[5 * (i + 0.5) * size, 1e-9 * size, 0.0] for i in range(4)]
    return V, [[i, i + 1, 4 + i] for i in range(3)] + [[i + 1, 5 + i, 4 + i] for i in range(3)]


@st.composite
def surfaces(draw):
    """A dict: vertices (N,3) float32-exact float64, polygons (list of id lists), what repair must do."""
    seed = draw(st.integers(0, 2**32 - 1))
    rng = np.random.default_rng(seed)
    kinds = draw(st.lists(st.sampled_from(["tetra", "cube", "prism", "grid", "ico"]), min_size=1, max_size=3))
    scale = 10.0 ** draw(st.floats(-3, 3))
    V, polys, dropped = [], [], []
    for k, kind in enumerate(kinds):
        if kind == "prism":
            cv, cf = _prism(draw(st.integers(3, 8)))
        elif kind == "grid":
            cv, cf = _grid(draw(st.integers(1, 4)), draw(st.integers(1, 4)), rng)
        else:
            cv, cf = {"tetra": _tetra, "cube": _cube, "ico": _ico}[kind]()
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        stretch = np.diag(rng.uniform(1.0, 3.0, size=3))
        X = (np.asarray(cv, float) @ stretch @ q.T) * scale * rng.uniform(0.2, 1.0) + [12.0 * scale * k, 0.0, 0.0]
        polys += [[len(V) + i for i in f] for f in cf]
        V += X.tolist()
    if draw(st.booleans()):  # a lone sliver strip, far from the rest
        sv, sf = _strip(scale)
        base = len(V)
        V += (np.asarray(sv) + [12.0 * scale * len(kinds), 0.0, 0.0]).tolist()
        dropped += list(range(len(polys), len(polys) + len(sf)))
        polys += [[base + i for i in f] for f in sf]
    n_degenerate = draw(st.integers(0, 2))
    for _ in range(n_degenerate):  # a triangle with a repeated corner
        a, b = rng.integers(0, len(V), size=2)
        polys.append([int(a), int(a), int(b)])
    if draw(st.booleans()):  # a duplicate vertex some faces use instead of the original
        face = int(rng.integers(0, len(polys)))
        corner = int(rng.integers(0, len(polys[face])))
        V.append(list(V[polys[face][corner]]))
        polys[face] = list(polys[face])
        polys[face][corner] = len(V) - 1
    n_stray = draw(st.integers(0, 2))
    far = draw(st.booleans())
    for _ in range(n_stray):  # points no face uses, as scans have
        V.append((rng.normal(size=3) * scale * (1e6 if far else 1.0)).tolist())
    # float32-exact positions: PLY stores float32, and the oracle matches positions exactly
    V = np.asarray(V, dtype=np.float32).astype(np.float64)
    return {"V": V, "polys": polys, "dropped": set(dropped), "far_strays": far and n_stray > 0,
            "uv": draw(st.booleans()), "negative": draw(st.booleans()), "decorate": draw(st.booleans()),
            "format": draw(st.sampled_from(["obj", "ply-ascii", "ply-binary"]))}


# ---------------------------------------------------------------------- writers
def _obj_text(s) -> str:
    V, n = s["V"], len(s["V"])
    lines = ["# generated by the fuzz", "o part"] if s["decorate"] else []
    for i, (x, y, z) in enumerate(V.tolist()):
        line = f"v {x!r} {y!r} {z!r}"
        if s["decorate"] and i % 3 == 0:
            line = "  " + line + "  # a comment"
        lines.append(line)
    if s["uv"]:
        lines += [f"vt {0.5 + 0.1 * (i % 5)!r} {0.5 - 0.1 * (i % 7)!r}" for i in range(n)]
    for k, poly in enumerate(s["polys"]):
        ids = [i - n if s["negative"] and k % 2 else i + 1 for i in poly]
        corners = [f"{i}/{i}" for i in ids] if s["uv"] else [str(i) for i in ids]
        lines.append("f " + " ".join(corners))
    return "\n".join(lines) + "\n"


def _ply_header(s, n_vertices=None, n_faces=None, binary=False) -> str:
    fmt = "binary_little_endian" if binary else "ascii"
    nv = len(s["V"]) if n_vertices is None else n_vertices
    nf = len(s["polys"]) if n_faces is None else n_faces
    return (f"ply\nformat {fmt} 1.0\ncomment fuzz\nelement vertex {nv}\nproperty float x\nproperty float y\n"
            f"property float z\nelement face {nf}\nproperty list uchar int vertex_indices\nend_header\n")


def _ply_bytes(s, n_vertices=None, n_faces=None) -> bytes:
    if s["format"] == "ply-binary":
        body = s["V"].astype("<f4").tobytes()
        body += b"".join(struct.pack(f"<B{len(p)}i", len(p), *p) for p in s["polys"])
        return _ply_header(s, n_vertices, n_faces, binary=True).encode() + body
    lines = [" ".join(repr(c) for c in v) for v in s["V"].tolist()]
    lines += [" ".join(str(i) for i in [len(p), *p]) for p in s["polys"]]
    return (_ply_header(s, n_vertices, n_faces) + "\n".join(lines) + "\n").encode()


def _write(s, tmp_path_factory, data=None):
    ext = "obj" if s["format"] == "obj" else "ply"
    path = tmp_path_factory.mktemp("fuzz") / f"case.{ext}"
    if data is None:
        data = _obj_text(s).encode() if ext == "obj" else _ply_bytes(s)
    path.write_bytes(data)
    return path


# ---------------------------------------------------------------------- the oracle
def _oriented(tri) -> tuple:
    """A triangle up to rotation of its corners (orientation kept)."""
    k = int(np.argmin(tri))
    return tuple(tri[k:]) + tuple(tri[:k])


def _expected_triangles(s, canonical) -> collections.Counter:
    out = collections.Counter()
    for k, poly in enumerate(s["polys"]):
        if k in s["dropped"]:
            continue
        ids = [canonical[i] for i in poly]
        for j in range(1, len(ids) - 1):  # the fan from the first corner, as OBJ and PLY readers triangulate
            tri = (ids[0], ids[j], ids[j + 1])
            if len(set(tri)) == 3:
                out[_oriented(tri)] += 1
    return out


@given(s=surfaces())
def test_valid_files_load_exactly_solve_back_and_step(s, tmp_path_factory, denoiser):
    path = _write(s, tmp_path_factory)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        mesh = Mesh.load(path)
    messages = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert all("far outside the surface" in m for m in messages), messages
    if s["far_strays"] and s["format"] != "obj":  # trimesh's OBJ reader drops unused vertices itself
        assert messages, "far stray vertices were not reported"

    first = {}
    canonical = [first.setdefault(tuple(p), i) for i, p in enumerate(s["V"].tolist())]
    lookup = {tuple(p): canonical[i] for i, p in enumerate(s["V"].tolist())}
    assert len({tuple(p) for p in mesh.vertices.tolist()}) == mesh.n_vertices  # welded
    ids = np.array([lookup[tuple(p)] for p in mesh.vertices.tolist()])
    got = collections.Counter(_oriented(tuple(t)) for t in ids[mesh.faces].tolist())
    assert got == _expected_triangles(s, canonical)
    # the file's own numbering: every generated vertex a face uses maps to its position; the others
    # (stray points not coinciding with a used one) to no geometry vertex
    assert mesh.n_file_vertex_ids == len(s["V"])
    used = np.zeros(len(s["V"]), bool)
    used[[i for poly in s["polys"] for i in poly]] = True
    np.testing.assert_array_equal(mesh.vertices[mesh.to_geometry_ids(np.flatnonzero(used))], s["V"][used])
    used_positions = {tuple(p) for p in s["V"][used].tolist()}
    alone = [i for i in np.flatnonzero(~used) if tuple(s["V"][i].tolist()) not in used_positions]
    assert (mesh.file_vertex_map[alone] == -1).all()

    unit, _ = mesh.normalized()
    solver = PoissonSolver(unit.vertices, unit.faces)
    out = solver.solve(solver.identity_jacobians(torch.float64)).numpy()
    np.testing.assert_allclose(out, unit.vertices, atol=1e-8)

    config = DeformConfig(iterations=1, views=1, raster_res=32)
    deformer = Deformer(mesh, ["a cube"], [1.0], denoiser=denoiser, config=config)
    deformer.step()
    V = deformer.result_vertices()
    assert V.shape == mesh.vertices.shape and np.isfinite(V).all()
    repaired = [name for name, done in (("duplicate", mesh.report.merged_vertices), ("degenerate", len(
        mesh.report.degenerate_faces)), ("sliver", len(mesh.report.sliver_faces)), ("stray", len(
        mesh.report.dropped_vertices))) if done]
    TALLY[f"valid {s['format']}: exact, J = I, one step"] += 1
    TALLY[f"valid, repaired: {'+'.join(repaired) or 'nothing'}"] += 1


# ---------------------------------------------------------------------- damaged files
OBJ_DAMAGE = ["index 0", "index past the end", "short face", "decimal comma", "trailing garbage", "two coordinates",
              "nan", "tiny scale", "huge scale", "directory"]
PLY_DAMAGE = ["more vertices declared", "fewer vertices declared", "more faces declared", "fewer faces declared",
              "truncated", "vertex id past the end", "edges only", "directory"]
# what the message must say, beyond the file's name
SAYS = {"index 0": "indices start at 1", "index past the end": "index", "short face": "at least 3 vertices",
        "decimal comma": "decimal comma", "trailing garbage": "not a number", "two coordinates": "needs 3",
        "nan": "NaN/inf", "tiny scale": "the surface spans", "huge scale": "the surface spans",
        "directory": "is a directory", "more vertices declared": "header", "fewer vertices declared": "header",
        "more faces declared": "header", "fewer faces declared": "header", "truncated": "truncated",
        "edges only": "edges and no faces", "vertex id past the end": "missing vertices"}


def _damage_obj(s, how, rng) -> bytes:
    lines = _obj_text(s).splitlines()
    v_lines = [i for i, line in enumerate(lines) if line.lstrip().startswith("v ")]
    f_lines = [i for i, line in enumerate(lines) if line.startswith("f ")]
    used = sorted({v for poly in s["polys"] for v in poly})  # trimesh's OBJ reader ignores unused vertices
    i = v_lines[int(rng.choice(used))]
    j = int(rng.choice(f_lines))
    if how in ("index 0", "index past the end"):
        corners = lines[j].split()[1:]
        k = int(rng.integers(0, len(corners)))
        bad = "0" if how == "index 0" else str(len(s["V"]) + int(rng.integers(1, 100)))
        corners[k] = bad + ("/1" if s["uv"] else "")
        lines[j] = "f " + " ".join(corners)
    elif how == "short face":
        lines.insert(j, "f " + " ".join(lines[j].split()[1:1 + int(rng.integers(1, 3))]))
    elif how == "decimal comma":
        words = lines[i].split("#")[0].split()
        words[1] = words[1].replace(".", ",") if "." in words[1] else words[1] + ",5"
        lines[i] = " ".join(words)
    elif how == "trailing garbage":
        lines[i] = lines[i].split("#")[0].rstrip() + " " + str(rng.choice(["abc", "1.0.0", "x1", "--"]))
    elif how == "two coordinates":
        lines[i] = " ".join(lines[i].split("#")[0].split()[:3])
    elif how == "nan":
        words = lines[i].split("#")[0].split()
        words[int(rng.integers(1, 4))] = str(rng.choice(["nan", "inf", "-inf"]))
        lines[i] = " ".join(words)
    elif how in ("tiny scale", "huge scale"):
        factor = 1e-120 if how == "tiny scale" else 1e220
        for k in v_lines:
            words = lines[k].split("#")[0].split()
            lines[k] = "v " + " ".join(repr(float(w) * factor) for w in words[1:])
    return ("\n".join(lines) + "\n").encode()


def _damage_ply(s, how, rng) -> bytes:
    nv, nf = len(s["V"]), len(s["polys"])
    extra = int(rng.integers(1, 4))
    if how == "more vertices declared":
        return _ply_bytes(s, n_vertices=nv + extra)
    if how == "fewer vertices declared":
        return _ply_bytes(s, n_vertices=max(nv - extra, 0))
    if how == "more faces declared":
        return _ply_bytes(s, n_faces=nf + extra)
    if how == "fewer faces declared":
        return _ply_bytes(s, n_faces=max(nf - extra, 0))
    if how == "truncated":
        data = _ply_bytes(s)
        body = data.index(b"end_header\n") + len(b"end_header\n")
        if s["format"] == "ply-binary":  # any byte short of the declared size
            return data[:int(rng.integers(body, len(data)))]
        # ASCII holds no sizes: only whole lines missing are detectable (a shortened last number is not)
        ends = [k + 1 for k in range(body, len(data)) if data[k:k + 1] == b"\n"]
        return data[:int(rng.choice(ends[:-1]))] if len(ends) > 1 else data[:body]
    if how == "vertex id past the end":
        polys = [list(p) for p in s["polys"]]
        k = int(rng.integers(0, len(polys)))
        polys[k][int(rng.integers(0, len(polys[k])))] = nv + extra - 1
        return _ply_bytes({**s, "polys": polys})
    if how == "edges only":
        edges = "".join(f"{p[0]} {p[1]}\n" for p in s["polys"])
        header = (f"ply\nformat ascii 1.0\nelement vertex {nv}\nproperty float x\nproperty float y\nproperty float z\n"
                  f"element edge {nf}\nproperty int vertex1\nproperty int vertex2\nend_header\n")
        return (header + "".join(" ".join(repr(c) for c in v) + "\n" for v in s["V"].tolist()) + edges).encode()
    raise AssertionError(how)


@given(s=surfaces(), seed=st.integers(0, 2**32 - 1))
def test_damaged_files_get_a_clear_mesh_error(s, seed, tmp_path_factory):
    rng = np.random.default_rng(seed)
    kinds = OBJ_DAMAGE if s["format"] == "obj" else PLY_DAMAGE
    how = kinds[int(rng.integers(0, len(kinds)))]  # evenly over the kinds (hypothesis favours the first)
    if how == "directory":
        path = tmp_path_factory.mktemp("fuzz") / ("case.obj" if s["format"] == "obj" else "case.ply")
        path.mkdir()
    else:
        data = _damage_obj(s, how, rng) if s["format"] == "obj" else _damage_ply(s, how, rng)
        path = _write(s, tmp_path_factory, data)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the stray-vertex warning may come before the error
        with pytest.raises(MeshError) as info:
            Mesh.load(path)
    message = str(info.value)
    assert str(path) in message and SAYS[how] in message, (how, message)
    if s["format"] == "obj" and how not in ("tiny scale", "huge scale", "directory", "nan"):
        assert "line " in message, (how, message)
    TALLY[f"damaged ({how}): clear MeshError"] += 1
