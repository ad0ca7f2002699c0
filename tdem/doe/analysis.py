"""Screening and response-surface analysis (statsmodels OLS, type-2 ANOVA).

Factor codes are renamed ``x_<code>`` inside every formula: a factor called
``C`` would otherwise be read by patsy as its categorical function ``C()``.

Screening (two-level designs with centre points): first-order model plus a
curvature indicator that is 1 on centre points (Minitab's "CtPt" term), so
its ANOVA row is the curvature test. Response surface: full quadratic in
coded units, lack of fit against pure error from replicated points, R^2,
adjusted and predicted R^2 (PRESS), adequate precision, and backward
elimination of terms with p > alpha that keeps the model hierarchical.
"""
from __future__ import annotations

import json
import math
import re
import sqlite3
from dataclasses import dataclass, field
from pathlib import Path
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np
import pandas as pd

from tdem.doe import designs
from tdem.doe.study import Factor, Study, response_unit, unit_label
from tdem.errors import DataError

_FACTOR_COL = re.compile(r"^[A-Z][0-9]?$")
_ID_COLS = {"run", "std", "no", "seed", "run_id", "std_order", "run_order", "point_type", "status", "error",
            "wall_time_s", "scene_hash", "spec_hash", "finished_at"}


# ----------------------------------------------------------------------------- data


@dataclass
class Dataset:
    data: pd.DataFrame            # coded factor columns named by code, responses, optional seed/point_type
    factors: List[Factor]         # coding of each factor (identity coding when unknown)
    responses: List[str]
    source: str
    study: Optional[Study] = None
    coded_known: bool = True      # False when the factor columns hold actual values (path tables)
    excluded: List[Tuple[str, str, str]] = field(default_factory=list)   # (run_id, status, error) not analysed

    def note(self, response: str) -> str:
        """One sentence on runs left out of the analysis (failed, incomplete, no value of the response)."""
        parts = []
        if self.excluded:
            parts.append(f"{len(self.excluded)} run(s) not finished and left out: " +
                         ", ".join(f"{r} ({st}: {err})" if err else f"{r} ({st})" for r, st, err in self.excluded))
        if response in self.data.columns:
            missing = self.data[self.data[response].isna()]
            if len(missing):
                ids = missing["run_id"].tolist() if "run_id" in missing.columns else [str(i + 1) for i in missing.index]
                parts.append(f"{len(missing)} run(s) without a value of {response} left out: {', '.join(map(str, ids))}")
        return ". ".join(parts) + ("." if parts else "")

    @property
    def codes(self) -> List[str]:
        return [f.code for f in self.factors]

    def unit(self, response: str) -> str:
        if self.study is not None:
            return self.study.response_unit(response)
        return response_unit(response)


def _read_coding(path) -> Dict[str, Factor]:
    try:
        t = pd.read_csv(path)
    except FileNotFoundError:
        raise DataError(f"coding file {path} does not exist") from None
    need = {"factor", "minus1", "plus1"}
    if not need <= set(t.columns):
        raise DataError(f"{path}: a coding file needs columns factor, unit, minus1, center, plus1; "
                        f"it has {', '.join(t.columns)}")
    out = {}
    for _, r in t.iterrows():
        lo, hi = float(r["minus1"]), float(r["plus1"])
        out[str(r["factor"])] = Factor(code=str(r["factor"]), key="", unit=str(r.get("unit", "-")),
                                       centre=0.5 * (lo + hi), half_range=0.5 * (hi - lo),
                                       name=str(r.get("meaning", "")))
    return out


