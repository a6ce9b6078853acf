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

# Every kernel has nogil=True: the window runs graph nodes on a worker thread, and a
# kernel holding the GIL would stall the GUI's event loop for its whole run.
# error_model="numpy" where a kernel divides: a float division by zero gives inf/NaN as
# IEEE says (each such case is selected away after) instead of numba's Python check, a
# branch per division that keeps the loop from vectorising.
_TWO_PI = 2.0 * np.pi
_INV_2PI = 1.0 / _TWO_PI


@njit(parallel=True, nogil=True, cache=True)
def temporal_unwrap_kernel(maps, mask, ratios, d_cycles, inv_thr, cut_cycles,
                           out_phase, out_order, out_ambiguous):  # pragma: no cover - compiled
    """Hierarchical temporal unwrapping, see :func:`fringescan.processing.unwrap.unwrap_temporal`.

    ``maps`` is a tuple of at least n (H, W) float64 C-contiguous wrapped phases
    (coarse first; entries after the n-th are padding, never read); ``mask`` (H, W)
    bool; ``ratios`` (n-1,) period ratios; ``d_cycles``
    the shift of the coarsest map's cut (cycles); ``inv_thr`` (n-1,) inverse
    ambiguity thresholds (per cycle); ``cut_cycles`` the distance to the cut
    below which a pixel is flagged (0: no check). Writes the outputs in place.
    """
    n = ratios.shape[0] + 1
    H, W = out_phase.shape
    for r in prange(H):
        c = np.empty(W)
        k = np.empty(W)
        res = np.zeros(W)
        row0 = maps[0][r]
        mrow = mask[r]
        for col in range(W):
            f = row0[col] * _INV_2PI
            kk = np.floor(f + d_cycles)
            # coarsest phase made absolute, in cycles (selects, not branches: vectorised)
            c[col] = f - kk if mrow[col] else np.nan
            k[col] = -kk  # fringe order of the coarsest map itself (n == 1)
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
                res[col] = e if e > res[col] else res[col]
                c[col] = m + kk
                k[col] = kk
        for col in range(W):
            cc = c[col]
            nan_c = np.isnan(cc)
            out_phase[r, col] = cc * _TWO_PI
            out_ambiguous[r, col] = nan_c | (res[col] > 1.0)
            out_order[r, col] = np.int32(0.0 if nan_c else k[col])


# --------------------------------------------------------------------------- atan2
def _atan_coefficients(degree: int = 9) -> tuple:
    """Coefficients of ``atan(x) / x`` as a polynomial in ``t = x^2`` on ``|x| <= tan(pi/8)``.

    Chebyshev interpolation (converted to the power basis): ``atan`` is analytic
    except at ``x = +-i`` (``t = -1``), 12 half-widths from the interval, so the
    series converges by a factor of about 25 a degree. The largest error of
    ``x P(x^2)`` against ``np.arctan`` on 200001 points: 7.8e-12 rad at degree 6,
    2.7e-13 at 7, 9.3e-15 at 8, 6.7e-16 (double rounding) at 9 and at 10, so 9.
    """
    from numpy.polynomial import Chebyshev, Polynomial

    t_max = float(np.tan(np.pi / 8.0)) ** 2

    def f(t):
        x = np.sqrt(t)
        out = np.ones_like(t)
        nz = x > 0
        out[nz] = np.arctan(x[nz]) / x[nz]
        return out

    cheb = Chebyshev.interpolate(f, degree, domain=[0.0, t_max])
    return tuple(float(c) for c in cheb.convert(kind=Polynomial, domain=[-1, 1],
                                                window=[-1, 1]).coef)


_ATAN_C = _atan_coefficients()
_TAN_PI_8 = float(np.tan(np.pi / 8.0))
_PI = float(np.pi)
_PI_2 = float(np.pi / 2.0)
_PI_4 = float(np.pi / 4.0)
(_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9) = _ATAN_C


