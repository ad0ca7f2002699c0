"""Synthetic 'measured' specimens for the coarse-scene loop demo: coarse-scene runs
with packing seeds 3-5 (the loop's own design uses seeds 1-2), a planted seating toe
of 0.4 mm the loop is not told about, diameter scatter (sd 0.4 mm) and 1 % force noise."""
import numpy as np
from tdem.loop import effects as fx
from tdem.loop import synthetic as syn

rng = np.random.default_rng(2026)
for s in (3, 4, 5):
    c = np.genfromtxt(f"/work/runs/loop_coarse/spec_seed{s}/curve.csv", delimiter=",", names=True)
    keep = c["displacement_mm"] > 0
    spec = syn.make_specimen(f"seed{s}", c["displacement_mm"][keep], c["force_N"][keep], rng, 15.0,
                             diameter_sd_mm=0.4, chain=[(fx.SeatingToe(), {"d_toe_mm": 0.4})], noise_sd_N=0.06)
    syn.write_csv(f"/work/runs/loop_coarse/measured_seed{s}.csv", spec)
    print(spec.name, len(spec.force_N), spec.force_N.max())
