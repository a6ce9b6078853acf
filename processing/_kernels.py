"""Compiled per-pixel kernels (numba), imported lazily by the functions that use them.

Why numba here: temporal unwrapping is one short recurrence per pixel over all
period maps. As whole-array numpy/OpenCV passes it costs six passes per map
(34 ms for 9 maps at 1280x1024 on 2 cores, measured); one pass that reads each
map once, vectorised along a row and parallel over rows, costs 9 ms, close to
the 7 ms it takes merely to read the 94 MB of input on this machine
(``benchmarks/bench_core.py``).
"""

from __future__ import annotations

import numba
import numpy as np
from numba import njit, prange

# OpenMP first: it is safe to call from several threads (a GUI worker and the main
# thread), and it avoids the warning numba gives for an older TBB on the machine.
numba.config.THREADING_LAYER_PRIORITY = ["omp", "tbb", "workqueue"]

_TWO_PI = 2.0 * np.pi
_INV_2PI = 1.0 / _TWO_PI


@njit(parallel=True, cache=True)
def temporal_unwrap_kernel(maps, mask, ratios, d_cycles, inv_thr, cut_cycles,
                           out_phase, out_order, out_ambiguous):  # pragma: no cover - compiled
    """Hierarchical temporal unwrapping, see :func:`fringescan.processing.unwrap.unwrap_temporal`.

    ``maps`` is a tuple of n (H, W) float64 C-contiguous wrapped phases (coarse
    first); ``mask`` (H, W) bool; ``ratios`` (n-1,) period ratios; ``d_cycles``
    the shift of the coarsest map's cut (cycles); ``inv_thr`` (n-1,) inverse
    ambiguity thresholds (per cycle); ``cut_cycles`` the distance to the cut
    below which a pixel is flagged (0: no check). Writes the outputs in place.
    """
    n = len(maps)
    H, W = out_phase.shape
    for r in prange(H):
        c = np.empty(W)
        k = np.empty(W)
        res = np.zeros(W)
        row0 = maps[0][r]
        for col in range(W):
            f = row0[col] * _INV_2PI
            kk = np.floor(f + d_cycles)
            c[col] = f - kk  # coarsest phase made absolute, in cycles
            k[col] = -kk  # fringe order of the coarsest map itself (n == 1)
            if not mask[r, col]:
                c[col] = np.nan
        if cut_cycles > 0:
            for col in range(W):
                t = c[col] + d_cycles
                if min(t, 1.0 - t) < cut_cycles:
                    res[col] = 2.0
        for i in range(1, n):
            ratio = ratios[i - 1]
            inv = inv_thr[i - 1]
            row = maps[i][r]
            for col in range(W):
                m = row[col] * _INV_2PI
                t = c[col] * ratio - m  # Eq. 3.24: scaled reference minus wrapped phase
                kk = np.rint(t)
                e = abs(t - kk) * inv
                if e > res[col]:
                    res[col] = e
                c[col] = m + kk
                k[col] = kk
        for col in range(W):
            cc = c[col]
            out_phase[r, col] = cc * _TWO_PI
            if np.isnan(cc):
                out_ambiguous[r, col] = True
                out_order[r, col] = 0
            else:
                out_ambiguous[r, col] = res[col] > 1.0
                out_order[r, col] = np.int32(k[col])