@njit(inline="always", nogil=True, cache=True)
def atan2_poly(y, x):  # pragma: no cover - compiled
    """``atan2(y, x)`` in (-pi, pi] without a libm call (branch-free selects, vectorisable).

    Octant reduction to ``r = min/max`` in [0, 1], then ``atan(r) = pi/4 +
    atan((r - 1) / (r + 1))`` above ``tan(pi/8)``, then the polynomial of
    :func:`_atan_coefficients`. Largest error against ``np.arctan2`` about
    1e-15 rad (``tests/test_kernels.py``). NaN in, NaN out; ``(0, 0)`` gives 0,
    ``(+0, x < 0)`` gives pi, so callers map -0 to +0 first for the (-pi, pi] range.
    Finite inputs up to 8.9e307 in magnitude (``|x| + |y|`` must not overflow; the
    phase kernel's sums of camera counts are below 1e12).
    """
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    # r = mn / mx > tan(pi/8) tested without dividing; above it z = (r - 1) / (r + 1) is
    # (mn - mx) / (mn + mx): one division either way (it was two, a fifth of the kernel's
    # arithmetic); mx = 0 (both zero) divides 0 by 1
    big = mn > _TAN_PI_8 * mx
    num = mn - mx if big else mn
    den = mn + mx if big else (mx if mx > 0.0 else 1.0)
    z = num / den
    t = z * z
    # Estrin's scheme: the degree-9 polynomial as a tree of depth 4 instead of Horner's
    # chain of dependent steps, whose latency (10 x 8 cycles without FMA, at degree 10) the
    # out-of-order core could not hide (3.2 ns a pixel on one 2.45 GHz core; 2.0 with this
    # and FMA contraction in the caller, the same 1e-15 rad)
    t2 = t * t
    t4 = t2 * t2
    p03 = (_C0 + _C1 * t) + (_C2 + _C3 * t) * t2
    p47 = (_C4 + _C5 * t) + (_C6 + _C7 * t) * t2
    p89 = _C8 + _C9 * t
    p = (p03 + p47 * t4) + p89 * (t4 * t4)
    a = z * p + (_PI_4 if big else 0.0)
    a = _PI_2 - a if ay > ax else a
    a = _PI - a if x < 0.0 else a
    a = -a if y < 0.0 else a
    s = ax + ay  # NaN exactly when an input is NaN: min/max alone may drop it
    return a if s >= 0.0 else s


@njit(parallel=True, nogil=True, cache=True, fastmath={"contract"}, error_model="numpy")
def phase_kernel(stack, weights, out_phase, out_mod, out_bg):  # pragma: no cover - compiled
    """N-step phase in one pass over the stack, see :func:`fringescan.processing.phase`.

    ``stack`` (n, H, W) any real dtype; ``weights`` (3, n) float64 giving
    ``(b sin Omega, b cos Omega, a)``; writes ``Omega`` (``atan2_poly``, -0
    mapped to +0), ``b = hypot`` and ``a`` into the (H, W) float64 outputs.
    Rows in parallel; per row the n frames are streamed once into three
    accumulators, four frames a sweep: one frame a sweep loads and stores the
    three accumulators per frame (48 bytes a pixel a frame through L1), which
    made 16 uint16 frames compute-bound at 3.8x their memory floor.
    """
    n, H, W = stack.shape
    for r in prange(H):
        s = np.zeros(W)
        c = np.zeros(W)
        a = np.zeros(W)
        k = 0
        while k + 4 <= n:
            s0, s1, s2, s3 = weights[0, k], weights[0, k + 1], weights[0, k + 2], weights[0, k + 3]
            c0, c1, c2, c3 = weights[1, k], weights[1, k + 1], weights[1, k + 2], weights[1, k + 3]
            a0, a1, a2, a3 = weights[2, k], weights[2, k + 1], weights[2, k + 2], weights[2, k + 3]
            r0 = stack[k, r]
            r1 = stack[k + 1, r]
            r2 = stack[k + 2, r]
            r3 = stack[k + 3, r]
            for col in range(W):
                v0 = np.float64(r0[col])
                v1 = np.float64(r1[col])
                v2 = np.float64(r2[col])
                v3 = np.float64(r3[col])
                s[col] += (s0 * v0 + s1 * v1) + (s2 * v2 + s3 * v3)
                c[col] += (c0 * v0 + c1 * v1) + (c2 * v2 + c3 * v3)
                a[col] += (a0 * v0 + a1 * v1) + (a2 * v2 + a3 * v3)
            k += 4
        while k < n:
            w0 = weights[0, k]
            w1 = weights[1, k]
            w2 = weights[2, k]
            row = stack[k, r]
            for col in range(W):
                v = np.float64(row[col])
                s[col] += w0 * v
                c[col] += w1 * v
                a[col] += w2 * v
            k += 1
        for col in range(W):
            sv = s[col] + 0.0
            cv = c[col]
            out_phase[r, col] = atan2_poly(sv, cv)
            out_mod[r, col] = np.sqrt(sv * sv + cv * cv)
            out_bg[r, col] = a[col]


# --------------------------------------------------------------------------- sin, cos
# Cody-Waite split of pi/2 (fdlibm's PIO2_1, PIO2_1T): k * _PIO2_HI is exact for |k| < 2^20,
# so the reduced argument keeps ~1e-16 absolute accuracy up to |x| <= SINCOS_POLY_MAX.
_PIO2_HI = 1.57079632673412561417e+00
_PIO2_LO = 6.07710050650619224932e-11
_INV_PIO2 = 2.0 / np.pi
#: Largest |x| the polynomial sine/cosine take (|k| < 2^20 quadrants); beyond it, libm.
SINCOS_POLY_MAX = 1.0e5