def load_dataset(path, response: Optional[str] = None, coding=None) -> Dataset:
    """Read a sweep folder, its runs.csv, or a plain table (factor columns A, B, ... in coded units)."""
    p = Path(path)
    study = None
    if p.is_dir():
        sj = p / "study.json"
        if not sj.exists():
            raise DataError(f"{p} is not a sweep folder (no study.json); give a folder written by 'tdem doe run' or a CSV")
        study = Study.from_dict(json.loads(sj.read_text()))
        db = p / "runs.sqlite"
        if db.exists():
            con = sqlite3.connect(str(db))
            try:
                df = pd.read_sql_query("SELECT * FROM runs ORDER BY std_order, run_id", con)
            finally:
                con.close()
        elif (p / "runs.csv").exists():
            df = pd.read_csv(p / "runs.csv")
        else:
            raise DataError(f"{p} holds no runs (no runs.sqlite or runs.csv)")
        source = str(p)
    elif p.is_file():
        try:
            df = pd.read_csv(p)
        except Exception as err:
            raise DataError(f"{p}: cannot read as CSV: {err}") from None
        sj = p.parent / "study.json"
        if any(c.endswith("_coded") for c in df.columns) and sj.exists():
            study = Study.from_dict(json.loads(sj.read_text()))
        source = str(p)
    else:
        raise DataError(f"{p} does not exist; give a sweep folder or a CSV file")

    excluded = []
    if "status" in df.columns:
        bad = df[df["status"] != "ok"]
        excluded = [(str(r.get("run_id", "")), str(r["status"]), "" if pd.isna(r.get("error")) else str(r.get("error")))
                    for _, r in bad.iterrows()]
        df = df[df["status"] == "ok"].copy()
    if study is not None:
        factors = list(study.varied)
        data = pd.DataFrame({f.code: df[f"{f.code}_coded"].astype(float).values for f in factors})
        responses = [r for r in study.responses if r in df.columns]
        for c in ("seed", "point_type", "run_id", "std_order"):
            if c in df.columns:
                data[c] = df[c].values
        for r in responses:
            data[r] = pd.to_numeric(df[r], errors="coerce").values
        return Dataset(data, factors, responses, source, study, excluded=excluded)

    coded_cols = [c for c in df.columns if str(c).endswith("_coded")]
    if coded_cols:
        # a sweep's runs.csv away from its study.json: coded columns, coding unknown
        codes = [c[: -len("_coded")] for c in coded_cols]
        df = df.drop(columns=[c for c in codes if c in df.columns]).rename(columns=dict(zip(coded_cols, codes)))
    else:
        codes = [c for c in df.columns if _FACTOR_COL.match(str(c))]
    if not codes:
        raise DataError(f"{p}: no factor columns found (expected single capital letters A, B, ... or a sweep's runs.csv)")
    others = [c for c in df.columns if c not in codes and c.lower() not in _ID_COLS
              and pd.api.types.is_numeric_dtype(df[c]) and not c.startswith("relative_error")]
    if response is not None and response not in df.columns:
        raise DataError(f"{p}: no response column {response!r}; columns: {', '.join(df.columns)}")
    responses = [response] if response else others
    if not responses:
        raise DataError(f"{p}: no numeric response column besides the factors; give --response NAME")
    known = _read_coding(coding) if coding else {}
    factors = [known.get(c, Factor(code=c, key="", unit="coded", centre=0.0, half_range=1.0)) for c in codes]
    data = pd.DataFrame({c: df[c].astype(float).values for c in codes})
    for r in responses:
        data[r] = pd.to_numeric(df[r], errors="coerce").values
    return Dataset(data, factors, responses, source, None, excluded=excluded)


def _response_of(ds: Dataset, response: Optional[str]) -> str:
    if response is None:
        if not ds.responses:
            raise DataError(f"{ds.source}: no response column")
        return ds.responses[0]
    if response not in ds.data.columns:
        raise DataError(f"{ds.source}: no response {response!r}; responses: {', '.join(ds.responses)}")
    return response


def guess_design(ds: Dataset) -> str:
    if ds.study is not None:
        return {"plackett_burman": "pb", "full_factorial": "pb", "central_composite": "ccd",
                "path": "path"}[ds.study.design_type]
    X = ds.data[ds.codes].values
    levels = np.unique(np.round(X, 9))
    return "pb" if set(levels) <= {-1.0, 0.0, 1.0} and not _has_axial(X) else "ccd"


def _has_axial(X) -> bool:
    nz = (np.abs(X) > 1e-9).sum(axis=1)
    return bool(np.any(nz == 1)) and X.shape[1] > 1


# ----------------------------------------------------------------------------- ANOVA helpers


def _v(code: str) -> str:
    return f"x_{code}"


def _fit(formula: str, frame: pd.DataFrame):
    import statsmodels.formula.api as smf
    return smf.ols(formula, frame).fit()


