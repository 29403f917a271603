"""Image correspondences: local intensity features and a search along vertex normals.

A reference image in which the template has been registered gives each vertex a feature
vector ``a_i`` (:meth:`reference`). In a new image, :meth:`search` samples ``n_samples``
candidates ``p = x_i + t n_i``, ``t`` in ``[-range_mm, +range_mm]`` (inside and outside),
scores each against ``a_i`` and keeps the best when its similarity exceeds ``threshold``;
otherwise vertex ``i`` gets no correspondence. The result, like surface correspondences,
is a displacement ``(N, 3)`` mm and a validity mask ``(N,)``. All vertices x samples are
evaluated in one fused numba pass (interpolation, features and similarity; no Python loop
over vertices); each class's ``similarities_reference`` is the plain NumPy version of it.

Two features share that driver (the :class:`ImageFeatures` protocol):

* :class:`HistogramMomentFeatures` (the paper, section 3.2): histogram moments in balls of
  radii ``s_k = (1, 2.5, 4.5) * sigma0`` around ``p``; similarity
  ``A_i(p) = prod_j (1 - |a_ij - a_j(p)|)`` over the nine features in [0, 1]. The ball
  means are computed only in the narrow band of voxels the searches read, brick by brick
  on demand (:mod:`skelmorph.correspond.bricks`), never for the whole volume.
* :class:`IntensityProfileFeatures` (SOFA's choice): intensities sampled along the normal,
  compared by normalised cross-correlation (in [-1, 1]).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from numba import njit, prange
from scipy import fft as sfft
from scipy import ndimage

from ..formats.images import ImageError, Volume
from .bricks import BRICK, BrickVolume, brick_interpolate, dense_to_bricks, line_index

RADIUS_FACTORS = (1.0, 2.5, 4.5)
N_FEATURES = 3 * len(RADIUS_FACTORS)


@dataclass
class ImageMatches:
    """Image correspondences: ``displacement`` (N, 3) mm (zero where invalid), ``valid``
    (N,) bool, ``similarity`` (N,) of the chosen candidate (NaN where none was defined)."""

    displacement: np.ndarray
    valid: np.ndarray
    similarity: np.ndarray

    @property
    def residual(self) -> float:
        """Mean length (mm) of the accepted displacements (inf when none is accepted)."""
        d = np.linalg.norm(self.displacement[self.valid], axis=1)
        return float(d.mean()) if len(d) else float("inf")


@runtime_checkable
class ImageFeatures(Protocol):
    """What the registration schedule needs from an image feature."""

    def reference(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Feature vectors (N, F) at template vertices registered in a reference image."""
        ...

    def search(self, positions: np.ndarray, normals: np.ndarray,
               reference_features: np.ndarray, *, range_mm: float, n_samples: int = 20,
               threshold: float = 0.2) -> ImageMatches:
        """Best candidate along each normal within +-range_mm (see module docstring)."""
        ...


# ---------------------------------------------------------------------------------------
# Interpolation kernel (all channels of all points in one call)
# ---------------------------------------------------------------------------------------


@njit(inline="always")
def _interpolate(stack, x, y, z, out, row):
    """Trilinear value of every channel at continuous index (x, y, z) into ``out[row]``."""
    n_i, n_j, n_k, n_c = stack.shape
    if not (0.0 <= x <= n_i - 1 and 0.0 <= y <= n_j - 1 and 0.0 <= z <= n_k - 1):
        for c in range(n_c):
            out[row, c] = np.nan
        return
    i0 = min(int(x), n_i - 2)
    j0 = min(int(y), n_j - 2)
    k0 = min(int(z), n_k - 2)
    fx, fy, fz = x - i0, y - j0, z - k0
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    w000, w001, w010, w011 = gx * gy * gz, gx * gy * fz, gx * fy * gz, gx * fy * fz
    w100, w101, w110, w111 = fx * gy * gz, fx * gy * fz, fx * fy * gz, fx * fy * fz
    for c in range(n_c):
        out[row, c] = (w000 * stack[i0, j0, k0, c] + w001 * stack[i0, j0, k0 + 1, c]
                       + w010 * stack[i0, j0 + 1, k0, c] + w011 * stack[i0, j0 + 1, k0 + 1, c]
                       + w100 * stack[i0 + 1, j0, k0, c] + w101 * stack[i0 + 1, j0, k0 + 1, c]
                       + w110 * stack[i0 + 1, j0 + 1, k0, c]
                       + w111 * stack[i0 + 1, j0 + 1, k0 + 1, c])


@njit(parallel=True, cache=True)
def _sample_lines_kernel(stack, inv, positions, directions, offsets, out):
    """``out[n * T + t] = stack(inv @ (positions[n] + offsets[t] * directions[n]))``."""
    n_t = offsets.shape[0]
    for n in prange(positions.shape[0]):
        for t in range(n_t):
            x, y, z = line_index(inv, positions, directions, n, offsets[t])
            _interpolate(stack, x, y, z, out, n * n_t + t)


