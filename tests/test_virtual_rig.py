"""The virtual rig's ground truth and rendering, against analytic answers.

Fringes are generated here with numpy (CONVENTIONS.md: I_k = 0.5 + 0.5 cos(2 pi u/P
+ 2 pi k/N)) and decoded with the closed form (Eq. 3.20), so these tests do not
depend on processing/patterns.py or processing/phase.py.
"""

from __future__ import annotations

import numpy as np
import pytest

from fringescan.devices.virtual import RigConfig, VirtualRig, load_mesh, rotation_about_axis

# Quarter resolution with the default field of view (f scaled with the size).
SMALL = dict(camera_size=(320, 256), camera_f_px=2835.0 / 4)
PROJ_SHAPE = (1080, 1920)
ALBEDO = 0.8


def quiet(**kw) -> RigConfig:
    """Noise off and 16-bit projector levels: renders are deterministic, the
    projector rounding (<= 0.5/65535) negligible."""
    return RigConfig(**{**SMALL, "shot_noise": False, "read_noise_e": 0.0,
                        "projector_bits": 16, **kw})


def fringes(period_px: float, n_steps: int) -> np.ndarray:
    """(n, 1080, 1920) vertical fringes, CONVENTIONS.md sign convention."""
    u = np.arange(PROJ_SHAPE[1], dtype=np.float64)
    alpha = 2 * np.pi * np.arange(n_steps) / n_steps
    rows = 0.5 + 0.5 * np.cos(2 * np.pi * u[None, :] / period_px + alpha[:, None])
    return np.repeat(rows[:, None, :], PROJ_SHAPE[0], axis=1)


def decode(images: np.ndarray):
    """Closed-form N-step phase (Eq. 3.20): wrapped phase, modulation b, background a."""
    img = np.asarray(images, dtype=np.float64)
    n = img.shape[0]
    alpha = 2 * np.pi * np.arange(n) / n
    s = np.tensordot(np.sin(alpha), img, axes=1)
    c = np.tensordot(np.cos(alpha), img, axes=1)
    return np.arctan2(-s, c), 2.0 / n * np.hypot(s, c), img.mean(axis=0)


def wrap(x):
    return np.angle(np.exp(1j * np.asarray(x)))


def interpolation_phase_bound(omega: float) -> float:
    """Max phase error of bilinear interpolation of cos(omega k) between samples.

    Between projector pixels k and k + 1 the remap returns (1 - f) e^{i omega k}
    + f e^{i omega (k + 1)} = e^{i omega k} ((1 - f) + f e^{i omega}); its phase
    differs from omega (k + f) by arg((1 - f) + f e^{i omega}) - omega f.
    """
    f = np.linspace(0, 1, 10001)
    return float(np.abs(np.angle((1 - f) + f * np.exp(1j * omega)) - omega * f).max())


# --------------------------------------------------------------------------- ground truth
def test_plane_depth_is_the_analytic_ray_plane_intersection():
    rig = VirtualRig("plane", quiet())
    gt = rig.ground_truth()
    K = rig.camera_model().K
    v, u = np.mgrid[0:256, 0:320].astype(np.float64)
    # The plane is z = 1100 mm (axis point), |x|, |y| <= 200 mm; pixel ray (xn, yn, 1).
    xn, yn = (u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1]
    X = np.stack([1100 * xn, 1100 * yn, np.full_like(xn, 1100.0)], axis=-1)
    inside = (np.abs(X[..., 0]) < 200 - 0.01) & (np.abs(X[..., 1]) < 200 - 0.01)
    outside = (np.abs(X[..., 0]) > 200 + 0.01) | (np.abs(X[..., 1]) > 200 + 0.01)
    assert inside.sum() > 0.5 * inside.size and outside.sum() > 1000
    assert gt.hit[inside].all() and not gt.hit[outside].any()
    # open3d casts in float32 (eps * 1100 mm ~ 7e-5 mm, the brief's 1e-3 mm bound);
    # the rig re-intersects the hit triangle in float64, so the error is float64
    # rounding: ~10 operations * 2.2e-16 * 1100 mm ~ 3e-12 mm; 1e-9 mm bounds it.
    np.testing.assert_allclose(gt.points[inside], X[inside], rtol=0, atol=1e-9)
    np.testing.assert_allclose(gt.depth[inside], 1100.0, rtol=0, atol=1e-9)
    np.testing.assert_allclose(gt.normals[inside],
                               np.broadcast_to([0.0, 0.0, -1.0], (inside.sum(), 3)), atol=1e-12)
    assert np.isnan(gt.points[outside]).all() and np.isnan(gt.albedo[outside]).all()
    np.testing.assert_array_equal(gt.albedo[inside], ALBEDO)


