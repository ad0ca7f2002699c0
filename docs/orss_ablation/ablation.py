"""Ablation of the specimen on the coarse scene: what each change of the paper's construction does.

Starts from scenes/orss_coarse.toml and rebuilds "today's specimen" (the builder before the
fidelity work: an overlap-free pith at solid fraction 0.58 inside the cortex, contact radius
factor 1.1, free ends), then applies each change alone and all together. Every row runs the
paper's calibrated parameters on packing seed 1 at 0.1 m/s to 6 mm, and settles for 3 ms
(walls held, local damping 0.7) before the platen moves, so a pre-load released at
formation shows up as "bonds broken before contact" rather than in the curve.

    python docs/orss_ablation/ablation.py [--out runs/ablation] [--rows today,all]

Writes <out>/<row>/ (a normal run directory each), ablation.csv, ablation.md and
ablation.png (the curves) beside them. A row already complete in <out> is not run again.
"""
from __future__ import annotations

import argparse
import copy
import csv
import json
import sys
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
COARSE = ROOT / "scenes" / "orss_coarse.toml"
PAPER = {"force_N": 58.80, "measured_N": 62.92, "measured_sd_N": 8.70, "deformation_mm": 3.63,
         "deformation_sd_mm": 0.73}


def _pith(doc):
    return doc["bodies"][0].setdefault("pith", {})


def today(doc):
    """The specimen tdem built before: overlap-free pith inside the cortex, factor 1.1, free ends."""
    pith = _pith(doc)
    for key in ("packing", "target_filling_rate", "into_cortex"):
        pith.pop(key, None)
    pith["target_solid_fraction"] = 0.58
    bond = doc["bond"]
    bond.pop("target_bonds_per_particle", None)
    bond["contact_radius_factor"] = 1.1
    doc["walls"] = [w for w in doc["walls"] if w.get("material") != "mirror"]
    doc["simulation"]["settle_time"] = "3 ms"
    return doc


def bond_count(doc):
    doc["bond"].pop("contact_radius_factor", None)
    doc["bond"]["target_bonds_per_particle"] = 4.60
    return doc


def dense_pith(doc, rate):
    """The shipped scene's pith volume, grown past jamming, kept inside the cortex (no pith-cortex pockets)."""
    pith = _pith(doc)
    pith.pop("target_solid_fraction", None)
    pith.update(packing="compressed", into_cortex=False, target_filling_rate=rate)
    return doc


def pith_cortex(doc):
    """Today's pith volume, free to fill the pockets between the cortex spheres and bond to them."""
    pith = _pith(doc)
    pith.update(packing="compressed", into_cortex=True)
    return doc


def end_planes(doc):
    """Frictionless planes at both ends of the segment (a symmetry plane of a longer stalk)."""
    body = doc["bodies"][0]
    half = _mm(body["length"]) / 2.0
    doc["materials"].setdefault("mirror", {"density": "7850 kg/m^3", "poisson": 0.3, "shear_modulus": "7.94e10 Pa"})
    doc["interactions"].append({"materials": ["orss", "mirror"], "restitution": 0.3, "static_friction": 0.0,
                                "rolling_friction": 0.0})
    for name, x, nx in (("end_low", -half, 1.0), ("end_high", half, -1.0)):
        doc["walls"].append({"name": name, "kind": "plane", "point": [f"{x} mm", 0.0, 0.0],
                             "normal": [nx, 0.0, 0.0], "material": "mirror", "size": ["16 mm", "16 mm"]})
    return doc


def _mm(text) -> float:
    value, unit = str(text).split()
    assert unit == "mm"
    return float(value)


def rows(shipped):
    rate = _pith(copy.deepcopy(shipped))["target_filling_rate"]
    base = today(copy.deepcopy(shipped))
    yield "today", "today's specimen", base
    yield "bond_count", "+ B/N 4.60 (bonding range from the count)", bond_count(copy.deepcopy(base))
    yield "dense_pith", f"+ dense pith (filling rate {rate:.1%}, inside the cortex)", dense_pith(copy.deepcopy(base), rate)
    yield "pith_cortex", "+ pith into the cortex pockets (today's pith volume)", pith_cortex(copy.deepcopy(base))
    yield "end_planes", "+ frictionless end planes", end_planes(copy.deepcopy(base))
    # dense pith, then let into the cortex pockets: the shipped pith plus B/N and end planes
    everything = end_planes(bond_count(pith_cortex(dense_pith(copy.deepcopy(base), rate))))
    yield "all", "all four together", everything
    yield "shipped", "scenes/orss_coarse.toml as shipped (all but the end planes)", copy.deepcopy(shipped)