def sample_lines(stack: np.ndarray, world_to_index: np.ndarray, positions: np.ndarray,
                 directions: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Trilinear samples of a channel-last stack (I, J, K, C) along lines, in one call.

    Sample ``(n, t)`` is at ``positions[n] + offsets[t] * directions[n]`` (mm), mapped to a
    continuous index by the 4x4 ``world_to_index``. Returns (N, T, C) float64, NaN outside
    the voxel-centre box ``[0, n-1]``.
    """
    positions = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
    directions = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
    offsets = np.ascontiguousarray(offsets, dtype=np.float64).ravel()
    inv = np.ascontiguousarray(world_to_index, dtype=np.float64)
    out = np.empty((len(positions) * len(offsets), stack.shape[3]), dtype=np.float64)
    _sample_lines_kernel(stack, inv, positions, directions, offsets, out)
    return out.reshape(len(positions), len(offsets), stack.shape[3])


def trilinear(stack: np.ndarray, index: np.ndarray) -> np.ndarray:
    """Trilinear values of a channel-last stack (I, J, K, C) at continuous indices (P, 3).

    Returns (P, C) float64; NaN outside the voxel-centre box ``[0, n-1]``.
    """
    index = np.asarray(index, dtype=np.float64).reshape(-1, 3)
    return sample_lines(stack, np.eye(4), index, np.zeros_like(index), np.zeros(1))[:, 0, :]


@njit(parallel=True, cache=True)
def _moment_similarity_kernel(pool, table, n_i, n_j, n_k, inv, positions, normals, offsets,
                              ref, lo, scale, shift, side, out, missing):
    """Fused ``prod_j (1 - |ref_nj - clip((f_j(p) - lo_j) * scale_j, 0, 1)|)`` per candidate,
    reading the ball means from the bricks (:mod:`skelmorph.correspond.bricks`);
    ``missing[n] = 1`` when a sample of vertex ``n`` needs a brick not computed yet.

    ``side > 0`` adds the two directional features: the smallest ball's mean at
    ``p - side n`` (inside) and ``p + side n`` (outside), features 9 and 10.
    """
    n_c = pool.shape[4]
    n_r = n_c // 2
    n_f = ref.shape[1]
    flat = pool.reshape(-1)
    for n in prange(positions.shape[0]):
        means = np.empty((3, n_c))
        for s in range(offsets.shape[0]):
            x, y, z = line_index(inv, positions, normals, n, offsets[s])
            if not brick_interpolate(flat, n_c, table, n_i, n_j, n_k, x, y, z, means, 0, n_c):
                missing[n] = 1
            mu0 = means[0, 0]
            sim = 1.0
            for k in range(n_r):
                m1 = means[0, 2 * k]
                m2 = means[0, 2 * k + 1]
                for order in range(3):
                    if order == 0:
                        f = m1 + shift
                    elif order == 1:
                        f = m1 - mu0
                    else:
                        f = m2 - 2.0 * mu0 * m1 + mu0 * mu0
                    j = 3 * k + order
                    v = min(max((f - lo[j]) * scale[j], 0.0), 1.0)
                    sim *= 1.0 - abs(ref[n, j] - v)
            if n_f > N_FEATURES:
                for e in range(2):
                    t = offsets[s] + (side if e == 1 else -side)
                    x, y, z = line_index(inv, positions, normals, n, t)
                    if not brick_interpolate(flat, n_c, table, n_i, n_j, n_k, x, y, z,
                                             means, 1 + e, 1):
                        missing[n] = 1
                    j = N_FEATURES + e
                    v = min(max((means[1 + e, 0] + shift - lo[j]) * scale[j], 0.0), 1.0)
                    sim *= 1.0 - abs(ref[n, j] - v)
                if np.isnan(means[1, 0]) or np.isnan(means[2, 0]):
                    sim = np.nan
            out[n, s] = np.nan if np.isnan(mu0) else sim


@njit(inline="always")
def _ball_sums(data, i, j, k, offsets, counts, shift, acc, interior):
    """Sums of ``x = I - shift`` and ``x^2`` over nested balls around voxel (i, j, k):
    ``offsets`` (M, 3) sorted by length, ball ``r`` = the first ``counts[r]`` of them;
    indices clamped to the volume (edge values) unless ``interior``. Into ``acc[2r]``,
    ``acc[2r + 1]``."""
    n_i, n_j, n_k = data.shape
    s = 0.0
    q = 0.0
    r = 0
    for m in range(offsets.shape[0]):
        ii = i + offsets[m, 0]
        jj = j + offsets[m, 1]
        kk = k + offsets[m, 2]
        if not interior:
            ii = min(max(ii, 0), n_i - 1)
            jj = min(max(jj, 0), n_j - 1)
            kk = min(max(kk, 0), n_k - 1)
        x = data[ii, jj, kk] - shift
        s += x
        q += x * x
        if m + 1 == counts[r]:
            acc[2 * r] = s
            acc[2 * r + 1] = q
            r += 1


@njit(parallel=True, cache=True)
def _ball_means_bricks(data, bricks, slots, chords, chord_end, counts, reach, shift, pool):
    """Ball means of every voxel of the given bricks into the pool, one k-column of a
    brick at a time, by the balls' chords ``c = (di, dj, h)`` (ball ``r``: chords
    ``chord_end[r-1] .. chord_end[r]-1``, each the run ``|dk| <= h``): the column's first
    voxel sums its chords' runs, then each step in k adds ``x[i+di, j+dj, k+h]`` and
    removes ``x[i+di, j+dj, k-1-h]`` per chord (a sliding window, which also holds with
    edge-clamped indices: a telescoping sum). Reads run along k (contiguous in memory)."""
    n_i, n_j, n_k = data.shape
    n_r = counts.shape[0]
    per = BRICK * BRICK
    for v in prange(bricks.shape[0] * per):
        b = v // per
        local = v - b * per
        li = local // BRICK
        lj = local % BRICK
        i = bricks[b, 0] * BRICK + li
        j = bricks[b, 1] * BRICK + lj
        k0 = bricks[b, 2] * BRICK
        interior = (i - reach[0] >= 0 and i + reach[0] < n_i and j - reach[1] >= 0
                    and j + reach[1] < n_j and k0 - reach[2] >= 0
                    and k0 + BRICK - 1 + reach[2] < n_k)
        sums = np.zeros((BRICK, 2 * n_r))  # per step: the first voxel's sums, then deltas
        c0 = 0
        for r in range(n_r):
            for c in range(c0, chord_end[r]):
                ii = i + chords[c, 0]
                jj = j + chords[c, 1]
                h = chords[c, 2]
                if not interior:
                    ii = min(max(ii, 0), n_i - 1)
                    jj = min(max(jj, 0), n_j - 1)
                for dk in range(-h, h + 1):
                    kk = k0 + dk if interior else min(max(k0 + dk, 0), n_k - 1)
                    x = data[ii, jj, kk] - shift
                    sums[0, 2 * r] += x
                    sums[0, 2 * r + 1] += x * x
                for lk in range(1, BRICK):
                    ka = k0 + lk + h
                    kb = k0 + lk - 1 - h
                    if not interior:
                        ka = min(max(ka, 0), n_k - 1)
                        kb = min(max(kb, 0), n_k - 1)
                    xa = data[ii, jj, ka] - shift
                    xb = data[ii, jj, kb] - shift
                    sums[lk, 2 * r] += xa - xb
                    sums[lk, 2 * r + 1] += xa * xa - xb * xb
            c0 = chord_end[r]
        row = pool[slots[b], li, lj]
        for lk in range(BRICK):
            for r in range(n_r):
                if lk > 0:
                    sums[lk, 2 * r] += sums[lk - 1, 2 * r]
                    sums[lk, 2 * r + 1] += sums[lk - 1, 2 * r + 1]
                row[lk, 2 * r] = sums[lk, 2 * r] / counts[r]
                row[lk, 2 * r + 1] = sums[lk, 2 * r + 1] / counts[r]


@njit(parallel=True, cache=True)
def _ball_means_voxels(data, voxels, offsets, counts, shift, out):
    """Ball means (:func:`_ball_sums`) at a list of voxels (P, 3) into ``out`` (P, 2R)."""
    n_r = counts.shape[0]
    for p in prange(voxels.shape[0]):
        acc = np.empty(2 * n_r)
        _ball_sums(data, voxels[p, 0], voxels[p, 1], voxels[p, 2], offsets, counts, shift,
                   acc, False)
        for r in range(n_r):
            out[p, 2 * r] = acc[2 * r] / counts[r]
            out[p, 2 * r + 1] = acc[2 * r + 1] / counts[r]


def ball_chords(offsets: np.ndarray, counts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(chords (Q, 3) int64 ``(di, dj, h)``, ends (R,)): ball ``r`` (the first ``counts[r]``
    of ``offsets``) is the union over its chords of ``(di, dj, dk)``, ``|dk| <= h``; its
    chords are rows ``ends[r-1] .. ends[r]-1``."""
    rows, ends = [], []
    for n in counts:
        ball = offsets[: int(n)]
        keys, inverse = np.unique(ball[:, :2], axis=0, return_inverse=True)
        h = np.zeros(len(keys), np.int64)
        np.maximum.at(h, inverse.ravel(), np.abs(ball[:, 2]))
        rows.append(np.column_stack([keys, h]))
        ends.append(sum(len(r) for r in rows))
    return (np.ascontiguousarray(np.concatenate(rows), dtype=np.int64),
            np.array(ends, dtype=np.int64))


