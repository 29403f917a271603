"""Shape matching on vertex clusters: fast summation == sparse == direct == reference.

Real bone meshes: MyoHand STL bones from the installed myo-sim package (metres -> mm,
each in its own local frame, so several bones overlap in space), and the ICL_MRI
lower-limb OBJ bones of ``../shared/data/lowerlimb`` (mm, scanner frame ~1 m from the
origin). Both decimated so that the whole file runs in seconds.
"""

from __future__ import annotations

import os

import numpy as np
import pytest
import scipy.sparse as sp
from helpers import join_decimated, masses_of
from scipy.sparse.csgraph import dijkstra

from skelmorph.deform import (
    Clusters,
    ShapeMatcher,
    apply_plasticity,
    build_clusters,
    shape_match_reference,
    summation_plan,
)
from skelmorph.geometry.rigid import apply, kabsch
from skelmorph.model import TemplateError

HAND = [
    "radius",
    "ulna",
    "scaphoid",
    "lunate",
    "capitate",
    "hamate",
    "2mc",
    "3mc",
    "2proxph",
    "2midph",
    "2distph",
]
LOWERLIMB = ["pelvis_no_sacrum", "femur_r", "tibia_r", "patella_r", "talus_r", "calcn_r"]
METHODS = ("fast", "direct", "sparse")


def _join(meshes, keep, scale):
    """The shared decimate-and-join (``helpers.join_decimated``) plus masses."""
    V, F, L = join_decimated(meshes, keep, scale, min_vertices=60)
    return V, F, L, masses_of(V, F)


@pytest.fixture(scope="module")
def hand():
    trimesh = pytest.importorskip("trimesh")
    myo_sim = pytest.importorskip("myo_sim")
    root = os.path.join(os.path.dirname(myo_sim.__file__), "models", "meshes")
    meshes = [trimesh.load(os.path.join(root, f"{n}.stl"), force="mesh") for n in HAND]
    return _join(meshes, 0.08, 1000.0)


@pytest.fixture(scope="module")
def limb(lowerlimb):
    import trimesh

    folder = lowerlimb / "automatic_ICL_MRI_Geometries"
    meshes = [trimesh.load(folder / f"{n}.obj", force="mesh") for n in LOWERLIMB]
    return _join(meshes, 0.2, 1.0)


def _rotation(w):
    th = np.linalg.norm(w)
    k = np.array([[0, -w[2], w[1]], [w[2], 0, -w[0]], [-w[1], w[0], 0]]) / max(th, 1e-300)
    return np.eye(3) + np.sin(th) * k + (1 - np.cos(th)) * k @ k


def _rigid_per_bone(V, L, rng, angle=0.6, shift=20.0):
    g = np.empty_like(V)
    for b in np.unique(L):
        s = L == b
        g[s] = V[s] @ _rotation(rng.normal(size=3) * angle).T + rng.normal(size=3) * shift
    return g


def _nonrigid_goals(V, L, seed=0):
    rng = np.random.default_rng(seed)
    g = _rigid_per_bone(V, L, rng, angle=0.3, shift=5.0)
    c = V.mean(0)
    bend = 0.002 * ((V - c) ** 2)[:, [1, 2, 0]]  # smooth non-rigid field
    return g + bend + rng.normal(scale=0.4, size=V.shape)


# ---------------------------------------------------------------------- clusters
def test_euclidean_clusters_match_brute_force(hand):
    V, F, L, m = hand
    S = 4.0
    cl = build_clusters(V, L, S)
    assert cl.n_clusters == len(V) and np.array_equal(cl.centres, np.arange(len(V)))
    rng = np.random.default_rng(0)
    for i in rng.choice(len(V), 300, replace=False):
        d = np.linalg.norm(V - V[i], axis=1)
        expected = np.flatnonzero((d < S) & (L == L[i]))
        assert np.array_equal(cl.members(i), expected)


