"""Image features (histogram moments, intensity profiles) and the search along normals."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh
from scipy import ndimage

from skelmorph.correspond.image import (
    N_FEATURES,
    HistogramMomentFeatures,
    HounsfieldEdgeFeatures,
    ImageCorrespondences,
    ImageFeatures,
    IntensityProfileFeatures,
    TwoWayEdgeCorrespondences,
    histogram_moments_reference,
    normalised_cross_correlation,
    sample_lines,
    search_offsets,
    trilinear,
)
from skelmorph.formats.images import ImageError, Volume, load_image
from skelmorph.simulate.phantom import ct_phantom


@pytest.fixture(scope="module")
def patella(lowerlimb: Path):
    mesh = trimesh.load(lowerlimb / "automatic_ICL_MRI_Geometries" / "patella_r.obj")
    return np.asarray(mesh.vertices, float), np.asarray(mesh.faces, np.int64)


@pytest.fixture(scope="module")
def phantoms(patella):
    """A reference CT phantom and a target phantom of the same bone, moved rigidly on the
    grid (a different sub-voxel placement) and with independent noise."""
    v, f = patella
    shift = np.array([0.37, -0.61, 0.23])
    reference, _ = ct_phantom([(v, f)], spacing=1.0, seed=0)
    target, _ = ct_phantom([(v + shift, f)], spacing=1.0, seed=1)
    normals = trimesh.Trimesh(v, f, process=False).vertex_normals
    return reference, target, v, v + shift, normals


def _noisy_volume(shape=(18, 15, 12), spacing=(0.7, 0.9, 1.3), seed=0) -> Volume:
    rng = np.random.default_rng(seed)
    data = ndimage.gaussian_filter(rng.normal(0, 300, shape), 1.0) + rng.normal(0, 30, shape)
    A = np.eye(4)
    A[:3, :3] = np.diag(spacing)[:, [1, 0, 2]] * [1, -1, 1]  # a permuted, flipped frame
    A[:3, 3] = [5.0, -3.0, 12.0]
    return Volume(np.rint(data).astype(np.int16), A)


# --------------------------------------------------------------------------------------
# Fast kernels against slow references
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma0", [1.0, 1.6])
def test_moments_fft_match_explicit_histograms(sigma0: float):
    vol = _noisy_volume()
    feats = HistogramMomentFeatures(vol, sigma0)
    rng = np.random.default_rng(1)
    idx = np.concatenate([rng.integers(0, vol.shape, (25, 3)),
                          [[0, 0, 0], [17, 14, 11], [0, 14, 5]]])  # borders: edge values
    pts = vol.index_to_world(idx.astype(float))
    fast = feats.raw_at(pts)
    slow = np.array([histogram_moments_reference(vol, p, sigma0) for p in pts])
    scale = np.abs(slow).max(0) + 1.0
    assert np.all(np.abs(fast - slow) <= 1e-5 * scale)
    assert np.abs(slow[:, 1]).max() < 1e-9 * scale[0]  # order 1 about its own mean: 0


def test_moments_on_real_ct(real_ct_path: Path):
    vol = load_image(real_ct_path)
    feats = HistogramMomentFeatures(vol, 3.0)  # 3 mm voxels: radii 3, 7.5, 13.5 mm
    rng = np.random.default_rng(2)
    pts = vol.index_to_world(rng.integers(5, np.array(vol.shape) - 5, (6, 3)).astype(float))
    slow = np.array([histogram_moments_reference(vol, p, 3.0) for p in pts])
    assert np.all(np.abs(feats.raw_at(pts) - slow) <= 1e-5 * (np.abs(slow).max(0) + 1.0))
    inside = vol.index_to_world(rng.uniform(0, np.array(vol.shape) - 1, (500, 3)))
    values = feats.at(inside)
    assert values.shape == (500, N_FEATURES)
    assert np.all((values >= 0) & (values <= 1))
    assert values[:, 0].std() > 0.1  # intensity varies across the abdomen


def test_gaussian_approximation_is_close_to_balls(phantoms):
    reference = phantoms[0]
    exact = HistogramMomentFeatures(reference, 1.0)
    approx = HistogramMomentFeatures(reference, 1.0, method="gaussian", ranges=exact.ranges)
    pts = phantoms[2]
    assert np.abs(exact.at(pts) - approx.at(pts)).mean() < 0.05


def test_trilinear_matches_map_coordinates():
    vol = _noisy_volume()
    stack = np.ascontiguousarray(np.stack([vol.data, 2 * vol.data + 1], -1).astype(np.float32))
    rng = np.random.default_rng(3)
    idx = rng.uniform(0, np.array(vol.shape) - 1, (400, 3))
    idx[:5] = np.array(vol.shape) - 1  # the far corner is inside
    ours = trilinear(stack, idx)
    for c in range(2):
        ref = ndimage.map_coordinates(stack[..., c].astype(float), idx.T, order=1)
        assert np.allclose(ours[:, c], ref, rtol=1e-6, atol=1e-3)
    outside = trilinear(stack, np.array([[-0.1, 1, 1], [1, 1, 11.5], [np.nan, 1, 1]]))
    assert np.all(np.isnan(outside))
    # along lines in world mm, through the volume's (permuted, flipped) affine
    lo, hi = vol.bounds()
    pos = rng.uniform(lo + 2.0, hi - 2.0, (30, 3))
    dirs = rng.normal(size=(30, 3))
    t = np.linspace(-1.5, 1.5, 7)
    lines = sample_lines(stack, np.linalg.inv(vol.affine), pos, dirs, t)
    pts = pos[:, None, :] + t[None, :, None] * dirs[:, None, :]
    expected = vol.sample(pts, fill=np.nan)
    assert np.isfinite(expected).mean() > 0.5
    assert np.allclose(lines[..., 0], expected, rtol=1e-6, atol=1e-3, equal_nan=True)


# --------------------------------------------------------------------------------------
# Features and search
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("kind", ["moments", "profiles"])
def test_fused_similarity_kernels_match_numpy(phantoms, kind: str):
    reference, target, surface, _, normals = phantoms
    rng = np.random.default_rng(6)
    pick = rng.choice(len(surface), 300, replace=False)
    pos = surface[pick] + rng.normal(0, 2.0, (300, 3))
    pos[:5] = reference.bounds()[1] + 3.0  # candidates outside the volume: NaN
    dirs = normals[pick]
    if kind == "moments":
        feats = HistogramMomentFeatures(target, 1.0)
    else:
        feats = IntensityProfileFeatures(target, 9, 8.0, sigma_mm=0.5)
    ref = feats.reference(surface[pick], dirs)
    ref[5:8] = ref[5:8].mean()  # flat reference rows
    t = search_offsets(6.0, 20)
    fast = feats._similarities(pos, dirs, t, ref)
    slow = feats.similarities_reference(pos, dirs, t, ref)
    assert np.isnan(fast[:5]).all() and np.isfinite(fast[8:]).mean() > 0.95
    assert np.allclose(fast, slow, rtol=1e-9, atol=1e-9, equal_nan=True)


def test_features_normalised_and_nan_outside(phantoms):
    reference = phantoms[0]
    feats = HistogramMomentFeatures(reference, 1.0)
    assert isinstance(feats, ImageFeatures)
    lo, hi = reference.bounds()
    rng = np.random.default_rng(4)
    values = feats.at(rng.uniform(lo, hi, (2000, 3)))
    assert np.all((values >= 0) & (values <= 1))
    assert np.all(values[:, 1] == 0)  # order 1 at the smallest radius: constant 0
    assert np.all(values.std(0)[[0, 2, 3, 4, 5, 6, 7, 8]] > 0.05)
    assert np.all(np.isnan(feats.at(np.array([hi + 5.0]))))


def _displaced(surface: np.ndarray, normals: np.ndarray, mm: float, seed: int = 5):
    sign = np.where(np.random.default_rng(seed).random(len(surface)) < 0.5, -1.0, 1.0)
    return surface + mm * sign[:, None] * normals


@pytest.mark.parametrize("kind", ["moments", "profiles"])
def test_search_recovers_the_surface(phantoms, kind: str):
    reference, target, surface_ref, surface_target, normals = phantoms
    if kind == "moments":
        ref_feats = HistogramMomentFeatures(reference, 1.0)
        tgt_feats = HistogramMomentFeatures(target, 1.0, ranges=ref_feats.ranges)
    else:
        ref_feats = IntensityProfileFeatures(reference, 11, 10.0)
        tgt_feats = IntensityProfileFeatures(target, 11, 10.0)
    a = ref_feats.reference(surface_ref, normals)
    start = _displaced(surface_target, normals, 3.0)
    before = np.round(np.linalg.norm(start - surface_target, axis=1).mean(), 9)
    for range_mm in (5.0, 8.0):
        m = tgt_feats.search(start, normals, a, range_mm=range_mm, n_samples=20, threshold=0.2)
        assert m.displacement.shape == start.shape and m.valid.dtype == bool
        assert m.valid.mean() > 0.9
        residual = np.linalg.norm(start + m.displacement - surface_target, axis=1)[m.valid]
        # candidates are 2 r / 19 apart: the best one is within half a step (<= 0.42 mm)
        assert np.median(residual) < 0.45 and residual.mean() < 0.5 and before == 3.0
        assert np.all(m.similarity[m.valid] > 0.2)
        assert np.all(m.displacement[~m.valid] == 0)


def test_registration_adapter(phantoms, patella):
    reference, target, surface_ref, surface_target, normals = phantoms
    ref_feats = HistogramMomentFeatures(reference, 1.0)
    tgt_feats = HistogramMomentFeatures(target, 1.0, ranges=ref_feats.ranges)
    corr = ImageCorrespondences(tgt_feats, ref_feats.reference(surface_ref), patella[1])
    assert corr.range_at(0.0) == 20.0 and corr.range_at(1.0) == 5.0
    assert corr.range_at(0.5) == pytest.approx(12.5)
    # a rigidly offset template: every vertex moves 2 mm along x; late (5 mm) search
    start = surface_target + [2.0, 0.0, 0.0]
    m = corr(start, progress=1.0)
    assert m.valid.mean() > 0.9 and np.isfinite(m.residual)
    # along-normal search recovers the normal part of the offset: the distance to the
    # true surface (not to the corresponding vertex) shrinks
    truth = trimesh.Trimesh(surface_target, patella[1], process=False)
    before = trimesh.proximity.closest_point(truth, start)[1]
    after = trimesh.proximity.closest_point(truth, start + m.displacement)[1]
    assert after[m.valid].mean() < 0.4 * before.mean()


def test_search_rules():
    vol = Volume(np.full((12, 12, 12), 100.0, np.float32), np.eye(4))
    feats = HistogramMomentFeatures(vol, 1.0)
    pts = np.array([[5.0, 5, 5], [6, 6, 6], [5, 6, 5]])
    normals = np.array([[1.0, 0, 0], [0, 0, 2.0], [0, 0, 0]])
    ref = feats.reference(pts, normals)
    m = feats.search(pts, normals, ref, range_mm=3.0)
    # a flat image: every candidate ties, the smallest offset (0) wins; zero normal: invalid
    assert np.array_equal(m.valid, [True, True, False])
    assert np.all(m.displacement == 0)
    none = feats.search(pts, normals, ref, range_mm=3.0, threshold=1.0)
    assert not none.valid.any()
    with pytest.raises(ImageError, match="same N"):
        feats.search(pts, normals[:2], ref, range_mm=3.0)
    with pytest.raises(ImageError, match=r"\(N, 9\)"):
        feats.search(pts, normals, ref[:, :4], range_mm=3.0)
    t = search_offsets(5.0, 20)
    assert len(t) == 21 and 0.0 in t and t[0] == -5.0 and t[-1] == 5.0
    assert len(search_offsets(5.0, 21)) == 21


def test_profiles_and_ncc():
    a = np.array([[1.0, 2.0, 3.0, 4.0]])
    assert normalised_cross_correlation(a, 3 * a + 7)[0] == pytest.approx(1.0)
    assert normalised_cross_correlation(a, -a)[0] == pytest.approx(-1.0)
    assert normalised_cross_correlation(a, np.ones((1, 4)))[0] == 0.0
    ijk = np.stack(np.meshgrid(*[np.arange(10)] * 3, indexing="ij"), -1)
    vol = Volume((10.0 * ijk[..., 0]).astype(np.float32), np.eye(4))
    prof = IntensityProfileFeatures(vol, 5, 4.0)
    p = prof.reference(np.array([[4.0, 4, 4]]), np.array([[2.0, 0, 0]]))
    assert np.allclose(p, [[20.0, 30.0, 40.0, 50.0, 60.0]])  # inside -> outside


@pytest.fixture(scope="module")
def real_ct_path(shared_data: Path) -> Path:
    return shared_data / "ct" / "example_ct.nii.gz"


# --------------------------------------------------------------------------------------
# Issue 15: directional features, band ranges, sub-sample refinement
# --------------------------------------------------------------------------------------


def test_directional_kernel_matches_numpy(phantoms):
    """The fused kernel with the inside / outside features against :meth:`at` per
    candidate, on a CT phantom of a real patella."""
    reference, target, surface, _, normals = phantoms
    rng = np.random.default_rng(7)
    pick = rng.choice(len(surface), 200, replace=False)
    pos = surface[pick] + rng.normal(0, 1.5, (200, 3))
    pos[:4] = reference.bounds()[1] + 3.0
    dirs = normals[pick]
    feats = HistogramMomentFeatures(target, 1.0, directional=True)
    assert feats.n_features == N_FEATURES + 2
    feats.learn_ranges(surface, normals, 6.0)
    ref = feats.reference(surface[pick], dirs)
    t = search_offsets(5.0, 15)
    fast = feats._similarities(pos, dirs, t, ref)
    slow = feats.similarities_reference(pos, dirs, t, ref)
    assert np.isnan(fast[:4]).all() and np.isfinite(fast[4:]).mean() > 0.95
    assert np.allclose(fast, slow, rtol=1e-9, atol=1e-9, equal_nan=True)
    # the two directional features are the smallest ball's mean at p -+ 2 sigma0 n
    raw = feats.raw_at(surface[pick], dirs)
    inner = HistogramMomentFeatures(target, 1.0).raw_at(surface[pick] - 2.0 * dirs)[:, 0]
    assert np.allclose(raw[:, N_FEATURES], inner, rtol=1e-6, atol=1e-3)
    # inside is bone (bright), outside soft tissue: the features tell them apart
    assert np.median(raw[:, N_FEATURES] - raw[:, N_FEATURES + 1]) > 100.0


def test_band_ranges_keep_the_bone_edge_contrast(phantoms):
    """Ranges learnt in a band around the bone are narrower than the whole volume's and
    every reference feature spreads over [0, 1] there."""
    reference, _, surface, _, normals = phantoms
    whole = HistogramMomentFeatures(reference, 1.0, directional=True)
    band = HistogramMomentFeatures(reference, 1.0, directional=True)
    band.learn_ranges(surface, normals, 6.0)
    w_whole = whole.ranges[:, 1] - whole.ranges[:, 0]
    w_band = band.ranges[:, 1] - band.ranges[:, 0]
    assert np.all(w_band[[0, 3, 6, 9, 10]] < w_whole[[0, 3, 6, 9, 10]])
    f = band.reference(surface, normals)
    g = whole.reference(surface, normals)
    assert np.all((f >= 0) & (f <= 1))
    # the same surface features spread over more of [0, 1]: contrast not compressed
    assert np.all(np.std(f, axis=0)[[0, 3, 9]] > np.std(g, axis=0)[[0, 3, 9]])
    with pytest.raises(ImageError, match="band around the template"):
        band.learn_ranges(surface + 1e4, normals, 6.0)


def _refine_loop(sim, offsets, best):
    """Plain reference: np.polyfit of a parabola through the three samples, per row."""
    out = []
    for row, b in zip(sim, best, strict=True):
        t0 = offsets[b]
        if b == 0 or b == len(offsets) - 1 or not np.isfinite(row[[b - 1, b + 1]]).all():
            out.append(t0)
            continue
        ts, ss = offsets[b - 1:b + 2], row[b - 1:b + 2]
        a2, a1, _ = np.polyfit(ts, ss, 2)
        if not (a2 < -1e-12 and ss[1] >= ss[0] and ss[1] >= ss[2]):
            out.append(t0)
            continue
        t = -a1 / (2 * a2)
        out.append(min(max(t, 0.5 * (ts[0] + t0)), 0.5 * (t0 + ts[2])))
    return np.array(out)


def test_refine_offsets_matches_a_parabola_loop():
    from skelmorph.correspond.image import refine_offsets

    rng = np.random.default_rng(8)
    offsets = search_offsets(5.0, 20)  # 20 + the stay sample: uneven around 0
    true = rng.uniform(-4.6, 4.6, 300)
    sim = 1.0 - 0.05 * (offsets[None, :] - true[:, None]) ** 2 + rng.normal(0, 1e-3, (300, 21))
    sim[:3, 4] = np.nan
    best = np.argmax(np.where(np.isfinite(sim), sim, -np.inf), axis=1)
    fast = refine_offsets(sim, offsets, best)
    assert np.allclose(fast, _refine_loop(sim, offsets, best), atol=1e-6)
    # an exact parabola is recovered to well below the sample step (0.5 mm)
    exact = 1.0 - 0.05 * (offsets[None, :] - true[:, None]) ** 2
    b = np.argmax(exact, axis=1)
    inner = (b > 0) & (b < len(offsets) - 1)
    assert np.abs(refine_offsets(exact, offsets, b) - true)[inner].max() < 1e-9


def test_search_refines_to_sub_voxel(phantoms):
    """A 0.37 mm shift of a CT phantom: the refined search finds it more closely than the
    best sample alone (0.53 mm steps)."""
    reference, target, surface, moved, normals = phantoms
    feats_r = HistogramMomentFeatures(reference, 1.0, directional=True)
    feats_r.learn_ranges(surface, normals, 6.0)
    ref = feats_r.reference(surface, normals)
    feats_t = HistogramMomentFeatures(target, 1.0, ranges=feats_r.ranges, directional=True)
    truth = np.einsum("ij,ij->i", moved - surface, normals / np.linalg.norm(
        normals, axis=1)[:, None])
    errs = {}
    for refine in (False, True):
        m = feats_t.search(surface, normals, ref, range_mm=5.0, n_samples=20, refine=refine)
        along = np.einsum("ij,ij->i", m.displacement, normals / np.linalg.norm(
            normals, axis=1)[:, None])
        errs[refine] = np.median(np.abs(along - truth)[m.valid])
    assert errs[True] < errs[False]


# --------------------------------------------------------------------------------------
# Narrow-band features: bricks computed on demand, equal to the whole-volume FFT
# --------------------------------------------------------------------------------------


@pytest.mark.parametrize("sigma0", [1.0, 1.6])
def test_band_bricks_equal_the_whole_volume_fft(sigma0: float):
    """Ball means computed brick by brick (anisotropic, flipped frame, borders included)
    equal the FFT of the whole volume at every voxel of every computed brick."""
    from skelmorph.correspond.bricks import BRICK

    vol = _noisy_volume(shape=(30, 21, 17))
    band = HistogramMomentFeatures(vol, sigma0)
    whole = HistogramMomentFeatures(vol, sigma0, method="fft")
    assert band.bricks.n_computed == 0  # nothing computed before it is read
    rng = np.random.default_rng(11)
    pts = vol.index_to_world(rng.uniform(0, np.array(vol.shape) - 1, (40, 3)))
    fast = band.raw_at(pts)
    assert 0 < band.bricks.n_computed < band.bricks.n_bricks
    assert np.allclose(fast, whole.raw_at(pts), rtol=1e-5, atol=1e-3)
    for brick in np.argwhere(band.bricks.table >= 0):
        lo = brick * BRICK
        hi = np.minimum(lo + BRICK, vol.shape)
        got = band.bricks.pool[band.bricks.table[tuple(brick)]][
            : hi[0] - lo[0], : hi[1] - lo[1], : hi[2] - lo[2]]
        want = whole._dense[lo[0]:hi[0], lo[1]:hi[1], lo[2]:hi[2]]
        assert np.allclose(got, want, rtol=1e-5, atol=1e-2)
    # the explicit histogram reference at voxel centres, borders included
    idx = np.array([[0, 0, 0], [29, 20, 16], [0, 20, 5], [13, 7, 9]])
    slow = np.array([histogram_moments_reference(vol, p, sigma0)
                     for p in vol.index_to_world(idx.astype(float))])
    got = band.raw_at(vol.index_to_world(idx.astype(float)))
    assert np.all(np.abs(got - slow) <= 1e-5 * (np.abs(slow).max(0) + 1.0))


def test_band_search_extends_lazily_and_matches_the_whole_volume(phantoms):
    """A search computes only the bricks its samples read; moving the surface computes
    more; the similarities equal those of the whole-volume features throughout."""
    reference, target, surface, _, normals = phantoms
    whole = HistogramMomentFeatures(target, 1.0, method="fft", directional=True)
    whole.learn_ranges(surface, normals, 6.0)
    band = HistogramMomentFeatures(target, 1.0, directional=True, ranges=whole.ranges)
    ref = whole.reference(surface, normals)
    unit = normals / np.linalg.norm(normals, axis=1)[:, None]
    t = search_offsets(4.0, 20)
    counts = []
    for shift in (0.0, 3.0, 6.0):  # the surface moves outwards: the band follows
        pos = surface + shift * unit
        fast = band._similarities(pos, unit, t, ref)
        slow = whole._similarities(pos, unit, t, ref)
        assert np.allclose(fast, slow, rtol=1e-5, atol=1e-5, equal_nan=True)
        counts.append(band.bricks.n_computed)
    assert counts[0] < counts[1] < counts[2] < band.bricks.n_bricks
    # nothing new for a search already covered
    assert band.prepare(surface, normals, 4.0) == 0
    m_fast = band.search(surface, normals, ref, range_mm=4.0)
    m_slow = whole.search(surface, normals, ref, range_mm=4.0)
    assert np.array_equal(m_fast.valid, m_slow.valid)
    assert np.abs(m_fast.displacement - m_slow.displacement).max() < 1e-3


# --------------------------------------------------------------------------------------
# Hounsfield edges (an intensity model for CT)
# --------------------------------------------------------------------------------------


def _vertebra(shared_data: Path, label: int = 29):
    from skelmorph.formats.images import labels_to_meshes
    from skelmorph.geometry.mesh import vertex_normals

    ct = load_image(shared_data / "ct" / "example_ct.nii.gz")
    labels = load_image(shared_data / "ct" / "example_ct_totalseg.nii.gz")
    v, f = labels_to_meshes(labels, {label: "v"})["v"]
    return ct, v, f, vertex_normals(v, f)


def test_edge_search_matches_a_loop(shared_data: Path):
    """Real 3 mm CT, L3's label surface moved off by random offsets along its normals: the
    vectorised crossing search equals the one-vertex-at-a-time loop, at three ranges."""
    ct, v, _, n = _vertebra(shared_data)
    rng = np.random.default_rng(4)
    pick = rng.choice(len(v), 150, replace=False)
    pts = v[pick] + rng.uniform(-4.0, 4.0, (150, 1)) * n[pick]
    edges = HounsfieldEdgeFeatures(ct)
    for range_mm in (0.0, 3.0, 8.0):
        m = edges.search(pts, n[pick] * 2.5, None, range_mm=range_mm)  # any normal length
        slow, found = edges.search_reference(pts, n[pick], range_mm=range_mm)
        assert np.array_equal(m.valid, found)
        assert found.sum() > (20 if range_mm == 0 else 60)
        t = np.einsum("ij,ij->i", m.displacement, n[pick])
        assert np.allclose(t[found], slow[found], atol=1e-9)
        assert np.all(np.abs(slow[found]) <= max(range_mm, 1.5) + 1e-9)  # r = 0: half a voxel
        assert np.array_equal(m.similarity, found.astype(float))


def test_edge_search_locates_a_ramp_crossing_exactly():
    """A linear ramp (I = 1000 - 100 x HU): the 200 HU crossing lies at x = 8 mm, found
    sub-voxel from any start within range (trilinear is exact on a ramp); a rising edge
    (inside darker than outside) is no bone edge; a flat image has none."""
    shape = (24, 6, 6)
    x = np.arange(shape[0], dtype=float) * 0.7
    data = np.broadcast_to((1000.0 - 100.0 * x)[:, None, None], shape).copy()
    vol = Volume(data.astype(np.float32), np.diag([0.7, 0.7, 0.7, 1.0]))
    starts = np.array([[6.1, 1.4, 1.4], [9.9, 1.4, 1.4], [8.0, 2.1, 1.4]])
    out = np.tile([1.0, 0.0, 0.0], (3, 1))
    m = HounsfieldEdgeFeatures(vol).search(starts, out, None, range_mm=3.0)
    assert m.valid.all()
    assert np.allclose(starts[:, 0] + m.displacement[:, 0], 8.0, atol=1e-4)
    assert not HounsfieldEdgeFeatures(vol).search(starts, -out, None, range_mm=3.0).valid.any()
    far = HounsfieldEdgeFeatures(vol).search(starts[:1] - [3.0, 0, 0], out[:1], None,
                                             range_mm=3.0)
    assert not far.valid.any()  # the crossing is 4.9 mm away, beyond the range
    flat = Volume(np.full(shape, 50.0, np.float32), vol.affine)
    assert not HounsfieldEdgeFeatures(flat).search(starts, out, None, range_mm=3.0).valid.any()


def test_edges_bring_a_real_vertebra_back_to_its_label_surface(shared_data: Path):
    """Real 3 mm CT: L3's label surface pushed 2 mm out along its normals; the 200 HU
    edge's goals lie near the label surface again (the label surface of this scan sits at
    its bone edge: a median of about 180 HU)."""
    from skelmorph.geometry.closest import TriangleBVH

    ct, v, f, n = _vertebra(shared_data)
    moved = v + 2.0 * n
    m = HounsfieldEdgeFeatures(ct).search(moved, n, None, range_mm=4.0)
    assert m.valid.mean() > 0.6  # measured 0.74 (a 3 mm scan: thin parts stay < 200 HU)
    goal = TriangleBVH(v, f).query(moved[m.valid] + m.displacement[m.valid]).distance
    assert np.median(goal) < 0.75, np.median(goal)  # from 2 mm; measured 0.58
    assert goal.mean() < 0.9, goal.mean()  # measured 0.71


def _edge_cloud(shared_data: Path, label: int = 29):
    """Real 3 mm CT, label ``label``'s surface (v, f) and the scan's 200 HU edge points
    within 12 mm of it (:func:`skelmorph.segment.edge_points_near`)."""
    from skelmorph.segment import crop_volume, edge_points_near

    ct, v, f, _ = _vertebra(shared_data, label)
    box = crop_volume(ct, v, 15.0)
    return ct, v, f, edge_points_near(box, 200.0, v, f, 12.0)


def test_edge_points_face_out_of_the_bone(shared_data: Path):
    """Real 3 mm CT: the 200 HU iso-surface's points, normals turned down the intensity:
    one voxel inside is brighter than one voxel outside at each point, and at the L3 label
    surface the nearest edge point's normal agrees with the label surface's."""
    from scipy.spatial import cKDTree

    from skelmorph.geometry.mesh import vertex_normals

    ct, v, f, (p, m) = _edge_cloud(shared_data)
    assert len(p) > 1000
    assert np.allclose(np.linalg.norm(m, axis=1), 1.0)
    h = 0.5 * float(ct.spacing.min())
    assert np.all(ct.sample(p - h * m) >= ct.sample(p + h * m))
    d, k = cKDTree(p).query(v)
    near = d < 1.5
    agree = np.einsum("ij,ij->i", m[k[near]], vertex_normals(v, f)[near])
    assert near.mean() > 0.5 and np.median(agree) > 0.8, (near.mean(), np.median(agree))


def _two_way_reference(corr: TwoWayEdgeCorrespondences, x: np.ndarray, progress: float):
    """Slow reference of :meth:`TwoWayEdgeCorrespondences.__call__`: one vertex and one
    edge point at a time (the closest points on the template from the tested BVH)."""
    from skelmorph.geometry.closest import TriangleBVH
    from skelmorph.geometry.mesh import face_normals, vertex_normals

    r = corr.range_at(progress)
    m = corr.inner(x, progress)
    n = vertex_normals(x, corr.faces)
    fwd = {}
    for i in range(len(x)):
        if m.valid[i]:
            fwd[i] = m.displacement[i]
            continue
        if not corr.closest:
            continue
        d = np.linalg.norm(corr.points - x[i], axis=1)
        for k in np.argsort(d, kind="stable")[:corr.neighbours]:
            if d[k] <= r and corr.normals[k] @ n[i] >= corr.normal_min:
                fwd[i] = corr.points[k] - x[i]
                break
    hit = TriangleBVH(x, corr.faces).query(corr.points)
    fn = face_normals(x, corr.faces)
    acc, wsum = np.zeros((len(x), 3)), np.zeros(len(x))
    for k in range(len(corr.points) if corr.beta is not None else 0):
        if hit.distance[k] <= r and corr.normals[k] @ fn[hit.face[k]] >= corr.normal_min:
            for c in range(3):
                i = corr.faces[hit.face[k], c]
                acc[i] += hit.barycentric[k, c] * (corr.points[k] - hit.points[k])
                wsum[i] += hit.barycentric[k, c]
    disp, valid = np.zeros((len(x), 3)), np.zeros(len(x), bool)
    for i in range(len(x)):
        b = acc[i] / wsum[i] if wsum[i] > 1e-12 else None
        if i in fwd:
            valid[i] = True
            disp[i] = fwd[i] if b is None else (1 - corr.beta) * fwd[i] + corr.beta * b
        elif b is not None:
            valid[i], disp[i] = True, b
    return disp, valid


@pytest.mark.parametrize(("closest", "beta"), [(True, None), (True, 0.5), (False, 0.0)])
def test_two_way_edges_match_a_loop(shared_data: Path, closest: bool, beta: float | None):
    """Real 3 mm CT, L3's label surface moved 3 mm out and shrunk 10 %: the vectorised
    edge correspondences (the closest-edge fallback, the backward term, or both) equal
    the loop reference, and add matches to the normal search's."""
    ct, v, f, (p, m) = _edge_cloud(shared_data)
    c = v.mean(0)
    x = c + 0.9 * (v - c) + np.array([3.0, 0.0, 0.0])
    inner = ImageCorrespondences(HounsfieldEdgeFeatures(ct), np.zeros((len(v), 0)), f,
                                 range_fn=lambda progress: 4.0)
    corr = TwoWayEdgeCorrespondences(inner, p, m, closest=closest, beta=beta,
                                     normal_min=0.5)
    got = corr(x, 0.5)
    disp, valid = _two_way_reference(corr, x, 0.5)
    assert np.array_equal(got.valid, valid)
    assert np.abs(got.displacement - disp).max() < 1e-9
    plain = inner(x, 0.5).valid
    assert got.valid.sum() > plain.sum() + 50, (got.valid.sum(), plain.sum())
    assert np.array_equal(got.similarity, valid.astype(float))


def test_two_way_edges_draw_an_overhang_onto_the_bone(shared_data: Path):
    """Real 3 mm CT: L3's label surface grown 12 % about its centroid, so its processes
    reach into soft tissue; where the normal search finds no crossing, the two-way goals
    lie near the label surface (the closest bone edge), nearer than the vertices were."""
    from skelmorph.geometry.closest import TriangleBVH

    ct, v, f, (p, m) = _edge_cloud(shared_data)
    c = v.mean(0)
    x = c + 1.12 * (v - c)
    inner = ImageCorrespondences(HounsfieldEdgeFeatures(ct), np.zeros((len(v), 0)), f,
                                 range_fn=lambda progress: 6.0)
    miss = ~inner(x, 0.0).valid
    got = TwoWayEdgeCorrespondences(inner, p, m)(x, 0.0)  # the default: closest, no backward
    new = miss & got.valid
    assert new.sum() > 0.3 * miss.sum(), (new.sum(), miss.sum())
    truth = TriangleBVH(v, f)
    before = truth.query(x[new]).distance
    after = truth.query(x[new] + got.displacement[new]).distance
    assert np.median(after) < 0.5 * np.median(before), (np.median(after), np.median(before))