def test_sphere_points_lie_on_the_sphere_within_the_faceting_sagitta():
    rig = VirtualRig("sphere", quiet())
    gt = rig.ground_truth()
    mesh = load_mesh("sphere")
    V, F = np.asarray(mesh.vertices), np.asarray(mesh.triangles)
    tri = V[F]
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    # A flat facet with its vertices on the sphere (r = 50) lies inside it; the
    # deepest point is the foot of the centre on the facet plane: sagitta
    # = max over facets of r - |n . v0|.
    sagitta = float((50.0 - np.abs(np.einsum("ij,ij->i", n, tri[:, 0]))).max())
    assert 0 < sagitta < 0.05  # icosphere level 5 on r = 50 mm: ~0.01 mm
    hit = gt.hit
    assert hit.sum() > 2000  # pi (50 mm / 1.55 mm per px)^2 ~ 3300 pixels
    r = np.linalg.norm(gt.points[hit] - [0.0, 0.0, 1100.0], axis=1)
    assert r.max() <= 50.0 + 1e-9 and r.min() >= 50.0 - sagitta - 1e-9
    # Normals: the facet normal is within the largest vertex-to-normal angle of
    # the radial direction (the cone of directions within an angle is convex).
    max_angle = float(np.arccos(np.clip(
        np.einsum("ijk,ik->ij", tri / 50.0, n).min(), -1, 1)))
    radial = (gt.points[hit] - [0.0, 0.0, 1100.0]) / r[:, None]
    ang = np.arccos(np.clip(np.einsum("ij,ij->i", gt.normals[hit], radial), -1, 1))
    assert ang.max() <= max_angle + 1e-9


def test_projector_uv_is_the_projection_of_the_points():
    rig = VirtualRig("bunny", quiet())
    gt = rig.ground_truth()
    proj = rig.projector_model()
    hit = gt.hit
    np.testing.assert_allclose(gt.projector_uv[hit], proj.project(gt.points[hit]),
                               rtol=0, atol=1e-9)
    # Independently: the projector ray through (u_p, v_p) passes through the point.
    d = proj.rays(gt.projector_uv[hit])
    w = gt.points[hit] - proj.center
    miss = np.linalg.norm(w - np.einsum("ij,ij->i", w, d)[:, None] * d, axis=1)
    assert miss.max() < 1e-6  # float64 rounding at ~1300 mm is ~1e-12 mm
    m = gt.mask
    uv = gt.projector_uv[m]
    assert (uv >= 0).all() and (uv[:, 0] <= 1919).all() and (uv[:, 1] <= 1079).all()
    assert not (gt.mask & gt.shadow).any() and ((gt.mask | gt.shadow) <= hit).all()
    assert np.isnan(gt.projector_uv[~hit]).all()


# --------------------------------------------------------------------------- shadows
def _segment_hits_sphere(a: np.ndarray, b: np.ndarray, centre: np.ndarray, radius: float):
    """Whether the segments a -> b (n, 3) pass within ``radius`` of ``centre``."""
    d = b - a
    t = np.clip(np.einsum("ij,ij->i", centre - a, d) / np.einsum("ij,ij->i", d, d), 0, 1)
    return np.linalg.norm(a + t[:, None] * d - centre, axis=1) < radius