def test_geodesic_clusters_match_full_dijkstra(hand):
    V, F, L, m = hand
    S = 5.0
    cl = build_clusters(V, L, S, metric="geodesic", faces=F)
    e = np.concatenate([F[:, [0, 1]], F[:, [1, 2]], F[:, [2, 0]]])
    w = np.linalg.norm(V[e[:, 0]] - V[e[:, 1]], axis=1)
    G = sp.csr_matrix((w, (e[:, 0], e[:, 1])), shape=(len(V), len(V)))
    rng = np.random.default_rng(1)
    src = rng.choice(len(V), 60, replace=False)
    D = dijkstra(G, directed=False, indices=src)
    for row, i in enumerate(src):
        assert np.array_equal(cl.members(i), np.flatnonzero(D[row] < S))
    # geodesic clusters are inside the Euclidean ones of the same size
    eu = build_clusters(V, L, S)
    assert np.all(np.isin(cl.members(src[0]), eu.members(src[0])))
    assert cl.counts.sum() < eu.counts.sum()


def test_clusters_never_span_bones_even_when_bones_overlap(hand):
    V, F, L, m = hand
    # a second copy of bone 0 at the very same place, labelled as another bone
    s = L == 0
    V2 = np.concatenate([V, V[s]])
    L2 = np.concatenate([L, np.full(s.sum(), L.max() + 1)])
    for kw in ({"size": 6.0}, {"size": np.inf}, {"size": 8.0, "centre_spacing": 3.0}):
        cl = build_clusters(V2, L2, **kw).validate()
        rows = np.repeat(np.arange(cl.n_clusters), cl.counts)
        assert np.all(L2[cl.indices] == cl.bone[rows])
        assert np.all(L2[cl.centres] == cl.bone)
    # validate() refuses a hand-made cluster that spans two bones
    bad = Clusters(
        np.array([0, 2]),
        np.array([0, int(np.flatnonzero(L2 == 1)[0])]),
        np.array([0]),
        np.array([0]),
        L2,
    )
    with pytest.raises(TemplateError, match="spans two bones"):
        bad.validate()


def test_size_inf_gives_one_cluster_per_bone(hand):
    V, F, L, m = hand
    cl = build_clusters(V, L, np.inf)
    assert cl.n_clusters == len(np.unique(L))
    assert np.array_equal(np.sort(cl.indices), np.arange(len(V)))


def test_subsampled_centres_cover_every_vertex(hand):
    V, F, L, m = hand
    for metric in ("euclidean", "geodesic"):
        cl = build_clusters(V, L, 8.0, metric=metric, faces=F, centre_spacing=3.0).validate()
        assert cl.n_clusters < len(V) / 3
        assert np.all(cl.vertex_counts >= 1)
    c = build_clusters(V, L, 8.0, centre_spacing=3.0).centres
    for b in np.unique(L):
        cb = V[c[L[c] == b]]
        d = np.linalg.norm(cb[:, None] - cb[None], axis=2) + np.eye(len(cb)) * 1e9
        assert d.min() >= 3.0


# ---------------------------------------------------------------------- plan
def test_plan_is_exact_and_saves_terms(hand):
    V, F, L, m = hand
    rng = np.random.default_rng(2)
    saved = {}
    for S in (3.0, 6.0, 12.0):
        cl = build_clusters(V, L, S)
        plan = summation_plan(cl, V)
        vals = rng.normal(size=(len(V), 5))
        direct = np.asarray(cl.membership() @ vals)
        assert np.abs(plan.sum(vals) - direct).max() < 1e-10
        assert 0.0 <= plan.terms_saved < 1.0
        saved[S] = plan.terms_saved
        # structure: a parent precedes its child inside the same chunk; the lists are the
        # exact set differences; the cost is what terms_saved reports
        pos = np.empty(plan.n_sets, dtype=np.int64)
        pos[plan.order] = np.arange(plan.n_sets)
        chunk = np.searchsorted(plan.chunk_ptr, np.arange(plan.n_sets), side="right") - 1
        has = plan.parent >= 0
        par_pos = pos[plan.parent[has]]
        assert np.all(par_pos < np.flatnonzero(has))
        assert np.all(chunk[par_pos] == chunk[np.flatnonzero(has)])
        for p in rng.choice(plan.n_sets, 50, replace=False):
            i, k = plan.order[p], plan.parent[p]
            add = plan.add_idx[plan.add_ptr[p] : plan.add_ptr[p + 1]]
            rem = plan.rem_idx[plan.rem_ptr[p] : plan.rem_ptr[p + 1]]
            mi = cl.members(i)
            mk = cl.members(k) if k >= 0 else np.zeros(0, dtype=np.int64)
            assert np.array_equal(add, np.setdiff1d(mi, mk))
            assert np.array_equal(rem, np.setdiff1d(mk, mi))
        cost = np.diff(plan.add_ptr) + np.diff(plan.rem_ptr) + has
        assert plan.plan_terms == cost.sum() and plan.direct_terms == cl.counts.sum()
    print("terms saved (hand, Euclidean):", {k: round(v, 3) for k, v in saved.items()})
    assert saved[6.0] > 0.5 and saved[12.0] > 0.5
    assert saved[12.0] > saved[3.0]


