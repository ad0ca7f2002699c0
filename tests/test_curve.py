"""tdem.measure.curve: rupture detection, initial stiffness, resampling, NRMSE.

Expected values come from the analytic curves built here (where the peak,
slope and drop are known by construction) or from a brute-force
implementation of the rupture definition written independently of the
scan in curve.py.
"""
import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from tdem.measure import curve
from tdem.measure.curve import find_rupture, find_yield, initial_stiffness, nrmse, post_peak_drop, resample


def stalk_curve(k=17.5, d_r=3.6, n=361, drop_to=0.5, d_max=6.0):
    """Linear rise F = k d up to d_r, then a sudden fall to drop_to x peak and a slow rise."""
    d = np.linspace(0.0, d_max, n)
    f = np.where(d <= d_r + 1e-12, k * d, drop_to * k * d_r + 2.0 * (d - d_r))
    return d, f


def brute_force_rupture(f, drop_fraction, min_force_fraction):
    """The definition, literally: the first local peak p (F[p] >= neighbours, F[p] above the
    floor) such that, in the stretch after p until the force first exceeds F[p], the force
    falls to F[p] (1 - drop_fraction) or below."""
    floor = min_force_fraction * f.max()
    for p in range(f.size):
        left = f[p - 1] if p > 0 else -np.inf
        right = f[p + 1] if p + 1 < f.size else -np.inf
        if not (f[p] >= left and f[p] >= right) or f[p] < floor or f[p] <= 0:
            continue
        after = f[p + 1:]
        above = np.nonzero(after > f[p])[0]
        window = after[: above[0]] if above.size else after
        if window.size and window.min() <= f[p] * (1 - drop_fraction):
            return p
    return None


def test_rupture_of_analytic_curve():
    d, f = stalk_curve()
    r = find_rupture(d, f)
    assert r is not None
    assert r.displacement_mm == pytest.approx(3.6)
    assert r.force_N == pytest.approx(17.5 * 3.6)
    # the lowest force after the peak is the first sample after it: 0.5 x 63 N + 2 N/mm x step
    step = d[1] - d[0]
    assert r.drop_N == pytest.approx(0.5 * 17.5 * 3.6 - 2.0 * step, rel=1e-9)
    assert d[r.index] == pytest.approx(3.6)


def test_rising_curve_has_no_rupture():
    d = np.linspace(0, 5, 200)
    assert find_rupture(d, 10 * d + d ** 2) is None


def test_shallow_drop_is_not_a_rupture_unless_threshold_lowered():
    d = np.linspace(0, 6, 601)
    f = np.interp(d, [0, 2, 2.1, 4, 4.1, 6], [0, 40, 36, 60, 30, 35])  # 10 % dip, then 50 % fall
    r = find_rupture(d, f)
    assert r.force_N == pytest.approx(60.0)
    r_low = find_rupture(d, f, drop_fraction=0.05)
    assert r_low.force_N == pytest.approx(40.0)


def test_tiny_early_peak_is_ignored():
    d = np.linspace(0, 6, 601)
    # contact chatter: a 5 N peak falling to 1 N (an 80 % drop) before the real 60 N peak
    f = np.interp(d, [0, 0.2, 0.3, 4, 4.1, 6], [0, 5, 1, 60, 30, 35])
    r = find_rupture(d, f)
    assert r.force_N == pytest.approx(60.0)
    # with the floor off, the chatter counts
    assert find_rupture(d, f, min_force_fraction=0.0).force_N == pytest.approx(5.0)


def test_noise_does_not_fake_a_rupture():
    rng = np.random.default_rng(4)
    d, f = stalk_curve(n=2001)
    noisy = f + rng.normal(0, 0.8, f.size)  # sd 0.8 N on a 63 N peak, far below 15 %
    r = find_rupture(d, noisy)
    # any sample within ~3 sd (2.4 N) of the true peak can hold the noisy maximum; the
    # signal climbs 17.5 N/mm, so the peak may sit up to 2.4 / 17.5 = 0.14 mm early
    assert r.displacement_mm == pytest.approx(3.6, abs=0.15)
    assert r.force_N == pytest.approx(63.0, abs=4 * 0.8)
    rising = 10 * d + rng.normal(0, 0.8, d.size)
    assert find_rupture(d, rising) is None


def test_median_window_removes_a_single_sample_spike():
    d, f = stalk_curve(n=361)
    f = f.copy()
    f[100] += 30.0  # one-sample glitch at 1.67 mm
    assert find_rupture(d, f).displacement_mm == pytest.approx(d[100])
    assert find_rupture(d, f, median_window=5).displacement_mm == pytest.approx(3.6)


