"""Tests of fringescan.processing.patterns (thesis 2.2, 2.3, 4.2, 4.3, Table 4.1)."""

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from fringescan.processing.patterns import (
    PROTOCOLS,
    FrameSpec,
    Protocol,
    binary_patterns,
    binary_to_gray,
    box_centres,
    checker_pattern,
    exponential_periods,
    fringe_patterns,
    get_protocol,
    gray_code_decode_bits,
    gray_code_orders,
    gray_code_patterns,
    gray_to_binary,
    linear_periods,
    phase_shifts,
    projector_timing,
    quantize,
    square_wave_patterns,
)
from fringescan.processing.phase import phase_from_equal_steps

THESIS = Path(__file__).resolve().parents[2] / "shared" / "reference" / "000_04a1c916ac2c382f.txt"


def wrap(x):
    return np.angle(np.exp(1j * x))


# ----------------------------------------------------------------- fringes
def test_phase_shifts():
    np.testing.assert_allclose(phase_shifts(4), [0, np.pi / 2, np.pi, 3 * np.pi / 2], atol=0)
    assert phase_shifts(16).shape == (16,)
    with pytest.raises(ValueError, match="n_steps"):
        phase_shifts(0)


def test_fringe_values_and_range():
    f = fringe_patterns(32, 4, size=(64, 8))
    assert f.shape == (4, 8, 64) and f.dtype == np.float64
    assert f.min() >= 0.0 and f.max() <= 1.0
    # Frame 0 at u = 0 is the crest (cos 0 = 1), at u = P/2 the trough.
    assert f[0, 0, 0] == 1.0 and abs(f[0, 0, 16]) < 1e-15
    # Rows are identical for axis "x".
    assert np.array_equal(f[:, 0], f[:, 7])
    g = fringe_patterns(32, 4, size=(64, 8), offset=0.3, amplitude=0.2)
    assert abs(g.max() - 0.5) < 1e-12 and abs(g.min() - 0.1) < 1e-3


@pytest.mark.parametrize("period", [4.0, 7.3, 16.0, 512.0, 2048.0])
@pytest.mark.parametrize("n_steps", [4, 8])
def test_period_exact_through_phase_recovery(period, n_steps):
    # The phase of the noiseless patterns must be wrap(2 pi u / P). Float64
    # cos/atan2 are accurate to a few ulp (~1e-15 rad at b = 0.5), so 1e-12 is
    # still sensitive: a relative period error of 1e-15 at u = 1919 would
    # already give 2 pi * 1919 / P * 1e-15 ~ 1e-14, and a wrong shift sign or
    # an off-by-one column gives errors of order 1 rad.
    stack = fringe_patterns(period, n_steps, size=(1920, 2))
    omega = phase_from_equal_steps(stack).wrapped_phase
    u = np.arange(1920)
    err = wrap(omega - 2 * np.pi * u / period)
    assert np.abs(err).max() < 1e-12


def test_axis_y_and_explicit_shifts():
    fx = fringe_patterns(16, 4, size=(40, 24))
    fy = fringe_patterns(16, 4, size=(24, 40), axis="y")
    assert fy.shape == (4, 40, 24)
    np.testing.assert_array_equal(fy, np.transpose(fx, (0, 2, 1)))
    shifts = [0.1, 1.3, 2.0]
    f = fringe_patterns(16, shifts=shifts, size=(16, 2))
    u = np.arange(16)
    for k, a in enumerate(shifts):
        np.testing.assert_allclose(f[k, 1], 0.5 + 0.5 * np.cos(2 * np.pi * u / 16 + a), atol=1e-15)


def test_fringe_bad_input():
    with pytest.raises(ValueError, match="Nyquist"):
        fringe_patterns(1.5)
    with pytest.raises(ValueError, match="axis"):
        fringe_patterns(16, axis="z")
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        fringe_patterns(16, offset=0.5, amplitude=0.6)
    with pytest.raises(ValueError, match="size"):
        fringe_patterns(16, size=(0, 10))
    with pytest.raises(ValueError, match="shifts"):
        fringe_patterns(16, shifts=[])


def test_square_wave():
    sq = square_wave_patterns(32, 4, size=(256, 2))
    assert set(np.unique(sq)) == {0.0, 1.0}
    assert sq.mean() == 0.5  # exactly 50 % duty cycle for P divisible by 4
    c = fringe_patterns(32, 4, size=(256, 2)) - 0.5  # = cos(...) / 2
    away = np.abs(c) > 1e-9  # off the zero crossings the sign decides
    assert np.array_equal(sq[away] == 1.0, c[away] > 0)