# ---------------------------------------------------------------------- matching
@pytest.mark.parametrize(
    "size,metric",
    [
        (3.0, "euclidean"),
        (7.0, "euclidean"),
        (15.0, "euclidean"),
        (4.0, "geodesic"),
        (10.0, "geodesic"),
    ],
)
def test_methods_equal_reference_hand(hand, size, metric):
    V, F, L, m = hand
    cl = build_clusters(V, L, size, metric=metric, faces=F)
    g = _nonrigid_goals(V, L)
    ref = shape_match_reference(V, m, cl, g)
    for method in METHODS:
        x = ShapeMatcher(V, m, cl, method=method).match(g)
        assert np.abs(x - ref).max() < 1e-9, method


@pytest.mark.parametrize("size,metric", [(12.0, "euclidean"), (20.0, "geodesic")])
def test_methods_equal_reference_lowerlimb(limb, size, metric):
    V, F, L, m = limb
    cl = build_clusters(V, L, size, metric=metric, faces=F)
    g = _nonrigid_goals(V, L, seed=3)
    ref = shape_match_reference(V, m, cl, g)
    for method in METHODS:
        x = ShapeMatcher(V, m, cl, method=method).match(g)
        assert np.abs(x - ref).max() < 1e-9, method


def test_subsampled_centres_equal_reference(hand):
    V, F, L, m = hand
    cl = build_clusters(V, L, 9.0, centre_spacing=4.0)
    g = _nonrigid_goals(V, L, seed=4)
    ref = shape_match_reference(V, m, cl, g)
    for method in METHODS:
        sm = ShapeMatcher(V, m, cl, method=method)
        assert not sm.symmetric
        assert np.abs(sm.match(g) - ref).max() < 1e-9, method


@pytest.mark.parametrize(
    "kw",
    [
        {"size": 5.0},
        {"size": 12.0},
        {"size": 6.0, "metric": "geodesic"},
        {"size": 10.0, "centre_spacing": 4.0},
    ],
)
def test_rigid_motion_per_bone_is_reproduced(hand, limb, kw):
    for V, F, L, m in (hand, limb):
        g = _rigid_per_bone(V, L, np.random.default_rng(5))
        cl = build_clusters(V, L, faces=F, **kw)
        for method in METHODS:
            x = ShapeMatcher(V, m, cl, method=method).match(g)
            assert np.abs(x - g).max() < 1e-9, method


def test_size_inf_is_each_bones_kabsch_fit(hand, limb):
    for V, _F, L, m in (hand, limb):
        g = _nonrigid_goals(V, L, seed=6)
        cl = build_clusters(V, L, np.inf)
        for method in METHODS:
            x = ShapeMatcher(V, m, cl, method=method).match(g)
            for b in np.unique(L):
                s = L == b
                T = kabsch(V[s], g[s], m[s])
                assert np.abs(apply(T, V[s]) - x[s]).max() < 1e-9