@njit(inline="always", nogil=True, cache=True)
def sincos_poly(x):  # pragma: no cover - compiled
    """``(sin x, cos x)`` for ``|x| <= SINCOS_POLY_MAX`` without a libm call (vectorisable).

    ``x = k pi/2 + r`` with ``|r| <= pi/4`` (Cody-Waite), then the Taylor series
    of sin to ``r^15`` and of cos to ``r^16``: the first omitted terms are
    ``(pi/4)^17 / 17! = 5e-17`` and ``(pi/4)^18 / 18! = 2e-18``, below double
    rounding, so the largest error against ``np.sin``/``np.cos`` is a few ulp
    (``tests/test_kernels.py``). The quadrant ``k mod 4`` picks signs and swaps
    by selects. NaN in, NaN out.
    """
    k = np.rint(x * _INV_PIO2)
    r = (x - k * _PIO2_HI) - k * _PIO2_LO
    t = r * r
    s = -7.647163731819816e-13  # -1/15!
    s = s * t + 1.6059043836821613e-10  # 1/13!
    s = s * t - 2.505210838544172e-08  # -1/11!
    s = s * t + 2.7557319223985893e-06  # 1/9!
    s = s * t - 1.984126984126984e-04  # -1/7!
    s = s * t + 8.333333333333333e-03  # 1/5!
    s = s * t - 1.6666666666666666e-01  # -1/3!
    s = r + r * t * s
    c = 4.779477332387385e-14  # 1/16!
    c = c * t - 1.1470745597729725e-11  # -1/14!
    c = c * t + 2.08767569878681e-09  # 1/12!
    c = c * t - 2.755731922398589e-07  # -1/10!
    c = c * t + 2.48015873015873e-05  # 1/8!
    c = c * t - 1.388888888888889e-03  # -1/6!
    c = c * t + 4.1666666666666664e-02  # 1/4!
    c = c * t - 0.5
    c = 1.0 + t * c
    q = k - 4.0 * np.floor(k * 0.25)  # the quadrant 0..3 as a float (NaN for NaN)
    odd = (q == 1.0) | (q == 3.0)
    sa = c if odd else s
    ca = s if odd else c
    sn = -sa if q >= 2.0 else sa
    cs = -ca if (q == 1.0) | (q == 2.0) else ca
    return sn, cs


# "contract" lets LLVM fuse a * b + c into one FMA (one rounding instead of two: never less
# accurate) and nothing else: NaN and inf keep their IEEE meaning, unlike full fastmath.
@njit(parallel=True, nogil=True, cache=True, fastmath={"contract"})
def residual_kernel(stack, cos_a, sin_a, phase, mod, bg, out):  # pragma: no cover - compiled
    """``out = sum_k (I_k - a - b cos(phi + alpha_k))^2`` in one pass over the stack.

    ``b cos(phi + alpha_k) = (b cos phi) cos alpha_k - (b sin phi) sin alpha_k``:
    one sine and cosine per pixel (:func:`sincos_poly`, vectorised: libm's are
    scalar calls and took 3/4 of the kernel's time), two multiply-adds per frame.
    ``stack`` (n, H, W) any real dtype; ``phase``, ``mod``, ``bg`` (H, W) float64.
    """
    n, H, W = stack.shape
    for r in prange(H):
        bc = np.empty(W)
        bs = np.empty(W)
        acc = np.empty(W)
        big = 0.0
        for col in range(W):
            big = max(big, abs(phase[r, col]))
        if big <= SINCOS_POLY_MAX:
            for col in range(W):
                b = mod[r, col]
                sn, cs = sincos_poly(phase[r, col])
                bc[col] = b * cs
                bs[col] = b * sn
        else:  # a phase beyond 1e5 rad, inf or NaN: libm's reduction
            for col in range(W):
                b = mod[r, col]
                bc[col] = b * np.cos(phase[r, col])
                bs[col] = b * np.sin(phase[r, col])
        bgr = bg[r]
        for col in range(W):
            acc[col] = 0.0
        k = 0
        while k + 4 <= n:  # four frames a sweep over the accumulator (see phase_kernel)
            c0, c1, c2, c3 = cos_a[k], cos_a[k + 1], cos_a[k + 2], cos_a[k + 3]
            s0, s1, s2, s3 = sin_a[k], sin_a[k + 1], sin_a[k + 2], sin_a[k + 3]
            r0 = stack[k, r]
            r1 = stack[k + 1, r]
            r2 = stack[k + 2, r]
            r3 = stack[k + 3, r]
            for col in range(W):
                g = bgr[col]
                x = bc[col]
                y = bs[col]
                e0 = np.float64(r0[col]) - g - x * c0 + y * s0
                e1 = np.float64(r1[col]) - g - x * c1 + y * s1
                e2 = np.float64(r2[col]) - g - x * c2 + y * s2
                e3 = np.float64(r3[col]) - g - x * c3 + y * s3
                acc[col] += (e0 * e0 + e1 * e1) + (e2 * e2 + e3 * e3)
            k += 4
        while k < n:
            ck = cos_a[k]
            sk = sin_a[k]
            row = stack[k, r]
            for col in range(W):
                e = np.float64(row[col]) - bgr[col] - bc[col] * ck + bs[col] * sk
                acc[col] += e * e
            k += 1
        for col in range(W):
            out[r, col] = acc[col]


