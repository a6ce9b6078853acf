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


# --------------------------------------------------------------------------- atan2
def _atan_coefficients(degree: int = 10) -> tuple:
    """Coefficients of ``atan(x) / x`` as a polynomial in ``t = x^2`` on ``|x| <= tan(pi/8)``.

    Chebyshev interpolation (converted to the power basis, evaluated by Horner):
    ``atan`` is analytic except at ``x = +-i`` (``t = -1``), 12 half-widths from
    the interval, so the series converges by a factor of about 25 a degree; at
    degree 10 the largest error of ``x P(x^2)`` against ``np.arctan`` is 7e-16
    rad (double rounding), measured on 200001 points.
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
(_C0, _C1, _C2, _C3, _C4, _C5, _C6, _C7, _C8, _C9, _C10) = _ATAN_C


@njit(inline="always", cache=True)
def atan2_poly(y, x):  # pragma: no cover - compiled
    """``atan2(y, x)`` in (-pi, pi] without a libm call (branch-free selects, vectorisable).

    Octant reduction to ``r = min/max`` in [0, 1], then ``atan(r) = pi/4 +
    atan((r - 1) / (r + 1))`` above ``tan(pi/8)``, then the polynomial of
    :func:`_atan_coefficients`. Largest error against ``np.arctan2`` about
    1e-15 rad (``tests/test_kernels.py``). NaN in, NaN out; ``(0, 0)`` gives 0,
    ``(+0, x < 0)`` gives pi, so callers map -0 to +0 first for the (-pi, pi] range.
    """
    ax = abs(x)
    ay = abs(y)
    mx = max(ax, ay)
    mn = min(ax, ay)
    r = mn / mx if mx > 0.0 else 0.0 * mn
    big = r > _TAN_PI_8
    z = (r - 1.0) / (r + 1.0) if big else r
    t = z * z
    p = _C10
    p = p * t + _C9
    p = p * t + _C8
    p = p * t + _C7
    p = p * t + _C6
    p = p * t + _C5
    p = p * t + _C4
    p = p * t + _C3
    p = p * t + _C2
    p = p * t + _C1
    p = p * t + _C0
    a = z * p + (_PI_4 if big else 0.0)
    a = _PI_2 - a if ay > ax else a
    a = _PI - a if x < 0.0 else a
    a = -a if y < 0.0 else a
    s = ax + ay  # NaN exactly when an input is NaN: min/max alone may drop it
    return a if s >= 0.0 else s


@njit(parallel=True, cache=True)
def phase_kernel(stack, weights, out_phase, out_mod, out_bg):  # pragma: no cover - compiled
    """N-step phase in one pass over the stack, see :func:`fringescan.processing.phase`.

    ``stack`` (n, H, W) any real dtype; ``weights`` (3, n) float64 giving
    ``(b sin Omega, b cos Omega, a)``; writes ``Omega`` (``atan2_poly``, -0
    mapped to +0), ``b = hypot`` and ``a`` into the (H, W) float64 outputs.
    Rows in parallel; per row the n frames are streamed once into three
    accumulators, so each input byte is read once.
    """
    n, H, W = stack.shape
    for r in prange(H):
        s = np.zeros(W)
        c = np.zeros(W)
        a = np.zeros(W)
        for k in range(n):
            w0 = weights[0, k]
            w1 = weights[1, k]
            w2 = weights[2, k]
            row = stack[k, r]
            for col in range(W):
                v = np.float64(row[col])
                s[col] += w0 * v
                c[col] += w1 * v
                a[col] += w2 * v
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


@njit(inline="always", cache=True)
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
@njit(parallel=True, cache=True, fastmath={"contract"})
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
        ck = cos_a[0]
        sk = sin_a[0]
        row = stack[0, r]
        for col in range(W):
            e = np.float64(row[col]) - bg[r, col] - bc[col] * ck + bs[col] * sk
            acc[col] = e * e
        for k in range(1, n):
            ck = cos_a[k]
            sk = sin_a[k]
            row = stack[k, r]
            for col in range(W):
                e = np.float64(row[col]) - bg[r, col] - bc[col] * ck + bs[col] * sk
                acc[col] += e * e
        for col in range(W):
            out[r, col] = acc[col]


@njit(parallel=True, cache=True)
def clip_flags_kernel(stack, high, low, use_high, use_low, out):  # pragma: no cover - compiled
    """``out[r, c]`` True where any frame is ``>= high`` (if ``use_high``) or ``<= low``.

    One read of the stack and no (n, H, W) boolean temporary (``(stack >=
    high).any(axis=0)`` writes and re-reads one).
    """
    n, H, W = stack.shape
    for r in prange(H):
        for col in range(W):
            out[r, col] = False
        for k in range(n):
            row = stack[k, r]
            for col in range(W):
                v = row[col]
                if (use_high and v >= high) or (use_low and v <= low):
                    out[r, col] = True


# --------------------------------------------------------------------------- organised clouds
@njit(inline="always", cache=True)
def _deinterleave(p, v, dst):  # pragma: no cover - compiled
    """Row ``v`` of an (H, W, 3) cloud into ``dst`` (3, W): x, y, z each contiguous."""
    row = p[v]
    for u in range(row.shape[0]):
        dst[0, u] = row[u, 0]
        dst[1, u] = row[u, 1]
        dst[2, u] = row[u, 2]


@njit(parallel=True, cache=True, fastmath={"contract"})
def normals_kernel(p, out):  # pragma: no cover - compiled
    """Central-difference normals of an organised cloud, see ``geometry.organized_normals``.

    ``p`` (H, W, 3) float64, ``out`` (H, W, 3) float64 (every entry written): the
    interior gets ``(X[v,u+1]-X[v,u-1]) x (X[v+1,u]-X[v-1,u])`` normalised and
    turned towards the origin, NaN where it is degenerate or not finite.

    LLVM does not vectorise the stride-3 (x, y, z) loads, and the square root
    and divisions are the costly part: each block of rows de-interleaves every
    input row once into a ring of three contiguous rows, the arithmetic runs
    branch-free (selects) on those, vectorised, and the result is interleaved
    back. The former one-loop version was 2.3-2.5x its copy floor.
    """
    H, W, _ = p.shape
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
                for u in range(W):
                    out[v, u, 0] = nan
                    out[v, u, 1] = nan
                    out[v, u, 2] = nan
                if v + 1 < H:
                    _deinterleave(p, v + 1, ring[(v + 1) % 3])
                continue
            _deinterleave(p, v + 1, ring[(v + 1) % 3])
            up, row, down = ring[(v - 1) % 3], ring[v % 3], ring[(v + 1) % 3]
            for u in range(1, W - 1):
                ax = row[0, u + 1] - row[0, u - 1]
                ay = row[1, u + 1] - row[1, u - 1]
                az = row[2, u + 1] - row[2, u - 1]
                bx = down[0, u] - up[0, u]
                by = down[1, u] - up[1, u]
                bz = down[2, u] - up[2, u]
                cx = ay * bz - az * by
                cy = az * bx - ax * bz
                cz = ax * by - ay * bx
                nn = np.sqrt(cx * cx + cy * cy + cz * cz)
                ok = (nn > 0.0) & (nn < np.inf)  # NaN: a missing neighbour
                # one division and three products (a vector division costs ~4 products;
                # within 1 ulp of dividing each component)
                inv = 1.0 / nn
                cx *= inv
                cy *= inv
                cz *= inv
                # towards the camera centre: n . (0 - X) >= 0 (a NaN centre is left as is)
                g = -1.0 if cx * row[0, u] + cy * row[1, u] + cz * row[2, u] > 0.0 else 1.0
                res[0, u] = cx * g if ok else nan
                res[1, u] = cy * g if ok else nan
                res[2, u] = cz * g if ok else nan
            o = out[v]
            for j in range(3):
                o[0, j] = nan
                o[W - 1, j] = nan
            for u in range(1, W - 1):
                o[u, 0] = res[0, u]
                o[u, 1] = res[1, u]
                o[u, 2] = res[2, u]


@njit(parallel=True, cache=True)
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


@njit(parallel=True, cache=True)
def clean_kernel(p, dh, dv, max_jump, cos_max, keep, normals):  # pragma: no cover - compiled
    """Jump and grazing test of ``geometry.discontinuity_mask`` from the precomputed parts.

    ``keep[v, u]`` is True where the point is finite, no 4-neighbour distance
    exceeds ``max_jump`` (NaN distances are no jump) and the angle between the
    ``normals`` (NaN: not judged) and the ray to the camera is at most the one
    whose cosine is ``cos_max``.
    """
    H, W, _ = p.shape
    for v in prange(H):
        for u in range(W):
            x = p[v, u, 0]
            y = p[v, u, 1]
            z = p[v, u, 2]
            ok = np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
            if ok and u > 0 and dh[v, u - 1] > max_jump:
                ok = False
            if ok and u + 1 < W and dh[v, u] > max_jump:
                ok = False
            if ok and v > 0 and dv[v - 1, u] > max_jump:
                ok = False
            if ok and v + 1 < H and dv[v, u] > max_jump:
                ok = False
            if ok:
                nx = normals[v, u, 0]
                ny = normals[v, u, 1]
                nz = normals[v, u, 2]
                dist = np.sqrt(x * x + y * y + z * z)
                cos_a = -(nx * x + ny * y + nz * z) / dist
                if cos_a < cos_max:  # NaN (no normal, or the origin itself) is not grazing
                    ok = False
            keep[v, u] = ok


# --------------------------------------------------------------------------- triangulation
@njit(parallel=True, cache=True)
def ray_plane_kernel(rays, coord, o_w, o_p, R, plane, k, parallel_cos,
                     out, valid):  # pragma: no cover - compiled
    """Camera ray / projector plane intersection per pixel, see ``geometry.triangulate``.

    ``rays`` (M, 3) unit world directions, ``coord`` (M,) projector coordinate
    (NaN: skipped), ``o_w`` the camera centre, ``o_p = R o_w + t``, ``R`` (3, 3)
    world -> projector; ``plane = (fx, skew, cx, fy, cy)``; ``k`` 0 for a
    column (normal ``(fx, skew, cx - u)``), 1 for a row (``(0, fy, cy - v)``).
    ``out`` (M, 3) gets ``o_w + s d`` and ``valid`` (M,) True where ``s > 0``,
    the ray is not parallel to the plane and the point lies in front of the
    projector; elsewhere NaN and False.
    """
    m = coord.shape[0]
    for i in prange(m):
        out[i, 0] = np.nan
        out[i, 1] = np.nan
        out[i, 2] = np.nan
        valid[i] = False
        c = coord[i]
        if not np.isfinite(c):
            continue
        dx = rays[i, 0]
        dy = rays[i, 1]
        dz = rays[i, 2]
        px = R[0, 0] * dx + R[0, 1] * dy + R[0, 2] * dz
        py = R[1, 0] * dx + R[1, 1] * dy + R[1, 2] * dz
        pz = R[2, 0] * dx + R[2, 1] * dy + R[2, 2] * dz
        if k == 0:
            nx = plane[0]
            ny = plane[1]
            nz = plane[2] - c
        else:
            nx = 0.0
            ny = plane[3]
            nz = plane[4] - c
        denom = nx * px + ny * py + nz * pz
        num = nx * o_p[0] + ny * o_p[1] + nz * o_p[2]
        n_norm = np.sqrt(nx * nx + ny * ny + nz * nz)
        if not abs(denom) > parallel_cos * n_norm:
            continue
        s = -num / denom
        if not (np.isfinite(s) and s > 0.0):
            continue
        if not o_p[2] + s * pz > 0.0:  # the plane's half behind the projector is never lit
            continue
        out[i, 0] = o_w[0] + s * dx
        out[i, 1] = o_w[1] + s * dy
        out[i, 2] = o_w[2] + s * dz
        valid[i] = True
