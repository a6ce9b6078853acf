"""Checks of a session before processing: frames, declared shifts and periods, calibration.

A measurement is never silently wrong: every check here names what it found
(the frame file, the manifest key, the calibration key) and how to fix it, as a
:class:`Finding`. :func:`check_session` runs them all without processing and
returns a :class:`Report` (``fringescan check SESSION`` prints it).

The phase origin of ``shift_rad``
---------------------------------
A fringe frame is ``I = a + b cos(2 pi u / P + shift_rad)`` (``docs/CONVENTIONS.md``):
``shift_rad`` is the phase of the pattern at projector column ``u = 0``. Software
that computes ``phi = -atan2(sum I_k sin d_k, sum I_k cos d_k)`` assumes
``I_k = a + b cos(phi + d_k)``, the same model: use ``shift_rad = d_k``. Patterns
centred elsewhere, ``cos(2 pi (u - u0) / P + d_k)``, need ``shift_rad = d_k - 2 pi u0 / P``;
sine patterns ``sin(2 pi u / P + d_k)`` need ``shift_rad = d_k - pi / 2``. The images
alone fix the shifts of one period only up to a common constant; the other
periods (temporal unwrapping) and the projector geometry fix the rest, which is
how :func:`check_shifts_and_periods` finds a missing origin.
"""

from __future__ import annotations

import math
import os
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "LEVELS",
    "Finding",
    "Report",
    "ShiftEstimate",
    "check_calibration",
    "check_frames",
    "check_session",
    "check_shifts_and_periods",
    "estimate_shifts",
]

LEVELS = ("error", "warning", "info")
_RANK = {lv: i for i, lv in enumerate(LEVELS)}
#: At most this many pixels enter each statistic (a random but seeded subsample).
_MAX_PIXELS = 20000


# --------------------------------------------------------------------------- findings
@dataclass(frozen=True)
class Finding:
    """One thing a check found.

    Attributes
    ----------
    level : {"error", "warning", "info"}
        error: the result would be wrong; warning: it may be; info: worth knowing.
    code : str
        A stable identifier, e.g. ``"bit-depth-top-bits"``.
    where : str
        What it is about: a frame file (``view_000/frames/0003_...png``), a manifest
        key path (``camera.bit_depth``) or a calibration key (``calibration.yml: T``).
    message : str
        What is wrong, with the numbers that show it.
    fix : str
        What to do about it.
    view : int or str or None
        The view it belongs to (None: the session or calibration as a whole).

    Examples
    --------
    >>> f = Finding("error", "frame-dark", "view_000/frames/0003.png", "the frame is black",
    ...             "recapture it", view=0)
    >>> f.line()
    'error: view_000/frames/0003.png: the frame is black. Fix: recapture it'
    """

    level: str
    code: str
    where: str
    message: str
    fix: str = ""
    view: int | str | None = None

    def __post_init__(self) -> None:
        if self.level not in LEVELS:
            raise ValueError(f"level must be one of {LEVELS}, got {self.level!r}")

    def line(self) -> str:
        """One readable line: level, where, message and fix."""
        text = f"{self.level}: {self.where}: {self.message}"
        return text + (f". Fix: {self.fix}" if self.fix else "")

    def to_dict(self) -> dict:
        return {"level": self.level, "code": self.code, "where": self.where,
                "message": self.message, "fix": self.fix, "view": self.view}


@dataclass
class Report:
    """All findings of a check, with what was measured on the way.

    Examples
    --------
    >>> r = Report([Finding("warning", "w", "camera.bit_depth", "odd", view=None),
    ...             Finding("error", "e", "view_000/frames/0001.png", "black", "retake", 0)])
    >>> r.ok, len(r.errors), len(r.warnings)
    (False, 1, 1)
    >>> print(r.text())  # doctest: +NORMALIZE_WHITESPACE
    session: 0 errors, 1 warning
      warning: camera.bit_depth: odd
    view 0: 1 error, 0 warnings
      error: view_000/frames/0001.png: black
        fix: retake
    NOT OK: processing this session would give a wrong or empty result (1 error, 1 warning)
    """

    findings: list[Finding] = field(default_factory=list)
    session: str = ""
    measured: dict = field(default_factory=dict)

    @property
    def errors(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "error"]

    @property
    def warnings(self) -> list[Finding]:
        return [f for f in self.findings if f.level == "warning"]

    @property
    def ok(self) -> bool:
        """No errors (warnings and infos allowed)."""
        return not self.errors

    def codes(self, level: str | None = None) -> set[str]:
        """The finding codes (of one level, or all)."""
        return {f.code for f in self.findings if level is None or f.level == level}

    def grouped(self) -> list[tuple[str, list[Finding]]]:
        """Findings grouped by view (session-wide first), errors first in each group."""
        groups: dict[str, list[Finding]] = {}
        for f in self.findings:
            key = "session" if f.view is None else f"view {f.view}"
            groups.setdefault(key, []).append(f)

        def order(k: str) -> tuple:
            if k == "session":
                return (0, "")
            v = k.split(" ", 1)[1]
            return (1, int(v)) if v.isdigit() else (2, v)

        return [(k, sorted(groups[k], key=lambda f: _RANK[f.level]))
                for k in sorted(groups, key=order)]

    def text(self) -> str:
        """The report as readable text: per view, errors first, each with its fix."""
        def count(n: int, word: str) -> str:
            return f"{n} {word}" + ("" if n == 1 else "s")

        lines = []
        for key, items in self.grouped():
            ne = sum(f.level == "error" for f in items)
            nw = sum(f.level == "warning" for f in items)
            lines.append(f"{key}: {count(ne, 'error')}, {count(nw, 'warning')}")
            for f in items:
                lines.append(f"  {f.level}: {f.where}: {f.message}")
                if f.fix:
                    lines.append(f"    fix: {f.fix}")
        ne, nw = len(self.errors), len(self.warnings)
        verdict = ("OK: no errors" if self.ok else
                   "NOT OK: processing this session would give a wrong or empty result")
        lines.append(f"{verdict} ({count(ne, 'error')}, {count(nw, 'warning')})")
        return "\n".join(lines)

    def to_dict(self) -> dict:
        return {"session": self.session, "ok": self.ok,
                "errors": len(self.errors), "warnings": len(self.warnings),
                "findings": [f.to_dict() for f in self.findings],
                "measured": _jsonable(self.measured)}


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return None if not math.isfinite(float(x)) else round(float(x), 6)
    if isinstance(x, (np.integer,)):
        return int(x)
    return x


# --------------------------------------------------------------------------- helpers
def _wrap(x: np.ndarray | float) -> np.ndarray | float:
    """Wrap angles to [-pi, pi)."""
    return (np.asarray(x) + np.pi) % (2 * np.pi) - np.pi


def _frames_list(indices: Sequence[int]) -> str:
    return ", ".join(f"{i:04d}" for i in indices)


def _subsample(mask: np.ndarray, rng: np.random.Generator, n: int = _MAX_PIXELS) -> np.ndarray:
    idx = np.flatnonzero(mask.ravel())
    if idx.size > n:
        idx = np.sort(rng.choice(idx, n, replace=False))
    return idx


def _trailing_zero_bits(value: int, width: int = 16) -> int:
    if value == 0:
        return 0
    return (value & -value).bit_length() - 1 if value else width


def _lit_mask(white: np.ndarray | None, black: np.ndarray | None) -> np.ndarray | None:
    """Pixels the projector lights: white - black above a quarter of its 99th percentile."""
    if white is None:
        return None
    w = np.asarray(white, np.float64)
    b = np.zeros_like(w) if black is None else np.asarray(black, np.float64)
    d = w - b
    p99 = float(np.percentile(d, 99))
    if p99 <= 0:
        return np.zeros(d.shape, bool)
    # A quarter of the bright end: shadows and the dark background drop out, dim
    # but lit surfaces (albedo or incidence 4x below the brightest) stay in.
    return d > 0.25 * p99