def _pure_error(X: np.ndarray, y: np.ndarray) -> Tuple[float, int]:
    """Sum of squares and df within groups of identical factor settings (replicates)."""
    keys = [tuple(np.round(r, 9)) for r in X]
    groups: Dict[tuple, list] = {}
    for k, v in zip(keys, y):
        groups.setdefault(k, []).append(v)
    ss = sum(float(((np.array(g) - np.mean(g)) ** 2).sum()) for g in groups.values())
    df = sum(len(g) - 1 for g in groups.values())
    return ss, df


def _row(source, df, ss, mse=None, dfe=None):
    from scipy import stats
    ms = ss / df if df > 0 else float("nan")
    F = p = float("nan")
    if mse is not None and df > 0 and mse > 0 and dfe and dfe > 0:
        F = ms / mse
        p = float(stats.f.sf(F, df, dfe))
    return {"source": source, "df": int(df), "ss": float(ss), "ms": float(ms), "F": float(F), "p": float(p)}


def _residual_rows(fit, X, y, mse, dfe, residual_name="Error") -> List[dict]:
    from scipy import stats
    sse = float(fit.ssr)
    rows = [_row(residual_name, dfe, sse)]
    rows[-1]["ms"] = mse
    ss_pe, df_pe = _pure_error(X, y)
    if df_pe > 0:
        ss_lof, df_lof = sse - ss_pe, dfe - df_pe
        lof = _row("Lack of fit", df_lof, max(ss_lof, 0.0))
        if df_lof > 0 and ss_pe > 0:
            lof["F"] = lof["ms"] / (ss_pe / df_pe)
            lof["p"] = float(stats.f.sf(lof["F"], df_lof, df_pe))
        rows.append(lof)
        rows.append(_row("Pure error", df_pe, ss_pe))
    return rows


# ----------------------------------------------------------------------------- screening


@dataclass
class ScreeningResult:
    response: str
    unit: str
    anova: pd.DataFrame
    effects: pd.DataFrame        # code, effect, coef, se, t, p (effects in response units)
    significant: List[str]
    alpha: float
    t_crit: float
    df_error: int
    intercept: float
    curvature: Optional[dict]
    n_runs: int
    note: str = ""               # what the analysis had to leave out, and why


def analyze_screening(ds: Dataset, response: Optional[str] = None, alpha: float = 0.05) -> ScreeningResult:
    from scipy import stats
    import statsmodels.api as sm
    response = _response_of(ds, response)
    d = ds.data.dropna(subset=[response])
    codes = ds.codes
    X = d[codes].values.astype(float)
    y = d[response].values.astype(float)
    frame = pd.DataFrame({_v(c): X[:, i] for i, c in enumerate(codes)})
    frame["y"] = y
    centre = np.all(np.abs(X) < 1e-12, axis=1)
    use_curv = bool(centre.any() and (~centre).any())
    note = ""
    if use_curv and (~centre).sum() < len(codes) + 1:
        # runs without a response left too few factorial points to fit the plane on them alone, and
        # the curvature term needs that plane: without it the centre points join the linear fit
        use_curv = False
        note = (f"only {int((~centre).sum())} factorial runs have a value of {response}, too few to separate "
                f"curvature from {len(codes)} main effects: no curvature term, the centre points join the "
                f"linear fit")
    frame["ctpt"] = centre.astype(float)
    terms = [_v(c) for c in codes] + (["ctpt"] if use_curv else [])
    if len(y) <= len(terms) + 1:
        raise DataError(f"{ds.source}: {len(y)} runs with a response cannot estimate {len(terms)} terms plus an "
                        f"error; add runs or centre points")
    design = np.column_stack([np.ones(len(y)), X] + ([centre.astype(float)] if use_curv else []))
    if np.linalg.matrix_rank(design) < design.shape[1]:
        raise DataError(f"{ds.source}: the {len(y)} runs with a value of {response} leave effects that cannot be "
                        f"told apart (runs without it: {len(ds.data) - len(y)}); rerun those with a response or "
                        f"add runs (a fold-over of the design)")
    fit = _fit("y ~ " + " + ".join(terms), frame)
    a2 = sm.stats.anova_lm(fit, typ=2)
    dfe = int(fit.df_resid)
    mse = float(fit.mse_resid)
    sst = float(((y - y.mean()) ** 2).sum())
    rows = [_row("Model", len(terms), sst - fit.ssr, mse, dfe)]
    if use_curv:
        red = _fit("y ~ ctpt", frame)
        rows.append(_row("Linear", len(codes), red.ssr - fit.ssr, mse, dfe))
    else:
        rows.append(_row("Linear", len(codes), sst - fit.ssr, mse, dfe))
    for c in codes:
        rows.append(_row(c, 1, float(a2.loc[_v(c), "sum_sq"]), mse, dfe))
    curvature = None
    if use_curv:
        rows.append(_row("Curvature", 1, float(a2.loc["ctpt", "sum_sq"]), mse, dfe))
        curvature = {"ss": rows[-1]["ss"], "F": rows[-1]["F"], "p": rows[-1]["p"],
                     "centre_mean": float(y[centre].mean()), "factorial_mean": float(y[~centre].mean())}
    rows += _residual_rows(fit, np.column_stack([X, centre]), y, mse, dfe, "Error")
    rows.append({"source": "Total", "df": len(y) - 1, "ss": sst, "ms": float("nan"), "F": float("nan"),
                 "p": float("nan")})
    anova = pd.DataFrame(rows, columns=["source", "df", "ss", "ms", "F", "p"])
    t_crit = float(stats.t.ppf(1 - alpha / 2, dfe))
    eff = []
    for c in codes:
        b = float(fit.params[_v(c)])
        eff.append({"code": c, "effect": 2 * b, "coef": b, "se_coef": float(fit.bse[_v(c)]),
                    "t": float(fit.tvalues[_v(c)]), "p": float(fit.pvalues[_v(c)])})
    effects = pd.DataFrame(eff)
    sig = [r["code"] for r in eff if r["p"] < alpha]
    sig.sort(key=lambda c: -abs(float(effects.set_index("code").loc[c, "t"])))
    return ScreeningResult(response, ds.unit(response), anova, effects, sig, alpha, t_crit, dfe,
                           float(fit.params["Intercept"]), curvature, len(y), note)


