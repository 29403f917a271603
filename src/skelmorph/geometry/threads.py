"""How many threads a numba ``prange`` kernel gets: one for small work.

A parallel region costs a wake-up and a barrier of every worker thread. On a quiet
machine that is tens of microseconds; on a busy one (more runnable processes than
cores) a worker may wait a whole scheduler slice: a closest-point query of 100 points
(inside a 40k-face sphere) measured 8.0 ms on two threads against 1.2 ms on one, and the
warm demo's CPU time fell from 21.8 to 14.2 s (2-core machine, load ~3.7-4.9,
2026-12-16). Kernels whose items are independent (no reduction across the ``prange``)
give bit-identical results on any number of threads, so small calls of those run on the
calling thread alone.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

import numba as nb

#: Items (query points, rows) below which an independent-items kernel runs on one thread.
SERIAL_BELOW = 2048


@contextmanager
def threads_for(n_items: int, serial_below: int = SERIAL_BELOW) -> Iterator[int]:
    """Within the block, numba kernels run on one thread when ``n_items < serial_below``
    (else on all of numba's threads); yields the thread count used. Only for kernels whose
    ``prange`` items are independent: their results do not depend on the thread count."""
    before = nb.get_num_threads()
    if n_items >= serial_below or before == 1:
        yield before
        return
    nb.set_num_threads(1)
    try:
        yield 1
    finally:
        nb.set_num_threads(before)