# --------------------------------------------------------------------------- frames
def check_frames(specs: Sequence[dict], images: Sequence[np.ndarray], *, bit_depth: int,
                 view: int | str = 0, names: Sequence[str] | None = None,
                 rng: int | np.random.Generator | None = 0) -> list[Finding]:
    """Check the frames of one view: codes, bit depth, repeats, exposure, signal, saturation.

    Parameters
    ----------
    specs : sequence of dict
        The manifest's frame entries (``kind``, ``axis``, ``period_px``, ``shift_rad``,
        ``file``), in capture order.
    images : sequence of (H, W) arrays
        The frames as read (integer codes unchanged).
    bit_depth : int
        The manifest's ``camera.bit_depth``: significant bits of a code.
    view : int or str
        The view index (stored in the findings).
    names : sequence of str, optional
        The frame files as the user knows them (e.g. ``view_000/frames/0003_...png``);
        default the specs' ``file``.
    rng : int or Generator, optional
        Seed of the pixel subsample the statistics use.

    Returns
    -------
    list of Finding
        Empty when every frame is fine.

    Notes
    -----
    *Codes*: a code above ``2**bit_depth - 1`` is refused; when the low ``z`` bits of
    every code of every frame are zero the camera stored ``16 - z``-bit codes in the
    top bits of 16. *Repeats*: two frames whose difference is below 3 % of the
    white-black range (rms over the lit pixels) show the same pattern (different
    phase steps of a 16-step set differ by >= 12 %). *Exposure and signal*: with the
    white ``W`` and black ``B`` frames each fringe frame is ``r_k = (I_k - B)/(W - B)
    = 1/2 + m/2 cos(phi + alpha_k)``. For each frame ``j`` of a period, ``(m cos phi,
    m sin phi)`` (and, with >= 5 frames, the background) are fitted by least squares
    to the other frames and predict ``p_j``; the frame whose exclusion leaves the
    others consistent but which itself misses its prediction is the bad one. Its gain
    ``g = sum r_j p_j / sum p_j^2`` says how its exposure differs (0: black, 0.5: half
    exposed) and the correlation of ``r_j - 1/2`` with ``p_j - 1/2`` whether it holds the
    fringes at all. *Saturation*: the fraction of lit pixels at the top code.

    Examples
    --------
    >>> specs = [{"kind": "white", "file": "w.png"}, {"kind": "black", "file": "b.png"}]
    >>> rng = np.random.default_rng(0)
    >>> imgs = [rng.integers(3990, 4010, (8, 8)).astype(np.uint16),
    ...         rng.integers(90, 110, (8, 8)).astype(np.uint16)]
    >>> [f.code for f in check_frames(specs, imgs, bit_depth=12)]
    []
    >>> [f.message[:34] for f in check_frames(specs, imgs, bit_depth=8)]
    ['codes up to 4009 exceed the 8-bit ']
    """
    if len(specs) != len(images):
        raise ValueError(f"{len(specs)} frame descriptions for {len(images)} images")
    rng = np.random.default_rng(rng)
    names = [str(s.get("file", f"frame {i}")) for i, s in enumerate(specs)] \
        if names is None else list(names)
    out: list[Finding] = []
    flagged: set[int] = set()
    n = len(images)
    if n == 0:
        return out
    bits = int(bit_depth)
    top = (1 << bits) - 1
    dtypes = [np.asarray(im).dtype for im in images]
    ints = [np.issubdtype(d, np.integer) for d in dtypes]
    maxes = [int(np.max(im)) if ints[i] else float(np.nanmax(im)) for i, im in enumerate(images)]
    where_bits = "camera.bit_depth"

    # --- 8-bit images among 16-bit ones, or 8-bit codes in a 16-bit file
    wide = [i for i in range(n) if ints[i] and dtypes[i].itemsize >= 2]
    narrow = [i for i in range(n) if ints[i] and dtypes[i].itemsize == 1]
    if narrow and wide:
        for i in narrow:
            out.append(Finding(
                "error", "frame-8bit", names[i],
                f"an 8-bit image among {len(wide)} 16-bit frames (codes up to {maxes[i]} "
                f"where the others reach {int(np.median([maxes[j] for j in wide]))})",
                "recapture it, or write it with the camera's other frames' pixel format "
                f"({bits}-bit codes in a 16-bit PNG)", view))
            flagged.add(i)
    elif narrow and bits > 8:
        out.append(Finding(
            "error", "bit-depth-mismatch", where_bits,
            f"the frames are 8-bit images (codes up to {max(maxes[i] for i in narrow)}) but "
            f"camera.bit_depth is {bits}",
            "set camera.bit_depth to 8 in session.json", view))
    kinds0 = [s.get("kind") for s in specs]
    # A frame no brighter than the black one is dark, not 8-bit (the exposure check says so).
    dark_top = (1.5 * float(np.percentile(images[kinds0.index("black")], 99.9))
                if "black" in kinds0 else 0.0)
    if len(wide) >= 3:
        ref = float(np.median([maxes[j] for j in wide]))
        for i in wide:
            # A 16-bit file holding 8-bit codes among frames of >= 10 bits.
            if (maxes[i] <= 255 < ref / 4 and kinds0[i] != "black"
                    and float(np.percentile(images[i], 99.9)) > dark_top):
                out.append(Finding(
                    "error", "frame-8bit", names[i],
                    f"holds 8-bit codes (up to {maxes[i]}) among frames reaching {ref:.0f}",
                    "recapture it with the camera's pixel format set as for the others "
                    f"({bits}-bit)", view))
                flagged.add(i)

    # --- codes against camera.bit_depth, codes stored in the top bits
    or_all = 0
    for i in wide:
        or_all |= int(np.bitwise_or.reduce(np.asarray(images[i]).ravel()))
    tz = _trailing_zero_bits(or_all) if wide else 0
    over = [i for i in range(n) if ints[i] and maxes[i] > top and i not in flagged]
    top_eff = top
    if tz >= 1 and wide:
        eff_bits = 16 - tz
        top_eff = ((1 << eff_bits) - 1) << tz
    if over:
        mx = max(maxes[i] for i in over)
        if tz >= 2:
            out.append(Finding(
                "error", "bit-depth-top-bits", where_bits,
                f"{16 - tz}-bit codes stored in the top bits of 16 (the low {tz} bits of every "
                f"code are 0; codes up to {mx}), but camera.bit_depth is {bits}",
                f"set camera.bit_depth to 16 or shift the frames right by {tz}", view))
        elif 2 * len(over) >= len(wide):
            need = max(int(mx).bit_length(), 1)
            out.append(Finding(
                "error", "bit-depth-exceeded", where_bits,
                f"codes up to {mx} exceed the {bits}-bit range (max {top}) in {len(over)} of "
                f"{len(wide)} frames",
                f"set camera.bit_depth to {need} (the camera's ADC bits) in session.json", view))
        else:
            for i in over:
                out.append(Finding(
                    "error", "code-range", names[i],
                    f"codes up to {maxes[i]} exceed the {bits}-bit range (max {top}) of "
                    "camera.bit_depth, unlike the other frames",
                    "recapture it (the camera's pixel format changed) or check "
                    "camera.bit_depth", view))
        flagged.update(over)
    elif tz >= 2 and bits == 16:
        out.append(Finding(
            "info", "bit-depth-top-bits", where_bits,
            f"{16 - tz}-bit codes stored in the top bits of 16 (low {tz} bits always 0); "
            "camera.bit_depth 16 reads them correctly", "", view))
    elif tz >= 2 and bits < 16 and wide:
        out.append(Finding(
            "warning", "bit-depth-top-bits", where_bits,
            f"the low {tz} bits of every code are 0: {16 - tz}-bit codes stored in the top bits "
            "of 16?", f"if so, set camera.bit_depth to 16 or shift the frames right by {tz}",
            view))
    # codes that use only a small part of the declared range (a clean capture's white
    # frame reaches 50-95 % of full scale)
    if wide and not over:
        bright = max(float(np.percentile(np.asarray(images[i])[::2, ::2], 99.9)) for i in wide)
        if bits > 8 and bright < top / 16:
            need = max(8, int(math.ceil(math.log2(max(bright, 1.0) + 1))))
            out.append(Finding(
                "error", "codes-too-low", where_bits,
                f"the brightest frame reaches only {bright:.0f} of {top} (99.9th percentile): "
                f"less than 1/16 of the {bits}-bit range",
                f"if the camera gives {need}-bit codes, set camera.bit_depth to {need}; "
                "otherwise the frames are far too dark (exposure, lens cap, projector off)",
                view))
        elif bits > 8 and bright < top / 4:
            need = max(8, int(math.ceil(math.log2(max(bright, 1.0) + 1))))
            out.append(Finding(
                "warning", "codes-low", where_bits,
                f"the brightest frame reaches only {bright:.0f} of {top} (99.9th percentile)",
                f"if the camera gives {need}-bit codes, set camera.bit_depth to {need}; "
                "otherwise lengthen the exposure", view))

    # --- lit area and scale from the white and black frames
    kinds = [s.get("kind") for s in specs]
    iw = kinds.index("white") if "white" in kinds else None
    ib = kinds.index("black") if "black" in kinds else None
    white = None if iw is None else np.asarray(images[iw], np.float64)
    black = None if ib is None else np.asarray(images[ib], np.float64)
    lit = _lit_mask(white, black)
    scale = None
    if lit is not None:
        diff = white - (0.0 if black is None else black)
        frac_lit = float(lit.mean())
        scale = float(np.median(diff[lit])) if lit.any() else 0.0
        bright_w = float(np.percentile(white, 99.9))
        # Contrast, not codes: white hardly above black is no light whatever the bit depth.
        if not lit.any() or scale < 0.1 * max(bright_w, 1.0):
            out.append(Finding(
                "error", "no-light", names[iw],
                f"the white frame is hardly brighter than the black one (median difference "
                f"{scale:.0f} codes at a level of {bright_w:.0f}): the projector shows nothing "
                "on the object",
                "check that the projector is on and aimed at the object, the lens cap is off "
                "and the exposure long enough, then recapture", view))
            lit = None
            scale = None
            # no light explains codes far below the range
            out = [f for f in out if f.code not in ("codes-too-low", "codes-low")]
        elif frac_lit < 0.005:
            out.append(Finding(
                "warning", "little-light", names[iw],
                f"only {100 * frac_lit:.2f} % of the pixels are lit", "aim the projector at "
                "the object", view))

    # --- saturation (fraction of lit pixels at the top code)
    for i in range(n):
        if i in flagged or not ints[i] or kinds[i] not in ("fringe", "white"):
            continue
        im = np.asarray(images[i])
        region = im[lit] if lit is not None else im.ravel()
        if region.size == 0:
            continue
        sat = float(np.count_nonzero(region >= top_eff)) / region.size
        if kinds[i] == "fringe" and sat > 0.10:
            out.append(Finding(
                "error", "saturated", names[i],
                f"{100 * sat:.1f} % of the lit pixels are saturated (code {top_eff})",
                "lower the exposure, the gain or the projector brightness and recapture", view))
        elif sat > 0.01:
            what = "texture and thresholds" if kinds[i] == "white" else "the phase"
            out.append(Finding(
                "warning", "saturated", names[i],
                f"{100 * sat:.1f} % of the lit pixels are saturated (code {top_eff}); this "
                f"biases {what} there", "lower the exposure a little", view))

    # --- repeated frames
    out += _repeated_frames(images, kinds, names, lit, scale, view, flagged, rng)

    # --- exposure and fringe signal per period
    if lit is not None and scale:
        out += _exposure_and_signal(specs, images, names, white, black, lit, view, flagged, rng)
    return out