# ----------------------------------------------------------------------------- response surface

Term = Tuple[int, ...]   # () intercept, (i,) linear, (i, j) i<j interaction, (i, i) square


def term_name(term: Term, codes: Sequence[str]) -> str:
    short = all(len(c) == 1 for c in codes)
    if len(term) == 0:
        return "Intercept"
    if len(term) == 1:
        return codes[term[0]]
    i, j = term
    if i == j:
        return f"{codes[i]}2" if short else f"{codes[i]}^2"
    return f"{codes[i]}{codes[j]}" if short else f"{codes[i]}*{codes[j]}"


def _term_formula(term: Term, codes) -> str:
    if len(term) == 1:
        return _v(codes[term[0]])
    i, j = term
    if i == j:
        return f"I({_v(codes[i])} ** 2)"
    return f"{_v(codes[i])}:{_v(codes[j])}"


def quadratic_terms(k: int) -> List[Term]:
    lin = [(i,) for i in range(k)]
    inter = [(i, j) for i in range(k) for j in range(i + 1, k)]
    sq = [(i, i) for i in range(k)]
    return lin + inter + sq


def model_matrix(X: np.ndarray, terms: Sequence[Term]) -> np.ndarray:
    X = np.atleast_2d(np.asarray(X, dtype=float))
    cols = [np.ones(len(X))]
    for t in terms:
        if len(t) == 1:
            cols.append(X[:, t[0]])
        else:
            cols.append(X[:, t[0]] * X[:, t[1]])
    return np.column_stack(cols)