def test_quantize_levels():
    ramp = np.linspace(0.0, 1.0, 100_001)
    for bits in (1, 2, 4, 8):
        q = quantize(ramp, bits)
        levels = np.unique(q)
        assert levels.size == 2**bits
        # Rounding to the nearest of L + 1 levels errs by at most 1 / (2 L).
        assert np.abs(q - ramp).max() <= 0.5 / (2**bits - 1) + 1e-15
    assert set(np.unique(quantize(fringe_patterns(8, 4, size=(64, 1)), 1))) == {0.0, 1.0}
    with pytest.raises(ValueError, match="bit_depth"):
        quantize(ramp, 0)
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        quantize(np.array([1.5]), 8)
    with pytest.raises(ValueError, match="NaN"):
        quantize(np.array([np.nan]), 8)


# ----------------------------------------------------------------- Table 4.1
# Thesis Table 4.1 "Gray scale projection and system speeds" (bits, fps, ms).
TABLE_4_1 = [
    (1, 6072, 0.016), (2, 3036, 0.033), (3, 1518, 0.066), (4, 759, 0.13),
    (5, 379, 0.26), (6, 189, 0.52), (7, 94, 1.05), (8, 47, 2.11),
    (9, 24, 4.22), (10, 12, 8.43), (11, 6, 16.9), (12, 3, 33.7),
    (13, 1.5, 67.5), (14, 0.7, 135),
]  # fmt: skip


@pytest.mark.parametrize(("bits", "fps", "ms"), TABLE_4_1)
def test_table_4_1(bits, fps, ms):
    t = projector_timing(bits)
    assert t == (bits, 2**bits, fps, ms)
    assert t.frame_rate_fps == fps and t.exposure_ms == ms


def test_table_4_1_against_thesis_text():
    if not THESIS.exists():
        pytest.skip("thesis text not available")
    text = THESIS.read_text(encoding="utf-8")
    block = text[text.index("Table 4.1. Gray scale") :]
    rows = re.findall(r"^(\d+)\s+([\d.]+)\s+([\d.]+)\s*$", block, flags=re.M)[:14]
    assert len(rows) == 14
    for bits, fps, ms in rows:
        t = projector_timing(int(bits))
        assert (t.frame_rate_fps, t.exposure_ms) == (float(fps), float(ms))


def test_table_range():
    for bad in (0, 15):
        with pytest.raises(ValueError, match="bit_depth"):
            projector_timing(bad)


# ----------------------------------------------------------------- binary and Gray code
def test_gray_conversion():
    n = np.arange(1 << 16, dtype=np.int64)
    g = binary_to_gray(n)
    # Adjacent codes differ in exactly one bit.
    diff = g[1:] ^ g[:-1]
    assert np.all((diff & (diff - 1)) == 0) and np.all(diff > 0)
    assert np.array_equal(gray_to_binary(g), n)
    assert np.unique(g).size == n.size
    with pytest.raises(ValueError, match="integer"):
        binary_to_gray(np.array([1.0]))
    with pytest.raises(ValueError, match="non-negative"):
        gray_to_binary(np.array([-1]))