def _repeated_frames(images, kinds, names, lit, scale, view, flagged, rng) -> list[Finding]:
    n = len(images)
    shape = np.asarray(images[0]).shape
    region = lit if lit is not None else np.ones(shape, bool)
    idx = _subsample(region, rng)
    if idx.size < 10:
        return []
    X = np.stack([np.asarray(im, np.float64).ravel()[idx] for im in images])
    if scale is None:
        scale = float(np.median(np.abs(X))) or 1.0
    sq = np.sum(X * X, axis=1)
    d2 = np.maximum(sq[:, None] + sq[None, :] - 2 * X @ X.T, 0.0) / idx.size
    out = []
    for j in range(n):
        if j in flagged:
            continue
        for i in range(j):
            same = np.array_equal(np.asarray(images[i]), np.asarray(images[j]))
            if i in flagged or not same and not kinds[i] == kinds[j] == "fringe":
                continue
            rms = math.sqrt(d2[i, j])
            if same or rms < 0.01 * scale:
                how = "is identical to" if same else (
                    f"shows the same pattern as (rms difference {100 * rms / scale:.1f} % of the "
                    "white-black range)")
                out.append(Finding(
                    "error", "frame-repeated", names[j], f"{how} {names[i]}",
                    "recapture it (the camera delivered a stale frame or the projector did "
                    "not change the pattern), or correct its 'file' in session.json if two "
                    "entries name the same image", view))
                flagged.add(j)
                break
    return out


def _level_groups(specs) -> dict[tuple[str, float], list[int]]:
    groups: dict[tuple[str, float], list[int]] = {}
    for i, s in enumerate(specs):
        if s.get("kind") == "fringe":
            groups.setdefault((s.get("axis", "x"), float(s["period_px"])), []).append(i)
    return groups


def _declared_shifts(specs, idx) -> np.ndarray:
    a = np.array([float(specs[i]["shift_rad"]) for i in idx])
    return a * np.pi / 180 if _looks_like_degrees(a) else a


def _looks_like_degrees(alpha: np.ndarray) -> bool:
    """Shifts beyond 2 pi that lie within [0, 360]: degrees written as radians."""
    return bool(np.max(np.abs(alpha)) > 2 * np.pi + 1e-3 and np.all(np.abs(alpha) <= 360 + 1e-6))


def _phase_spread(uv: np.ndarray) -> float:
    """Smaller over larger eigenvalue of the pixels' unit phasors (1: all round the circle)."""
    b = np.maximum(np.hypot(uv[0], uv[1]), 1e-30)
    ev = np.linalg.eigvalsh(np.cov(np.stack([uv[0] / b, uv[1] / b])))
    return float(ev[0] / ev[1]) if ev[1] > 0 else 0.0


def _fits_another_shift(r, coef, alpha_j, fit_bg, miss) -> bool:
    """Whether the frame is a good fringe of another shift (the shift check reports it)."""
    grid = np.linspace(-np.pi, np.pi, 720, endpoint=False)
    a0 = coef[0] if fit_bg else 0.5
    u, v = (coef[1], coef[2]) if fit_bg else (coef[0], coef[1])
    best, arg = np.inf, 0.0
    for g in grid:
        res = float(np.sqrt(np.mean((r - (a0 + u * np.cos(g) + v * np.sin(g))) ** 2)))
        if res < best:
            best, arg = res, g
    return best < 0.5 * miss and abs(float(_wrap(arg - alpha_j))) > 0.2


def _exposure_and_signal(specs, images, names, white, black, lit, view, flagged, rng
                         ) -> list[Finding]:
    out = []
    idx_px = _subsample(lit, rng)
    wf, bf = white.ravel()[idx_px], (0.0 if black is None else black.ravel()[idx_px])
    den = np.maximum(wf - bf, 1e-9)
    for (_axis, period), idx in _level_groups(specs).items():
        n = len(idx)
        if n < 4 or any(i in flagged for i in idx):
            continue
        alpha = _declared_shifts(specs, idx)
        R = np.stack([(np.asarray(images[i], np.float64).ravel()[idx_px] - bf) / den
                      for i in idx])
        fit_bg = n >= 5  # with 4 frames the background is taken as the white-black mid level
        loo_pred, rest_res, loo_coef = np.empty_like(R), np.empty(n), []
        for j in range(n):
            others = [k for k in range(n) if k != j]
            cols = [np.cos(alpha[others]), np.sin(alpha[others])]
            if fit_bg:
                cols.insert(0, np.ones(n - 1))
            A = np.column_stack(cols)
            y = R[others] - (0.0 if fit_bg else 0.5)
            coef, *_ = np.linalg.lstsq(A, y, rcond=None)
            loo_coef.append(coef)
            rest_res[j] = float(np.sqrt(np.mean((A @ coef - y) ** 2)))
            row = [np.cos(alpha[j]), np.sin(alpha[j])]
            if fit_bg:
                row.insert(0, 1.0)
            loo_pred[j] = np.asarray(row) @ coef + (0.0 if fit_bg else 0.5)
        A = np.column_stack([np.ones(n), np.cos(alpha), np.sin(alpha)])
        full, *_ = np.linalg.lstsq(A, R, rcond=None)
        miss = np.sqrt(np.mean((R - loo_pred) ** 2, axis=1))
        gains = np.sum(R * loo_pred, axis=1) / np.maximum(np.sum(loo_pred ** 2, axis=1), 1e-30)
        gain_res = np.sqrt(np.mean((R - gains[:, None] * loo_pred) ** 2, axis=1))
        # Candidates: frames whose exclusion leaves the rest consistent (noise level). With
        # four equal steps a frame and its opposite step are both candidates; the bad one is
        # the one whose own data are a scaled copy of its prediction.
        best = float(np.min(rest_res))
        cands = [k for k in range(n) if rest_res[k] <= 2 * best + 0.005]
        rest = [k for k in range(n) if k not in cands]
        if len(cands) > 2 or not rest or min(rest_res[rest]) < 2 * max(rest_res[cands]):
            cands = []
        j = min(cands, key=lambda k: gain_res[k]) if cands else -1
        # Flag: it misses its prediction by more than 10 % of the white-black range (a
        # 20 % exposure change of a mid-grey fringe).
        # A frame of another shift is the shift check's to report, but only a period whose
        # phases spread round the circle can tell a shift from an exposure change.
        uv = loo_coef[j][-2:] if j >= 0 else None
        spread_ok = uv is not None and _phase_spread(uv) > 0.2
        pj, rj = (loo_pred[j], R[j]) if j >= 0 else (R[0], R[0])
        pc, rc = pj - pj.mean(), rj - rj.mean()
        corr = float(np.sum(pc * rc) / math.sqrt(max(np.sum(pc * pc) * np.sum(rc * rc), 1e-30)))
        # Evidence of a bad frame, not of a model that fits no frame (a non-linear projector):
        # the frame is a scaled copy of its prediction (exposure, black), or holds no fringe.
        scaled = j >= 0 and gain_res[j] < 0.3 * miss[j]
        if j >= 0 and miss[j] > 0.10 and (scaled or corr < 0.3) and not (
                spread_ok and _fits_another_shift(R[j], loo_coef[j], alpha[j], fit_bg, miss[j])):
            gain = float(gains[j])
            i = idx[j]
            flagged.add(i)
            if gain < 0.2:
                msg = (f"is black or nearly so: {100 * gain:.0f} % of the exposure of the other "
                       f"frames of period {period:g} px")
                code = "frame-dark"
            elif corr < 0.5:
                msg = (f"shows no fringes of period {period:g} px (correlation {corr:.2f} with "
                       f"what the other steps predict; exposure {100 * gain:.0f} %)")
                code = "frame-no-signal"
            else:
                msg = (f"is exposed differently from the other frames of period {period:g} px: "
                       f"{100 * gain:.0f} % of their level (white and black frames give the "
                       "scale)")
                code = "frame-exposure"
            # One fringe wider than the object: each frame is nearly uniform there, and a
            # non-linear projector (gamma) then looks like an exposure change.
            wide_period = not spread_ok
            if wide_period:
                msg += ("; for a period wider than the object a non-linear projector (gamma) "
                        "looks the same")
            out.append(Finding("warning" if wide_period else "error", code, names[i], msg,
                               "recapture it (projector or camera out of step, exposure or "
                               "gain changed, flicker)"
                               + ("; if the projector has a gamma, correct it" if wide_period
                                  else ""), view))
        # Whole period without modulation (m = amplitude over half the white-black range).
        m = float(np.median(2 * np.hypot(full[1], full[2])))
        if m < 0.1:
            out.append(Finding(
                "error" if m < 0.03 else "warning", "period-no-signal",
                f"frames {_frames_list(idx)}",
                f"period {period:g} px has a median modulation of {100 * m:.1f} % of the "
                "white-black range", "the fringes are too fine for the optics, out of focus, or "
                "not shown: check the projector and the focus", view))
    return out


# --------------------------------------------------------------------------- shifts
@dataclass
class ShiftEstimate:
    """Phase shifts estimated from the images of one period (:func:`estimate_shifts`).

    Attributes
    ----------
    shifts : (N,) float64
        ``alpha_k - alpha_0`` in [0, 2 pi), radians (frame 0 is the reference).
    reliable : bool
        False when the pixels' phases cover too little of the circle (a coarse period
        over a small object): the shifts are then not determined by the images.
    spread : float
        Smaller over larger eigenvalue of the pixels' ``(cos phi, sin phi)`` scatter
        (1: phases all round the circle, 0: all the same).
    residual : float
        RMS residual of the fit over the modulation (noise relative to the fringe).
    """

    shifts: np.ndarray
    reliable: bool
    spread: float
    residual: float