@njit(parallel=True, nogil=True, cache=True)
def clip_flags_kernel(stack, high, low, use_high, use_low, out):  # pragma: no cover - compiled
    """``out[r, c]`` True where any frame is ``>= high`` (if ``use_high``) or ``<= low``.

    One read of the stack and no (n, H, W) boolean temporary (``(stack >=
    high).any(axis=0)`` writes and re-reads one). ``high`` and ``low`` have the
    stack's dtype for integer frames (:func:`clip_thresholds`), so the comparisons
    run on the integers, vectorised, without a float conversion per sample.
    """
    n, H, W = stack.shape
    for r in prange(H):
        acc = np.zeros(W, dtype=np.uint8)
        _clip_row_flags(stack, r, high, low, use_high, use_low, acc)
        for col in range(W):
            out[r, col] = acc[col] != 0


@njit(parallel=True, nogil=True, cache=True)
def validity_kernel(stack, mod, min_mod, high, low, use_high, use_low,
                    out):  # pragma: no cover - compiled
    """``out = (mod >= min_mod) & ~clipped`` in one pass: see ``phase.validity_mask``.

    The modulation test, the clipping flags of every frame and the final mask
    are one sweep per row (the former numpy comparison, kernel and ``&= ~`` made
    three passes and two (H, W) temporaries). NaN modulation is invalid.
    """
    n, H, W = stack.shape
    for r in prange(H):
        acc = np.zeros(W, dtype=np.uint8)
        _clip_row_flags(stack, r, high, low, use_high, use_low, acc)
        m = mod[r]
        for col in range(W):
            out[r, col] = (m[col] >= min_mod) & (acc[col] == 0)


@njit(inline="always", nogil=True, cache=True)
def _clip_row_flags(stack, r, high, low, use_high, use_low, acc):  # pragma: no cover - compiled
    """``acc[c] |= frame[r, c] >= high`` / ``<= low`` over the frames, branch-free inside.

    Four frames a sweep (one load and store of ``acc`` per four frames, as in
    ``phase_kernel``); a test that is off compares against a threshold that no
    value passes only through the flags, never through a sentinel value.
    """
    n = stack.shape[0]
    W = stack.shape[2]
    hi_on = np.uint8(1 if use_high else 0)
    lo_on = np.uint8(1 if use_low else 0)
    if hi_on == 0 and lo_on == 0:
        return
    k = 0
    while k + 4 <= n:
        r0 = stack[k, r]
        r1 = stack[k + 1, r]
        r2 = stack[k + 2, r]
        r3 = stack[k + 3, r]
        for col in range(W):
            v0 = r0[col]
            v1 = r1[col]
            v2 = r2[col]
            v3 = r3[col]
            h = (v0 >= high) | (v1 >= high) | (v2 >= high) | (v3 >= high)
            lw = (v0 <= low) | (v1 <= low) | (v2 <= low) | (v3 <= low)
            acc[col] |= (np.uint8(h) & hi_on) | (np.uint8(lw) & lo_on)
        k += 4
    while k < n:
        row = stack[k, r]
        for col in range(W):
            v = row[col]
            acc[col] |= (np.uint8(v >= high) & hi_on) | (np.uint8(v <= low) & lo_on)
        k += 1


# --------------------------------------------------------------------------- organised clouds
@njit(inline="always", nogil=True, cache=True)
def _deinterleave(p, v, dst):  # pragma: no cover - compiled
    """Row ``v`` of a flat (H, 3W) cloud into ``dst`` (3, W): x, y, z each contiguous.

    The cloud is passed as ``points.reshape(H, 3 * W)``: with the constant stride 3
    of ``row[3 * u + j]`` LLVM vectorises the de-interleave (shuffles of whole
    vectors), which it cannot do through the run-time stride of ``p[v, u, j]`` on an
    (H, W, 3) array (that was a scalar load and store per value: 2 ms per 1.3 MP
    cloud in and out, in cache, about half of the normals' time).
    """
    row = p[v]
    for u in range(dst.shape[1]):
        dst[0, u] = row[3 * u]
        dst[1, u] = row[3 * u + 1]
        dst[2, u] = row[3 * u + 2]


@njit(inline="always", nogil=True, cache=True)
def _interleave(src, o, u0, u1):  # pragma: no cover - compiled
    """``o[3u + j] = src[j, u]`` for ``u0 <= u < u1``: back into a flat (3W,) row."""
    for u in range(u0, u1):
        o[3 * u] = src[0, u]
        o[3 * u + 1] = src[1, u]
        o[3 * u + 2] = src[2, u]


@njit(inline="always", nogil=True, cache=True)
def _central_cross(up, row, down, u):  # pragma: no cover - compiled
    """``(X[v,u+1] - X[v,u-1]) x (X[v+1,u] - X[v-1,u])`` from three de-interleaved
    (3, W) rows: the unnormalised central-difference normal at column ``u``."""
    ax = row[0, u + 1] - row[0, u - 1]
    ay = row[1, u + 1] - row[1, u - 1]
    az = row[2, u + 1] - row[2, u - 1]
    bx = down[0, u] - up[0, u]
    by = down[1, u] - up[1, u]
    bz = down[2, u] - up[2, u]
    return ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx


