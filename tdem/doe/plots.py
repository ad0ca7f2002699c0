"""PNG plots of the DOE analyses (matplotlib Figure objects, Agg; no pyplot state)."""
from __future__ import annotations

from pathlib import Path
from typing import List, Sequence

import numpy as np

from tdem import io as tio
from tdem.doe.study import unit_label


def _figure(w=6.4, h=4.2):
    from matplotlib.figure import Figure
    return Figure(figsize=(w, h))


def _axis_label(f) -> str:
    u = unit_label(f.unit)
    return f"{f.code}: {f.name or f.code}" + (f" ({u})" if u else "")


def pareto(screen, factors, path: Path) -> Path:
    eff = screen.effects.copy()
    eff["abs_t"] = eff["t"].abs()
    eff = eff.sort_values("abs_t")
    fig = _figure(6.4, 0.35 * len(eff) + 1.5)
    ax = fig.add_subplot(111)
    colors = ["tab:red" if p < screen.alpha else "tab:gray" for p in eff["p"]]
    ax.barh(eff["code"], eff["abs_t"], color=colors)
    ax.axvline(screen.t_crit, color="tab:blue", ls="--",
               label=f"t critical = {screen.t_crit:.3f} (alpha {screen.alpha}, df {screen.df_error})")
    ax.set_xlabel("|standardised effect| (t value, -)")
    ax.set_ylabel("factor")
    ax.set_title(f"Pareto chart of standardised effects: {screen.response}")
    ax.legend(loc="lower right", fontsize=8)
    tio.write_png(fig, path)
    return path