@dataclass
class SurfaceModel:
    """A polynomial (up to quadratic) in coded units, with the data it was fitted to."""
    factors: List[Factor]
    response: str
    unit: str
    terms: List[Term]
    coefs: np.ndarray            # intercept first, then one per term
    X: np.ndarray                # coded design used for the fit
    y: np.ndarray
    source: str = ""
    study: Optional[dict] = None
    design_region: Optional[List[Tuple[float, float]]] = None   # coded bounds for optimisation

    @property
    def codes(self) -> List[str]:
        return [f.code for f in self.factors]

    def predict_coded(self, Xc) -> np.ndarray:
        return model_matrix(Xc, self.terms) @ self.coefs

    def to_coded(self, actual) -> np.ndarray:
        A = np.atleast_2d(np.asarray(actual, dtype=float))
        return np.column_stack([self.factors[i].coded(A[:, i]) for i in range(len(self.factors))])

    def to_actual(self, coded) -> np.ndarray:
        C = np.atleast_2d(np.asarray(coded, dtype=float))
        return np.column_stack([self.factors[i].actual(C[:, i]) for i in range(len(self.factors))])

    def predict_actual(self, actual) -> np.ndarray:
        return self.predict_coded(self.to_coded(actual))

    def _ols(self):
        import statsmodels.api as sm
        return sm.OLS(self.y, model_matrix(self.X, self.terms)).fit()

    def prediction(self, coded, level: float = 0.95) -> dict:
        """Prediction with the confidence interval of the mean and the prediction interval of one new run."""
        # centred on this model's own coefficients (a truncated model is not its own least-squares fit);
        # widths from the least-squares fit of the same terms
        fit = self._ols()
        pr = fit.get_prediction(model_matrix(coded, self.terms)).summary_frame(alpha=1 - level)
        r = pr.iloc[0]
        m = float(self.predict_coded(coded)[0])
        shift = m - float(r["mean"])
        return {"mean": m, "ci": (float(r["mean_ci_lower"]) + shift, float(r["mean_ci_upper"]) + shift),
                "pi": (float(r["obs_ci_lower"]) + shift, float(r["obs_ci_upper"]) + shift),
                "mse": float(fit.mse_resid), "df_resid": int(fit.df_resid)}

    def quadratic_form(self):
        k = len(self.factors)
        b0 = 0.0
        b = np.zeros(k)
        B = np.zeros((k, k))
        b0 = float(self.coefs[0])
        for t, c in zip(self.terms, self.coefs[1:]):
            if len(t) == 1:
                b[t[0]] += c
            elif t[0] == t[1]:
                B[t[0], t[0]] += c
            else:
                B[t[0], t[1]] += c / 2
                B[t[1], t[0]] += c / 2
        return b0, b, B

    def actual_coefficients(self) -> Dict[str, float]:
        """Coefficients of the same polynomial in actual units (x_coded = (X - centre) / half_range)."""
        b0, b, B = self.quadratic_form()
        c = np.array([f.centre for f in self.factors])
        D = np.diag([1.0 / f.half_range for f in self.factors])
        Q = D @ B @ D
        lin = D @ b - 2 * Q @ c
        const = b0 - b @ D @ c + c @ Q @ c
        out = {"Intercept": float(const)}
        present = set(self.terms)
        for t in self.terms:
            if len(t) == 1:
                out[term_name(t, self.codes)] = float(lin[t[0]])
        # expansion can create linear terms absent in coded form (from squares/interactions)
        for i in range(len(self.factors)):
            if (i,) not in present and abs(lin[i]) > 0:
                out[term_name((i,), self.codes)] = float(lin[i])
        for t in self.terms:
            if len(t) == 2:
                i, j = t
                out[term_name(t, self.codes)] = float(Q[i, i] if i == j else 2 * Q[i, j])
        return out

    def equation_coded(self, digits: int = 4) -> str:
        parts = [f"{self.coefs[0]:.{digits}g}"]
        for t, c in zip(self.terms, self.coefs[1:]):
            parts.append(f"{'-' if c < 0 else '+'} {abs(c):.{digits}g}·{_eq_term(t, self.codes)}")
        return f"{self.response} [{self.unit}] = " + " ".join(parts)

    def equation_actual(self, digits: int = 6) -> str:
        co = self.actual_coefficients()
        parts = [f"{co['Intercept']:.{digits}g}"]
        for name, c in co.items():
            if name == "Intercept":
                continue
            parts.append(f"{'-' if c < 0 else '+'} {abs(c):.{digits}g}·{_eq_name(name, self.codes)}")
        units = ", ".join(f"{f.code} in {unit_label(f.unit) or '-'}" for f in self.factors)
        return f"{self.response} [{self.unit}] = " + " ".join(parts) + f"   ({units})"

    def to_json(self) -> dict:
        return {"kind": "polynomial", "response": self.response, "unit": self.unit,
                "factors": [f.to_dict() for f in self.factors],
                "terms": [term_name(t, self.codes) for t in self.terms], "term_index": [list(t) for t in self.terms],
                "coefficients_coded": {"Intercept": float(self.coefs[0]),
                                       **{term_name(t, self.codes): float(c) for t, c in zip(self.terms, self.coefs[1:])}},
                "coefficients_actual": self.actual_coefficients(),
                "equation_coded": self.equation_coded(), "equation_actual": self.equation_actual(),
                "design_region_coded": self.design_region,
                "data": {"X_coded": self.X.tolist(), "y": self.y.tolist()}, "source": self.source,
                "study": self.study}

    @staticmethod
    def from_json(d: dict) -> "SurfaceModel":
        factors = [Factor.from_dict(f) for f in d["factors"]]
        terms = [tuple(t) for t in d["term_index"]]
        coefs = [d["coefficients_coded"]["Intercept"]] + [d["coefficients_coded"][n] for n in d["terms"]]
        reg = d.get("design_region_coded")
        return SurfaceModel(factors, d["response"], d.get("unit", "-"), terms, np.array(coefs, dtype=float),
                            np.array(d["data"]["X_coded"], dtype=float), np.array(d["data"]["y"], dtype=float),
                            d.get("source", ""), d.get("study"), [tuple(r) for r in reg] if reg else None)