@njit(nogil=True, cache=True, fastmath={"afn", "arcp"})
def _rsqrt_f32(q):  # pragma: no cover - compiled
    """``1 / sqrt(q)`` to float32 precision (about 23 bits), as a float64.

    Its own function for its own flags: ``afn``/``arcp`` let LLVM use the 8-lane
    reciprocal square root estimate with a float32 Newton step; LLVM inlines it into
    the caller's vector loop and keeps these flags on these instructions only (the
    caller's float64 arithmetic stays IEEE). The caller refines the result.
    """
    return np.float64(np.float32(1.0) / np.sqrt(np.float32(q)))


@njit(inline="always", nogil=True, cache=True, error_model="numpy")
def _exact_normals(up, row, down, res):  # pragma: no cover - compiled
    """Redo ``res[:, u]`` of :func:`normals_kernel` with the exact square root and
    division where ``|c|^2`` is outside (1e-30, 1e30) (float32 would lose it)."""
    for u in range(1, row.shape[1] - 1):
        cx, cy, cz = _central_cross(up, row, down, u)
        nn = cx * cx + cy * cy + cz * cz
        if (nn > 0.0) and (nn < np.inf) and not ((nn > 1e-30) and (nn < 1e30)):
            inv = 1.0 / np.sqrt(nn)
            g = -inv if cx * row[0, u] + cy * row[1, u] + cz * row[2, u] > 0.0 else inv
            res[0, u] = cx * g
            res[1, u] = cy * g
            res[2, u] = cz * g


@njit(parallel=True, nogil=True, cache=True, fastmath={"contract"}, error_model="numpy")
def normals_kernel(p, out):  # pragma: no cover - compiled
    """Central-difference normals of an organised cloud, see ``geometry.organized_normals``.

    ``p`` (H, 3W) float64 (an (H, W, 3) cloud reshaped), ``out`` (H, 3W) float64
    (every entry written): the interior gets
    ``(X[v,u+1]-X[v,u-1]) x (X[v+1,u]-X[v-1,u])`` normalised (relative error under
    1e-13, see :func:`_rsqrt_f32`) and turned towards the origin, NaN where it is
    degenerate or not finite.

    Each block of rows de-interleaves every input row once into a ring of three
    contiguous rows (vectorised, :func:`_deinterleave`), the arithmetic runs
    branch-free (selects) on those, vectorised, and the result is interleaved
    back. The former one-loop version was 2.3-2.5x its copy floor.
    """
    H = p.shape[0]
    W = p.shape[1] // 3
    nan = np.nan
    nblocks = min(H, 64)  # a few per core: rows differ little in cost
    for bi in prange(nblocks):
        v0 = bi * H // nblocks
        v1 = (bi + 1) * H // nblocks
        ring = np.empty((3, 3, W))
        res = np.empty((3, W))
        if v0 > 0:
            _deinterleave(p, v0 - 1, ring[(v0 - 1) % 3])
        _deinterleave(p, v0, ring[v0 % 3])
        for v in range(v0, v1):
            if v == 0 or v == H - 1:
                out[v, :] = nan
                if v + 1 < H:
                    _deinterleave(p, v + 1, ring[(v + 1) % 3])
                continue
            _deinterleave(p, v + 1, ring[(v + 1) % 3])
            up, row, down = ring[(v - 1) % 3], ring[v % 3], ring[(v + 1) % 3]
            slow = 0
            for u in range(1, W - 1):
                cx, cy, cz = _central_cross(up, row, down, u)
                nn = cx * cx + cy * cy + cz * cz
                ok = (nn > 0.0) & (nn < np.inf)  # NaN: a missing neighbour
                # 1 / |c| from the float32 reciprocal square root (8 lanes, no division)
                # and one Newton step in float64: relative error under 1e-13 (the exact
                # square root and division were a sixth of the kernel); |c|^2 outside
                # float32's comfortable range is redone exactly below
                fast = (nn > 1e-30) & (nn < 1e30)
                r = _rsqrt_f32(nn if fast else 1.0)
                inv = r * (1.5 - 0.5 * nn * r * r)
                slow += np.int64(ok & (not fast))
                # towards the camera centre: n . (0 - X) >= 0 (a NaN centre is left as is);
                # the sign and the NaN of a missing normal folded into one factor
                cd = cx * row[0, u] + cy * row[1, u] + cz * row[2, u]
                g = -inv if cd > 0.0 else inv
                g = g if ok else nan
                res[0, u] = cx * g
                res[1, u] = cy * g
                res[2, u] = cz * g
            if slow:
                _exact_normals(up, row, down, res)
            o = out[v]
            for j in range(3):
                o[j] = nan
                o[3 * (W - 1) + j] = nan
            _interleave(res, o, 1, W - 1)