@settings(max_examples=150, deadline=None)
# no subnormal forces: after a simulation in the same process (a pytest-xdist worker that ran one)
# a subnormal like 5e-324 compares as 0 in find_rupture's scalar arithmetic (the Taichi CPU
# runtime leaves the FPU's denormals-are-zero mode on; seen in CI, reproduced by running the mini
# scene first), while the pure-Python brute force sees it. Forces of 1e-308 N are not physics
@given(st.lists(st.floats(0, 100, allow_nan=False, allow_subnormal=False), min_size=3, max_size=60),
       st.floats(0.05, 0.6), st.floats(0.0, 0.8))
def test_rupture_matches_brute_force_definition(values, drop, floor):
    f = np.array(values)
    d = np.arange(f.size, dtype=float)
    # noise_factor=0: the bare definition (random lists are all "noise")
    r = find_rupture(d, f, drop_fraction=drop, min_force_fraction=floor, noise_factor=0.0)
    p = brute_force_rupture(f, drop, floor)
    if p is None:
        assert r is None
    else:
        assert r is not None
        # plateaus: any sample of the same peak value and position in the run is the same peak
        assert r.force_N == f[p]
        assert r.index <= p


def test_initial_stiffness_of_linear_stage_with_toe_and_noise():
    rng = np.random.default_rng(7)
    k = 17.5
    d = np.linspace(0, 6, 1201)
    toe = 0.6  # quadratic seating region up to 0.6 mm, then tangent line
    f = np.where(d < toe, k * d ** 2 / (2 * toe), k * (d - toe / 2))
    f = np.where(d <= 3.8, f, 0.5 * k * (3.8 - toe / 2))
    f = f + rng.normal(0, 0.3, d.size)
    assert initial_stiffness(d, f) == pytest.approx(k, rel=0.02)


def test_initial_stiffness_ignores_softening_near_the_peak():
    # F = k d (1 - d / (2 d_p)): tangent k at the origin, peak at d_p. A chord over
    # 10-60 % of the peak would be lower; the steepest sub-band is close to k.
    k, dp = 20.0, 4.0
    d = np.linspace(0, dp, 2001)
    f = k * d * (1 - d / (2 * dp))
    est = initial_stiffness(d, f, up_to="peak")
    # the steepest sub-band 10-35 % of the peak: the slope at its middle force
    f_mid = 0.225 * k * dp / 2
    d_mid = dp * (1 - np.sqrt(1 - 2 * f_mid / (k * dp)))
    assert est == pytest.approx(k * (1 - d_mid / dp), rel=0.01)
    # the chord over 10-60 % of the peak (4 N to 24 N) is clearly flatter
    chord = 20.0 / (dp * (np.sqrt(1 - 0.1) - np.sqrt(1 - 0.6)))
    assert est > chord + 1.0


def test_initial_stiffness_up_to_force():
    d = np.linspace(0, 5, 501)
    f = np.where(d < 2, 30 * d, 60 + 5 * (d - 2))  # kink at 60 N
    assert initial_stiffness(d, f, up_to=60.0) == pytest.approx(30.0, rel=1e-6)


def test_post_peak_drop_and_recovery():
    d = np.linspace(0, 8, 801)
    f = np.interp(d, [0, 3, 3.1, 5, 8], [0, 60, 40, 45, 90])  # falls to 40 N, later exceeds 60 N
    drop = post_peak_drop(d, f)
    assert drop.drop_N == pytest.approx(20.0)
    assert drop.drop_fraction == pytest.approx(1 / 3)
    assert drop.min_displacement_mm == pytest.approx(3.1)
    assert drop.recovers
    d2, f2 = stalk_curve()
    assert not post_peak_drop(d2, f2).recovers
    assert post_peak_drop(d, 10 * d) is None


def test_resample_is_exact_on_lines_and_never_extrapolates():
    d = np.array([0.0, 1.0, 1.0, 3.0])
    f = 2.0 * d + 1.0
    out = resample(d, f, [-0.5, 0.0, 0.5, 2.0, 3.0, 3.5])
    assert np.isnan(out[0]) and np.isnan(out[-1])
    np.testing.assert_allclose(out[1:-1], [1.0, 2.0, 5.0, 7.0])
    # unsorted input is sorted first
    np.testing.assert_allclose(resample(d[::-1], f[::-1], [2.0]), [5.0])


def test_nrmse_constant_offset_and_nan_skipping():
    b = np.linspace(0, 50, 11)
    assert nrmse(b + 2.5, b) == pytest.approx(2.5 / 50)
    a = b + 2.5
    a[3] = np.nan
    assert nrmse(a, b) == pytest.approx(2.5 / 50)
    with pytest.raises(ValueError):
        nrmse(np.ones(3), np.ones(3))