def run_row(name, doc, out: Path) -> dict:
    from tdem.run import run_scene
    from tdem.scene.load import scene_from_document

    folder = out / name
    summary_path = folder / "summary.json"
    if summary_path.is_file():
        s = json.loads(summary_path.read_text())
        if s.get("complete"):
            return s
    scene = scene_from_document(doc, str(COARSE))
    print(f"[ablation] {name}: running", flush=True)
    return run_scene(scene, folder, progress=False)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", default=str(ROOT / "runs" / "ablation"))
    ap.add_argument("--rows", default=None, help="comma-separated row names (default: all)")
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    with open(COARSE, "rb") as fh:
        shipped = tomllib.load(fh)
    wanted = set(args.rows.split(",")) if args.rows else None
    table = []
    for name, label, doc in rows(shipped):
        if wanted and name not in wanted:
            continue
        s = run_row(name, doc, out)
        ic = s.get("initial_contacts") or {}
        table.append({
            "row": name, "what": label, "particles": s["n_particles"],
            "bonds_per_particle": round(s["bonds_per_particle"], 3),
            "contact_radius_factor": round(s["contact_radius_factor"], 4),
            "cortex_pith_bonds": s["bonds_by_region"]["cortex_pith"],
            "pith_pressure_kPa": round((ic.get("pith_pressure_Pa") or 0.0) / 1e3, 3),
            "broken_before_contact": s.get("bonds_broken_before_contact"),
            "rupture_force_N": _r(s.get("rupture_force_N")), "rupture_displacement_mm": _r(s.get("rupture_displacement_mm")),
            "initial_stiffness_N_per_mm": _r(s.get("initial_stiffness_N_per_mm")),
            "bonds_broken": s["n_bonds_broken"], "n_bonds": s["n_bonds"],
        })
        print(f"[ablation] {name}: {table[-1]['rupture_force_N']} N at {table[-1]['rupture_displacement_mm']} mm",
              flush=True)
    _write(out, table)
    return 0


def _r(v, nd=3):
    return None if v is None else round(float(v), nd)


def _write(out: Path, table):
    if not table:
        return
    with open(out / "ablation.csv", "w", newline="", encoding="utf-8") as fh:
        w = csv.DictWriter(fh, fieldnames=list(table[0]))
        w.writeheader()
        w.writerows(table)
    head = ("| row | particles | B/N | factor | cortex-pith bonds | pith pressure (kPa) | broken before contact "
            "| rupture force (N) | deformation at rupture (mm) | initial stiffness (N/mm) | bonds broken by 6 mm |")
    lines = [head, "|" + " --- |" * 10]
    for t in table:
        lines.append(f"| {t['what']} | {t['particles']} | {t['bonds_per_particle']:.2f} | {t['contact_radius_factor']:.3f} "
                     f"| {t['cortex_pith_bonds']} | {t['pith_pressure_kPa']:.2f} | {t['broken_before_contact']} "
                     f"| {t['rupture_force_N']} | {t['rupture_displacement_mm']} | {t['initial_stiffness_N_per_mm']} "
                     f"| {t['bonds_broken']} of {t['n_bonds']} |")
    lines.append(f"| paper: simulation at the optimum | 34,054 | 4.60 | | | | | {PAPER['force_N']} | larger than physical | | |")
    lines.append(f"| paper: physical tests (n = 10) | | | | | | | {PAPER['measured_N']} ± {PAPER['measured_sd_N']} "
                 f"| {PAPER['deformation_mm']} ± {PAPER['deformation_sd_mm']} | | |")
    (out / "ablation.md").write_text("\n".join(lines) + "\n", encoding="utf-8")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    import numpy as np

    fig, ax = plt.subplots(figsize=(7.0, 4.4))
    for t in table:
        c = np.genfromtxt(out / t["row"] / "curve.csv", delimiter=",", names=True)
        ax.plot(c["displacement_mm"], c["force_N"], lw=1.2, label=t["what"])
    ax.errorbar([PAPER["deformation_mm"]], [PAPER["measured_N"]], xerr=[PAPER["deformation_sd_mm"]],
                yerr=[PAPER["measured_sd_N"]], fmt="ks", ms=4, label="paper: measured rupture (mean ± sd)")
    ax.set_xlabel("platen displacement since first contact (mm)")
    ax.set_ylabel("platen force (N)")
    ax.set_title("coarse ORSS scene, paper's parameters, seed 1")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out / "ablation.png", dpi=120)
    plt.close(fig)


if __name__ == "__main__":
    sys.exit(main())
