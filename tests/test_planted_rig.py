"""The loop tests' test rig (tests/planted.py) against closed forms, and the loop's own
measuring chain (tdem.loop.effects) against the rig where both describe the same rig.

The rig is written independently of the loop so that the loop is tested on curves it did not
make; these checks make sure the rig does what its docstring says.
"""
import numpy as np
import pytest

import planted
from tdem.loop import effects as fx
from tdem.loop.curves import recorded

K = 2.0                                       # N/mm: a linear specimen F = K s
S = np.linspace(0.0, 3.0, 301)


def test_a_frame_in_series_softens_a_linear_specimen_to_the_series_stiffness():
    c = 0.3                                   # mm/N
    u, f = planted.on_the_rig(S, K * S, frame_mm_per_N=c)
    # springs in series: F = u / (1/K + c)
    np.testing.assert_allclose(f, u / (1 / K + c), rtol=1e-12, atol=1e-12)
    assert u[-1] <= S[-1] + c * K * S[-1]


def test_the_seating_toe_ramps_quadratically_and_joins_the_line_shifted_by_half_its_length():
    d = 0.8                                   # mm
    u, f = planted.on_the_rig(S, K * S, toe_mm=d, step_mm=0.001)
    below, above = u < d, u > d
    # s = u^2 / (2 d) below d: F = K u^2 / (2 d); above, F = K (u - d / 2). The record
    # interpolates the simulation's samples (ds = 0.01 mm apart) linearly in the crosshead's
    # travel, where s is quadratic in u: between two samples the force's error is at most
    # K ds / 4 (the largest gap between a chord and the parabola it spans, at its middle).
    ds = S[1] - S[0]
    np.testing.assert_allclose(f[below], K * u[below] ** 2 / (2 * d), atol=K * ds / 4 * (1 + 1e-9))
    assert np.abs(f[below] - K * u[below] ** 2 / (2 * d)).max() > K * ds / 8    # the bound is the chord's
    np.testing.assert_allclose(f[above], K * (u[above] - d / 2), rtol=1e-9, atol=1e-9)


def test_the_crosshead_never_goes_back_and_a_snap_drops_the_force_at_the_crosshead():
    # a specimen that snaps from 2 N to 0.4 N at s = 1 mm, behind a 0.5 mm/N frame
    s = np.array([0.0, 0.5, 1.0, 1.001, 2.0])
    f = np.array([0.0, 1.0, 2.0, 0.4, 2.4])
    u, fr = planted.on_the_rig(s, f, frame_mm_per_N=0.5, step_mm=0.01)
    assert np.all(np.diff(u) > 0)
    # travel s + 0.5 F: 0, 1.0, 2.0, 1.201, 3.2. Up to u = 2 the specimen follows its loading
    # branch; past 2 the crosshead takes the snap at once: the first state that reaches u lies on
    # the segment from (1.201 mm, 0.4 N) to (3.2 mm, 2.4 N)
    on = u <= 2.0
    np.testing.assert_allclose(fr[on], np.interp(u[on], [0.0, 1.0, 2.0], [0.0, 1.0, 2.0]), atol=1e-12)
    late = u > 2.0 + 1e-9
    np.testing.assert_allclose(fr[late], 0.4 + (u[late] - 1.201) / (3.2 - 1.201) * 2.0, rtol=1e-9)


def test_size_gain_and_noise():
    rng = np.random.default_rng(3)
    sp = planted.specimen("a", S, K * S, rng, model_diameter_mm=15.0, diameter_sd_mm=0.5, gain_per_N=0.1,
                          noise_sd_N=0.0, give_diameter=True)
    D = sp.geometry["diameter_mm"]
    assert D == pytest.approx(np.random.default_rng(3).normal(15.0, 0.5))
    # geometric similarity: s and F both scale by D / 15, so F = K s is unchanged, then the gain
    force = K * sp.displacement_mm
    np.testing.assert_allclose(sp.force_N, force * (1 + 0.1 * force), rtol=1e-9, atol=1e-12)
    assert sp.displacement_mm[-1] == pytest.approx(S[-1] * D / 15.0, abs=0.01)
    # the noise comes from a stream of its own: the same diameters whatever the noise
    noisy = planted.specimen("a", S, K * S, np.random.default_rng(3), diameter_sd_mm=0.5, noise_sd_N=0.05,
                             give_diameter=True)
    assert noisy.geometry == sp.geometry
    resid = noisy.force_N - K * noisy.displacement_mm
    assert resid.std() == pytest.approx(0.05, rel=0.15)


@pytest.mark.parametrize("rig, chain", [
    ({"frame_mm_per_N": 0.3}, [(fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / 0.3})]),
    ({"toe_mm": 0.8}, [(fx.SeatingToe(), {"d_toe_mm": 0.8})]),
    ({"toe_mm": 0.8, "frame_mm_per_N": 0.3},
     [(fx.SeatingToe(), {"d_toe_mm": 0.8}), (fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / 0.3})]),
])
def test_the_loops_chain_maps_a_stable_curve_as_the_rig_records_it(rig, chain):
    # a stiffening specimen without a snap: the loop's chain (then the crosshead's rule) and the
    # rig give the same record, read at the same crosshead positions
    s = np.linspace(0.0, 3.0, 3001)
    f = K * s + 0.5 * s**2
    u, fr = planted.on_the_rig(s, f, step_mm=0.01, **rig)
    d, fl = recorded(*fx.apply_chain(s, f, chain))
    np.testing.assert_allclose(fr, np.interp(u, d, fl), rtol=1e-6, atol=1e-6)