def main_effects(ds, screen, path: Path) -> Path:
    codes = ds.codes
    y = ds.data[screen.response].values.astype(float)
    X = ds.data[codes].values.astype(float)
    n = len(codes)
    cols = min(n, 6)
    rows = int(np.ceil(n / cols))
    fig = _figure(1.9 * cols + 1, 2.2 * rows + 0.6)
    unit = screen.unit
    axes = fig.subplots(rows, cols, sharey=True, squeeze=False)
    centre = np.all(np.abs(X) < 1e-12, axis=1)
    for i, c in enumerate(codes):
        ax = axes[i // cols][i % cols]
        lo = y[(X[:, i] < 0) & ~centre].mean()
        hi = y[(X[:, i] > 0) & ~centre].mean()
        ax.plot([-1, 1], [lo, hi], "o-", color="tab:blue")
        ax.axhline(y.mean(), color="gray", lw=0.8, ls=":")
        if centre.any():
            ax.plot([0], [y[centre].mean()], "s", color="tab:orange", ms=4)
        ax.set_title(c)
        ax.set_xticks([-1, 1])
        if i % cols == 0:
            ax.set_ylabel(f"mean {screen.response} ({unit})")
    for j in range(n, rows * cols):
        axes[j // cols][j % cols].set_visible(False)
    fig.suptitle("Main effects (coded levels; square = centre points)")
    tio.write_png(fig, path)
    return path


def residual_diagnostics(result, path: Path) -> Path:
    from scipy import stats
    r = result.residuals
    unit = result.unit
    fig = _figure(12, 3.8)
    a1, a2, a3 = fig.subplots(1, 3)
    stud = np.asarray(r["studentized"])
    (osm, osr), (slope, inter, _) = stats.probplot(stud, dist="norm")
    a1.plot(osr, osm, "o", ms=4)
    xs = np.linspace(min(osr), max(osr), 10)
    a1.plot(xs, (xs - inter) / slope if slope else xs, "r-", lw=1)
    a1.set_xlabel("externally studentised residual (-)")
    a1.set_ylabel("normal quantile (-)")
    a1.set_title("Normal plot of residuals")
    a2.plot(r["fitted"], stud, "o", ms=4)
    a2.axhline(0, color="gray", lw=0.8)
    a2.set_xlabel(f"predicted {result.response} ({unit})")
    a2.set_ylabel("studentised residual (-)")
    a2.set_title("Residuals vs predicted")
    a3.plot(r["observed"], r["fitted"], "o", ms=4)
    lim = [min(r["observed"].min(), r["fitted"].min()), max(r["observed"].max(), r["fitted"].max())]
    a3.plot(lim, lim, "r-", lw=1)
    a3.set_xlabel(f"actual {result.response} ({unit})")
    a3.set_ylabel(f"predicted {result.response} ({unit})")
    a3.set_title("Predicted vs actual")
    tio.write_png(fig, path)
    return path


def surface_pairs(model) -> List[tuple]:
    pairs = [t for t in model.terms if len(t) == 2 and t[0] != t[1]]
    if not pairs:
        k = len(model.factors)
        pairs = [(i, j) for i in range(k) for j in range(i + 1, k)][:3]
    return pairs


def response_surface(model, i: int, j: int, path: Path, n: int = 41) -> Path:
    lo_i, hi_i = (model.design_region[i] if model.design_region else (-1, 1))
    lo_j, hi_j = (model.design_region[j] if model.design_region else (-1, 1))
    gi = np.linspace(lo_i, hi_i, n)
    gj = np.linspace(lo_j, hi_j, n)
    Gi, Gj = np.meshgrid(gi, gj)
    C = np.zeros((Gi.size, len(model.factors)))
    C[:, i] = Gi.ravel()
    C[:, j] = Gj.ravel()
    Z = model.predict_coded(C).reshape(Gi.shape)
    fi, fj = model.factors[i], model.factors[j]
    Ai, Aj = fi.actual(Gi), fj.actual(Gj)
    fig = _figure(11, 4.4)
    ax1 = fig.add_subplot(1, 2, 1, projection="3d")
    ax1.plot_surface(Ai, Aj, Z, cmap="viridis", linewidth=0, antialiased=True)
    ax1.set_xlabel(_axis_label(fi), fontsize=8)
    ax1.set_ylabel(_axis_label(fj), fontsize=8)
    ax1.set_zlabel(f"{model.response} ({model.unit})", fontsize=8)
    ax2 = fig.add_subplot(1, 2, 2)
    cs = ax2.contourf(Ai, Aj, Z, levels=15, cmap="viridis")
    ax2.contour(Ai, Aj, Z, levels=15, colors="k", linewidths=0.4)
    fig.colorbar(cs, ax=ax2, label=f"{model.response} ({model.unit})")
    ax2.set_xlabel(_axis_label(fi))
    ax2.set_ylabel(_axis_label(fj))
    others = [f.code for k, f in enumerate(model.factors) if k not in (i, j)]
    fig.suptitle(f"Response surface {fi.code}-{fj.code}" + (f" ({', '.join(others)} at centre)" if others else ""))
    tio.write_png(fig, path)
    return path


def path_plot(pres, path: Path) -> Path:
    t = pres.table
    fig = _figure(6.4, 4.0)
    ax = fig.add_subplot(111)
    ax.plot(t["step"], t[pres.response], "o-", label=f"{pres.response}")
    missing = t[t[pres.response].isna()]
    if len(missing):
        # steps that ran but gave no value (for the rupture force: the curve never dropped within the stroke)
        ax.plot(missing["step"], [pres.target] * len(missing), "x", color="tab:red", ms=9,
                label=f"no {pres.response} (see runs.csv)")
    ax.axhline(pres.target, color="tab:red", ls="--", label=f"target {pres.target:g} {pres.unit}")
    ax.set_xlabel("path step (-)")
    ax.set_ylabel(f"{pres.response} ({pres.unit})")
    ax2 = ax.twinx()
    ax2.plot(t["step"], t["relative_error_pct"], "s:", color="tab:gray", label="relative error")
    ax2.set_ylabel("relative error, eq. 7 (%)")
    ax.axvline(pres.best_step, color="tab:green", lw=0.8)
    ax.legend(loc="upper left", fontsize=8)
    ax.set_title(f"Path of steepest ascent (best step {pres.best_step})")
    tio.write_png(fig, path)
    return path


def validation_plot(values: Sequence[float], target: float, predicted: float, unit: str, response: str,
                    path: Path) -> Path:
    v = np.asarray(values, dtype=float)
    fig = _figure(6.0, 3.6)
    ax = fig.add_subplot(111)
    ax.plot(np.arange(1, len(v) + 1), v, "o", label="validation runs")
    ax.axhline(target, color="tab:red", ls="--", label=f"target {target:g} {unit}")
    ax.axhline(predicted, color="tab:blue", ls=":", label=f"model prediction {predicted:.4g} {unit}")
    if len(v):
        ax.axhline(v.mean(), color="tab:green", lw=0.8, label=f"mean {v.mean():.4g} {unit}")
    ax.set_xlabel("packing seed index (-)")
    ax.set_ylabel(f"{response} ({unit})")
    ax.legend(fontsize=8)
    tio.write_png(fig, path)
    return path