def _eq_term(t: Term, codes) -> str:
    if len(t) == 1:
        return codes[t[0]]
    if t[0] == t[1]:
        return f"{codes[t[0]]}²"
    return f"{codes[t[0]]}·{codes[t[1]]}"


def _eq_name(name: str, codes) -> str:
    for i, c in enumerate(codes):
        if name == c:
            return c
    for i in range(len(codes)):
        for j in range(i, len(codes)):
            if name == term_name((i, j), codes):
                return _eq_term((i, j), codes)
    return name


@dataclass
class SurfaceResult:
    response: str
    unit: str
    anova: pd.DataFrame
    coefficients: pd.DataFrame     # term, coef, se, t, p  (coded units)
    r2: float
    r2_adj: float
    r2_pred: float
    press: float
    adequate_precision: float
    model: SurfaceModel
    full_model: SurfaceModel
    truncated_model: SurfaceModel   # full-model coefficients of its terms with p < alpha, no refit (eq. 9 style)
    full_anova: pd.DataFrame
    full_stats: dict
    removed: List[str]
    alpha: float
    n_runs: int
    residuals: Dict[str, np.ndarray] = field(default_factory=dict)


def _fit_terms(codes, frame, terms):
    return _fit("y ~ " + " + ".join(_term_formula(t, codes) for t in terms), frame)


def _surface_anova(codes, frame, X, y, terms):
    import statsmodels.api as sm
    fit = _fit_terms(codes, frame, terms)
    a2 = sm.stats.anova_lm(fit, typ=2)
    dfe, mse = int(fit.df_resid), float(fit.mse_resid)
    sst = float(((y - y.mean()) ** 2).sum())
    rows = [_row("Model", len(terms), sst - fit.ssr, mse, dfe)]
    for t in terms:
        rows.append(_row(term_name(t, codes), 1, float(a2.loc[_term_formula(t, codes), "sum_sq"]), mse, dfe))
    rows += _residual_rows(fit, X, y, mse, dfe, "Residual")
    rows.append({"source": "Cor total", "df": len(y) - 1, "ss": sst, "ms": float("nan"), "F": float("nan"),
                 "p": float("nan")})
    anova = pd.DataFrame(rows, columns=["source", "df", "ss", "ms", "F", "p"])
    infl = fit.get_influence()
    h = infl.hat_matrix_diag
    resid = np.asarray(fit.resid)
    with np.errstate(divide="ignore", invalid="ignore"):
        press = float(np.sum((resid / (1 - h)) ** 2))
    p = len(terms) + 1
    yhat = np.asarray(fit.fittedvalues)
    adeq = float((yhat.max() - yhat.min()) / math.sqrt(p * mse / len(y))) if mse > 0 else float("inf")
    st = {"r2": float(fit.rsquared), "r2_adj": float(fit.rsquared_adj), "r2_pred": 1 - press / sst,
          "press": press, "adequate_precision": adeq, "mse": mse, "df_resid": dfe,
          "sd": math.sqrt(mse), "mean": float(y.mean()), "cv_pct": 100 * math.sqrt(mse) / float(y.mean())
          if y.mean() else float("nan")}
    pvals = {}
    for t in terms:
        pvals[t] = float(a2.loc[_term_formula(t, codes), "PR(>F)"])
    try:
        stud = np.asarray(infl.resid_studentized_external)
    except Exception:
        stud = resid / math.sqrt(mse) if mse > 0 else resid
    return fit, anova, st, pvals, {"residual": resid, "fitted": yhat, "studentized": stud, "observed": y,
                                   "leverage": h}