def test_yield_point_of_a_bilinear_curve_is_where_theory_puts_it():
    # stiffness k to 2 mm, then 2 % of k: the secant over [d, d + 0.25 mm] is
    # k ((2 - d) 0.98 / 0.25 + 0.02), below 0.1 k once d > 2 - 0.02 mm / 0.98 = 1.9796 mm
    k = 10.0
    d = np.arange(0.0, 4.0 + 1e-9, 0.01)
    f = np.where(d < 2.0, k * d, 2.0 * k + 0.02 * k * (d - 2.0))
    knee = find_yield(d, f)
    assert knee.displacement_mm == pytest.approx(1.98) and knee.force_N == pytest.approx(19.8)
    assert knee.stiffness_N_per_mm == pytest.approx(k)
    assert find_rupture(d, f) is None          # it yields; no drop to call a rupture


def test_yield_point_survives_noise_and_is_absent_where_the_slope_stays_high():
    rng = np.random.default_rng(3)
    k = 10.0
    d = np.arange(0.0, 4.0 + 1e-9, 0.01)
    f = np.where(d < 2.0, k * d, 2.0 * k + 0.02 * k * (d - 2.0)) + rng.normal(0.0, 0.05, d.size)
    knee = find_yield(d, f)
    assert abs(knee.displacement_mm - 1.98) <= 0.03
    # hardening that never falls under 10 % of the initial slope: no yield point
    assert find_yield(d, 10 * d + d ** 2) is None
    # a window that runs past the end of the curve does not decide
    assert find_yield(d[d <= 2.1], f[d <= 2.1]) is None


# --------------------------------------------------------------------------- first contact

def _plateau_curve(d):
    # pre-contact travel to 0.5 mm, a rise of 0.3 N/mm to a 0.035 N plateau (a stalk's first
    # contacts, about twice the trigger) with a dip to 0.030 N between 0.7 and 1.0 mm, then
    # the loading branch to a 1 N peak and a rupture
    f = np.clip((d - 0.5) * 0.3, 0.0, 0.035)
    f = np.where((d > 0.7) & (d < 1.0), 0.035 - 0.005 * np.sin(np.pi * (d - 0.7) / 0.3), f)
    f = np.where(d >= 1.0, 0.035 + (d - 1.0) * 0.8, f)
    return np.where(d > 2.2, 0.3, f)


def test_first_contact_ignores_noise_dips_on_a_plateau_above_the_trigger():
    # 0.01 mm rows, 3 per bin, noise sd 0.01 N: a bin's sd is 0.0058 N, and the plateau lies
    # 2-3 of them above the 0.018 N trigger. The noise-free crossing is 0.5 + 0.018 / 0.3 mm.
    # The plateau begins at 0.617 mm; a zero there or later would have taken a noise dip for
    # the start of contact (the earlier last-row-below rule did so in 28 of these 300 draws).
    d = np.arange(0.0, 6.0, 0.01)
    f0 = _plateau_curve(d)
    truth = 0.5 + 0.018 / 0.3
    assert curve.first_contact(d, f0, 0.018)[1] == pytest.approx(truth, abs=1e-12)
    rng = np.random.default_rng(1)
    zeros = np.array([curve.first_contact(d, f0 + rng.normal(0.0, 0.01, d.size), 0.018)[1]
                      for _ in range(300)])
    assert np.all(np.abs(zeros - truth) < 0.1), zeros[np.abs(zeros - truth) >= 0.1]


def test_first_contact_ignores_a_spike_before_contact_but_not_a_lost_contact():
    d = np.arange(0.0, 6.0, 0.01)
    f = _plateau_curve(d)
    truth = 0.5 + 0.018 / 0.3
    spiked = f.copy()
    spiked[20:23] = 0.05   # a knock of 3 x the trigger during the pre-contact travel, one bin long
    assert curve.first_contact(d, spiked, 0.018)[1] == pytest.approx(truth, abs=1e-9)
    # the specimen touches, rolls off and lies free for 0.9 mm: contact starts at the second rise
    lost = np.where((d > 0.62) & (d < 1.5), 0.0, f)
    lost = np.where(d >= 1.5, np.maximum(0.0, (d - 1.5) * 0.3), lost)
    lost = np.where(d >= 1.5 + 0.035 / 0.3, 0.035 + (d - 1.5 - 0.035 / 0.3) * 0.8, lost)
    assert curve.first_contact(d, lost, 0.018)[1] == pytest.approx(1.5 + 0.018 / 0.3, abs=1e-9)


@settings(max_examples=300, deadline=None)
@given(st.lists(st.floats(-1e6, 1e6, allow_nan=False, allow_subnormal=False), min_size=1, max_size=80),
       st.booleans())
def test_lean_median_is_numpys_bit_for_bit(values, with_nan):
    # the stiffness and noise rules call it instead of np.median (their cost in the loop's fits)
    a = np.array(values)
    if with_nan:
        a[len(a) // 2] = np.nan
    ref = float(np.median(a))
    got = curve._median(a)
    assert got == ref or (np.isnan(ref) and np.isnan(got))
    assert np.isnan(curve._median(np.array([])))