def test_sphere_in_front_of_a_plane_casts_the_analytic_shadow():
    plane, sphere = load_mesh("plane"), load_mesh("sphere")
    centre_o = np.array([0.0, 0.0, -150.0])  # 150 mm in front of the plane
    sphere.translate(centre_o)
    rig = VirtualRig(plane + sphere, quiet())
    gt = rig.ground_truth()
    on_plane = gt.hit & (np.abs(gt.depth - 1100.0) < 1e-6)
    X = gt.points[on_plane]
    cp = np.broadcast_to(rig.projector_model().center, X.shape)
    centre = centre_o + [0.0, 0.0, 1100.0]
    # The faceted sphere lies between its inscribed (r - sagitta, sagitta < 0.05 mm
    # from the test above) and circumscribed (r) spheres: a plane point whose
    # segment to the projector crosses the inner one is shadowed, one whose
    # segment misses the outer one is lit.
    must_shadow = _segment_hits_sphere(X, cp, centre, 50.0 - 0.05)
    must_light = ~_segment_hits_sphere(X, cp, centre, 50.0)
    assert must_shadow.sum() > 500 and must_light.sum() > 5000  # the test can fail
    shadow = gt.shadow[on_plane]
    assert shadow[must_shadow].all() and not shadow[must_light].any()
    assert not gt.mask[on_plane][must_shadow].any()

    white = rig.render(np.ones(PROJ_SHAPE))
    cfg = rig.config
    # A shadowed pixel sees only the ambient: e = F * albedo * ambient, rounded.
    ambient_code = np.rint(cfg.white_level * ALBEDO * cfg.ambient * cfg.max_code)
    assert np.all(white[gt.shadow] == ambient_code)
    # Lit plane points face the projector at cos > 0.4: > 20x the ambient.
    assert white[gt.mask & (np.abs(gt.depth - 1100.0) < 1e-6)].min() > 20 * ambient_code


# --------------------------------------------------------------------------- rendering
def test_noise_free_fringes_decode_to_the_projector_column():
    P, N = 32.0, 4
    rig = VirtualRig("plane", quiet())
    gt = rig.ground_truth()
    phase, b, a = decode(rig.render_sequence(fringes(P, N)))
    m = gt.mask
    err = wrap(phase[m] - 2 * np.pi * gt.projector_uv[m, 0] / P)
    omega = 2 * np.pi / P
    # Error budget (noise off):
    #  - camera quantisation, |eps_k| <= 0.5 code: |dOmega| <= |sum eps_k e^{i a_k}|
    #    / (N b / 2) <= (N/2) / (N b/2) = 1 / b (b in codes);
    #  - bilinear interpolation between projector pixels (exact formula above,
    #    1.2e-4 rad at P = 32); the Gaussian defocus is symmetric: no phase shift;
    #  - projector rounding to 16 bits: <= 2/65535 = 3.1e-5 rad (same argument);
    #  - float32 projector coordinates: spacing 1.2e-4 px below 2048 -> omega * 6e-5
    #    = 1.2e-5 rad; float32 render arithmetic ~1e-7 relative: negligible.
    bound = 1.0 / b[m].min() + interpolation_phase_bound(omega) + 2 / 65535 + 1.2e-5
    assert bound < 2e-3
    assert np.abs(err).max() <= bound
    # In rms: the quantisation is random-like, sqrt(2/N) (1/sqrt(12)) / b ~ 5e-5
    # rad (x1.5 for the spread of b), the interpolation at most its maximum.
    q_rms = np.sqrt(2 / N) / (np.sqrt(12) * b[m].min())
    assert np.sqrt(np.mean(err**2)) <= np.hypot(interpolation_phase_bound(omega), 1.5 * q_rms)


def test_defocus_scales_the_fringe_amplitude_by_the_gaussian_mtf():
    P, N, sigma = 16.0, 4, 2.0
    sharp = VirtualRig("plane", quiet(defocus_px=0.0))
    blurred = VirtualRig("plane", quiet(defocus_px=sigma))
    pats = fringes(P, N)
    _, b0, a0 = decode(sharp.render_sequence(pats))
    _, b1, a1 = decode(blurred.render_sequence(pats))
    m = sharp.ground_truth().mask
    ratio = b1[m] / b0[m]
    expected = np.exp(-2 * np.pi**2 * sigma**2 / P**2)  # 0.735
    # Blur and bilinear interpolation are linear, so the interpolation's amplitude
    # factor cancels in the ratio. Budget: |db| <= 1 code per render (quantisation,
    # same argument as the phase) -> 1/b0 + 1/b1 relative; cv2's kernel is the
    # sampled Gaussian cut at +-4 sigma and renormalised: its MTF differs from the
    # continuous one by the aliasing term exp(-2 pi^2 sigma^2) ~ 1e-34 and the
    # cut tail (2 Q(4) = 6.3e-5) counted twice, relative 2 * 6.3e-5 / 0.735.
    tol = 1.0 / b0[m].min() + 1.0 / b1[m].min() + 2 * 6.3e-5 / expected + 2 / 65535
    assert np.abs(ratio / expected - 1).max() <= tol
    # The background does not change with the blur (the kernel sums to 1).
    assert np.abs(a1[m] - a0[m]).max() <= 1.0