@njit(parallel=True, nogil=True, cache=True)
def neighbour_distances_kernel(p, dh, dv):  # pragma: no cover - compiled
    """4-neighbour distances: ``dh`` (H, W-1) along rows, ``dv`` (H-1, W); NaN if one is missing."""
    H, W, _ = p.shape
    for v in prange(H):
        for u in range(W):
            if u + 1 < W:
                x = p[v, u + 1, 0] - p[v, u, 0]
                y = p[v, u + 1, 1] - p[v, u, 1]
                z = p[v, u + 1, 2] - p[v, u, 2]
                dh[v, u] = np.sqrt(x * x + y * y + z * z)
            if v + 1 < H:
                x = p[v + 1, u, 0] - p[v, u, 0]
                y = p[v + 1, u, 1] - p[v, u, 1]
                z = p[v + 1, u, 2] - p[v, u, 2]
                dv[v, u] = np.sqrt(x * x + y * y + z * z)


# --------------------------------------------------------------------------- exact selection
#: Largest finite float64: the upper end of a bracket that holds every finite value.
FLOAT64_MAX = float(np.finfo(np.float64).max)


@njit(inline="always", nogil=True, cache=True)
def _bracket_count(x, c, r):  # pragma: no cover - compiled
    """``(finite, finite below the bracket, in the bracket)`` counts of ``x``, vectorised.

    The bracket is ``{q : |fl(q - c)| <= r}`` (``c``, ``r`` finite): ``fl(q - c)`` is
    monotonic in ``q``, so this is an interval of float64 values, and the values
    below it are exactly those with ``fl(q - c) < -r``; no non-finite value is in
    it. One comparison, not two: LLVM turns ``lo <= q and q <= hi`` into two
    branches, one taken at random on a sample's middle (10x slower). Products of
    0/1 integers keep the counting loop branch-free.
    """
    n_fin = 0
    n_lo = 0
    n_in = 0
    for i in range(x.shape[0]):
        q = x[i]
        t = q - c
        fin = np.int64(abs(q) <= FLOAT64_MAX)
        n_fin += fin
        n_lo += np.int64(t < -r) * fin
        n_in += np.int64(abs(t) <= r)
    return n_fin, n_lo, n_in


@njit(inline="always", nogil=True, cache=True)
def _bracket_compact(x, c, r, buf, pos):  # pragma: no cover - compiled
    """Append the values of ``x`` in the bracket of :func:`_bracket_count` to ``buf``.

    Starts at ``pos`` and returns the new end. Branch-free: every value is stored
    at ``pos`` and ``pos`` advances only past those in the bracket (the store
    lands in the same cache line until it does), so the runs in and out of the
    bracket on a cloud cost no mispredicted branches; ``buf`` needs one slot
    beyond the last value kept (``buf`` is as long as the values of its block).
    """
    last = buf.shape[0] - 1
    for i in range(x.shape[0]):
        q = x[i]
        buf[min(pos, last)] = q
        pos += np.int64(abs(q - c) <= r)
    return pos


@njit(parallel=True, nogil=True, cache=True)
def bracket_gather_kernel(x, c, r, nblocks, counts, buf):  # pragma: no cover - compiled
    """One pass of the exact selection over a 1-D float64 array ``x``.

    Block ``b`` (of ``nblocks`` equal slices of ``x``) writes ``counts[b] =
    (finite values, finite values below the bracket, values in it)`` (the bracket
    ``|q - c| <= r`` of :func:`_bracket_count`) and copies the values in the bracket
    to ``buf`` from its slice's own start (``buf`` as long as ``x``; only the
    written part is touched). Chunks of 2048 are counted first (vectorised) and
    compacted only when they hold a value of the bracket.
    """
    m = x.shape[0]
    for b in prange(nblocks):
        i0 = b * m // nblocks
        i1 = (b + 1) * m // nblocks
        n_fin = 0
        n_lo = 0
        pos = i0
        for j in range(i0, i1, 2048):
            xs = x[j:min(j + 2048, i1)]
            f, lw, h = _bracket_count(xs, c, r)
            n_fin += f
            n_lo += lw
            if h > 0:
                pos = _bracket_compact(xs, c, r, buf, pos)
        counts[b, 0] = n_fin
        counts[b, 1] = n_lo
        counts[b, 2] = pos - i0


@njit(inline="always", nogil=True, cache=True)
def _sq_lengths(a, b, out, shift):  # pragma: no cover - compiled
    """``out[u] = |a[:, u + shift] - b[:, u]|^2`` of two de-interleaved (3, W) rows.

    Written ``x*x + y*y + z*z`` left to right with no fused multiply-add, as
    ``np.linalg.norm(..., axis=-1) ** 2`` rounds it, so ``sqrt(out)`` is bit for bit
    the distance of the float64 reference.
    """
    for u in range(out.shape[0]):
        x = a[0, u + shift] - b[0, u]
        y = a[1, u + shift] - b[1, u]
        z = a[2, u + shift] - b[2, u]
        out[u] = x * x + y * y + z * z


@njit(inline="always", nogil=True, cache=True)
def _count_compact(q, c, r, buf, pos, tally):  # pragma: no cover - compiled
    """Count ``q`` into ``tally`` (finite, below, in the bracket) and gather its values
    in the bracket into ``buf`` at ``pos`` (compacted only when one is there)."""
    f, lw, h = _bracket_count(q, c, r)
    tally[0] += f
    tally[1] += lw
    if h > 0:
        pos = _bracket_compact(q, c, r, buf, pos)
    return pos