def test_plasticity_and_set_rest(hand):
    V, F, L, m = hand
    cl = build_clusters(V, L, 6.0)
    g = _nonrigid_goals(V, L, seed=7)
    sm = ShapeMatcher(V, m, cl)
    x = sm.match(g)
    half = apply_plasticity(V, x, rate=0.5)
    assert np.allclose(half, V + 0.5 * (x - V), atol=0, rtol=0)
    assert np.array_equal(apply_plasticity(V, x), x)
    new_rest = apply_plasticity(V, x, 1.0)
    sm.set_rest(new_rest)
    # the new rest shape is now the undeformed one: goals at rest come back unchanged
    assert np.abs(sm.match(new_rest) - new_rest).max() < 1e-9
    fresh = ShapeMatcher(new_rest, m, cl)
    g2 = _nonrigid_goals(V, L, seed=8)
    assert np.abs(sm.match(g2) - fresh.match(g2)).max() < 1e-9
    assert np.abs(sm.match(g2) - shape_match_reference(new_rest, m, cl, g2)).max() < 1e-9
    with pytest.raises(TemplateError, match="rate"):
        apply_plasticity(V, x, rate=1.5)


def test_affine_blend(hand):
    V, F, L, m = hand
    cl = build_clusters(V, L, 10.0)
    g = _nonrigid_goals(V, L, seed=9)
    ref = shape_match_reference(V, m, cl, g, affine_ratio=0.5)
    for method in METHODS:
        x = ShapeMatcher(V, m, cl, method=method, affine_ratio=0.5).match(g)
        assert np.abs(x - ref).max() < 1e-8, method
    # beta = 1 reproduces a global affine map of the goals (curved, non-flat clusters)
    B = np.array([[1.1, 0.1, 0.0], [0.0, 0.9, 0.2], [0.05, 0.0, 1.2]])
    ga = V @ B.T + np.array([3.0, -2.0, 1.0])
    xa = ShapeMatcher(V, m, cl, affine_ratio=1.0).match(ga)
    assert np.abs(xa - ga).max() < 1e-6
    # while rigid matching (beta = 0) does not
    assert np.abs(ShapeMatcher(V, m, cl).match(ga) - ga).max() > 0.1


def test_timing_and_rotations_exposed(hand):
    V, F, L, m = hand
    cl = build_clusters(V, L, 6.0)
    sm = ShapeMatcher(V, m, cl)
    g = _rigid_per_bone(V, L, np.random.default_rng(10))
    sm.match(g)
    assert set(sm.last_timing) >= {"sums", "rotations", "back_sums", "total"}
    R = sm.rotations
    assert R.shape == (cl.n_clusters, 3, 3)
    assert np.abs(np.linalg.det(R) - 1).max() < 1e-12
    assert 0.0 <= sm.last_newton_share <= 1.0


def test_bad_inputs_raise_one_line_errors(hand):
    V, F, L, m = hand
    with pytest.raises(TemplateError, match="size"):
        build_clusters(V, L, 0.0)
    with pytest.raises(TemplateError, match="faces"):
        build_clusters(V, L, 5.0, metric="geodesic")
    with pytest.raises(TemplateError, match="metric"):
        build_clusters(V, L, 5.0, metric="manhattan")
    with pytest.raises(TemplateError, match="vertex_bone"):
        build_clusters(V, L[:-1], 5.0)
    with pytest.raises(TemplateError, match="centre_spacing"):
        build_clusters(V, L, 5.0, centre_spacing=6.0)
    with pytest.raises(TemplateError, match="memberships"):
        build_clusters(V, L, 50.0, max_entries=1000)
    cl = build_clusters(V, L, 5.0)
    with pytest.raises(TemplateError, match="method"):
        ShapeMatcher(V, m, cl, method="slow")
    with pytest.raises(TemplateError, match="masses"):
        ShapeMatcher(V, -m, cl)
    zero = m.copy()
    zero[cl.members(0)] = 0.0
    with pytest.raises(TemplateError, match="zero total mass"):
        ShapeMatcher(V, zero, cl)
    with pytest.raises(TemplateError, match="rebuild"):
        ShapeMatcher(V[:-1], m[:-1], cl)
    sm = ShapeMatcher(V, m, cl)
    bad = V.copy()
    bad[3, 1] = np.nan
    with pytest.raises(TemplateError, match="NaN"):
        sm.match(bad)
    with pytest.raises(TemplateError, match="shape"):
        sm.match(V[:-1])