def test_phase_noise_matches_the_n_step_prediction():
    P, N = 32.0, 4
    cfg = quiet(shot_noise=True, read_noise_e=5.0)
    noisy = VirtualRig("plane", cfg, rng=1234)
    clean = VirtualRig("plane", quiet())
    pats = fringes(P, N)
    phi_n, _, _ = decode(noisy.render_sequence(pats))
    phi_c, b, a = decode(clean.render_sequence(pats))
    m = clean.ground_truth().mask
    # Per frame sigma_k^2 = (e_k + read^2) / K^2 + 1/12 (codes; K e-/code, the
    # 1/12 of rounding). The closed form gives var = (2/(N b))^2 sum sigma_k^2
    # sin^2(Omega + a_k); sigma_k^2 is linear in cos(Omega + a_k) and
    # sum sin^2 cos = 0 for N = 4, so var = 2 sigma^2(a) / (N b^2):
    # std = sqrt(2/N) sigma(a) / b with sigma(a) the noise at the background.
    K = cfg.full_well_e / cfg.max_code
    sigma_a = np.sqrt((a[m] * K + cfg.read_noise_e**2) / K**2 + 1 / 12)
    predicted = np.sqrt(2 / N) * sigma_a / b[m]
    z = wrap(phi_n[m] - phi_c[m]) / predicted
    # n ~ 4e4 pixels: the sample std of z has a relative sd of 1/sqrt(2n) ~ 0.4 %;
    # the neglected second order is (sigma/b)^2 ~ 1e-4. 5 % is > 10 such sd and
    # still catches a wrong noise model (e.g. shot noise missing: -60 %,
    # Poisson variance doubled: +41 %). The brief's 20 % is met a fortiori.
    assert m.sum() > 20000
    assert abs(z.std() - 1) < 0.05
    assert abs(z.mean()) < 5 / np.sqrt(m.sum())  # unbiased, 5 sd of the mean


def test_ten_times_the_exposure_saturates_and_clips():
    rig = VirtualRig("plane", RigConfig(**SMALL), rng=0)
    gt = rig.ground_truth()
    white = np.ones(PROJ_SHAPE)
    normal = rig.render(white)
    # Default exposure: the brightest lit pixel is F * albedo * (cos + ambient)
    # <= 0.8 * 1.02 of full scale (+ a few sigma of noise): no saturation.
    assert normal.max() < 0.82 * rig.config.max_code
    hot = rig.render(white, exposure_ms=10 * rig.config.exposure_ms)
    # 10x: every lit pixel gets >= 10 * 0.8 * 0.8 * cos, cos > 0.4 on the plane:
    # > 2.5x full well, far beyond the noise, so all of them clip at 2**14 - 1.
    assert np.all(hot[gt.mask] == 2**14 - 1)
    assert hot.max() == 2**14 - 1
    with pytest.raises(ValueError, match="exposure_ms"):
        rig.render(white, exposure_ms=0.0)


def _harmonics(rig: VirtualRig, pattern: np.ndarray, omega: float, row: int) -> np.ndarray:
    """|c_n| for n = 1..3 of the normalised intensity of one camera row versus the
    true projector column (a 1-D spectrum along the fringe coordinate)."""
    gt = rig.ground_truth()
    img = rig.render(pattern).astype(np.float64)
    black = rig.render(np.zeros(PROJ_SHAPE)).astype(np.float64)
    white = rig.render(np.ones(PROJ_SHAPE)).astype(np.float64)
    m = gt.mask[row]
    # (I - I_black) / (I_white - I_black) removes ambient, albedo and shading.
    y = (img[row, m] - black[row, m]) / (white[row, m] - black[row, m])
    u = gt.projector_uv[row, m, 0]
    cols = [np.ones_like(u)]
    for n in (1, 2, 3):
        cols += [np.cos(n * omega * u), np.sin(n * omega * u)]
    coef = np.linalg.lstsq(np.stack(cols, axis=1), y, rcond=None)[0]
    return np.hypot(coef[1::2], coef[2::2])