def estimate_shifts(stack: np.ndarray, mask: np.ndarray | None = None, *,
                    direction: tuple[float, float] = (1.0, 0.0), iterations: int = 30,
                    rng: int | np.random.Generator | None = 0) -> ShiftEstimate:
    """Estimate each frame's phase shift from the images themselves.

    Parameters
    ----------
    stack : (N, H, W) array
        The N >= 3 frames of one period, ``I_k = a + b cos(phi + alpha_k)``.
    mask : (H, W) bool array, optional
        Pixels to use (high modulation); default all.
    direction : (float, float)
        The camera-image direction ``(du, dv)`` along which the projector coordinate
        (hence ``phi``) increases; it resolves the sign (see Notes). For vertical
        fringes and a projector beside the camera, ``(1, 0)``.
    iterations : int
        Alternations of the least-squares steps.
    rng : int or Generator, optional
        Seed of the pixel subsample.

    Returns
    -------
    ShiftEstimate

    Raises
    ------
    ValueError
        For fewer than 3 frames, a mask of another shape, or fewer than 10 pixels.

    Notes
    -----
    Advanced iterative algorithm (Wang and Han 2004) started from the principal
    components (Vargas et al. 2011). Over M pixels, ``D = I - mean_k I`` is the
    rank-2 product ``D_k(x) = cos(alpha_k) u(x) + sin(alpha_k) v(x)`` with
    ``u = b cos phi``, ``v = -b sin phi``; its first two left singular vectors give
    the start. Then alternately, per pixel ``(a, u, v)`` from
    ``I_k = a + u cos alpha_k + v sin alpha_k`` (Eq. 3.17) and per frame
    ``(cos alpha_k, sin alpha_k)`` from the same equation over all pixels.
    ``{phi + c, alpha_k - c}`` and ``{-phi, -alpha_k}`` give the same images, so the
    images fix the shifts only relative to frame 0 and up to their sign; the sign
    is the one for which ``phi`` grows along ``direction`` (projector columns grow
    that way in the camera image), and the common constant is the phase origin,
    which only other periods or the projector geometry can check. From five frames on
    the exact fit is unique; four frames (and a per-pixel background) fit exactly a
    one-parameter family of shift sets (a conic through four points), so there the
    answer is the member nearest the principal-component start, which assumes the
    pixels' phases are spread evenly round the circle (a period of many fringes).

    References
    ----------
    Z. Wang and B. Han, "Advanced iterative algorithm for phase extraction of
    randomly phase-shifted interferograms", Opt. Lett. 29 (2004) 1671-1673.
    J. Vargas, J. A. Quiroga and T. Belenguer, "Phase-shifting interferometry based
    on principal component analysis", Opt. Lett. 36 (2011) 1326-1328.

    Examples
    --------
    >>> u = np.arange(64.0)[None, :].repeat(8, axis=0)
    >>> alpha = np.array([0.0, 1.2, 2.9, 4.4, 5.3])
    >>> stack = 100 + 50 * np.cos(2 * np.pi * u / 16 + alpha[:, None, None])
    >>> est = estimate_shifts(stack, iterations=200)
    >>> np.round(est.shifts, 6).tolist(), est.reliable
    ([0.0, 1.2, 2.9, 4.4, 5.3], True)
    """
    st = np.asarray(stack, dtype=np.float64)
    if st.ndim != 3 or st.shape[0] < 3:
        raise ValueError(f"stack must be (N >= 3, H, W), got shape {st.shape}")
    n, h, w = st.shape
    m = np.ones((h, w), bool) if mask is None else np.asarray(mask, bool)
    if m.shape != (h, w):
        raise ValueError(f"mask must have shape {(h, w)}, got {m.shape}")
    m = m & np.all(np.isfinite(st), axis=0)
    idx = _subsample(m, np.random.default_rng(rng))
    if idx.size < 10:
        raise ValueError(f"estimate_shifts needs at least 10 valid pixels, got {idx.size}")
    X = st.reshape(n, -1)[:, idx]
    D = X - X.mean(axis=0)
    U, S, _ = np.linalg.svd(D, full_matrices=False)
    alpha = np.arctan2(U[:, 1] * S[1], U[:, 0] * S[0])
    for _ in range(int(iterations)):
        A = np.column_stack([np.ones(n), np.cos(alpha), np.sin(alpha)])
        coef, *_ = np.linalg.lstsq(A, X, rcond=None)  # (3, M): a, u, v per pixel
        alpha = _best_shifts(coef, X, alpha)
    A = np.column_stack([np.ones(n), np.cos(alpha), np.sin(alpha)])
    coef, *_ = np.linalg.lstsq(A, X, rcond=None)
    b = np.hypot(coef[1], coef[2])
    residual = float(np.sqrt(np.mean((A @ coef - X) ** 2)) / max(np.median(b), 1e-30))
    cphi, sphi = coef[1] / np.maximum(b, 1e-30), -coef[2] / np.maximum(b, 1e-30)
    cov = np.cov(np.stack([cphi, sphi]))
    ev = np.linalg.eigvalsh(cov)
    spread = float(ev[0] / ev[1]) if ev[1] > 0 else 0.0
    # Sign: phi computed with these shifts must grow along `direction`.
    from fringescan.processing.phase import phase_from_shifts

    phi = phase_from_shifts(st, alpha).wrapped_phase
    if _gradient_sign(phi, m, direction) < 0:
        alpha = -alpha
    rel = np.mod(alpha - alpha[0], 2 * np.pi)
    rel[np.isclose(rel, 2 * np.pi, atol=1e-9)] = 0.0
    # Below 0.2 the phases span less than about 1.6 rad: the frame step is ill-posed. Three
    # frames fit any three shifts exactly (three unknowns per pixel): nothing to estimate.
    return ShiftEstimate(rel, spread > 0.2 and n >= 4, spread, residual)


def _best_shifts(coef: np.ndarray, X: np.ndarray, alpha: np.ndarray) -> np.ndarray:
    """Per frame the shift minimising sum_x (I_k - a - u cos alpha - v sin alpha)^2.

    A constrained (on the unit circle) least-squares step, so the alternation only
    ever lowers the residual: a 0.1 degree grid, then Newton steps.
    """
    B = coef[1:]  # (2, M): u, v
    Q = B @ B.T
    p = B @ (X - coef[0]).T  # (2, N)
    grid = np.linspace(-np.pi, np.pi, 3600, endpoint=False)
    c, s = np.cos(grid), np.sin(grid)
    quad = Q[0, 0] * c * c + 2 * Q[0, 1] * c * s + Q[1, 1] * s * s
    f = quad[:, None] - 2 * (c[:, None] * p[0] + s[:, None] * p[1])
    a = grid[np.argmin(f, axis=0)]
    for _ in range(3):
        c, s = np.cos(a), np.sin(a)
        d1 = (2 * (Q[1, 1] - Q[0, 0]) * c * s + 2 * Q[0, 1] * (c * c - s * s)
              + 2 * (p[0] * s - p[1] * c))
        d2 = (2 * (Q[1, 1] - Q[0, 0]) * (c * c - s * s) - 8 * Q[0, 1] * c * s
              + 2 * (p[0] * c + p[1] * s))
        a = a - np.where(d2 > 0, d1 / np.where(d2 > 0, d2, 1.0), 0.0)
    return a