def _removable(t: Term, terms: Sequence[Term]) -> bool:
    """Hierarchy: a main effect stays while any interaction or square containing it stays."""
    if len(t) != 1:
        return True
    i = t[0]
    return not any(len(u) == 2 and i in u for u in terms)


def analyze_surface(ds: Dataset, response: Optional[str] = None, alpha: float = 0.05, eliminate: bool = True,
                    region: Optional[List[Tuple[float, float]]] = None) -> SurfaceResult:
    response = _response_of(ds, response)
    d = ds.data.dropna(subset=[response])
    codes = ds.codes
    k = len(codes)
    X = d[codes].values.astype(float)
    y = d[response].values.astype(float)
    frame = pd.DataFrame({_v(c): X[:, i] for i, c in enumerate(codes)})
    frame["y"] = y
    terms = quadratic_terms(k)
    if len(y) <= len(terms) + 1:
        lost = len(ds.data) - len(y)
        raise DataError(f"{ds.source}: {len(y)} runs with a value of {response} cannot fit a full quadratic in {k} "
                        f"factors ({len(terms) + 1} coefficients) with an error estimate"
                        + (f"; {lost} run(s) have none (see runs.csv: for the rupture force, curves that never "
                           f"dropped within the stroke): narrow the region or lengthen the stroke" if lost else
                           "; use a central composite design"))
    if region is None:
        region = [(-1.0, 1.0)] * k
    unit = ds.unit(response)
    fit, anova, st, pvals, res = _surface_anova(codes, frame, X, y, terms)
    full_model = SurfaceModel(ds.factors, response, unit, list(terms), np.asarray(fit.params, dtype=float), X, y,
                              ds.source, ds.study.to_dict() if ds.study else None, region)
    full = (fit, anova, st, pvals, res)
    keep = [t for t in terms if pvals[t] < alpha]
    for t in list(keep):      # hierarchy: the main effects of kept interactions and squares
        for i in set(t):
            if len(t) == 2 and (i,) not in keep:
                keep.append((i,))
    keep = [t for t in terms if t in keep]
    pfull = np.asarray(fit.params, dtype=float)
    tr_coefs = np.array([pfull[0]] + [pfull[1 + terms.index(t)] for t in keep])
    truncated = SurfaceModel(ds.factors, response, unit, keep, tr_coefs, X, y, ds.source,
                             ds.study.to_dict() if ds.study else None, region)
    removed = []
    cur = list(terms)
    while eliminate:
        cand = [t for t in cur if pvals[t] > alpha and _removable(t, cur)]
        if not cand:
            break
        worst = max(cand, key=lambda t: pvals[t])
        cur.remove(worst)
        removed.append(term_name(worst, codes))
        fit, anova, st, pvals, res = _surface_anova(codes, frame, X, y, cur)
    model = SurfaceModel(ds.factors, response, unit, list(cur), np.asarray(fit.params, dtype=float), X, y,
                         ds.source, ds.study.to_dict() if ds.study else None, region)
    coef_rows = [{"term": "Intercept", "coef": float(fit.params.iloc[0]), "se": float(fit.bse.iloc[0]),
                  "t": float(fit.tvalues.iloc[0]), "p": float(fit.pvalues.iloc[0])}]
    for i, t in enumerate(cur):
        coef_rows.append({"term": term_name(t, codes), "coef": float(fit.params.iloc[i + 1]),
                          "se": float(fit.bse.iloc[i + 1]), "t": float(fit.tvalues.iloc[i + 1]),
                          "p": float(fit.pvalues.iloc[i + 1])})
    return SurfaceResult(response, unit, anova, pd.DataFrame(coef_rows), st["r2"], st["r2_adj"], st["r2_pred"],
                         st["press"], st["adequate_precision"], model, full_model, truncated, full[1], full[2], removed,
                         alpha, len(y), res)