def test_projector_gamma_adds_a_second_harmonic():
    P = 32.0
    omega = 2 * np.pi / P
    pattern = fringes(P, 1)[0]
    row = 128
    linear = _harmonics(VirtualRig("plane", quiet(defocus_px=0.0)), pattern, omega, row)
    gamma = _harmonics(VirtualRig("plane", quiet(defocus_px=0.0, projector_gamma=2.2)),
                       pattern, omega, row)
    # Expected: Fourier series of (0.5 + 0.5 cos x)^2.2.
    x = 2 * np.pi * np.arange(4096) / 4096
    c = np.abs(np.fft.rfft((0.5 + 0.5 * np.cos(x)) ** 2.2)) * 2 / x.size
    expected = c[2] / c[1]  # ~0.25
    # gamma 1: linear interpolation of a sampled cosine has no 2 omega line; its
    # images at 2 pi +- omega are attenuated by the triangle kernel's
    # sinc^2 ~ (omega / 2 pi)^2 ~ 1e-3 each and may alias anywhere: bound 2.5e-3,
    # plus quantisation (1/(white - black) ~ 1e-4 per pixel).
    assert linear[1] / linear[0] < 3e-3
    # gamma 2.2: bilinear interpolation attenuates harmonic n by a factor between
    # cos(n omega / 2) and 1, so the ratio c2/c1 lies within 1 - cos(omega) = 1.9 %
    # of the series' value (+ the same 3e-3 absolute leakage).
    ratio = gamma[1] / gamma[0]
    assert expected > 0.1
    assert abs(ratio - expected) <= (1 - np.cos(omega)) * expected + 3e-3


def test_render_validates_the_pattern():
    rig = VirtualRig("plane", RigConfig(camera_size=(16, 16)))
    with pytest.raises(ValueError, match="shape"):
        rig.render(np.zeros((1920, 1080)))
    with pytest.raises(ValueError, match=r"\[0, 1\]"):
        rig.render(np.full(PROJ_SHAPE, 2.0))
    with pytest.raises(ValueError, match=r"\(n, H_p, W_p\)"):
        rig.render_sequence(np.zeros(PROJ_SHAPE))


def test_texture_albedo_follows_the_object():
    from fringescan.devices.virtual import checker_texture

    tex = checker_texture(20.0, 0.3, 0.9)
    rig = VirtualRig("plane", quiet(), albedo=tex)
    gt = rig.ground_truth()
    X_o = gt.points[gt.hit] - [0.0, 0.0, 1100.0]  # angle 0: object frame = translated world
    np.testing.assert_array_equal(gt.albedo[gt.hit], tex(X_o))
    assert set(np.unique(gt.albedo[gt.hit])) == {0.3, 0.9}
    with pytest.raises(ValueError, match="albedo"):
        VirtualRig("plane", quiet(), albedo=1.5)


# --------------------------------------------------------------------------- turntable
def _distance_to_faces(X: np.ndarray, V: np.ndarray, F: np.ndarray) -> np.ndarray:
    """Distance of each point to the plane of the nearest triangle that contains its
    foot point (barycentric coordinates >= -1e-9): exact for points on the mesh."""
    best = np.full(len(X), np.inf)
    for a, b, c in V[F]:
        n = np.cross(b - a, c - a)
        n /= np.linalg.norm(n)
        h = (X - a) @ n
        foot = X - h[:, None] * n
        # Barycentric coordinates of the foot point.
        v0, v1, v2 = b - a, c - a, foot - a
        d00, d01, d11 = v0 @ v0, v0 @ v1, v1 @ v1
        d20, d21 = v2 @ v0, v2 @ v1
        den = d00 * d11 - d01 * d01
        bv = (d11 * d20 - d01 * d21) / den
        bw = (d00 * d21 - d01 * d20) / den
        inside = (bv >= -1e-9) & (bw >= -1e-9) & (bv + bw <= 1 + 1e-9)
        best = np.where(inside, np.minimum(best, np.abs(h)), best)
    return best