def _gradients(phi: np.ndarray, valid: np.ndarray, stride: int = 1
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Wrapped differences over ``stride`` pixels along u and v, and their mask."""
    s = int(stride)
    gu = _wrap(phi[:-s, s:] - phi[:-s, :-s])
    gv = _wrap(phi[s:, :-s] - phi[:-s, :-s])
    ok = valid[:-s, :-s] & valid[:-s, s:] & valid[s:, :-s]
    return gu, gv, ok


def _chain_sign(phi: np.ndarray, pred: np.ndarray, valid: np.ndarray) -> int:
    """+1 if ``phi`` follows the coarser periods' prediction, -1 if it runs the other way."""
    if not valid.any():
        return 0
    plus = abs(np.mean(np.exp(1j * (phi - pred)[valid])))
    minus = abs(np.mean(np.exp(1j * (-phi - pred)[valid])))
    if minus > 0.5 and minus > plus + 0.3:
        return -1
    return 1 if plus > 0.5 and plus > minus + 0.3 else 0


def _gradient_sign(phi: np.ndarray, valid: np.ndarray, direction) -> float:
    gu, gv, ok = _gradients(phi, valid)
    d = np.asarray(direction, np.float64)
    d = d / max(np.linalg.norm(d), 1e-30)
    if not ok.any():
        return 0.0
    return float(np.median(gu[ok] * d[0] + gv[ok] * d[1]))


def _expected_direction(calibration, axis: str) -> tuple[float, float] | None:
    """Camera-image direction along which the projector coordinate grows (from the rig)."""
    try:
        cam, prj = calibration.camera, calibration.projector
        c = np.array([[cam.K[0, 2], cam.K[1, 2]]])
        k = 0 if axis == "x" else 1
        dirs = []
        for z in (0.5, 1.0, 2.0, 4.0):
            depth = z * max(float(np.linalg.norm(prj.t)), 1.0) * 2
            pts = []
            for duv in ((0, 0), (1, 0), (0, 1)):
                ray = cam.rays(c + np.array(duv, float))[0]
                pts.append(ray * depth / ray[2])
            p = prj.project(np.array(pts))[:, k]
            dirs.append((p[1] - p[0], p[2] - p[0]))
        d = np.median(np.array(dirs), axis=0)
        if not np.all(np.isfinite(d)) or np.linalg.norm(d) == 0:
            return None
        return float(d[0]), float(d[1])
    except Exception:  # a calibration too broken to say: the caller falls back
        return None


def _nice_period(p: float, declared: float | None = None) -> float:
    """The period to suggest for a measured one.

    A power of two or a reordering of the declared value's digits (218 for 128) within
    6 % (the measurement's accuracy against a coarse period), else the measured period
    rounded to an integer.
    """
    from itertools import permutations

    cands = {float(2 ** k) for k in range(1, 13)}
    if declared is not None and float(declared).is_integer():
        digits = str(int(declared))
        cands |= {float("".join(q)) for q in permutations(digits) if q[0] != "0"}
    near = [c for c in cands if abs(c / p - 1) < 0.06]
    if near:
        return min(near, key=lambda c: abs(c / p - 1))
    return float(round(p))


def check_shifts_and_periods(specs: Sequence[dict], images: Sequence[np.ndarray], *,
                             view: int | str = 0, names: Sequence[str] | None = None,
                             direction: dict[str, tuple[float, float]] | None = None,
                             lit: np.ndarray | None = None, skip: Sequence[int] = (),
                             extent: dict[str, float] | None = None,
                             rng: int | np.random.Generator | None = 0
                             ) -> tuple[list[Finding], dict]:
    """Check the declared ``shift_rad`` and ``period_px`` of a view against its images.

    Parameters
    ----------
    specs, images, view, names
        As :func:`check_frames`.
    direction : dict, optional
        Per axis (``"x"``, ``"y"``) the camera-image direction along which the
        projector coordinate grows (from the calibration); default ``(1, 0)`` for x
        and ``(0, 1)`` for y, and sign findings are then warnings.
    lit : (H, W) bool array, optional
        Lit pixels (from the white and black frames).
    skip : sequence of int
        Frames already found bad (their periods are not checked).
    extent : dict, optional
        Projector width (``"x"``) and height (``"y"``) in px: the coarsest period gives an
        absolute coordinate only if it is at least that long.
    rng : int or Generator, optional
        Seed of the pixel subsamples.

    Returns
    -------
    findings : list of Finding
    measured : dict
        ``shifts`` (per period: declared and estimated, relative to frame 0),
        ``period_ratio`` (measured over declared ratio to the reference period),
        ``origin_rad`` (phase of each period against the coarsest), and
        ``projector_coord`` ((H, W) projector coordinate from the unwrapped finest
        period, NaN where unknown) with its ``axis``.

    Notes
    -----
    Per period the wrapped phase ``phi`` is computed with the declared shifts
    (Eq. 3.18). *Degrees*: shifts beyond 2 pi within [0, 360]. *Sign*: ``phi`` must
    grow along ``direction``; with the shifts negated it falls. *Shifts*:
    :func:`estimate_shifts` against the declared ones, relative to frame 0, 0.2 rad
    tolerance (the estimate's noise is ~1e-3 rad; the smallest difference a flipped
    16-step set shows is 2 * 2 pi / 16 = 0.79 rad). *Periods*: the wrapped phase
    gradients of two periods are in the ratio of the periods,
    ``grad phi_l / grad phi_ref = P_ref / P_l``, measured by least squares with the
    finest unaliased period as the regressor; a deviation over 3 % is a typo.
    *Origin*: unwrapping coarse to fine, period ``l`` must match
    ``Phi_(l-1) P_(l-1) / P_l``; the circular mean of the difference is its phase
    offset ``c_l`` (0 when the shifts share the origin of the coarsest period).
    """
    from fringescan.processing.phase import phase_from_shifts

    rng = np.random.default_rng(rng)
    names = [str(s.get("file", f"frame {i}")) for i, s in enumerate(specs)] \
        if names is None else list(names)
    out: list[Finding] = []
    measured: dict = {"shifts": {}, "period_ratio": {}, "origin_rad": {}}
    groups = _level_groups(specs)
    by_axis: dict[str, list[tuple[float, list[int]]]] = {}
    for (axis, period), idx in groups.items():
        by_axis.setdefault(axis, []).append((period, idx))
    skip = set(skip)
    extents = extent or {}
    for axis, levels in by_axis.items():
        extent = extents.get(axis)
        levels.sort(key=lambda t: -t[0])
        counts = [len(ix) for _, ix in levels]
        usual = max(counts)
        # A group too small to give a phase: usually a period_px typo in its frames.
        for period, idx in levels:
            if len(idx) >= 3:
                continue
            short = [p for p, ix in levels if len(ix) + len(idx) == usual and p != period]
            guess = min(short, key=lambda p: abs(p - period)) if short else None
            hint = (f"period_px {guess:g} (that period has {usual - len(idx)} of the usual "
                    f"{usual} frames)" if guess is not None else "the period of its neighbours")
            out.append(Finding(
                "error", "period-group", f"frames {_frames_list(idx)}",
                f"only {len(idx)} frame(s) have period_px {period:g} on axis {axis}: a phase "
                "needs at least 3 phase-shifted images",
                f"in session.json set period_px of frame(s) {_frames_list(idx)} to {hint}", view))
        levels_all = list(levels)
        levels = [(p, ix) for p, ix in levels if len(ix) >= 3 and not skip.intersection(ix)]
        if not levels:
            continue
        default_dir = (1.0, 0.0) if axis == "x" else (0.0, 1.0)
        geo = direction is not None and direction.get(axis) is not None
        d = direction[axis] if geo else default_dir
        sign_level = "error" if geo else "warning"
        phis, valids, usable = [], [], []
        Phi_run, P_run = None, None  # running temporal unwrap for the sign of fine periods
        for period, idx in levels:
            raw = np.array([float(specs[i]["shift_rad"]) for i in idx])
            alpha = raw
            if _looks_like_degrees(raw):
                alpha = raw * np.pi / 180
                out.append(Finding(
                    "error", "shift-degrees", f"frames {_frames_list(idx)}",
                    f"period {period:g} px: shift_rad runs up to {np.max(np.abs(raw)):g}: "
                    "degrees given for radians",
                    f"multiply shift_rad of frames {_frames_list(idx)} by pi/180 (e.g. 90 -> "
                    "1.5707963)", view))
            stack = np.stack([np.asarray(images[i], np.float64) for i in idx])
            try:
                res = phase_from_shifts(stack, alpha)
            except ValueError as exc:
                out.append(Finding("error", "shift-singular", f"frames {_frames_list(idx)}",
                                   f"period {period:g} px: {exc}",
                                   "give each frame its own shift_rad", view))
                continue
            b = res.modulation
            region = lit if lit is not None else np.ones(b.shape, bool)
            ref_b = float(np.percentile(b[region], 90)) if region.any() else 0.0
            valid = region & (b > 0.25 * ref_b)
            if valid.sum() < 50:
                continue
            phi = res.wrapped_phase
            gu, gv, gok = _gradients(phi, valid)
            gmed = float(np.median(np.hypot(gu[gok], gv[gok]))) if gok.any() else np.inf
            # Beyond ~1 rad per camera pixel the wrapped gradient aliases (a fringe of under
            # 6 pixels can run backwards in space) although each pixel's phase is right: the
            # sign then comes from the coarser periods, temporally.
            pred = None if Phi_run is None else Phi_run * P_run / period
            temporal = gmed >= 1.0 and pred is not None
            if temporal:
                flipped = _chain_sign(phi, pred, valid) < 0
            else:
                flipped = _gradient_sign(phi, valid, d) < 0
            rel_decl = np.mod(alpha - alpha[0], 2 * np.pi)
            entry = {"declared": rel_decl, "frames": list(idx)}
            try:
                est = estimate_shifts(stack, valid, direction=d, rng=rng)
                if temporal and _chain_sign(
                        phase_from_shifts(stack, est.shifts).wrapped_phase, pred, valid) < 0:
                    est.shifts = np.mod(-est.shifts, 2 * np.pi)
                entry.update(estimated=est.shifts, reliable=est.reliable, spread=est.spread)
            except ValueError:
                est = None
            measured["shifts"][f"{axis}{period:g}"] = entry
            if flipped:
                out.append(Finding(
                    sign_level, "shift-sign", f"frames {_frames_list(idx)}",
                    f"period {period:g} px: the declared shifts run the other way (the phase "
                    "falls where the projector coordinate grows"
                    + ("" if geo else ", assuming projector columns grow with camera columns")
                    + ")", f"negate shift_rad of frames {_frames_list(idx)}", view))
                phi = -phi
            elif est is not None and est.reliable:
                err = _wrap(est.shifts - rel_decl)
                bad = [idx[k] for k in range(len(idx)) if abs(err[k]) > 0.2]
                if bad:
                    fixes = ", ".join(f"{idx[k]:04d}: {float(alpha[0] + est.shifts[k]):.4f}"
                                      for k in range(len(idx)) if abs(err[k]) > 0.2)
                    out.append(Finding(
                        "error", "shift-frame", f"frames {_frames_list(bad)}",
                        f"period {period:g} px: the images say these frames are shifted by "
                        + ", ".join(f"{float(est.shifts[k]):.3f}" for k in range(len(idx))
                                    if abs(err[k]) > 0.2)
                        + " rad from frame "
                        f"{idx[0]:04d}, the manifest by "
                        + ", ".join(f"{float(rel_decl[k]):.3f}" for k in range(len(idx))
                                    if abs(err[k]) > 0.2),
                        f"set shift_rad of frame {fixes}", view))
                    continue
            if pred is None:
                Phi_run = phi
            else:
                c, _ = _circmean(_wrap(phi - pred)[valid])
                Phi_run = phi + 2 * np.pi * np.round((pred + c - phi) / (2 * np.pi)) - c
            P_run = period
            phis.append(phi)
            valids.append(valid)
            usable.append((period, idx))
        if len(usable) < 2:
            if usable and usable[0][0] == levels_all[0][0] and (
                    extent is None or usable[0][0] >= extent):
                measured["projector_coord"] = _coord_single(phis, valids, usable, axis)
            continue
        if _check_period_ratios(usable, phis, valids, view, out, measured, axis) is not None:
            coord = _check_origins(usable, phis, valids, view, out, measured, axis)
            # absolute only from the session's coarsest period, one fringe over the projector
            if usable[0][0] == levels_all[0][0] and (extent is None or usable[0][0] >= extent):
                measured["projector_coord"] = coord
                measured["axis"] = axis
    return out, measured


def _coord_single(phis, valids, usable, axis):
    if len(usable) != 1:
        return None
    period = usable[0][0]
    return np.where(valids[0], np.mod(phis[0], 2 * np.pi) * period / (2 * np.pi), np.nan)


def _check_period_ratios(usable, phis, valids, view, out, measured, axis) -> list[float] | None:
    """Measure each period against the next coarser one; name the fewest periods that are off.

    Returns the periods to unwrap with (declared, or measured where a typo was found),
    or None when the periods cannot be measured.
    """
    D = [p for p, _ in usable]
    grads = [_gradients(p, v) for p, v in zip(phis, valids, strict=True)]
    med = [float(np.median(np.hypot(gu[ok], gv[ok]))) if ok.any() else np.inf
           for gu, gv, ok in grads]
    ratios: list[float] = []  # measured P_(l-1) / P_l
    P = list(D)
    valid = np.logical_and.reduce(valids)
    Phi = phis[0].copy()
    for lv in range(1, len(usable)):
        q = D[lv - 1] / D[lv]
        # Both phases move < 0.5 rad per camera pixel (median): wrapped differences alias
        # beyond pi and a steeper phase reaches pi at foreshortened edges, biasing low. Then
        # grad phi_l / grad phi_(l-1) = P_(l-1) / P_l by least squares on the finer one.
        raw = None
        if med[lv] < 0.5 and med[lv - 1] < 0.5:
            # Over a stride where the finer phase moves ~0.8 rad: the noise of both phases is
            # then negligible against the differences (per-pixel differences of a coarse
            # phase are noise-dominated, and the noise in the regressor biases the ratio).
            stride = int(np.clip(0.8 / max(med[lv], 1e-6), 1, min(phis[0].shape) // 4))
            gu_c, gv_c, ok_c = _gradients(phis[lv - 1], valids[lv - 1], stride)
            gu_f, gv_f, ok_f = _gradients(phis[lv], valids[lv], stride)
            m = ok_c & ok_f
            rho = q
            if m.sum() > 50:
                rho = float(np.sum(gu_f[m] ** 2 + gv_f[m] ** 2)
                            / np.sum(gu_c[m] * gu_f[m] + gv_c[m] * gv_f[m]))
                res = np.concatenate([gu_c[m] - gu_f[m] / rho, gv_c[m] - gv_f[m] / rho])
                fine2 = float(np.sum((gu_f[m] / rho) ** 2 + (gv_f[m] / rho) ** 2))
                # relative standard error, x2: neighbouring differences share a pixel
                rel_se = 2 * math.sqrt(float(np.sum(res ** 2)) / max(res.size - 1, 1) / fine2)
                raw = rho
                # 3 % or 5 standard errors: within that the declared ratio stands
                if abs(rho / q - 1) <= max(0.03, 5 * rel_se):
                    rho = q
        else:
            # Unwrapped against the coarser period: the ratio that makes them coherent.
            rho = q
            sub = np.flatnonzero(valid.ravel())[:: max(1, int(valid.sum()) // 5000)]
            if sub.size > 50:
                cand = q * np.exp(np.linspace(np.log(0.25), np.log(4.0), 2001))
                z = np.abs(np.mean(np.exp(1j * (phis[lv].ravel()[sub][None, :]
                                                 - cand[:, None] * Phi.ravel()[sub][None, :])),
                                   axis=1))
                zq = float(np.abs(np.mean(np.exp(1j * (phis[lv].ravel()[sub]
                                                        - q * Phi.ravel()[sub])))))
                if zq < 0.5 and z.max() > 0.6:
                    rho = float(cand[int(np.argmax(z))])
        ratios.append(rho)
        measured["period_ratio"][f"{axis}{D[lv]:g}"] = (rho if raw is None else raw) / q
        # unwrap this period with the measured ratio, so the next one is measured too
        pred = Phi * rho
        c, _ = _circmean(_wrap(phis[lv] - pred)[valid]) if valid.any() else (0.0, 0.0)
        Phi = phis[lv] + 2 * np.pi * np.round((pred + c - phis[lv]) / (2 * np.pi)) - c
    # 3 %: two periods' phases are one projector coordinate scaled, exact up to noise
    # (measured within 1 % on clean sessions); a typo is rarely that close.
    best = None
    for anchor in range(len(D)):
        cand = [0.0] * len(D)
        cand[anchor] = D[anchor]
        for lv in range(anchor + 1, len(D)):
            cand[lv] = cand[lv - 1] / ratios[lv - 1]
        for lv in range(anchor - 1, -1, -1):
            cand[lv] = cand[lv + 1] * ratios[lv]
        changed = [lv for lv in range(len(D)) if abs(cand[lv] / D[lv] - 1) > 0.03]
        if best is None or len(changed) < len(best[1]):
            best = (cand, changed)
    cand, changed = best
    if not changed:
        return D
    # An error beyond 15 %: typos are far off (218 for 128, 46 for 64), while a strongly
    # curved surface can bias the measured ratio by a few per cent (the 254 mm cylinder at
    # 32 px read 30 px): below that it is a warning, and the declared periods stand.
    severe = [lv for lv in changed if abs(cand[lv] / D[lv] - 1) > 0.15]
    for lv in changed:
        idx = usable[lv][1]
        true = _nice_period(cand[lv], D[lv])
        others = ", ".join(f"{D[k]:g}" for k in range(len(D)) if k not in changed)
        out.append(Finding(
            "error" if severe else "warning", "period-ratio", f"frames {_frames_list(idx)}",
            f"period_px {D[lv]:g} does not fit the images: against period(s) {others} px "
            f"their phase gives {cand[lv]:.0f} px",
            f"set period_px of frames {_frames_list(idx)} to {true:g}", view))
        if severe:
            P[lv] = true
    return None if severe else D


def _circmean(x: np.ndarray) -> tuple[float, float]:
    z = np.mean(np.exp(1j * x))
    return float(np.angle(z)), float(np.abs(z))


def _check_origins(usable, phis, valids, view, out, measured, axis) -> np.ndarray:
    P = [p for p, _ in usable]
    valid = np.logical_and.reduce(valids)
    Phi = phis[0].copy()  # the coarsest period, taken as absolute
    offsets = [0.0]
    for lv in range(1, len(usable)):
        q = P[lv - 1] / P[lv]
        pred = Phi * q
        c, coh = _circmean(_wrap(phis[lv] - pred)[valid]) if valid.any() else (0.0, 0.0)
        measured.setdefault("coherence", {})[f"{axis}{P[lv]:g}"] = coh
        if coh < 0.3:
            idx = usable[lv][1]
            out.append(Finding(
                "error", "period-unwrap", f"frames {_frames_list(idx)}",
                f"period {P[lv]:g} px cannot be unwrapped from period {P[lv - 1]:g} px "
                f"(phase coherence {coh:.2f}): wrong shifts, or periods too far apart for "
                "the noise", f"check shift_rad of frames {_frames_list(idx)}", view))
            return np.full(Phi.shape, np.nan)
        offsets.append(c)
        k = np.round((pred + c - phis[lv]) / (2 * np.pi))
        Phi = phis[lv] + 2 * np.pi * k - c  # offset removed: the chain stays on the coarsest
    for lv in range(1, len(usable)):
        measured["origin_rad"][f"{axis}{P[lv]:g}"] = offsets[lv]
    c = np.array(offsets[1:])
    ratio = P[0] / np.array(P[1:])
    # 0.5 rad: a tenth of a fringe shift of a period against the coarsest is beyond noise
    # (its circular mean over thousands of pixels is good to ~0.01 rad) and still small
    # against the pi where temporal unwrapping breaks.
    tol = 0.5
    coord = np.where(valid, Phi * P[-1] / (2 * np.pi), np.nan)
    if np.all(np.abs(c) <= tol):
        return coord
    frames_all = [i for _, ix in usable for i in ix]
    # Fewest periods off first: only when every finer period is off can one common origin
    # (or the coarsest period's) explain them (otherwise its multiples alias onto any c_l).
    if len(c) >= 2 and np.all(np.abs(c) > tol):
        grid = np.linspace(-np.pi, np.pi, 7201)
        # a common origin c0 for every period: c_l = c0 (1 - P_0 / P_l)
        cost = np.max(np.abs(_wrap(c[None, :] - grid[:, None] * (1 - ratio[None, :]))), axis=1)
        best = int(np.argmin(cost + 1e-6 * np.abs(grid)))
        if cost[best] < tol / 2:
            c0 = float(grid[best])
            out.append(Finding(
                "error", "shift-origin", f"frames {_frames_list(frames_all)}",
                f"the shifts of every period lack the same phase origin: the images put each "
                f"pattern's phase at projector column 0 at shift_rad {c0:+.3f} rad (e.g. sine "
                "instead of cosine patterns, or phase zero at another column)",
                f"add {c0:.4f} to shift_rad of frames {_frames_list(frames_all)}", view))
            return coord
        # only the coarsest off: c_l = -c0 P_0 / P_l
        cost = np.max(np.abs(_wrap(c[None, :] + grid[:, None] * ratio[None, :])), axis=1)
        best = int(np.argmin(cost + 1e-6 * np.abs(grid)))
        if cost[best] < tol / 2:
            c0 = float(grid[best])
            idx = usable[0][1]
            out.append(Finding(
                "error", "shift-origin", f"frames {_frames_list(idx)}",
                f"period {P[0]:g} px: its shifts lack the phase origin of the other periods "
                f"(offset {c0:+.3f} rad, {c0 * P[0] / (2 * np.pi):+.1f} projector px)",
                f"add {c0:.4f} to shift_rad of frames {_frames_list(idx)}", view))
            return coord
    for lv in range(1, len(usable)):
        if abs(offsets[lv]) <= tol:
            continue
        idx = usable[lv][1]
        alt = "" if len(usable) > 2 else f" (or period {P[0]:g} px is the one off)"
        # A warning, not an error: an uncorrected projector gamma bends the finer phases by
        # the same kind of offset (measured 0.65-1.07 rad at 16 px with gamma 2.2).
        out.append(Finding(
            "warning", "shift-origin", f"frames {_frames_list(idx)}",
            f"period {P[lv]:g} px: its phase is offset by {offsets[lv]:+.3f} rad "
            f"({offsets[lv] * P[lv] / (2 * np.pi):+.1f} projector px) from what the coarser "
            f"periods predict: its shifts lack their phase origin{alt}, or the projector is "
            "not linear (a gamma that `fringescan calibrate gamma --rig` would correct)",
            f"add {offsets[lv]:.4f} to shift_rad of frames {_frames_list(idx)}, or calibrate "
            "the projector's gamma", view))
    return coord


# --------------------------------------------------------------------------- calibration
_CAL_KEYS = ("camera_matrix", "camera_distortion", "camera_size", "projector_matrix",
             "projector_distortion", "projector_size", "R", "T")


def _read_raw_calibration(path: Path) -> dict[str, np.ndarray | None]:
    from fringescan.processing.session import open_filestorage

    fs = open_filestorage(path)
    try:
        raw = {}
        for key in _CAL_KEYS:
            node = fs.getNode(key)
            m = None if node.empty() else node.mat()
            raw[key] = None if m is None else np.asarray(m, dtype=np.float64)
        return raw
    finally:
        fs.release()


def check_calibration(calibration: Any, *, projector_coord: np.ndarray | None = None,
                      axis: str = "x", where: str = "calibration.yml",
                      rng: int | np.random.Generator | None = 0) -> list[Finding]:
    """Check a camera-projector calibration on its own and against a view's data.

    Parameters
    ----------
    calibration : Calibration or path-like
        A :class:`~fringescan.processing.session.Calibration`, or the FileStorage file
        (read key by key, so a NaN or a non-rotation is named by its key before the
        models are built).
    projector_coord : (H, W) array, optional
        The projector coordinate of each camera pixel measured in a view (NaN where
        unknown), e.g. ``check_shifts_and_periods``'s ``measured["projector_coord"]``.
    axis : {"x", "y"}
        Which projector coordinate ``projector_coord`` holds.
    where : str
        The file name used in the findings.
    rng : int or Generator, optional
        Seed of the pixel subsample.

    Returns
    -------
    list of Finding

    Notes
    -----
    On its own: every value finite, ``R`` orthonormal with ``det R = +1``, not
    ``R = I, T = 0`` (no extrinsics), a baseline ``|T|`` of at least 5 mm (0.6 is a
    600 mm baseline written in metres). With data: a subsample of the measured pixels
    is triangulated (ray-plane, Eq. 5.10-5.13) with ``(R, T)`` and with the inverse
    ``(R^T, -R^T T)``; the object must lie in front of both devices and inside the
    projector's image (rows too), at a depth between 0.3 and 50 baselines.

    Examples
    --------
    >>> from fringescan.processing.camera import PinholeModel
    >>> from fringescan.processing.session import Calibration
    >>> cam = PinholeModel.from_fov((64, 48), 100.0)
    >>> [f.code for f in check_calibration(Calibration(cam, cam))]
    ['calibration-no-extrinsics']
    """
    from fringescan.processing.camera import PinholeModel
    from fringescan.processing.session import Calibration, SessionError, load_calibration

    out: list[Finding] = []
    if isinstance(calibration, (str, os.PathLike)):
        path = Path(calibration)
        where = path.name
        try:
            raw = _read_raw_calibration(path)
        except SessionError as exc:
            return [Finding("error", "calibration-unreadable", where, str(exc),
                            "write it as OpenCV FileStorage YAML (see the README)")]
        for key, m in raw.items():
            if m is None:
                out.append(Finding("error", "calibration-missing-key", f"{where}: {key}",
                                   f"key '{key}' is missing",
                                   f"add '{key}' (see the README's calibration format)"))
            elif not np.all(np.isfinite(m)):
                out.append(Finding(
                    "error", "calibration-not-finite", f"{where}: {key}",
                    f"'{key}' holds NaN or inf ({int(np.sum(~np.isfinite(m)))} of {m.size} "
                    "values)", "recalibrate, or copy the values from the calibration tool's "
                    "output again"))
        R = raw.get("R")
        if R is not None and R.size == 9 and np.all(np.isfinite(R)):
            R = R.reshape(3, 3)
            dev = float(np.max(np.abs(R @ R.T - np.eye(3))))
            if dev > 1e-6:
                out.append(Finding(
                    "error", "calibration-not-rotation", f"{where}: R",
                    f"R is not a rotation (R R^T differs from I by up to {dev:.3g})",
                    "give the 3x3 rotation matrix (cv2.Rodrigues turns a rotation vector "
                    "into one); a scaled or transposed-and-edited matrix is not one"))
            elif np.linalg.det(R) < 0:
                out.append(Finding("error", "calibration-not-rotation", f"{where}: R",
                                   "R is a reflection (det R = -1), not a rotation",
                                   "recalibrate: a mirrored image or a left-handed frame"))
        if out:
            return out
        T = raw["T"].ravel() if raw.get("T") is not None else np.zeros(3)
        early = _extrinsics_findings(np.asarray(R).reshape(3, 3), T, where)
        if early:
            return early
        try:
            calibration = load_calibration(path)
        except (SessionError, ValueError) as exc:
            return [Finding("error", "calibration-unreadable", where, str(exc),
                            "fix the named key")]
    if not isinstance(calibration, Calibration):
        raise ValueError(f"calibration must be a Calibration or a path, got "
                         f"{type(calibration).__name__}")
    cam, prj = calibration.camera, calibration.projector
    for name, arr in (("camera_matrix", cam.K), ("camera_distortion", cam.dist),
                      ("projector_matrix", prj.K), ("projector_distortion", prj.dist),
                      ("R", prj.R), ("T", prj.t)):
        if not np.all(np.isfinite(arr)):
            out.append(Finding("error", "calibration-not-finite", f"{where}: {name}",
                               f"'{name}' holds NaN or inf", "recalibrate"))
    if out:
        return out
    baseline = float(np.linalg.norm(prj.t))
    early = _extrinsics_findings(prj.R, prj.t, where)
    if early:
        return early
    if projector_coord is None:
        return out
    coord = np.asarray(projector_coord, np.float64)
    if coord.shape != (cam.height, cam.width):
        out.append(Finding("warning", "calibration-size", f"{where}: camera_size",
                           f"the calibration is for {cam.width}x{cam.height} but the frames are "
                           f"{coord.shape[1]}x{coord.shape[0]}", "use the calibration of "
                           "this camera resolution"))
        return out
    ok = np.isfinite(coord)
    idx = _subsample(ok, np.random.default_rng(rng), 5000)
    if idx.size < 50:
        return out
    uv = cam.pixel_grid().reshape(-1, 2)[idx]
    u_p = coord.ravel()[idx]
    given = _triangulation_score(cam, prj, uv, u_p, axis)
    inv = PinholeModel(K=prj.K, size=prj.size, dist=prj.dist, R=prj.R.T, t=-prj.R.T @ prj.t)
    inverse = _triangulation_score(cam, inv, uv, u_p, axis)
    z = given["depth"]
    axis_pt, axis_dir = calibration.turntable_axis_point, calibration.turntable_axis_direction
    if axis_pt is not None and axis_dir is not None and np.all(np.isfinite(axis_pt)):
        # On a turntable the object stands on the axis: its visible surface lies within the
        # object's own radius of it. R, T inverted put it beside the axis instead (both
        # hypotheses triangulate *a* surface in front of both devices from x fringes alone).
        rg = _axis_distance(given["points"], axis_pt, axis_dir)
        ri = _axis_distance(inverse["points"], axis_pt, axis_dir)
        if rg[0] > 2 * max(rg[1], 20.0) and ri[0] <= 2 * max(ri[1], 20.0):
            return out + [Finding(
                "error", "calibration-RT-inverted", f"{where}: R, T",
                f"with R, T as given the measured surface lies {rg[0]:.0f} mm from the "
                f"turntable axis (the object is {2 * rg[1]:.0f} mm across); with R, T inverted "
                f"it stands on the axis ({ri[0]:.0f} mm): R, T map the projector into the camera",
                "replace R by R^T and T by -R^T T (fringescan wants X_p = R X_c + T, "
                "cv2.stereoCalibrate's convention with the camera first)")]
        if rg[0] > 2 * max(rg[1], 20.0):
            out.append(Finding(
                "warning", "calibration-axis", f"{where}: turntable_axis_point",
                f"the measured surface lies {rg[0]:.0f} mm from the turntable axis (the object "
                f"is {2 * rg[1]:.0f} mm across)", "recalibrate the turntable axis, or check "
                "R, T"))
    if given["good"] < 0.5 and inverse["good"] > max(0.8, 2 * given["good"]):
        out.append(Finding(
            "error", "calibration-RT-inverted", f"{where}: R, T",
            f"with R, T as given only {100 * given['good']:.0f} % of the measured points lie in "
            f"front of both devices and inside the projector image; with them inverted "
            f"{100 * inverse['good']:.0f} % do: R, T map the projector into the camera",
            "replace R by R^T and T by -R^T T (fringescan wants X_p = R X_c + T, "
            "cv2.stereoCalibrate's convention with the camera first)"))
        return out
    if given["good"] < 0.5:
        out.append(Finding(
            "error", "calibration-implausible", f"{where}: R, T",
            f"only {100 * given['good']:.0f} % of the measured points triangulate in front of "
            "both devices and inside the projector image", "the calibration does not belong to "
            "these frames (or the projector size is wrong): recalibrate"))
        return out
    if np.isfinite(z) and not 0.3 * baseline <= z <= 50 * baseline:
        out.append(Finding(
            "error", "calibration-implausible", f"{where}: T",
            f"the measured points lie at a median depth of {z:.1f} mm for a {baseline:.1f} mm "
            f"baseline (a depth of 0.3-50 baselines is plausible)",
            "check the units of T (mm) and of the camera/projector matrices (px)"))
    return out


def _extrinsics_findings(R: np.ndarray, T: np.ndarray, where: str) -> list[Finding]:
    baseline = float(np.linalg.norm(T))
    if baseline < 1e-9:
        what = "R = I and T = 0" if np.allclose(R, np.eye(3), atol=1e-9) else "T = 0"
        return [Finding("error", "calibration-no-extrinsics", f"{where}: R, T",
                        f"{what}: the projector sits in the camera, nothing can be "
                        "triangulated", "give the stereo extrinsics X_p = R X_c + T "
                        "(cv2.stereoCalibrate's R, T in mm) or run `fringescan calibrate`")]
    if baseline < 5.0:
        return [Finding(
            "error", "calibration-T-metres", f"{where}: T",
            f"the baseline |T| is {baseline:.3g} mm: T looks like metres "
            f"({1000 * baseline:.0f} mm); fringescan's lengths are millimetres",
            "multiply T by 1000")]
    return []


def _axis_distance(X: np.ndarray, point, direction) -> tuple[float, float]:
    """Median distance of points from an axis, and half their extent across it (mm)."""
    if X.shape[0] < 10:
        return 0.0, float("inf")
    d = np.asarray(direction, np.float64)
    d = d / np.linalg.norm(d)
    rel = X - np.asarray(point, np.float64)
    perp = rel - np.outer(rel @ d, d)
    e1 = np.cross(d, [1.0, 0, 0] if abs(d[0]) < 0.9 else [0, 1.0, 0])
    e1 /= np.linalg.norm(e1)
    e2 = np.cross(d, e1)
    half = 0.5 * max(np.ptp(np.percentile(perp @ e, [5, 95])) for e in (e1, e2))
    return float(np.median(np.linalg.norm(perp, axis=1))), float(half)


def _triangulation_score(cam, prj, uv, u_p, axis) -> dict:
    from fringescan.processing.geometry import triangulate_points

    X = triangulate_points(cam, prj, uv, u_p, axis=axis)
    fin = np.all(np.isfinite(X), axis=1)
    if not fin.any():
        return {"good": 0.0, "depth": float("nan"), "points": np.zeros((0, 3))}
    zc = X[:, 2]
    Xp = prj.to_device(np.where(fin[:, None], X, 0.0))
    pp = prj.project(np.where(fin[:, None], X, 0.0))
    other = pp[:, 1] if axis == "x" else pp[:, 0]
    extent = prj.height if axis == "x" else prj.width
    good = fin & (zc > 0) & (Xp[:, 2] > 0) & (other >= -0.5) & (other <= extent - 0.5)
    return {"good": float(good.mean()), "points": X[good],
            "depth": float(np.median(zc[good])) if good.any() else float("nan")}


# --------------------------------------------------------------------------- session
def check_session(session: Any, views: Sequence[int] | None = None, *,
                  rng: int | None = 0, shift_views: Sequence[int] | None = None) -> Report:
    """Check a session without processing it: every frame, shift, period and the calibration.

    Parameters
    ----------
    session : fringescan.processing.session.Session
    views : sequence of int, optional
        The views to check (default all).
    shift_views : sequence of int, optional
        The views whose shifts and periods are estimated from the images (the
        slow part: ~3 s a 14-frame view at 1.3 MP); default every checked view.
        ``process`` checks the first view's (declarations are per session) and
        every view's frames.
    rng : int, optional
        Seed of the pixel subsamples (the report is reproducible).

    Returns
    -------
    Report
        Findings per view and for the calibration; ``measured`` holds per view the
        shifts, period ratios and phase origins found.

    Raises
    ------
    SessionError
        For a view that is not in the session.
    """
    from fringescan.processing.session import CALIBRATION, SessionError, read_image

    rep = Report(session=str(session.root))
    indices = list(session.view_indices) if views is None else [int(v) for v in views]
    for v in indices:
        session._view(v)  # raises SessionError naming the known views
    if len(session.manifest.get("cameras") or []) >= 2:
        # the per-view checks group one camera's frames; both cameras' would mix
        raise SessionError(f"{session.root} is a two-camera session (manifest 'cameras'): its "
                           "frames are checked and measured by `fringescan stereo process`")
    cal_name = session.manifest.get("calibration", CALIBRATION)
    # "calibration": null is a session of images only (phase maps, no points)
    cal_path = session.root / (cal_name if cal_name is not None else CALIBRATION)
    if cal_name is None:
        cal_path = session.root / ".no-calibration"  # never read, whatever lies beside
    cal_findings = check_calibration(cal_path) if cal_path.is_file() else [Finding(
        "info", "calibration-absent", "session.json: calibration",
        f"no calibration file ({cal_path.name}): phase maps only, no points",
        "add calibration.yml to measure points")]
    cal_ok = not any(f.level == "error" for f in cal_findings)
    calib = None
    if cal_ok and cal_path.is_file():
        try:
            calib = session.calibration
        except SessionError as exc:
            cal_findings.append(Finding("error", "calibration-size", cal_path.name, str(exc),
                                        "use the calibration made for this camera resolution"))
            cal_ok = False
    direction = None
    if calib is not None:
        direction = {a: _expected_direction(calib, a) for a in ("x", "y")}
    rep.findings += cal_findings
    prj = session.manifest.get("projector", {})
    extent = {"x": prj.get("width"), "y": prj.get("height")}
    if calib is not None:
        extent = {"x": calib.projector.width, "y": calib.projector.height}
    bits = session.camera_bit_depth
    data_checked = False
    for v in indices:
        entry = session._view(v)
        folder = entry["folder"]
        specs = entry["frames"]
        missing = session.missing_frames(v)
        if missing:
            rep.findings.append(Finding(
                "error", "view-incomplete", f"{folder}",
                f"{len(missing)} frames missing (first {missing[0].name})",
                f"finish the capture (fringescan scan {session.root} --resume) or fix the "
                "'file' entries", v))
            continue
        names = [f"{folder}/{s['file']}" for s in specs]
        try:
            images = [read_image(session.root / folder / s["file"]) for s in specs]
        except SessionError as exc:
            rep.findings.append(Finding("error", "frame-unreadable", folder, str(exc),
                                        "replace the file", v))
            continue
        shapes = {im.shape for im in images}
        if len(shapes) > 1:
            cam = session.manifest["camera"]
            for nm, im in zip(names, images, strict=True):
                if im.shape != (cam["height"], cam["width"]):
                    rep.findings.append(Finding(
                        "error", "frame-size", nm, f"is {im.shape[1]}x{im.shape[0]}, the "
                        f"manifest's camera is {cam['width']}x{cam['height']}", "recapture or "
                        "crop it", v))
            continue
        ff = check_frames(specs, images, bit_depth=bits, view=v, names=names, rng=rng)
        rep.findings += ff
        bad_frames = {names.index(f.where) for f in ff if f.where in names
                      and f.level == "error"}
        fatal = {"bit-depth-top-bits", "bit-depth-exceeded", "codes-too-low", "no-light",
                 "bit-depth-mismatch"}
        if any(f.code in fatal and f.level == "error" for f in ff):
            continue  # the phase checks would only repeat the frames' problem
        if shift_views is not None and v not in shift_views:
            continue
        if session.manifest.get("protocol", {}).get("method") == "fft":
            continue  # single-frame Fourier phase: no phase steps to check
        kinds = [s.get("kind") for s in specs]
        white = images[kinds.index("white")] if "white" in kinds else None
        black = images[kinds.index("black")] if "black" in kinds else None
        lit = _lit_mask(white, black)
        sf, meas = check_shifts_and_periods(specs, images, view=v, names=names,
                                            direction=direction, lit=lit, skip=bad_frames,
                                            extent=extent, rng=rng)
        rep.findings += sf
        coord = meas.pop("projector_coord", None)
        rep.measured[f"view {v}"] = meas
        if (calib is not None and cal_ok and coord is not None and not data_checked
                and not any(f.level == "error" for f in sf)):
            extra = check_calibration(calib, projector_coord=coord,
                                      axis=meas.get("axis", "x"), where=cal_path.name, rng=rng)
            rep.findings += extra
            data_checked = True
    return rep
