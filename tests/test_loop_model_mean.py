"""The loop's model mean: each packing seed recorded through the measuring chain, then averaged.

The measured mean is the mean of specimens that were each recorded through
the machine's chain and zeroed at first contact; the model's mean curve is
formed the same way (tdem.loop.fit.Model.predict). A frame compliance c maps
a linear seed F = k s to F = k / (1 + c k) u, so the mean of the mapped seeds
has the slope mean(k / (1 + c k)), which is below k_mean / (1 + c k_mean)
(the map of the mean): the closed form tells the two apart.
"""
from __future__ import annotations

import numpy as np
import pytest

from tdem.loop import effects as fx
from tdem.loop import fit
from tdem.loop.catalogue import SceneGeometry, build_catalogue
from tdem.loop.surrogate import CurveSurrogate

GRID_MM = np.linspace(0.1, 6.0, 60)


def _frame_candidate():
    geo = SceneGeometry(15.0, (0.0, 0.0, 0.0), 1, (0.0, 0.0, 15.0), 0.0)
    return build_catalogue(geo, rupture_displacement_mm=3.0, rupture_force_N=2.0)["frame_compliance"]


def test_model_mean_is_the_mean_of_each_seed_recorded_through_the_frame():
    stiffness_N_per_mm = np.array([0.3, 0.45, 0.6, 0.9, 1.4])
    sur = CurveSurrogate(GRID_MM, stiffness_N_per_mm[:, None] * GRID_MM[None, :])
    model = fit.Model(sur, [], _frame_candidate())
    c = 0.5   # mm/N, within the candidate's range (0 to 0.75 mm/N)
    predicted = model.predict({"compliance_mm_per_N": c})
    mean_of_mapped = np.mean(stiffness_N_per_mm / (1 + c * stiffness_N_per_mm)) * GRID_MM
    k_mean = stiffness_N_per_mm.mean()
    map_of_mean = k_mean / (1 + c * k_mean) * GRID_MM
    np.testing.assert_allclose(predicted, mean_of_mapped, rtol=1e-12, atol=1e-12)
    # the two forms differ here by far more than the comparison's tolerance
    assert np.max(np.abs(map_of_mean - mean_of_mapped)) > 0.05


def _curves(rng, n, noisy):
    out = []
    for _ in range(n):
        rupture_mm, k = rng.uniform(2.0, 4.0), rng.uniform(0.4, 0.8)
        x = GRID_MM - rng.uniform(0.0, 0.3)
        f = np.where(x < rupture_mm, k * np.clip(x, 0, None) * (1 + 0.05 * np.sin(7 * x + rng.uniform(0, 6))),
                     0.5 * k * rupture_mm + 0.1 * (x - rupture_mm))
        if noisy and rng.integers(0, 2):   # a curve whose start does not rise steadily
            f = f + rng.normal(0.0, 0.01, f.size)
        out.append(f)
    return np.array(out)


@pytest.mark.parametrize("noisy", [False, True])
def test_all_seeds_at_once_equal_each_seed_mapped_alone(noisy):
    # mapped_mean forms every seed at once and reads the trigger crossing off the raw forces
    # where the trigger rule's isotonic fit gives the same; it must equal the rule itself
    # (mapped_row: recorded, zeroed_coarse) applied seed by seed, NaN where a seed stops short
    rng = np.random.default_rng(3 + noisy)
    for trial in range(160):
        chain = [[], [(fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / rng.uniform(0.05, 1.5)})],
                 [(fx.SeatingToe(), {"d_toe_mm": rng.uniform(0.0, 1.5)})],
                 [(fx.SeatingToe(), {"d_toe_mm": rng.uniform(0.0, 1.5)}),
                  (fx.FrameCompliance(), {"k_frame_N_per_mm": 1 / rng.uniform(0.05, 1.5)})]][trial % 4]
        trigger_N = None if trial // 4 % 2 else rng.uniform(0.005, 0.1)
        if not chain and trigger_N is None:
            continue
        runs = _curves(rng, 8, noisy)
        together = fit.mapped_mean(GRID_MM, runs, chain, trigger_N)
        alone = np.mean([fit._on_grid(*fit.mapped_row(GRID_MM, r, chain, trigger_N, within_grid=False), GRID_MM)
                         for r in runs], axis=0)
        np.testing.assert_array_equal(np.isnan(together), np.isnan(alone))
        ok = np.isfinite(alone)
        np.testing.assert_allclose(together[ok], alone[ok], rtol=0, atol=1e-12)


def test_the_refinement_matrix_is_the_refined_start():
    f = np.random.default_rng(0).uniform(0.0, 2.0, GRID_MM.size)
    d_ref, f_ref = fit.refined_start(GRID_MM, f)
    d0, refine = fit.refine_matrix(GRID_MM)
    k = refine.shape[1]
    np.testing.assert_array_equal(d0, d_ref)
    np.testing.assert_allclose(np.concatenate([refine @ f[:k], f[k:]]), f_ref, rtol=0, atol=1e-14)