def test_turntable_rotates_the_ground_truth_about_the_axis():
    angle = 90.0
    rig = VirtualRig("step_gauge", quiet())
    gt0 = rig.ground_truth()
    rig.set_turntable(angle)
    gt90 = rig.ground_truth()
    assert rig.angle_deg == angle and gt90 is not gt0
    # Positive = counter-clockwise seen from above: +x of the object goes to +z.
    c = np.array([0.0, 0.0, 1100.0])
    np.testing.assert_allclose(rig.turntable_pose(angle) @ [100, 0, 0, 1], [0, 0, 1200, 1],
                               atol=1e-12)
    # The same scene built from the object-frame vertices turned by R(90) about the
    # axis, seen at angle 0, must give the same points pixel by pixel.
    mesh = load_mesh("step_gauge")
    R = rotation_about_axis(rig.config.turntable_axis_direction, angle)
    mesh.vertices = type(mesh.vertices)(np.asarray(mesh.vertices) @ R.T)
    ref = VirtualRig(mesh, quiet()).ground_truth()
    both = gt90.hit & ref.hit
    assert both.sum() > 1000 and np.array_equal(gt90.hit, ref.hit)
    diff = np.linalg.norm(gt90.points[both] - ref.points[both], axis=1)
    # Both are float64 re-intersections of a float32 cast; at a crease the two casts
    # may pick neighbouring triangles, which agree to the float32 ray precision
    # (~1.6e-4 mm at 1.3 m); 1e-3 mm bounds it.
    assert diff.max() < 1e-3
    # And the 90-degree points, turned back into the object frame, lie on the mesh.
    X_o = (gt90.points[gt90.hit] - c) @ R
    g = load_mesh("step_gauge")
    dist = _distance_to_faces(X_o, np.asarray(g.vertices), np.asarray(g.triangles))
    assert dist.max() < 1e-9  # float64 re-intersection on ~200 mm coordinates
    # At 0 degrees the step gauge faces the camera (front at z = 1100 - 40); at 90
    # its object z (-40 ... 20 mm) lies along world -x, so world x spans -20 ... 40
    # (the reverse sense would give -40 ... 20).
    assert np.nanmin(gt0.depth) == pytest.approx(1100 - 40, abs=1e-9)
    x90 = gt90.points[gt90.hit, 0]
    assert 20 < x90.max() <= 40 + 1e-9 and x90.min() >= -20 - 1e-9


# --------------------------------------------------------------------------- end to end
def test_cylinder_radius_end_to_end_through_the_processing_chain():
    """Patterns -> rig -> phase -> temporal unwrapping -> triangulation -> radius."""
    patterns = pytest.importorskip("fringescan.processing.patterns")
    phase = pytest.importorskip("fringescan.processing.phase")
    unwrap = pytest.importorskip("fringescan.processing.unwrap")
    geometry = pytest.importorskip("fringescan.processing.geometry")

    rig = VirtualRig("cylinder", RigConfig(**SMALL), rng=7)  # default noise, 8-bit projector
    gt = rig.ground_truth()
    periods = (2048.0, 256.0, 32.0)  # 2048 >= 1920: the coarsest phase is absolute
    wrapped = []
    for p in periods:
        imgs = rig.render_sequence(patterns.fringe_patterns(p, 4, size=(1920, 1080)))
        wrapped.append(phase.phase_from_equal_steps(imgs).wrapped_phase)
    res = unwrap.unwrap_temporal(wrapped, periods, extent_px=1920.0, mask=gt.mask)
    u_p = geometry.projector_from_phase(res.unwrapped_phase, periods[-1])
    tri = geometry.triangulate(rig.camera_model(), rig.projector_model(), u_p, mask=gt.mask)
    ok = tri.valid & gt.mask & ~res.ambiguous
    assert ok.sum() > 0.9 * gt.mask.sum()
    # Phase noise sqrt(2/4) sigma/b ~ 0.01 rad and the 8-bit projector rounding
    # (<= 2/255 = 0.008 rad) give u_p errors ~0.05 px, i.e. ~0.05 mm in depth
    # (0.52 mm per projector px at 1.25 m, 29 degree triangulation angle).
    err = np.linalg.norm(tri.points[ok] - gt.points[ok], axis=1)
    assert np.median(err) < 0.1
    # The radius about the known axis (vertical through (0, 0, 1100)) averages
    # ~1e4 such points: far inside the thesis's 0.05 % = 0.064 mm tolerance of the
    # 254 mm calibrated cylinder (faceting sagitta 1.5e-4 mm).
    r = np.hypot(tri.points[ok, 0], tri.points[ok, 2] - 1100.0)
    assert abs(np.mean(r) - 127.0) < 0.064