def nested_ball_offsets(radii_mm, spacing: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(offsets (M, 3) int64 sorted by length in mm, counts (R,)): ball ``r`` of radius
    ``radii_mm[r]`` (increasing) is the first ``counts[r]`` offsets (:func:`ball_offsets`)."""
    spacing = np.asarray(spacing, dtype=float)
    off = ball_offsets(max(radii_mm), spacing)
    length = np.linalg.norm(off * spacing, axis=1)
    order = np.argsort(length, kind="stable")
    off, length = off[order], length[order]
    counts = np.array([int(np.sum(length <= r * (1 + 1e-9))) for r in radii_mm], np.int64)
    return np.ascontiguousarray(off, dtype=np.int64), counts


@njit(parallel=True, cache=True)
def _profile_ncc_kernel(stack, inv, positions, normals, offsets, profile_offsets, ref_unit,
                        ref_norm, out):
    """Fused NCC of the profile at each candidate with a centred, unit reference profile."""
    n_l = profile_offsets.shape[0]
    for n in prange(positions.shape[0]):
        vals = np.empty((n_l, 1))
        for s in range(offsets.shape[0]):
            for m in range(n_l):
                x, y, z = line_index(inv, positions, normals, n, offsets[s] + profile_offsets[m])
                _interpolate(stack, x, y, z, vals, m)
            mean = 0.0
            for m in range(n_l):
                mean += vals[m, 0]
            mean /= n_l
            num = 0.0
            sq = 0.0
            for m in range(n_l):
                d = vals[m, 0] - mean
                num += d * ref_unit[n, m]
                sq += d * d
            den = np.sqrt(sq) * ref_norm[n]
            if np.isnan(den) or np.isnan(num):
                out[n, s] = np.nan
            elif den > 1e-12:
                out[n, s] = num * ref_norm[n] / den
            else:
                out[n, s] = 0.0


def _as_points(x: np.ndarray, what: str) -> np.ndarray:
    arr = np.asarray(x, dtype=float)
    if arr.ndim != 2 or arr.shape[1] != 3:
        raise ImageError(f"{what} must have shape (N, 3), got {arr.shape}")
    return arr


def search_offsets(range_mm: float, n_samples: int) -> np.ndarray:
    """Candidate offsets (mm) along the normal: ``n_samples`` evenly over ``[-r, r]``, plus
    0 (stay) when an even count leaves it out; sorted."""
    if not (np.isfinite(range_mm) and range_mm >= 0) or int(n_samples) < 1:
        raise ImageError(f"search needs range_mm >= 0 and n_samples >= 1 "
                         f"(got {range_mm}, {n_samples})")
    t = np.linspace(-range_mm, range_mm, int(n_samples)) if n_samples > 1 else np.zeros(1)
    if not np.any(np.isclose(t, 0.0, atol=1e-12)):
        t = np.sort(np.append(t, 0.0))
    return t


def refine_offsets(sim: np.ndarray, offsets: np.ndarray, best: np.ndarray) -> np.ndarray:
    """Sub-sample offsets (N,) mm: the vertex of the parabola through the similarities at
    samples ``best - 1``, ``best``, ``best + 1`` (any spacing), kept between the midpoints
    to those neighbours; the best sample itself at the ends of the range, where a
    neighbour is undefined, or where the three samples are not strictly concave."""
    offsets = np.asarray(offsets, dtype=float)
    n, n_s = sim.shape
    t0 = offsets[best]
    if n_s < 3:
        return t0
    rows = np.arange(n)
    b = np.clip(best, 1, n_s - 2)
    tm, tp = offsets[b - 1], offsets[b + 1]
    s_m, s_0, s_p = sim[rows, b - 1], sim[rows, b], sim[rows, b + 1]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        dm, dp = t0 - tm, t0 - tp
        num = dm * dm * (s_0 - s_p) - dp * dp * (s_0 - s_m)
        den = dm * (s_0 - s_p) - dp * (s_0 - s_m)
        # strictly concave: the best is above at least one neighbour and not below either
        ok = ((best > 0) & (best < n_s - 1) & np.isfinite(s_m) & np.isfinite(s_p)
              & (s_0 >= s_m) & (s_0 >= s_p) & ((s_0 > s_m) | (s_0 > s_p))
              & (np.abs(den) > 1e-15))
        t = np.clip(t0 - 0.5 * num / np.where(ok, den, 1.0), 0.5 * (tm + t0), 0.5 * (t0 + tp))
    return np.where(ok, t, t0)


class _NormalSearch:
    """The shared driver: subclasses give ``_similarities(positions, normals, t, ref)``."""

    volume: Volume

    def _similarities(self, positions: np.ndarray, normals: np.ndarray, offsets: np.ndarray,
                      reference_features: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def search(self, positions: np.ndarray, normals: np.ndarray,
               reference_features: np.ndarray, *, range_mm: float, n_samples: int = 20,
               threshold: float = 0.2, refine: bool = True) -> ImageMatches:
        """Best candidate along each unit normal within ``+-range_mm``, if above threshold.

        ``positions``, ``normals`` (N, 3) mm / any length (zero normals are invalid);
        ``reference_features`` (N, F) from :meth:`reference`. Ties go to the smallest
        ``|t|``; ``refine`` moves the best offset to the vertex of the parabola through the
        best sample and its two neighbours (:func:`refine_offsets`). Vectorised over all
        N x S candidates.
        """
        positions = _as_points(positions, "positions")
        normals = _as_points(normals, "normals")
        ref = np.asarray(reference_features, dtype=float)
        if normals.shape != positions.shape or ref.ndim != 2 or len(ref) != len(positions):
            raise ImageError(f"search: positions {positions.shape}, normals {normals.shape} and "
                             f"reference_features {ref.shape} must have the same N")
        length = np.linalg.norm(normals, axis=1)
        ok = length > 1e-12
        unit = normals / np.where(ok, length, 1.0)[:, None]
        offsets = search_offsets(range_mm, n_samples)
        sim = self._similarities(positions, unit, offsets, ref)
        sim = np.where(np.isfinite(sim) & ok[:, None], sim, -np.inf)
        order = np.argsort(np.abs(offsets), kind="stable")
        best = order[np.argmax(sim[:, order], axis=1)]
        rows = np.arange(len(positions))
        best_sim = sim[rows, best]
        valid = best_sim > threshold
        t_best = refine_offsets(sim, offsets, best) if refine else offsets[best]
        displacement = np.where(valid[:, None], t_best[:, None] * unit, 0.0)
        similarity = np.where(np.isfinite(best_sim), best_sim, np.nan)
        return ImageMatches(displacement, valid, similarity)


# ---------------------------------------------------------------------------------------
# Histogram moments
# ---------------------------------------------------------------------------------------


def ball_offsets(radius_mm: float, spacing: np.ndarray) -> np.ndarray:
    """Integer voxel offsets (M, 3) whose centres lie within ``radius_mm`` (anisotropic)."""
    spacing = np.asarray(spacing, dtype=float)
    h = np.floor(radius_mm / spacing + 1e-9).astype(int)
    grids = np.meshgrid(*[np.arange(-n, n + 1) for n in h], indexing="ij")
    off = np.stack([g.ravel() for g in grids], axis=1)
    keep = np.linalg.norm(off * spacing, axis=1) <= radius_mm * (1 + 1e-9)
    return off[keep]


def _ball_kernel(radius_mm: float, spacing: np.ndarray) -> np.ndarray:
    off = ball_offsets(radius_mm, spacing)
    h = np.abs(off).max(0)
    kernel = np.zeros(tuple(2 * h + 1))
    kernel[tuple((off + h).T)] = 1.0
    return kernel / kernel.sum()


def _ball_means_fft(x: np.ndarray, spacing: np.ndarray, radii: list[float]) -> list[np.ndarray]:
    """Means of ``x`` and ``x**2`` over each ball (edge-replicated borders), by FFT.

    The volume is padded once, transformed twice (x and x^2), multiplied by each ball's
    spectrum and transformed back: 2 + 3 forward and 6 inverse real FFTs in all.
    """
    kernels = [_ball_kernel(r, spacing) for r in radii]
    n = np.array(x.shape)
    h = np.max([np.array(k.shape) // 2 for k in kernels], axis=0)
    shape = [sfft.next_fast_len(int(n[a] + 2 * h[a]), real=True) for a in range(3)]
    pad = [(int(h[a]), int(shape[a] - n[a] - h[a])) for a in range(3)]
    padded = np.pad(x, pad, mode="edge")
    spectra = [sfft.rfftn(padded, workers=-1), sfft.rfftn(padded * padded, workers=-1)]
    del padded
    crop = tuple(slice(int(h[a]), int(h[a] + n[a])) for a in range(3))
    out = []
    for kernel in kernels:
        full = np.zeros(shape)
        kh = np.array(kernel.shape) // 2
        full[: kernel.shape[0], : kernel.shape[1], : kernel.shape[2]] = kernel
        full = np.roll(full, tuple(-kh), axis=(0, 1, 2))  # centre the ball on index 0
        k_spec = sfft.rfftn(full, workers=-1)
        for spec in spectra:
            out.append(sfft.irfftn(spec * k_spec, s=shape, workers=-1)[crop].astype(np.float32))
    return out


def _ball_means_gaussian(x: np.ndarray, spacing: np.ndarray,
                         radii: list[float]) -> list[np.ndarray]:
    """Separable approximation: a Gaussian with the ball's per-axis variance ``r^2 / 5``."""
    out = []
    sq = x * x
    for r in radii:
        sigma = r / np.sqrt(5.0) / spacing
        for arr in (x, sq):
            out.append(ndimage.gaussian_filter(arr, sigma, mode="nearest").astype(np.float32))
    return out


def moments_from_means(means: np.ndarray) -> np.ndarray:
    """Raw features (..., 9) from ball means (..., 6) ``[E0[I], E0[I^2], E1[I], ...]``.

    For radius ``k``, with ``mu0 = E0[I]`` the smallest ball's mean: order 0 ``E_k[I]``,
    order 1 ``E_k[I] - mu0`` (gradient-like), order 2 ``E_k[(I - mu0)^2]``.
    """
    m1 = means[..., 0::2]
    m2 = means[..., 1::2]
    mu0 = m1[..., :1]
    feats = np.stack([m1, m1 - mu0, m2 - 2.0 * mu0 * m1 + mu0 * mu0], axis=-1)
    return feats.reshape(*means.shape[:-1], N_FEATURES)


def histogram_moments_reference(volume: Volume, point: np.ndarray,
                                sigma0_mm: float = 1.0) -> np.ndarray:
    """Slow, explicit reference: raw features (9,) from the intensity histogram of the voxels
    whose centres lie within each ball around ``point`` (indices clamped at the borders).

    ``m(s, n) = sum_i (i - mu0)^n h_s(i) / N_s`` for n = 1, 2, and ``m(s, 0)`` = the ball's
    mean intensity ``sum_i i h_s(i) / N_s``; ``mu0`` is the smallest ball's mean.
    """
    c = volume.world_to_index(np.asarray(point, float).reshape(1, 3))[0]
    spacing = volume.spacing
    shape = np.array(volume.shape)
    feats, mu0 = [], None
    for factor in RADIUS_FACTORS:
        r = factor * sigma0_mm
        h = np.ceil(r / spacing).astype(int) + 1
        base = np.round(c).astype(int)
        grids = np.meshgrid(*[np.arange(base[a] - h[a], base[a] + h[a] + 1) for a in range(3)],
                            indexing="ij")
        idx = np.stack([g.ravel() for g in grids], axis=1)
        inside = np.linalg.norm((idx - c) * spacing, axis=1) <= r * (1 + 1e-9)
        idx = np.clip(idx[inside], 0, shape - 1)
        values = volume.data[idx[:, 0], idx[:, 1], idx[:, 2]].astype(np.float64)
        levels, counts = np.unique(values, return_counts=True)  # the histogram h_s(i)
        n_vox = counts.sum()
        mean = float((levels * counts).sum() / n_vox)
        if mu0 is None:
            mu0 = mean
        feats += [mean, float(((levels - mu0) * counts).sum() / n_vox),
                  float(((levels - mu0) ** 2 * counts).sum() / n_vox)]
    return np.array(feats)


class HistogramMomentFeatures(_NormalSearch):
    """Histogram moments of orders 0-2 in balls of radii ``(1, 2.5, 4.5) * sigma0_mm``.

    Ball means of ``x = I - shift`` and ``x^2`` at three radii (six channels, float32),
    stored in 8^3-voxel bricks (:class:`skelmorph.correspond.bricks.BrickVolume`).
    ``method="band"`` (default) computes a brick only when a search or a lookup first
    reads it, each voxel by one pass over the largest ball's voxel offsets sorted by length
    (the smaller balls are its first ``counts[r]``; borders edge-replicated): features in
    the narrow band around the surface, never the whole volume. ``"fft"`` computes the
    exact balls of the whole volume by FFT up front (the reference the band path is tested
    against), ``"gaussian"`` a separable approximation with the ball's second moment. A
    point's features are then one trilinear interpolation of the bricks plus
    :func:`moments_from_means`; feature ``3k + n`` is order ``n`` at radius ``k``. Order 0 is
    read as the ball's mean intensity (the paper's ``m(p_s, 0) / N``; a zeroth moment proper
    would be the constant ``N``); orders 1, 2 are about the smallest ball's mean
    (method.md section 6, **(choice)**).

    ``directional=True`` adds two features that tell inside from outside (the nine above
    are rotation invariant): the smallest ball's mean at ``p - 2 sigma0 n`` (inside) and at
    ``p + 2 sigma0 n`` (outside), ``n`` the unit normal; features 9 and 10.

    Normalisation to [0, 1]: ``clip((f - lo) / (hi - lo), 0, 1)`` per feature. ``lo``/``hi``
    are by default the 0.5th / 99.5th percentiles of that feature over the volume's voxels
    (a fixed random subsample of ``max_voxels`` when larger); :meth:`learn_ranges` replaces
    them by the 1st / 99th percentiles in a band around a placed template (the bone edge's
    contrast, not the whole body's). A feature constant there maps to 0. Pass ``ranges``
    (F, 2) — e.g. the reference image's ``.ranges`` — to normalise a target image the same
    way. Intensities are used as given (CT in Hounsfield units is absolute).
    """

    def __init__(self, volume: Volume, sigma0_mm: float = 1.0, *, method: str = "band",
                 ranges: np.ndarray | None = None, max_voxels: int = 250_000,
                 directional: bool = False) -> None:
        if not isinstance(volume, Volume):
            raise ImageError(f"HistogramMomentFeatures needs a Volume, got {type(volume)}")
        if not (np.isfinite(sigma0_mm) and sigma0_mm > 0):
            raise ImageError(f"sigma0_mm must be > 0 mm, got {sigma0_mm}")
        if method not in ("band", "fft", "gaussian"):
            raise ImageError(f"unknown method {method!r}; use 'band', 'fft' or 'gaussian'")
        self.volume = volume
        self.sigma0_mm = float(sigma0_mm)
        self.radii_mm = [f * self.sigma0_mm for f in RADIUS_FACTORS]
        self.directional = bool(directional)
        self.side_mm = 2.0 * self.sigma0_mm if self.directional else 0.0
        self.n_features = N_FEATURES + (2 if self.directional else 0)
        self.method = method
        self._max_voxels = int(max_voxels)
        self._inv = np.linalg.inv(volume.affine)
        data = np.asarray(volume.data)
        if data.dtype.kind not in "iuf" or data.dtype == np.float16:  # numba-readable
            data = data.astype(np.float32)
        self._shift = float(data.mean(dtype=np.float64))  # centring: E[I^2] well conditioned
        n_c = 2 * len(RADIUS_FACTORS)
        if method == "band":  # ball means computed only in the bricks a search reads
            self._data = data
            self._offsets, self._counts = nested_ball_offsets(self.radii_mm, volume.spacing)
            self._reach = np.abs(self._offsets).max(0).astype(np.int64)
            self._chords, self._chord_end = ball_chords(self._offsets, self._counts)
            self.bricks = BrickVolume(volume.shape, n_c, self._fill, self._inv)
        else:  # the whole volume at once (the reference path)
            x = data.astype(np.float64) - self._shift
            ball = _ball_means_fft if method == "fft" else _ball_means_gaussian
            stack = np.stack(ball(x, volume.spacing, self.radii_mm), axis=-1)
            del x
            self._dense = stack
            self.bricks = BrickVolume(volume.shape, n_c, dense_to_bricks(stack), self._inv)
            self.bricks.ensure_bricks(np.argwhere(self.bricks.table < 0))
        self._ranges = None if ranges is None else self._check_ranges(ranges)

    def _fill(self, bricks: np.ndarray, slots: np.ndarray, pool: np.ndarray) -> None:
        _ball_means_bricks(self._data, bricks, slots, self._chords, self._chord_end,
                           self._counts, self._reach, self._shift, pool)

    def _voxel_means(self, voxels: np.ndarray) -> np.ndarray:
        """Ball means (P, 6) at integer voxels (P, 3), without the bricks."""
        voxels = np.ascontiguousarray(voxels, dtype=np.int64).reshape(-1, 3)
        if self.method != "band":
            return self._dense[tuple(voxels.T)].astype(np.float64)
        out = np.empty((len(voxels), 2 * len(RADIUS_FACTORS)))
        _ball_means_voxels(self._data, voxels, self._offsets, self._counts, self._shift, out)
        return out

    @property
    def ranges(self) -> np.ndarray:
        """Normalisation ranges (F, 2) ``[lo, hi]`` per feature: given, learnt
        (:meth:`learn_ranges`) or, on first use, the volume's 0.5th / 99.5th percentiles
        (over a fixed random subsample of ``max_voxels`` voxels when larger)."""
        if self._ranges is None:
            n = int(np.prod(self.volume.shape))
            flat = np.arange(n)
            if n > self._max_voxels:  # a fixed random subsample (no aliasing with the grid)
                flat = np.random.default_rng(0).integers(0, n, self._max_voxels)
            voxels = np.stack(np.unravel_index(flat, self.volume.shape), axis=1)
            raw = self._raw(self._voxel_means(voxels))
            if self.directional:  # inside / outside means: the order-0 statistics
                raw = np.concatenate([raw, raw[:, :1], raw[:, :1]], axis=1)
            self._ranges = np.stack([np.percentile(raw, 0.5, axis=0),
                                     np.percentile(raw, 99.5, axis=0)], axis=1)
        return self._ranges

    @ranges.setter
    def ranges(self, value: np.ndarray) -> None:
        self._ranges = self._check_ranges(value)

    def prepare(self, positions: np.ndarray, normals: np.ndarray, range_mm: float,
                n_samples: int = 20) -> int:
        """Compute the bricks that a search within ``+-range_mm`` from ``positions`` reads
        (feature preparation up front); returns how many were computed."""
        unit = _unit(_as_points(normals, "normals"))
        return self.bricks.ensure_lines(_as_points(positions, "positions"), unit,
                                        self._line_offsets(search_offsets(range_mm,
                                                                          n_samples)))

    def _line_offsets(self, offsets: np.ndarray) -> np.ndarray:
        """Every offset along the normal that candidates at ``offsets`` read."""
        offsets = np.asarray(offsets, dtype=float)
        if not self.directional:
            return offsets
        return np.concatenate([offsets, offsets - self.side_mm, offsets + self.side_mm])

    def _check_ranges(self, ranges) -> np.ndarray:
        ranges = np.asarray(ranges, dtype=float)
        if ranges.shape != (self.n_features, 2):
            raise ImageError(f"ranges must have shape ({self.n_features}, 2), got "
                             f"{ranges.shape}")
        return ranges

    def learn_ranges(self, points: np.ndarray, normals: np.ndarray, half_width_mm: float,
                     n_steps: int = 9) -> np.ndarray:
        """Set (and return) ``ranges`` (F, 2) from the 1st / 99th percentiles of the raw
        features at ``points + t n``, ``t`` in ``[-half_width_mm, half_width_mm]`` (LPS mm),
        i.e. in a band around a template placed in this image."""
        points = _as_points(points, "points")
        unit = _unit(_as_points(normals, "normals"))
        t = np.linspace(-half_width_mm, half_width_mm, int(n_steps))
        cand = (points[:, None, :] + t[None, :, None] * unit[:, None, :])
        raw = self.raw_at(cand.reshape(-1, 3), np.repeat(unit, len(t), axis=0))
        raw = raw[np.all(np.isfinite(raw), axis=1)]
        if len(raw) < 10:
            raise ImageError("the band around the template holds fewer than 10 points "
                             "inside the image; place the template in the image first")
        self.ranges = self._check_ranges(np.stack([np.percentile(raw, 1.0, axis=0),
                                                   np.percentile(raw, 99.0, axis=0)], axis=1))
        return self.ranges

    def raw_at(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Unnormalised features (P, F) at LPS points (P, 3) mm; NaN outside the volume.

        The directional features need ``normals`` (P, 3) (unit or not)."""
        points = _as_points(points, "points")
        means = self.bricks.sample_lines(points, np.zeros_like(points), np.zeros(1))
        raw = self._raw(means[:, 0, :])
        if not self.directional:
            return raw
        if normals is None:
            raise ImageError("directional moment features need the normals at the points")
        unit = _unit(_as_points(normals, "normals"))
        side = self.bricks.sample_lines(points, unit, np.array([-self.side_mm, self.side_mm]),
                                        n_channels=1)[:, :, 0] + self._shift
        return np.concatenate([raw, side], axis=1)

    def _raw(self, means: np.ndarray) -> np.ndarray:
        feats = moments_from_means(means)
        feats[..., 0::3] += self._shift
        return feats

    def normalise(self, raw: np.ndarray) -> np.ndarray:
        """Raw features (..., F) -> [0, 1] with this image's ``ranges`` (NaN stays NaN)."""
        lo, hi = self.ranges[:, 0], self.ranges[:, 1]
        width = hi - lo
        scaled = (raw - lo) / np.where(width > 1e-12 * (1 + np.abs(hi)), width, np.inf)
        return np.clip(scaled, 0.0, 1.0)

    def at(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Features (P, F) in [0, 1] at LPS points (P, 3) mm; NaN rows outside the volume."""
        return self.normalise(self.raw_at(points, normals))

    def reference(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """Reference feature vectors (N, F); the nine moments are rotation invariant, the
        directional features need ``normals``."""
        return self.at(points, normals)

    def _check(self, ref: np.ndarray) -> None:
        if ref.shape[1] != self.n_features:
            raise ImageError(f"histogram-moment reference features must be "
                             f"(N, {self.n_features}), got {ref.shape}")

    def _similarities(self, positions, normals, offsets, ref):
        """(N, S) similarities, one fused numba pass (interpolate, features, product)."""
        self._check(ref)
        lo, hi = self.ranges[:, 0], self.ranges[:, 1]
        width = hi - lo
        scale = np.where(width > 1e-12 * (1 + np.abs(hi)), 1.0 / np.where(width > 0, width, 1),
                         0.0)
        positions = np.ascontiguousarray(positions, dtype=np.float64)
        normals = np.ascontiguousarray(normals, dtype=np.float64)
        offsets = np.ascontiguousarray(offsets, dtype=np.float64)
        ref = np.ascontiguousarray(ref, dtype=np.float64)
        lo = np.ascontiguousarray(lo)
        b = self.bricks

        def run(p, n, r):
            out = np.empty((len(p), len(offsets)))
            missing = np.zeros(len(p), dtype=np.uint8)
            _moment_similarity_kernel(b.pool, b.table, *b.shape, b.inv, p, n, offsets, r, lo,
                                      scale, self._shift, self.side_mm, out, missing)
            return out, missing

        out, missing = run(positions, normals, ref)
        if missing.any():  # the surface moved out of the band: extend it, redo those rows
            rows = np.flatnonzero(missing)
            b.ensure_lines(positions[rows], normals[rows], self._line_offsets(offsets))
            out[rows] = run(positions[rows], normals[rows], ref[rows])[0]
        return out

    def similarities_reference(self, positions, normals, offsets, ref):
        """Slow reference of the fused kernel: :meth:`at` at every candidate, then the product."""
        self._check(ref)
        cand = positions[:, None, :] + np.asarray(offsets)[None, :, None] * normals[:, None, :]
        nrm = np.repeat(normals, len(offsets), axis=0)
        feats = self.at(cand.reshape(-1, 3), nrm).reshape(len(positions), len(offsets),
                                                          self.n_features)
        return np.prod(1.0 - np.abs(ref[:, None, :] - feats), axis=2)


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.maximum(np.linalg.norm(v, axis=1), 1e-12)[:, None]


# ---------------------------------------------------------------------------------------
# Intensity profiles
# ---------------------------------------------------------------------------------------


def normalised_cross_correlation(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """NCC over the last axis (broadcasting): ``<a - ā, b - b̄> / (|a - ā| |b - b̄|)``.

    0 where either profile is flat; NaN propagates.
    """
    a = a - a.mean(axis=-1, keepdims=True)
    b = b - b.mean(axis=-1, keepdims=True)
    num = (a * b).sum(axis=-1)
    den = np.sqrt((a * a).sum(axis=-1) * (b * b).sum(axis=-1))
    ncc = np.where(den > 1e-12, num / np.where(den > 1e-12, den, 1.0), 0.0)
    return np.where(np.isnan(num) | np.isnan(den), np.nan, ncc)


class IntensityProfileFeatures(_NormalSearch):
    """Intensities at ``n_samples`` points evenly spread over ``length_mm`` along the normal,
    centred on the point (from inside, ``-n``, to outside, ``+n``), compared by NCC.

    ``sigma_mm`` > 0 pre-smooths the volume with a Gaussian (mm, per axis) once.
    """

    def __init__(self, volume: Volume, n_samples: int = 11, length_mm: float = 10.0, *,
                 sigma_mm: float = 0.0) -> None:
        if not isinstance(volume, Volume):
            raise ImageError(f"IntensityProfileFeatures needs a Volume, got {type(volume)}")
        if int(n_samples) < 3 or not (length_mm > 0):
            raise ImageError(f"profiles need n_samples >= 3 and length_mm > 0 "
                             f"(got {n_samples}, {length_mm})")
        self.volume = volume
        self.n_samples = int(n_samples)
        self.length_mm = float(length_mm)
        self.profile_offsets = np.linspace(-length_mm / 2, length_mm / 2, self.n_samples)
        data = volume.data.astype(np.float32)
        if sigma_mm > 0:
            data = ndimage.gaussian_filter(data, sigma_mm / volume.spacing, mode="nearest")
        self.stack = np.ascontiguousarray(data[..., None])
        self._inv = np.linalg.inv(volume.affine)

    def _profiles(self, points: np.ndarray, normals: np.ndarray, offsets: np.ndarray):
        """Profiles (N, S, L) for candidate offsets (S,) along unit normals."""
        t = offsets[:, None] + self.profile_offsets[None, :]  # (S, L)
        vals = sample_lines(self.stack, self._inv, points, normals, t.ravel())
        return vals.reshape(len(points), len(offsets), self.n_samples)

    def reference(self, points: np.ndarray, normals: np.ndarray) -> np.ndarray:
        """Reference profiles (N, n_samples); NaN where a sample falls outside the volume."""
        points = _as_points(points, "points")
        normals = _as_points(normals, "normals")
        unit = normals / np.maximum(np.linalg.norm(normals, axis=1), 1e-12)[:, None]
        return self._profiles(points, unit, np.zeros(1))[:, 0, :]

    def _check(self, ref: np.ndarray) -> None:
        if ref.shape[1] != self.n_samples:
            raise ImageError(f"profile reference features must be (N, {self.n_samples}), "
                             f"got {ref.shape}")

    def _similarities(self, positions, normals, offsets, ref):
        """(N, S) NCC, one fused numba pass (sample the profile, correlate)."""
        self._check(ref)
        centred = ref - ref.mean(axis=1, keepdims=True)
        norm = np.sqrt((centred * centred).sum(axis=1))
        unit = centred / np.where(norm > 0, norm, 1.0)[:, None]
        out = np.empty((len(positions), len(offsets)))
        _profile_ncc_kernel(self.stack, self._inv, np.ascontiguousarray(positions),
                            np.ascontiguousarray(normals), np.ascontiguousarray(offsets),
                            self.profile_offsets, np.ascontiguousarray(unit), norm, out)
        return out

    def similarities_reference(self, positions, normals, offsets, ref):
        """Slow reference of the fused kernel: sample all profiles, then NumPy NCC."""
        self._check(ref)
        return normalised_cross_correlation(ref[:, None, :],
                                            self._profiles(positions, normals, offsets))


EDGE_STEP_VOXELS = 0.5  # the edge search samples the line every half voxel (or finer)


class HounsfieldEdgeFeatures:
    """CT bone edges from an intensity model (nothing learnt from a reference image).

    Hounsfield units are absolute across scans, so the bone surface of a CT is where the
    intensity, going outward along the normal, falls through ``level_hu`` (default 200 HU,
    between cortex, 300-1500, and soft tissue, 0-100). :meth:`search` samples the line
    ``x_i + u n_i`` (trilinear, every ``EDGE_STEP_VOXELS`` x the finest voxel or finer) over
    ``u`` in ``[-R - w, R + w]`` (``w`` = one coarsest voxel, ``R = max(r, w / 2)``) and
    takes the outward crossing ``I(u_k) >= level > I(u_k+1)`` nearest to ``u = 0`` with
    ``|t| <= R``, located linearly between the two samples:
    ``t = u_k + (I(u_k) - level) / (I(u_k) - I(u_k+1)) du``. The similarity of a match is 1
    (a crossing), of a vertex without one 0; at ``r = 0`` (the verdict's score) it says
    whether the vertex lies within half a voxel of an edge. Why not the learnt features for
    another person's CT: at a template laid onto the truth (0.1-0.3 mm), the learnt
    moments' goals fell 1.4-2.3 mm from the truth surface, this model's 0.4-0.7 mm (issue 15
    trace, ``benchmarks/trace_cross_scan.py``).
    """

    def __init__(self, volume: Volume, level_hu: float = 200.0) -> None:
        if not isinstance(volume, Volume):
            raise ImageError(f"HounsfieldEdgeFeatures needs a Volume, got {type(volume)}")
        if not np.isfinite(level_hu):
            raise ImageError(f"edge level must be finite (HU), got {level_hu}")
        self.volume = volume
        self.level_hu = float(level_hu)
        self.stack = np.ascontiguousarray(np.asarray(volume.data, np.float32)[..., None])
        self._inv = np.linalg.inv(volume.affine)
        self.step_mm = EDGE_STEP_VOXELS * float(volume.spacing.min())
        self.width_mm = float(volume.spacing.max())

    def reference(self, points: np.ndarray, normals: np.ndarray | None = None) -> np.ndarray:
        """No reference features (an intensity model): a (N, 0) placeholder."""
        return np.zeros((len(_as_points(points, "points")), 0))

    def _window(self, range_mm: float) -> float:
        return max(float(range_mm), 0.5 * self.width_mm)

    def _line(self, range_mm: float, n_samples: int) -> np.ndarray:
        reach = self._window(range_mm) + self.width_mm
        step = min(self.step_mm, 2.0 * float(range_mm) / max(int(n_samples) - 1, 1)
                   if range_mm > 0 else self.step_mm)
        m = int(np.ceil(2.0 * reach / step)) + 1
        return np.linspace(-reach, reach, m)

    def search(self, positions: np.ndarray, normals: np.ndarray,
               reference_features: np.ndarray | None = None, *, range_mm: float,
               n_samples: int = 20, threshold: float = 0.2, refine: bool = True
               ) -> ImageMatches:
        """The outward ``level_hu`` crossing nearest each vertex within ``+-range_mm``
        (class docstring); ``n_samples`` only caps the sample step at the candidates'
        spacing, ``threshold`` and ``refine`` are kept for the shared interface (the
        crossing is always located sub-sample). Vectorised over all vertices x samples."""
        positions = _as_points(positions, "positions")
        normals = _as_points(normals, "normals")
        if normals.shape != positions.shape:
            raise ImageError(f"search: positions {positions.shape} and normals "
                             f"{normals.shape} must have the same N")
        if not (np.isfinite(range_mm) and range_mm >= 0):
            raise ImageError(f"search needs range_mm >= 0, got {range_mm}")
        length = np.linalg.norm(normals, axis=1)
        ok = length > 1e-12
        unit = normals / np.where(ok, length, 1.0)[:, None]
        u = self._line(range_mm, n_samples)
        vals = sample_lines(self.stack, self._inv, positions, unit, u)[:, :, 0]
        inside, outside = vals[:, :-1], vals[:, 1:]
        with np.errstate(invalid="ignore", divide="ignore"):
            frac = (inside - self.level_hu) / (inside - outside)
            t = u[:-1] + frac * (u[1] - u[0])
        cross = ((inside >= self.level_hu) & (outside < self.level_hu)
                 & (np.abs(t) <= self._window(range_mm) + 1e-12))
        dist = np.where(cross, np.abs(t), np.inf)
        best = np.argmin(dist, axis=1)
        rows = np.arange(len(positions))
        valid = np.isfinite(dist[rows, best]) & ok
        t_best = np.where(valid, t[rows, best], 0.0)
        displacement = t_best[:, None] * unit
        similarity = valid.astype(float)
        return ImageMatches(displacement, valid & (similarity > threshold), similarity)

    def search_reference(self, positions: np.ndarray, normals: np.ndarray, *,
                         range_mm: float, n_samples: int = 20) -> tuple[np.ndarray, np.ndarray]:
        """Slow reference of :meth:`search`: (offset (N,) NaN where none, found (N,)), one
        vertex and one sample pair at a time."""
        u = self._line(range_mm, n_samples)
        offsets = np.full(len(positions), np.nan)
        for i, (p, n) in enumerate(zip(positions, normals, strict=True)):
            n = n / np.linalg.norm(n)
            vals = [trilinear(self.stack, self.volume.world_to_index(p + x * n)[None])[0, 0]
                    for x in u]
            for k in range(len(u) - 1):
                a, b = vals[k], vals[k + 1]
                if a >= self.level_hu > b:
                    t = u[k] + (a - self.level_hu) / (a - b) * (u[k + 1] - u[k])
                    if (abs(t) <= self._window(range_mm) + 1e-12
                            and not abs(t) >= abs(offsets[i])):
                        offsets[i] = t
        return offsets, np.isfinite(offsets)


class ImageCorrespondences:
    """The registration's ``correspondences`` callable for an image target.

    ``__call__(positions (N, 3), progress in [0, 1]) -> ImageMatches``: vertex normals of
    the current template surface (``faces``), then :meth:`ImageFeatures.search` with the
    half-range ``range_fn(progress)`` (mm) when given, else a range shrinking linearly from
    ``range_start_mm`` to ``range_end_mm`` as ``progress`` goes from 0 to 1 (paper, section
    4.3: 20 samples, 20 mm down to 5 mm). ``refine``: sub-sample refinement of the best
    offset (:func:`refine_offsets`).
    """

    def __init__(self, features: ImageFeatures, reference_features: np.ndarray,
                 faces: np.ndarray, *, range_start_mm: float = 20.0, range_end_mm: float = 5.0,
                 n_samples: int = 20, threshold: float = 0.2, range_fn=None,
                 refine: bool = True) -> None:
        self.features = features
        self.reference_features = np.asarray(reference_features, dtype=float)
        self.faces = np.asarray(faces, dtype=np.int64)
        self.range_start_mm = float(range_start_mm)
        self.range_end_mm = float(range_end_mm)
        self.n_samples = int(n_samples)
        self.threshold = float(threshold)
        self.range_fn = range_fn
        self.refine = bool(refine)

    def range_at(self, progress: float) -> float:
        """Search half-range (mm) at ``progress`` in [0, 1]."""
        if self.range_fn is not None:
            return float(self.range_fn(progress))
        p = min(max(float(progress), 0.0), 1.0)
        return self.range_start_mm + p * (self.range_end_mm - self.range_start_mm)

    def __call__(self, positions: np.ndarray, progress: float = 0.0) -> ImageMatches:
        from ..geometry.mesh import vertex_normals

        positions = _as_points(positions, "positions")
        normals = vertex_normals(positions, self.faces)
        return self.features.search(positions, normals, self.reference_features,
                                    range_mm=self.range_at(progress), n_samples=self.n_samples,
                                    threshold=self.threshold, refine=self.refine)


def oriented_edge_points(volume: Volume, vertices: np.ndarray, faces: np.ndarray
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(points (K, 3) mm, unit outward normals (K, 3)) of an iso-surface of ``volume``
    (marching cubes: ``vertices``, ``faces``), each normal turned to point down the
    intensity, ``I(p - h m) >= I(p + h m)`` with ``h`` half the finest voxel: out of the
    bone for a CT level. Points whose mesh normal vanishes are dropped."""
    from ..geometry.mesh import vertex_normals

    p = _as_points(vertices, "vertices")
    m = vertex_normals(p, np.asarray(faces, np.int64))
    ok = np.linalg.norm(m, axis=1) > 0.5
    p, m = p[ok], m[ok]
    h = 0.5 * float(volume.spacing.min())
    down = volume.sample(p - h * m) >= volume.sample(p + h * m)
    return p, np.where(down[:, None], m, -m)


class TwoWayEdgeCorrespondences:
    """CT edge correspondences from the target's own bone edge as well, the image analogue
    of the surface target's closest points (:mod:`skelmorph.correspond.surface`).

    ``inner`` (:class:`ImageCorrespondences` over :class:`HounsfieldEdgeFeatures`) searches
    each template vertex's normal line; the target's bone edge, ``points`` ``p_k`` with
    outward ``normals`` ``m_k`` (:func:`oriented_edge_points` of its ``level_hu``
    iso-surface), adds what that line cannot see. Per call, ``r`` = the level's half-range
    (``inner.range_at``), ``n`` the current template's normals:

    * forward ``f_i``: the normal line's crossing; with ``closest``, for a vertex without
      one (its line lies in soft tissue: a template process longer than the target's, or
      never leaves bone) the closest edge point within ``r`` whose normal agrees,
      ``m_k . n_i >= normal_min`` (among the ``neighbours`` nearest), as a closest point
      on a surface would be: an overhanging process is drawn back onto the bone;
    * backward ``b_i`` (``beta`` not None): each edge point within ``r`` of the current
      surface, closest point ``z_k`` on triangle ``t`` (barycentric ``w``), normals
      agreeing (``m_k . n_t >= normal_min``), gives ``p_k - z_k`` to ``t``'s corners with
      weights ``w``, averaged per vertex; blended by
      :func:`skelmorph.correspond.surface.blend_both_ways`: ``(1 - beta) f_i + beta b_i``
      where both exist, else the one that does. Off by default in :func:`skelmorph.
      segment.segment` (``[segment] edge_blend < 0``): on the 1.5 mm CT pairs with a T12
      target its edge points on the ribs beside the processes pulled the template onto
      them (issue 15, session 11: ts3 L1 -> T12 0.94 -> 1.69 mm with it, 0.82 without).

    Matches keep ``displacement`` (mm), ``valid``, ``similarity`` (1 matched, 0 not); the
    gate, leash and fill-in of :class:`skelmorph.segment.RobustCorrespondences` follow.
    """

    def __init__(self, inner: ImageCorrespondences, points: np.ndarray, normals: np.ndarray,
                 *, closest: bool = True, beta: float | None = None, normal_min: float = 0.5,
                 neighbours: int = 8) -> None:
        from scipy.spatial import cKDTree

        self.inner = inner
        self.faces = inner.faces
        self.points = _as_points(points, "points")
        self.normals = _as_points(normals, "normals")
        if self.normals.shape != self.points.shape:
            raise ImageError(f"edge points {self.points.shape} and normals "
                             f"{self.normals.shape} differ")
        self.closest = bool(closest)
        self.beta = None if beta is None else float(beta)
        self.normal_min = float(normal_min)
        self.neighbours = int(neighbours)
        self.tree = cKDTree(self.points) if len(self.points) else None

    @property
    def range_fn(self):
        return self.inner.range_fn

    def range_at(self, progress: float) -> float:
        return self.inner.range_at(progress)

    def closest_forward(self, positions: np.ndarray, normals: np.ndarray, range_mm: float
                        ) -> tuple[np.ndarray, np.ndarray]:
        """(goal (N, 3) mm, found (N,)): each vertex's closest edge point within
        ``range_mm`` among its ``neighbours`` nearest whose normal agrees."""
        n = len(positions)
        goal, found = np.array(positions, float), np.zeros(n, bool)
        if self.tree is None or n == 0:
            return goal, found
        k = min(self.neighbours, len(self.points))
        dist, idx = self.tree.query(positions, k=k, distance_upper_bound=range_mm)
        dist, idx = dist.reshape(n, k), idx.reshape(n, k)
        near = np.isfinite(dist)
        safe = np.where(near, idx, 0)
        agree = near & (np.einsum("nkj,nj->nk", self.normals[safe], normals)
                        >= self.normal_min)
        found = agree.any(axis=1)
        first = np.argmax(agree, axis=1)  # nearest first: cKDTree sorts by distance
        rows = np.arange(n)
        goal[found] = self.points[safe[rows, first]][found]
        return goal, found

    def backward(self, positions: np.ndarray, range_mm: float):
        """Closest points on the current template (faces) of the edge points within
        ``range_mm`` and ``ok`` (K,): found, and normals agreeing."""
        from ..geometry.closest import TriangleBVH
        from ..geometry.mesh import face_normals

        hit = TriangleBVH(positions, self.faces).query(self.points, max_distance=range_mm)
        fn = face_normals(positions, self.faces)
        face = np.where(hit.face >= 0, hit.face, 0)
        ok = (hit.face >= 0) & (np.einsum("kj,kj->k", self.normals, fn[face])
                                >= self.normal_min)
        return hit, ok

    def __call__(self, positions: np.ndarray, progress: float = 0.0) -> ImageMatches:
        from ..geometry.mesh import vertex_normals
        from .surface import blend_both_ways

        positions = _as_points(positions, "positions")
        r = self.range_at(progress)
        m = self.inner(positions, progress)
        fwd = positions + np.asarray(m.displacement, float)
        fok = np.asarray(m.valid, bool).copy()
        miss = ~fok
        if self.closest and miss.any():
            normals = vertex_normals(positions, self.faces)
            goal, found = self.closest_forward(positions[miss], normals[miss], r)
            fwd[miss] = goal
            fok[np.flatnonzero(miss)[found]] = True
        if self.beta is None:
            disp = np.where(fok[:, None], fwd - positions, 0.0)
            return ImageMatches(disp, fok, fok.astype(float))
        hit, bok = self.backward(positions, r)
        bary = np.where(bok[:, None], hit.barycentric, 0.0)
        disp, valid = blend_both_ways(positions, fwd, fok, self.points, hit.points,
                                      np.where(bok, hit.face, 0), bary, bok, self.faces,
                                      self.beta)
        return ImageMatches(disp, valid, valid.astype(float))