@njit(parallel=True, nogil=True, cache=True)
def clean_prepare_kernel(p, c, r, cos_max, nblocks, counts, buf,
                         max_q, pre):  # pragma: no cover - compiled
    """The one pass over the cloud of ``geometry.discontinuity_mask``.

    ``p`` is the (H, W, 3) cloud reshaped to (H, 3W) float64. Per pixel it writes
    ``max_q[v, u]``, the largest squared distance to a 4-neighbour (NaN distances, a
    missing neighbour, left out; -inf when there is none), and ``pre[v, u]``: the
    point is finite and not seen at a grazing angle (the central-difference normal,
    as :func:`normals_kernel` forms it, makes an angle with the ray to the camera
    whose cosine is at least ``cos_max``; no normal at the border or beside a
    missing neighbour: not judged). The jump test then needs only the threshold:
    ``keep = pre & ~(max_q >= q_jump)`` (:func:`jump_keep_kernel`), exactly what
    comparing the four distances gives, as ``max`` is monotonic.

    At the same time every squared distance (each pair once: a row's W-1 horizontal
    then its W vertical ones to the row below) is counted and gathered for the exact
    median as :func:`bracket_gather_kernel` does with the bracket ``|q - c| <= r``:
    block ``b`` (of ``nblocks`` blocks of rows) writes ``counts[b]`` and gathers from
    offset ``v0 * 2W`` of ``buf`` (length ``H * 2W``). A bracket that holds no
    square (``c = -1, r = 0``) gathers nothing and costs only the counting.

    Rows are de-interleaved into a ring of three (:func:`_deinterleave`); the
    distances and normals are never stored, and the per-pixel loops have no branch.
    This replaces a pass that only gathered and a second that recomputed every
    distance and normal once the threshold was known (49 B per pixel moved, now 24
    + 9 + 9 + 1).
    """
    H = p.shape[0]
    W = p.shape[1] // 3
    nan = np.nan
    ninf = -np.inf
    cos2 = cos_max * cos_max
    for bi in prange(nblocks):
        v0 = bi * H // nblocks
        v1 = (bi + 1) * H // nblocks
        ring = np.empty((3, 3, W))
        qh = np.empty(W + 1)  # qh[u]: squared distance of pixels u - 1 and u; NaN off the row
        qh[0] = nan
        qh[W] = nan
        qv = np.empty((2, W))  # squared distance to the row below, of rows v - 1 and v
        none = np.full(W, nan)  # the distance to a row outside the image
        tally = np.zeros(2, dtype=np.int64)
        pos = v0 * 2 * W
        start = pos
        if v0 < v1:
            _deinterleave(p, v0, ring[v0 % 3])
            if v0 > 0:  # the distance to the row above is counted by the block above
                _deinterleave(p, v0 - 1, ring[(v0 - 1) % 3])
                _sq_lengths(ring[v0 % 3], ring[(v0 - 1) % 3], qv[(v0 - 1) % 2], 0)
        for v in range(v0, v1):
            row = ring[v % 3]
            up = ring[(v - 1) % 3]
            down = ring[(v + 1) % 3]
            qup = qv[(v - 1) % 2] if v > 0 else none
            qdown = none
            _sq_lengths(row, row, qh[1:W], 1)
            pos = _count_compact(qh[1:W], c, r, buf, pos, tally)
            if v + 1 < H:
                qdown = qv[v % 2]
                _deinterleave(p, v + 1, down)
                _sq_lengths(down, row, qdown, 0)
                pos = _count_compact(qdown, c, r, buf, pos, tally)
            mq = max_q[v]
            pv = pre[v]
            for u in range(W):
                m = ninf
                a = qh[u]
                m = a if a > m else m  # NaN: not greater, left out
                a = qh[u + 1]
                m = a if a > m else m
                a = qup[u]
                m = a if a > m else m
                a = qdown[u]
                m = a if a > m else m
                mq[u] = m
                pv[u] = ((abs(row[0, u]) <= FLOAT64_MAX) & (abs(row[1, u]) <= FLOAT64_MAX)
                         & (abs(row[2, u]) <= FLOAT64_MAX))
            if not 0 < v < H - 1:
                continue
            for u in range(1, W - 1):
                cx, cy, cz = _central_cross(up, row, down, u)
                nn2 = cx * cx + cy * cy + cz * cz
                x = row[0, u]
                y = row[1, u]
                z = row[2, u]
                # The normal turned to the camera makes cos = |c . X| / (|c| |X|) with the
                # ray back to it; grazing when cos < cos_max, i.e. (c . X)^2 < cos_max^2
                # |c|^2 |X|^2: no square root or division (the reference takes two of
                # each; the decisions differ only within a few ulp of the limit angle).
                # |c|^2 in (0, inf): a normal exists (none at the border: not judged).
                cd = cx * x + cy * y + cz * z
                g2 = cd * cd - cos2 * (nn2 * (x * x + y * y + z * z))
                graze = (nn2 > 0.0) & (nn2 < np.inf) & (g2 < 0.0)
                pv[u] = pv[u] & (not graze)
        counts[bi, 0] = tally[0]
        counts[bi, 1] = tally[1]
        counts[bi, 2] = pos - start


