"""The platen curve, the wall forces and the final state of a run, as files.

``curve.csv`` rows: time (s), platen displacement since first contact (mm),
platen force (N), intact bonds, kinetic energy (J); ``curve.png`` draws the
force and the intact bonds against the displacement.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from tdem import io as tio

CURVE_COLUMNS = ["time_s", "displacement_mm", "force_N", "intact_bonds", "kinetic_energy_J"]
WALL_COLUMNS = ["time_s", "wall", "fx_N", "fy_N", "fz_N"]


def write_curve(path, rows) -> None:
    tio.write_csv(path, CURVE_COLUMNS, rows)


def write_wall_forces(path, rows) -> None:
    tio.write_csv(path, WALL_COLUMNS, rows)


def write_final_state(path, state: dict, bonds=None) -> None:
    """``final_state.npz``: the particle state and, with bonds, their table (ends, state, failure record)."""
    arrays = dict(state)
    if bonds is not None:
        arrays.update(bond_i=bonds.i, bond_j=bonds.j, bond_intact=bonds.intact, bond_break_mode=bonds.break_mode,
                      bond_break_time_s=bonds.break_time_s, bond_normal_ratio=bonds.normal_ratio,
                      bond_shear_ratio=bonds.shear_ratio)
    tio.write_npz(path, **arrays)


def plot_curve(rows, summary: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    arr = np.array([r[1:4] for r in rows], float)
    fig, ax = plt.subplots(figsize=(6.4, 4.0))
    ax.plot(arr[:, 0], arr[:, 1], color="tab:blue", lw=1.5, label="platen force")
    ax.set_xlabel("platen displacement since first contact (mm)")
    ax.set_ylabel("force (N)", color="tab:blue")
    if summary.get("rupture_force_N") is not None:
        ax.plot([summary["rupture_displacement_mm"]], [summary["rupture_force_N"]], "o", color="tab:red",
                label=f"rupture {summary['rupture_force_N']:.2f} N at {summary['rupture_displacement_mm']:.2f} mm")
    ax2 = ax.twinx()
    ax2.plot(arr[:, 0], arr[:, 2], color="tab:gray", lw=1.0, ls="--", label="intact bonds")
    ax2.set_ylabel("intact bonds (count)", color="tab:gray")
    lines = ax.get_legend_handles_labels()
    lines2 = ax2.get_legend_handles_labels()
    ax.legend(lines[0] + lines2[0], lines[1] + lines2[1], loc="upper left", fontsize=8)
    ax.set_title("diametral compression")
    ax.grid(alpha=0.3)
    tio.write_png(fig, path)
    plt.close(fig)