# ----------------------------------------------------------------------------- path of steepest ascent


@dataclass
class PathResult:
    response: str
    unit: str
    table: pd.DataFrame           # step, factor actual values, response, relative_error_pct
    best_step: int
    target: float
    coding: Dict[str, Tuple[float, float]]   # code -> (centre, half_range) for the next design
    factors: List[Factor]


def analyze_path(ds: Dataset, target: float, response: Optional[str] = None) -> PathResult:
    """Eq. (7) relative error per step; the best step and its neighbours give the next design's coding."""
    response = _response_of(ds, response)
    d = ds.data.copy()
    if "std_order" in d.columns:
        d = d.sort_values("std_order")
    codes = ds.codes
    actual = np.column_stack([ds.factors[i].actual(d[c].values.astype(float)) for i, c in enumerate(codes)])
    y = d[response].values.astype(float)
    re = designs.relative_error_pct(y, target)
    best = designs.best_path_step(list(y), target)
    n = len(y)
    coding = {}
    for i, c in enumerate(codes):
        v = actual[:, i]
        lo = v[best - 1] if best > 0 else v[best] - (v[best + 1] - v[best])
        hi = v[best + 1] if best < n - 1 else v[best] + (v[best] - v[best - 1])
        coding[c] = (0.5 * (lo + hi), 0.5 * abs(hi - lo))
    steps = d["std_order"].values.astype(int) if not ds.coded_known and "std_order" in d.columns else np.arange(n)
    tab = pd.DataFrame({"step": steps})
    for i, c in enumerate(codes):
        tab[c] = actual[:, i]
    tab[response] = y
    tab["relative_error_pct"] = re
    return PathResult(response, ds.unit(response), tab, int(steps[best]), float(target), coding, ds.factors)


def path_dataset_from_table(path, response: str = "rupture_force_N") -> Dataset:
    """A path table with actual values per factor (like the paper's Table 6; a 'no' column gives the order)."""
    t = pd.read_csv(path)
    if response not in t.columns:
        raise DataError(f"{path}: no response column {response!r}")
    cols = [c for c in t.columns if c.lower() not in _ID_COLS and c != response and not c.startswith("relative_error")]
    factors = []
    data = pd.DataFrame()
    for c in cols:
        code = c.split("_")[0]
        unit = "mm" if c.endswith("_mm") else ("N/m^3" if "N_per_m3" in c else "-")
        factors.append(Factor(code=code, key="", unit=unit, centre=0.0, half_range=1.0))
        data[code] = t[c].astype(float).values
    data[response] = pd.to_numeric(t[response], errors="coerce").values
    # rows without a response (the paper's base point) stay: they keep the step numbering
    if "no" in t.columns:
        data["std_order"] = t["no"].values
    return Dataset(data, factors, [response], str(path), None, coded_known=False)


# ----------------------------------------------------------------------------- output


def anova_csv_rows(anova: pd.DataFrame):
    for _, r in anova.iterrows():
        yield [r["source"], int(r["df"]), _blank(r["ss"]), _blank(r["ms"]), _blank(r["F"]), _blank(r["p"])]


def _blank(v):
    return "" if v is None or (isinstance(v, float) and math.isnan(v)) else float(v)


def fmt_p(p: float) -> str:
    if p is None or (isinstance(p, float) and math.isnan(p)):
        return ""
    return "< 0.0001" if p < 1e-4 else f"{p:.4f}"


def fmt(v, digits: int = 4) -> str:
    if v is None or (isinstance(v, float) and math.isnan(v)):
        return ""
    return f"{v:.{digits}g}"


def anova_markdown(anova: pd.DataFrame, unit: str) -> str:
    u2 = f"{unit}²" if unit not in ("-", "") else "-"
    lines = [f"| source | df | SS ({u2}) | MS ({u2}) | F (-) | p (-) |", "|---|---|---|---|---|---|"]
    for _, r in anova.iterrows():
        lines.append(f"| {r['source']} | {int(r['df'])} | {fmt(r['ss'], 6)} | {fmt(r['ms'], 6)} | "
                     f"{fmt(r['F'], 4)} | {fmt_p(r['p'])} |")
    return "\n".join(lines)
