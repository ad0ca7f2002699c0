"""tdem.loop.effects, measuring-chain part: apply each effect to an analytic
curve, compare with what theory says it must do, and recover its parameter
by fitting.
"""
import numpy as np
import pytest

from tdem.loop import effects as fx
from tdem.measure.curve import find_rupture, initial_stiffness, resample

K, D_R = 17.5, 3.6  # analytic specimen: N/mm, rupture displacement mm


def specimen(n=721, d_max=6.0):
    d = np.linspace(0.0, d_max, n)
    f = np.where(d <= D_R + 1e-12, K * d, 0.5 * K * D_R + 2.0 * (d - D_R))
    return d, f


def machine_sampled(curve, step=0.01):
    """What a machine logging at fixed displacement steps records of a curve."""
    d, f = curve
    grid = np.arange(0.0, d.max(), step)
    return grid, resample(d, f, grid)


def test_catalogue_entries_are_documented():
    for name, cls in fx.CATALOGUE.items():
        effect = cls()
        assert effect.name == name
        assert "Residual signature" in cls.__doc__
        for p in effect.parameters:
            assert p.unit and p.lower <= p.default <= p.upper


def test_frame_compliance_theory_and_fit():
    sim = specimen()
    k_frame = 250.0
    meas_raw = fx.FrameCompliance().apply(*sim, {"k_frame_N_per_mm": k_frame})
    r = find_rupture(*meas_raw)
    assert r.force_N == pytest.approx(K * D_R)
    assert r.displacement_mm == pytest.approx(D_R + K * D_R / k_frame)
    # springs in series
    assert initial_stiffness(*meas_raw) == pytest.approx(1 / (1 / K + 1 / k_frame), rel=1e-6)
    meas = machine_sampled((meas_raw[0][: r.index + 1], meas_raw[1][: r.index + 1]))
    fit = fx.FrameCompliance().fit(sim, meas)
    assert fit["k_frame_N_per_mm"] == pytest.approx(k_frame, rel=5e-3)


def test_seating_toe_quadratic_ramp_and_fit():
    sim = specimen(n=3601)
    toe = 0.8
    u, f = fx.SeatingToe().apply(*sim, {"d_toe_mm": toe})
    inside = (u > 0) & (u < toe)
    np.testing.assert_allclose(f[inside], K * u[inside] ** 2 / (2 * toe), rtol=1e-9)
    beyond = (u >= toe) & (u < D_R)
    np.testing.assert_allclose(f[beyond], K * (u[beyond] - toe / 2), rtol=1e-9)
    r = find_rupture(u, f)
    assert r.displacement_mm == pytest.approx(D_R + toe / 2)
    assert r.force_N == pytest.approx(K * D_R)
    # stiffness above the toe is the specimen's (the toe ends at 7 N, 11 % of 63 N, inside
    # the lowest sub-band, but the steepest sub-band lies above it)
    assert initial_stiffness(u, f) == pytest.approx(K, rel=1e-6)
    fit = fx.SeatingToe().fit(specimen(), machine_sampled((u, f)))
    assert fit["d_toe_mm"] == pytest.approx(toe, rel=0.01)


def test_diameter_scaling_theory_and_fit():
    sim = specimen()
    eff = fx.DiameterScaling(model_diameter_mm=15.0)
    meas = eff.apply(*sim, {"diameter_mm": 16.12})
    s = 16.12 / 15.0
    r = find_rupture(*meas)
    assert r.force_N == pytest.approx(K * D_R * s)
    assert r.displacement_mm == pytest.approx(D_R * s)
    # equal length: F/delta unchanged
    assert initial_stiffness(*meas) == pytest.approx(K, rel=1e-9)
    fit = eff.fit(sim, machine_sampled(meas, step=0.005))
    assert fit["diameter_mm"] == pytest.approx(16.12, rel=2e-3)
    assert fit["length_ratio"] == pytest.approx(1.0, rel=5e-3)
    # a shorter specimen: force scales with the length ratio too
    meas2 = eff.apply(*sim, {"diameter_mm": 16.12, "length_ratio": 0.8})
    assert find_rupture(*meas2).force_N == pytest.approx(K * D_R * s * 0.8)


def test_measurement_noise_sd_recovered():
    sim = specimen(n=4001)
    meas = fx.MeasurementNoise().apply(*sim, {"force_sd_N": 0.4, "seed": 3})
    resid = meas[1] - sim[1]
    assert abs(resid.mean()) < 4 * 0.4 / np.sqrt(resid.size)
    assert resid.std() == pytest.approx(0.4, rel=0.05)
    fit = fx.MeasurementNoise().fit(sim, meas)
    assert fit["force_sd_N"] == pytest.approx(0.4, rel=0.08)
    # displacement noise is independent of force noise
    d2, f2 = fx.MeasurementNoise().apply(*sim, {"displacement_sd_mm": 0.002, "seed": 1})
    np.testing.assert_array_equal(f2, sim[1])
    assert (d2 - sim[0]).std() == pytest.approx(0.002, rel=0.05)


def test_chain_and_parameter_checks():
    sim = specimen()
    chain = [(fx.SeatingToe(), {"d_toe_mm": 0.5}), (fx.FrameCompliance(), {"k_frame_N_per_mm": 300.0})]
    d, f = fx.apply_chain(*sim, chain)
    r = find_rupture(d, f)
    # toe shifts by d_toe / 2, the frame by F / k_frame
    assert r.displacement_mm == pytest.approx(D_R + 0.25 + K * D_R / 300.0)
    with pytest.raises(ValueError, match="outside"):
        fx.SeatingToe().apply(*sim, {"d_toe_mm": -1.0})
    with pytest.raises(ValueError, match="unknown parameter"):
        fx.FrameCompliance().apply(*sim, {"k": 1.0})