@njit(parallel=True, nogil=True, cache=True)
def jump_keep_kernel(max_q, pre, q_jump, keep):  # pragma: no cover - compiled
    """``keep = pre & ~(max_q >= q_jump)`` (2-D arrays), the second step of the cleaning.

    ``q_jump`` is the smallest square whose root exceeds the jump threshold
    (``sqrt(q) > t`` exactly when ``q >= q_jump``), see ``geometry._square_threshold``.
    """
    H, W = keep.shape
    for v in prange(H):
        mq = max_q[v]
        pv = pre[v]
        kv = keep[v]
        for u in range(W):
            kv[u] = pv[u] & (not mq[u] >= q_jump)


# --------------------------------------------------------------------------- triangulation
@njit(parallel=True, nogil=True, cache=True, error_model="numpy")
def ray_plane_kernel(rays, coord, o_w, o_p, R, plane, k, parallel_cos,
                     out, valid):  # pragma: no cover - compiled
    """Camera ray / projector plane intersection per pixel, see ``geometry.triangulate``.

    ``rays`` (3, M) unit world directions (planar), ``coord`` (M,) projector coordinate
    (NaN: skipped), ``o_w`` the camera centre, ``o_p = R o_w + t``, ``R`` (3, 3)
    world -> projector; ``plane = (fx, skew, cx, fy, cy)``; ``k`` 0 for a
    column (normal ``(fx, skew, cx - u)``), 1 for a row (``(0, fy, cy - v)``).
    ``out`` (3M,) (an (M, 3) array flattened) gets ``o_w + s d`` and ``valid`` (M,)
    True where ``s > 0``,
    the ray is not parallel to the plane and the point lies in front of the
    projector; elsewhere NaN and False.
    """
    m = coord.shape[0]
    nan = np.nan
    nblocks = max(1, min(64, m // 1024))
    nx0 = plane[0] if k == 0 else 0.0
    ny0 = plane[1] if k == 0 else plane[3]
    nz0 = plane[2] if k == 0 else plane[4]
    pc2 = parallel_cos * parallel_cos
    # The plane of coordinate c has the normal n = (nx0, ny0, nz0 - c) in the projector
    # frame, so with the ray R d: n . R d = (R^T n) . d = A . d - c B . d, where
    # A = R^T (nx0, ny0, nz0) and B = R^T e_z (the projector's depth of d), and
    # n . o_p = n0 - c o_p[2]: two dot products per pixel instead of rotating the ray.
    a0 = R[0, 0] * nx0 + R[1, 0] * ny0 + R[2, 0] * nz0
    a1 = R[0, 1] * nx0 + R[1, 1] * ny0 + R[2, 1] * nz0
    a2 = R[0, 2] * nx0 + R[1, 2] * ny0 + R[2, 2] * nz0
    b0, b1, b2 = R[2, 0], R[2, 1], R[2, 2]
    n0 = nx0 * o_p[0] + ny0 * o_p[1] + nz0 * o_p[2]
    nxy2 = nx0 * nx0 + ny0 * ny0
    # Chunks of 256 pixels: the planar rays read by vector loads, the arithmetic
    # branch-free (selects, NaN where invalid) so it vectorises, the points interleaved
    # into the flat output after (constant stride 3: vector shuffles). The former
    # per-pixel loop with early exits ran scalar (square root and division per pixel)
    # at 2.7x its memory floor.
    for b in prange(nblocks):
        i0 = b * m // nblocks
        i1 = (b + 1) * m // nblocks
        res = np.empty((3, 256))
        for j0 in range(i0, i1, 256):
            n = min(256, i1 - j0)
            for j in range(n):
                c = coord[j0 + j]
                dx = rays[0, j0 + j]
                dy = rays[1, j0 + j]
                dz = rays[2, j0 + j]
                pz = b0 * dx + b1 * dy + b2 * dz
                denom = a0 * dx + a1 * dy + a2 * dz - c * pz
                num = n0 - c * o_p[2]
                # |denom| > cos |n| squared on both sides: no square root per pixel (the
                # division that remains and the square root were the compute floor)
                nz = nz0 - c
                n_sq = nxy2 + nz * nz
                s = -num / denom
                # c finite; the ray not parallel to the plane; in front of the camera and
                # of the projector (the plane's half behind the projector is never lit)
                ok = ((abs(c) <= FLOAT64_MAX) & (denom * denom > pc2 * n_sq)
                      & (abs(s) <= FLOAT64_MAX) & (s > 0.0) & (o_p[2] + s * pz > 0.0))
                res[0, j] = o_w[0] + s * dx if ok else nan
                res[1, j] = o_w[1] + s * dy if ok else nan
                res[2, j] = o_w[2] + s * dz if ok else nan
                valid[j0 + j] = ok
            _interleave(res, out[3 * j0:3 * (j0 + n)], 0, n)