def test_binary_patterns_decode():
    b = binary_patterns(5, size=(100, 3)) > 0.5
    weights = 2 ** np.arange(4, -1, -1)
    code = np.tensordot(weights, b.astype(int), axes=(0, 0))
    u = np.arange(100)
    assert np.array_equal(code[0], u * 32 // 100)
    assert np.array_equal(code[2], code[0])


@pytest.mark.parametrize(("period", "axis"), [(32.0, "x"), (30.5, "x"), (16.0, "y")])
def test_gray_decode_every_column(period, axis):
    size = (1920, 4) if axis == "x" else (4, 1080)
    extent = 1920 if axis == "x" else 1080
    n_bits = math.ceil(math.log2(math.ceil(extent / period)))
    g = gray_code_patterns(n_bits, size=size, axis=axis, period_px=period) > 0.5
    m = gray_code_decode_bits(g)
    line = m[0] if axis == "x" else m[:, 0]
    assert np.array_equal(line, np.floor(np.arange(extent) / period).astype(int))
    # Each pattern transition changes exactly one bit (the Gray property on screen).
    profile = g[:, 0, :] if axis == "x" else g[:, :, 0]
    changes = np.count_nonzero(profile[:, 1:] != profile[:, :-1], axis=0)
    assert changes.max() == 1


def test_gray_default_period_and_too_few_bits():
    g = gray_code_patterns(4, size=(64, 1)) > 0.5
    assert np.array_equal(gray_code_decode_bits(g)[0], np.arange(64) // 4)
    with pytest.raises(ValueError, match="bits"):
        gray_code_patterns(5, size=(1920, 1), period_px=32)  # 60 periods need 6 bits


def test_complementary_gray_as_documented():
    P, n_bits = 32.0, 6
    g = gray_code_patterns(n_bits, size=(1920, 2), period_px=P, complementary=True) > 0.5
    assert g.shape == (n_bits + 1, 2, 1920)
    u = np.arange(1920)
    # All n_bits + 1 planes decode to the half-period index j = floor(2u/P).
    assert np.array_equal(gray_code_decode_bits(g)[0], np.floor(2 * u / P).astype(int))
    # The extra plane changes only at u = (m + 1/2) P.
    edges = np.flatnonzero(g[-1, 0, 1:] != g[-1, 0, :-1]) + 1
    assert np.array_equal(edges, (np.arange(edges.size) * P + P / 2).astype(int))
    # Orders with the phase of the matching fringes give the absolute phase.
    omega = phase_from_equal_steps(fringe_patterns(P, 4, size=(1920, 2))).wrapped_phase
    for comp, planes in ((True, g), (False, g[:-1])):
        k = gray_code_orders(planes, omega, complementary=comp)
        err = omega + 2 * np.pi * k - 2 * np.pi * u / P
        # Where omega ~ 0 at u = mP the plain rule is ambiguous to rounding; away from it exact.
        ok = np.abs(err) < 1e-9
        assert ok.all() if comp else ok[:, u % P != 0].all()


def test_complementary_gray_tolerates_edge_misregistration():
    # Camera blur or a 1-px registration error moves the captured code edges.
    # Shift every code plane by s pixels (|s| < P/4 keeps each decision a
    # quarter period away from the edge it uses): the complementary rule
    # still gives the true order everywhere, the plain rule fails at the edges.
    P, n_bits, width = 32.0, 6, 1920
    u = np.arange(width)
    g = gray_code_patterns(n_bits, size=(width, 1), period_px=P, complementary=True) > 0.5
    omega = wrap(2 * np.pi * u / P)[None, :]
    truth = np.rint((2 * np.pi * u / P - omega[0]) / (2 * np.pi))
    for s in (-7, -3, 3, 7):
        shifted = np.roll(g, s, axis=2)
        k_comp = gray_code_orders(shifted, omega, complementary=True)[0]
        k_plain = gray_code_orders(shifted[:-1], omega)[0]
        inner = slice(abs(s), width - abs(s))  # np.roll wraps the first |s| columns
        assert np.array_equal(k_comp[inner], truth[inner])
        assert not np.array_equal(k_plain[inner], truth[inner])


def test_decode_bits_validation():
    with pytest.raises(ValueError, match="0/1"):
        gray_code_decode_bits(np.array([[2]]))
    with pytest.raises(ValueError, match="shape"):
        gray_code_decode_bits(np.array(True))
    with pytest.raises(ValueError, match="match"):
        gray_code_orders(np.zeros((3, 2, 2), bool), np.zeros((2, 3)))


# ----------------------------------------------------------------- boxes
@pytest.mark.parametrize("s", [8, 16, 32])
def test_checker_and_centres(s):
    size = (1920, 1080)
    c = checker_pattern(s, size=size)
    assert c.shape == (1080, 1920) and set(np.unique(c)) == {0.0, 1.0}
    nu, nv = 1920 // s, 1080 // s
    blocks = c[: nv * s, : nu * s].reshape(nv, s, nu, s)
    # Each square is uniform and neighbours alternate (top-left white).
    assert np.all(blocks.min(axis=(1, 3)) == blocks.max(axis=(1, 3)))
    j, i = np.mgrid[0:nv, 0:nu]
    assert np.array_equal(blocks[:, 0, :, 0], ((i + j) % 2 == 0).astype(float))
    # Centres are the mean pixel coordinate of each complete square, row-major.
    centres = box_centres(s, size)
    assert centres.shape == (nu * nv, 2)
    vv, uu = np.mgrid[0 : nv * s, 0 : nu * s]
    mean_u = uu.reshape(nv, s, nu, s).mean(axis=(1, 3)).ravel()
    mean_v = vv.reshape(nv, s, nu, s).mean(axis=(1, 3)).ravel()
    np.testing.assert_allclose(centres, np.stack([mean_u, mean_v], axis=1), atol=1e-12)


# ----------------------------------------------------------------- sequences
def test_exponential_periods():
    assert exponential_periods() == (512, 256, 128, 64, 32, 16, 8, 4)
    p = exponential_periods(512, 4, 4)
    assert p[0] == 512 and p[-1] == 4 and len(p) == 4
    ratios = np.array(p[:-1]) / np.array(p[1:])
    # Geometric: every ratio ~ 128**(1/3) = 5.04 up to the rounding to whole pixels.
    assert np.all(np.abs(ratios - 128 ** (1 / 3)) < 0.3)
    with pytest.raises(ValueError, match="collide"):
        exponential_periods(8, 4, 6)


def test_linear_periods():
    p = linear_periods(512, 4, 128)
    assert p[0] == 512 and p[-1] == 4 and len(p) == 128
    counts = 512 / np.array(p)  # fringe counts t = 1, 2, ..., 128
    np.testing.assert_allclose(counts, np.arange(1, 129), rtol=1e-12)
    assert np.allclose(np.diff(512 / np.array(linear_periods(512, 4, 10))), 127 / 9)
    with pytest.raises(ValueError, match="exceed"):
        linear_periods(4, 8, 3)


# ----------------------------------------------------------------- protocols
def test_presets():
    assert set(PROTOCOLS) == {
        "thesis-sculpture", "fast-4step", "thesis-cylinder", "demo", "fft-single",
        "graycode-4step",
        "heterodyne-3f",
    }  # fmt: skip
    s = get_protocol("thesis-sculpture")
    assert s.periods_px == (2048, 512, 256, 128, 64, 32, 16, 8, 4)
    assert s.n_steps == 16 and s.bit_depth == 9
    assert s.timing().frame_rate_fps == 24  # thesis 7.2: 9-bit at 24 fps
    assert s.n_frames == 2 + 9 * 16
    g = get_protocol("graycode-4step")
    assert g.n_frames == 2 + 4 + 7
    assert get_protocol("fft-single").n_frames == 1
    with pytest.raises(ValueError, match="demo"):
        get_protocol("nope")


@pytest.mark.parametrize("name", sorted(PROTOCOLS))
def test_protocol_round_trip_and_frames(name):
    p = PROTOCOLS[name]
    d = json.loads(json.dumps(p.to_dict()))
    assert Protocol.from_dict(d) == p
    frames = p.frames()
    assert len(frames) == p.n_frames
    kinds = [f.kind for f in frames]
    head = ["white", "black"] if p.white_black else []
    assert kinds[: len(head)] == head
    fringes = [f for f in frames if f.kind == "fringe"]
    assert [f.period_px for f in fringes] == [q for q in p.periods_px for _ in range(p.n_steps)]
    assert [f.step for f in fringes] == list(range(p.n_steps)) * len(p.periods_px)
    grays = [f for f in frames if f.kind == "gray"]
    assert [f.bit for f in grays] == list(range(p.gray_bits + p.complementary_gray))
    assert kinds == head + ["fringe"] * len(fringes) + ["gray"] * len(grays)


def test_protocol_pattern():
    p = get_protocol("graycode-4step")
    frames = p.frames()
    size = (1920, 4)
    assert np.all(p.pattern(frames[0], size) == 1) and np.all(p.pattern(frames[1], size) == 0)
    fr = frames[3]  # period 32, step 1
    expected = quantize(fringe_patterns(32, 4, size=size)[1], 8)
    np.testing.assert_array_equal(p.pattern(fr, size), expected)
    gray = np.stack([p.pattern(f, size) for f in frames if f.kind == "gray"])
    np.testing.assert_array_equal(
        gray, gray_code_patterns(6, size=size, period_px=32, complementary=True)
    )
    # 9 bits: 512 levels.
    q = get_protocol("thesis-sculpture").pattern(FrameSpec("fringe", "x", 512.0, 0, 0.0), size)
    assert np.allclose(q * 511, np.rint(q * 511), atol=1e-9)


def test_protocol_validation():
    with pytest.raises(ValueError, match="coarse to fine"):
        Protocol("p", (16, 32), 4)
    with pytest.raises(ValueError, match="n_steps"):
        Protocol("p", (16,), 2)
    with pytest.raises(ValueError, match="complementary"):
        Protocol("p", (16,), 4, complementary_gray=True)
    with pytest.raises(ValueError, match="method"):
        Protocol("p", (16,), 4, method="wavelet")
    with pytest.raises(ValueError, match="unknown"):
        Protocol.from_dict({"name": "p", "periods_px": [16], "n_steps": 4, "colour": 1})
    with pytest.raises(ValueError, match="kind"):
        FrameSpec("rainbow")