# --------------------------------------------------------------------------- second camera
SECOND = {"center_mm": [1200.0, 0.0, 0.0]}  # the projector (600, 0, 0) between the cameras


def test_a_second_camera_leaves_camera_one_bit_identical():
    """Adding a second camera changes nothing of camera 1: truth, frames (same seed), dict."""
    pattern = fringes(32.0, 4)[1]
    one = VirtualRig("sphere", RigConfig(**SMALL), rng=5)
    two = VirtualRig("sphere", RigConfig(**SMALL, second_camera=SECOND), rng=5)
    assert (one.n_cameras, two.n_cameras) == (1, 2)
    np.testing.assert_array_equal(one.render(pattern), two.render(pattern))
    a, b = one.ground_truth(), two.ground_truth(0)
    np.testing.assert_array_equal(a.points, b.points)
    np.testing.assert_array_equal(a.mask, b.mask)
    # one-camera rigs are described exactly as before (manifests, rig files)
    assert "second_camera" not in RigConfig(**SMALL).to_dict()
    d = two.config.to_dict()
    assert d["second_camera"] == {"center_mm": [1200.0, 0.0, 0.0],
                                  "target_mm": [0.0, 0.0, 1100.0],
                                  "f_px": 2835.0 / 4, "size": [320, 256]}
    assert RigConfig.from_dict(d) == two.config


def test_second_camera_truth_is_its_own_ray_cast():
    """Camera 2's truth: its points project onto its own pixel centres and lie on the sphere;
    its rendered fringes decode to the projector column of those points."""
    rig = VirtualRig("sphere", quiet(second_camera=SECOND))
    gt = rig.ground_truth(1)
    cam = rig.camera_model(1)
    assert np.allclose(cam.center, [1200.0, 0.0, 0.0])
    assert gt.mask.sum() > 1000
    v, u = np.nonzero(gt.hit)
    # float64 re-intersection of the hit triangle: the point is on the pixel's ray to
    # rounding (1e-9 px, as the plane test's 1e-9 mm)
    np.testing.assert_allclose(cam.project(gt.points[v, u]), np.stack([u, v], 1), atol=1e-6)
    # 100 mm sphere about (0, 0, 1100): the mesh's facets lie at most their sagitta inside
    # (-0.015 mm measured over camera 1's view, see test_devices), never outside
    r = np.linalg.norm(gt.points[gt.hit] - [0.0, 0.0, 1100.0], axis=1)
    assert np.all(r <= 50.0 + 1e-6) and np.all(r > 50.0 - 0.02)
    # camera 2 sees the sphere from the other side of the projector: x of its points > 0 mostly
    assert np.median(gt.points[gt.mask][:, 0]) > 0
    wrapped, b, _ = decode(rig.render_sequence(fringes(32.0, 4), camera=1))
    expect = 2 * np.pi * gt.projector_uv[..., 0] / 32.0
    err = wrap(wrapped - expect)[gt.mask & (b > 0.1 * b.max())]
    # noise-free: the error is the bilinear projector sampling (interpolation_phase_bound
    # at 2 pi / 32) plus defocus symmetry (0); 16-bit levels add < 1e-4 rad
    assert np.abs(err).max() < interpolation_phase_bound(2 * np.pi / 32) + 1e-3


def test_second_camera_refusals_name_the_key():
    with pytest.raises(ValueError, match="second_camera needs center_mm"):
        RigConfig(second_camera={"target_mm": [0, 0, 1100]})
    with pytest.raises(ValueError, match=r"second_camera: unknown keys \['centre_mm'\]"):
        RigConfig(second_camera={"centre_mm": [1200, 0, 0]})
    with pytest.raises(ValueError, match="second_camera.f_px must be finite and > 0"):
        RigConfig(second_camera={"center_mm": [1200, 0, 0], "f_px": 0})
    with pytest.raises(ValueError, match="this rig has no second_camera"):
        VirtualRig("plane", RigConfig(camera_size=(8, 8))).render(np.zeros(PROJ_SHAPE), camera=1)
