"""Derived image channels stored in bricks that are computed on demand (a narrow band).

A channel-last volume ``(I, J, K, C)`` of derived features (e.g. ball means of ``I`` and
``I^2``) is split into bricks of ``B^3 = 8^3`` voxels. :class:`BrickVolume` keeps a table
``(ceil(I/B), ceil(J/B), ceil(K/B))`` of slots (-1: not computed yet) into a pool
``(slots, B, B, B, C)`` float32. Before a search, :meth:`BrickVolume.ensure_lines` marks
every brick holding a trilinear corner of one of the search's samples
``positions[n] + offsets[t] * directions[n]`` (mm) and computes only the missing ones
(``fill(bricks, slots, pool)``, one call for all of them): features exist only in the
band the search visits around the current surface, extended lazily as it moves, never in
the whole volume. The pool's brick-major layout also keeps the samples of one normal in a
few contiguous 12 KB blocks (the whole-volume channel-last stack strides over MBs).

:func:`brick_interpolate` is the trilinear read for numba kernels; :meth:`sample_lines`
its NumPy-facing driver; :func:`dense_to_bricks` fills the pool from a whole-volume stack
(the reference path the tests compare with).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np
from numba import njit, prange

BRICK_BITS = 3
BRICK = 1 << BRICK_BITS  # voxels per brick side
_MASK = BRICK - 1


@njit(inline="always")
def brick_interpolate(flat, n_ch, table, n_i, n_j, n_k, x, y, z, out, row, n_c):
    """Trilinear value of channels ``0 .. n_c - 1`` at continuous index (x, y, z) into
    ``out[row, :n_c]``; NaN outside the voxel-centre box ``[0, n-1]``. ``flat`` is the
    pool ``(slots, B, B, B, n_ch)`` as one C-ordered vector (one index per read). Returns
    False (and writes NaN) when a corner lies in a brick not computed yet."""
    if not (0.0 <= x <= n_i - 1 and 0.0 <= y <= n_j - 1 and 0.0 <= z <= n_k - 1):
        for c in range(n_c):
            out[row, c] = np.nan
        return True
    i0 = min(int(x), n_i - 2)
    j0 = min(int(y), n_j - 2)
    k0 = min(int(z), n_k - 2)
    fx, fy, fz = x - i0, y - j0, z - k0
    gx, gy, gz = 1.0 - fx, 1.0 - fy, 1.0 - fz
    li, lj, lk = i0 & _MASK, j0 & _MASK, k0 & _MASK
    sk = n_ch  # strides of the pool in the flat vector
    sj = BRICK * sk
    si = BRICK * sj
    if li < _MASK and lj < _MASK and lk < _MASK:  # the 8 corners in one brick (67 %)
        slot = table[i0 >> BRICK_BITS, j0 >> BRICK_BITS, k0 >> BRICK_BITS]
        if slot < 0:
            for c in range(n_c):
                out[row, c] = np.nan
            return False
        w000, w001, w010, w011 = gx * gy * gz, gx * gy * fz, gx * fy * gz, gx * fy * fz
        w100, w101, w110, w111 = fx * gy * gz, fx * gy * fz, fx * fy * gz, fx * fy * fz
        base = slot * BRICK * si + li * si + lj * sj + lk * sk
        for c in range(n_c):
            p = base + c
            out[row, c] = (w000 * flat[p] + w001 * flat[p + sk]
                           + w010 * flat[p + sj] + w011 * flat[p + sj + sk]
                           + w100 * flat[p + si] + w101 * flat[p + si + sk]
                           + w110 * flat[p + si + sj] + w111 * flat[p + si + sj + sk])
        return True
    for c in range(n_c):
        out[row, c] = 0.0
    for corner in range(8):  # corners across brick borders: one slot each
        di = corner >> 2
        dj = (corner >> 1) & 1
        dk = corner & 1
        i, j, k = i0 + di, j0 + dj, k0 + dk
        w = (fx if di else gx) * (fy if dj else gy) * (fz if dk else gz)
        slot = table[i >> BRICK_BITS, j >> BRICK_BITS, k >> BRICK_BITS]
        if slot < 0:
            for c in range(n_c):
                out[row, c] = np.nan
            return False
        base = slot * BRICK * si + (i & _MASK) * si + (j & _MASK) * sj + (k & _MASK) * sk
        for c in range(n_c):
            out[row, c] += w * flat[base + c]
    return True


@njit(inline="always")
def line_index(inv, positions, directions, n, t):
    """Continuous voxel index of ``positions[n] + t * directions[n]`` (mm) by the 4x4 ``inv``."""
    px = positions[n, 0] + t * directions[n, 0]
    py = positions[n, 1] + t * directions[n, 1]
    pz = positions[n, 2] + t * directions[n, 2]
    return (inv[0, 0] * px + inv[0, 1] * py + inv[0, 2] * pz + inv[0, 3],
            inv[1, 0] * px + inv[1, 1] * py + inv[1, 2] * pz + inv[1, 3],
            inv[2, 0] * px + inv[2, 1] * py + inv[2, 2] * pz + inv[2, 3])


@njit(parallel=True, cache=True)
def _mark_lines(inv, positions, directions, offsets, n_i, n_j, n_k, mark):
    """``mark[brick] = 1`` for every brick holding a trilinear corner of a sample."""
    for n in prange(positions.shape[0]):
        for t in range(offsets.shape[0]):
            x, y, z = line_index(inv, positions, directions, n, offsets[t])
            if not (0.0 <= x <= n_i - 1 and 0.0 <= y <= n_j - 1 and 0.0 <= z <= n_k - 1):
                continue
            i0 = min(int(x), n_i - 2)
            j0 = min(int(y), n_j - 2)
            k0 = min(int(z), n_k - 2)
            for bi in range(i0 >> BRICK_BITS, ((i0 + 1) >> BRICK_BITS) + 1):
                for bj in range(j0 >> BRICK_BITS, ((j0 + 1) >> BRICK_BITS) + 1):
                    for bk in range(k0 >> BRICK_BITS, ((k0 + 1) >> BRICK_BITS) + 1):
                        mark[bi, bj, bk] = 1  # same value from every thread: benign


@njit(parallel=True, cache=True)
def _sample_kernel(pool, table, n_i, n_j, n_k, inv, positions, directions, offsets, n_c,
                   out):
    n_t = offsets.shape[0]
    flat = pool.reshape(-1)
    n_ch = pool.shape[4]
    for n in prange(positions.shape[0]):
        for t in range(n_t):
            x, y, z = line_index(inv, positions, directions, n, offsets[t])
            brick_interpolate(flat, n_ch, table, n_i, n_j, n_k, x, y, z, out, n * n_t + t,
                              n_c)


class BrickVolume:
    """A ``shape + (n_channels,)`` float32 volume computed brick by brick on demand.

    ``fill(bricks (M, 3) int64, slots (M,) int64, pool)`` must write the channels of the
    voxels ``bricks[m] * B + (0..B-1)^3`` into ``pool[slots[m]]`` (voxels beyond
    ``shape`` in border bricks are never read). ``world_to_index`` (4x4) maps LPS mm to
    continuous voxel indices. ``compute_s`` / ``n_computed`` count the work done.
    """

    def __init__(self, shape: tuple[int, int, int], n_channels: int,
                 fill: Callable[[np.ndarray, np.ndarray, np.ndarray], None],
                 world_to_index: np.ndarray) -> None:
        self.shape = tuple(int(s) for s in shape)
        self.n_channels = int(n_channels)
        self.fill = fill
        self.inv = np.ascontiguousarray(world_to_index, dtype=np.float64)
        grid = tuple(-(-s // BRICK) for s in self.shape)
        self.table = np.full(grid, -1, dtype=np.int64)
        self.pool = np.empty((0, BRICK, BRICK, BRICK, self.n_channels), dtype=np.float32)
        self.n_computed = 0
        self.compute_s = 0.0

    @property
    def n_bricks(self) -> int:
        """Bricks of the whole volume (computed or not)."""
        return int(self.table.size)

    def ensure_bricks(self, bricks: np.ndarray) -> int:
        """Compute the bricks (M, 3) not computed yet; returns how many were computed."""
        bricks = np.asarray(bricks, dtype=np.int64).reshape(-1, 3)
        if len(bricks):
            bricks = bricks[self.table[tuple(bricks.T)] < 0]
            bricks = np.unique(bricks, axis=0)
        if not len(bricks):
            return 0
        t0 = time.perf_counter()
        start = self.n_computed
        need = start + len(bricks)
        if need > len(self.pool):  # grow geometrically (amortised copies)
            grown = np.empty((max(need, 2 * len(self.pool), 64),) + self.pool.shape[1:],
                             dtype=np.float32)
            grown[:start] = self.pool[:start]
            self.pool = grown
        slots = np.arange(start, need, dtype=np.int64)
        self.fill(bricks, slots, self.pool)
        self.table[tuple(bricks.T)] = slots
        self.n_computed = need
        self.compute_s += time.perf_counter() - t0
        return len(bricks)

    def ensure_lines(self, positions: np.ndarray, directions: np.ndarray,
                     offsets: np.ndarray) -> int:
        """Compute every missing brick that a trilinear sample at ``positions[n] +
        offsets[t] * directions[n]`` (mm) reads; returns how many were computed."""
        positions = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
        directions = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
        offsets = np.ascontiguousarray(offsets, dtype=np.float64).ravel()
        mark = np.zeros(self.table.shape, dtype=np.uint8)
        _mark_lines(self.inv, positions, directions, offsets, *self.shape, mark)
        return self.ensure_bricks(np.argwhere(mark & (self.table < 0)))

    def sample_lines(self, positions: np.ndarray, directions: np.ndarray,
                     offsets: np.ndarray, n_channels: int | None = None) -> np.ndarray:
        """Trilinear samples (N, T, C) float64 at ``positions[n] + offsets[t] *
        directions[n]`` (mm), computing the bricks they need; NaN outside the volume."""
        positions = np.ascontiguousarray(positions, dtype=np.float64).reshape(-1, 3)
        directions = np.ascontiguousarray(directions, dtype=np.float64).reshape(-1, 3)
        offsets = np.ascontiguousarray(offsets, dtype=np.float64).ravel()
        n_c = self.n_channels if n_channels is None else int(n_channels)
        self.ensure_lines(positions, directions, offsets)
        out = np.empty((len(positions) * len(offsets), n_c), dtype=np.float64)
        _sample_kernel(self.pool, self.table, *self.shape, self.inv, positions, directions,
                       offsets, n_c, out)
        return out.reshape(len(positions), len(offsets), n_c)


def dense_to_bricks(stack: np.ndarray) -> Callable[[np.ndarray, np.ndarray, np.ndarray], None]:
    """A ``fill`` that copies bricks out of a whole-volume stack (I, J, K, C)."""
    stack = np.asarray(stack, dtype=np.float32)
    n = np.array(stack.shape[:3])
    padded_shape = -(-n // BRICK) * BRICK
    padded = np.zeros(tuple(padded_shape) + stack.shape[3:], dtype=np.float32)
    padded[: n[0], : n[1], : n[2]] = stack
    g = padded_shape // BRICK
    view = padded.reshape(g[0], BRICK, g[1], BRICK, g[2], BRICK, -1).transpose(
        0, 2, 4, 1, 3, 5, 6)

    def fill(bricks: np.ndarray, slots: np.ndarray, pool: np.ndarray) -> None:
        pool[slots] = view[tuple(bricks.T)]

    return fill
