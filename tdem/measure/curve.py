"""Force-displacement curve analysis shared by simulated and measured curves.

Curves are plain numpy arrays: displacement in mm (platen travel, growing
as the specimen is compressed) and force in N (compression positive). The
functions here never read files and never raise :class:`tdem.errors.TdemError`;
malformed arrays are a programming error and raise ``ValueError``.

Rules, in one place:

* **Rupture** (:func:`find_rupture`): the first breakage point is the first
  *running maximum* of the (optionally median-filtered) force after which the
  force falls by at least ``drop_fraction`` x that peak before it climbs
  above the peak again. Peaks lower than ``min_force_fraction`` x the global
  maximum are ignored (contact chatter at first touch). Noise: the fall must
  also exceed ``noise_factor`` x the sample noise sd, estimated from the
  curve itself (:func:`estimate_noise_sd`, second differences), so jitter
  on a low peak just above the floor cannot pass for a rupture; on a clean
  curve that estimate is ~0 and only ``drop_fraction`` matters. Isolated
  one-sample spikes are removed by ``median_window``. Only running maxima need checking: if a lower local
  peak qualified, the earlier higher one qualifies too (its drop window
  contains the lower peak's window and its threshold is higher), so the
  first qualifying peak is always a running maximum.
* **Initial stiffness** (:func:`initial_stiffness`): the slope of the
  linear-elastic stage, taken on the loading branch (before the reference
  peak) between 10 % and 60 % of the reference force (rupture force, or the
  peak force when there is no rupture). That band is cut into overlapping
  sub-bands 25 % of the reference force wide (10-35 %, 15-40 %, ... 35-60 %);
  each gets a Theil-Sen slope (median of pairwise slopes, insensitive to
  noise and outliers) and the steepest sub-band wins. Taking the steepest
  sub-band keeps a seating toe that reaches above 10 % and a softening just
  below the peak from biasing the slope low.
* **Yield point** (:func:`find_yield`): where the loading branch stops
  being stiff, for curves that yield instead of snapping (no 15 % drop):
  the first row above ``min_force_fraction`` (20 %) of the peak force from
  which the secant slope over the next ``window_mm`` (0.25 mm) of travel is
  below ``slope_fraction`` (10 %) of the initial stiffness (taken up to the
  peak). A knee, not a breakage: reported beside the rupture, never as it.
* **First contact** (:func:`contact_zero`): with a trigger force F_t, the
  force up to the peak is replaced by its isotonic fit (the non-decreasing
  curve closest to it in least squares, pool-adjacent-violators); the
  specimen is in contact from the first row where that fit reaches F_t,
  and displacement zero is the linear interpolation of the crossing of F_t
  between that row and the one before. On a rising curve this is the
  crossing itself. A noise spike above F_t during a dwell or the
  pre-contact travel is pooled with the lower rows after it, and a noise
  dip below F_t once the force has risen (a stalk's first contacts often
  hold a plateau a few times F_t) with the higher rows before it, so
  neither moves the zero; a real unloading below F_t, long enough to pull
  the pooled force under it, still does. (Until 2026-12-22 the zero was
  the last row below F_t before the peak: on the mini stalk's 0.03 N
  plateau, with 1 % force noise, one noisy bin below the 0.018 N trigger
  moved the zero by up to 0.35 mm and swallowed a planted seating toe.)
  tdem's default trigger is ``TRIGGER_FRACTION`` (2 %) of the peak force;
  measured and simulated curves that are compared get the same absolute
  F_t (docs/loop.md). The rule is applied to the binned curve (next point,
  :func:`first_contact`), so the noise does not move the zero.
* **Binning before detection** (:func:`bin_curve`): measured curves are
  sampled densely (200 Hz is ~1 um of travel per sample at 10 mm/min), so
  a running maximum of raw samples follows the noise. Rupture and stiffness
  of measured curves (``tdem measured``) and of every curve the loop
  compares are found on the curve averaged over consecutive displacement
  bins ``1 / BIN_COUNT`` of its travel wide (bin means of displacement and
  of force); a curve sampled more coarsely than that is left as it is.
"""
from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Optional, Tuple, Union

import numpy as np
from scipy.optimize import isotonic_regression


TRIGGER_FRACTION = 0.02   # default trigger force, share of the peak force
# default rupture rule: the fall after a peak, share of that peak, that makes it a rupture. The
# one default of tdem run (output.rupture_drop_fraction), tdem measured and tdem loop; a scene
# that sets its own value gives it to all three
RUPTURE_DROP_FRACTION = 0.15
BIN_COUNT = 200           # displacement bins over a curve's travel before rupture detection


@dataclass(frozen=True)
class Rupture:
    """The first breakage point of a curve."""

    force_N: float            # force at the peak before the drop
    displacement_mm: float    # displacement at that peak
    index: int                # row of the peak in the input arrays
    drop_N: float             # depth of the fall after the peak (peak - lowest force before recovery)


@dataclass(frozen=True)
class PostPeakDrop:
    """How the force behaves after the rupture peak."""

    drop_N: float                 # peak force - lowest force before it climbs back above the peak
    drop_fraction: float          # drop_N / peak force
    min_force_N: float            # lowest force in that stretch
    min_displacement_mm: float    # where it is reached
    recovers: bool                # the force later climbs above the rupture peak again


def _as_curve(displacement_mm, force_N):
    d = np.asarray(displacement_mm, dtype=float).ravel()
    f = np.asarray(force_N, dtype=float).ravel()
    if d.shape != f.shape:
        raise ValueError(f"displacement and force differ in length ({d.size} vs {f.size})")
    if d.size and not (np.all(np.isfinite(d)) and np.all(np.isfinite(f))):
        raise ValueError("curve contains NaN or infinite values")
    return d, f


def _running_median(x: np.ndarray, window: int) -> np.ndarray:
    if window <= 1 or x.size < window:
        return x
    if window % 2 == 0:
        raise ValueError(f"median_window must be odd, got {window}")
    half = window // 2
    padded = np.pad(x, half, mode="edge")
    windows = np.lib.stride_tricks.sliding_window_view(padded, window)
    return np.median(windows, axis=1)


def find_rupture(
    displacement_mm,
    force_N,
    drop_fraction: float = RUPTURE_DROP_FRACTION,
    min_force_fraction: float = 0.2,
    median_window: int = 1,
    noise_factor: float = 8.0,
) -> Optional[Rupture]:
    """First breakage point: see the module docstring for the rule.

    ``median_window`` (odd, samples) filters the force before detection; the
    reported peak is then the largest raw force within half a window of the
    filtered peak. ``noise_factor`` (0 turns it off) sets the smallest fall
    counted, in units of the curve's own noise sd. Returns ``None`` when no
    peak qualifies (a curve that only
    rises, or whose falls are all shallower than ``drop_fraction``).
    """
    if not 0.0 < drop_fraction < 1.0:
        raise ValueError(f"drop_fraction must lie in (0, 1), got {drop_fraction}")
    if not 0.0 <= min_force_fraction <= 1.0:
        raise ValueError(f"min_force_fraction must lie in [0, 1], got {min_force_fraction}")
    d, f_raw = _as_curve(displacement_mm, force_N)
    if d.size < 3:
        return None
    f = _running_median(f_raw, median_window)
    f_global = float(f.max())
    if f_global <= 0.0:
        return None
    f_floor = min_force_fraction * f_global
    noise_drop = noise_factor * estimate_noise_sd(f) if noise_factor > 0 else 0.0
    if not np.isfinite(noise_drop):
        noise_drop = 0.0

    peak = 0
    low = f[0]                   # lowest force since the current peak
    for j in range(1, f.size):
        if f[j] > f[peak]:
            peak, low = j, f[j]
            continue
        low = min(low, f[j])
        fall = f[peak] - low
        if f[peak] > 0 and f[peak] >= f_floor and fall > 0 and fall >= max(drop_fraction * f[peak], noise_drop):
            break
    else:
        return None

    # Depth of the whole fall: continue until the force climbs above the peak.
    after = f[peak + 1:]
    above = np.nonzero(after > f[peak])[0]
    stretch = after[: above[0]] if above.size else after
    half = median_window // 2
    lo, hi = max(0, peak - half), min(f.size, peak + half + 1)
    raw_peak = lo + int(np.argmax(f_raw[lo:hi]))
    return Rupture(
        force_N=float(f_raw[raw_peak]),
        displacement_mm=float(d[raw_peak]),
        index=int(raw_peak),
        drop_N=float(f[peak] - stretch.min()),
    )


@dataclass(frozen=True)
class YieldPoint:
    """Where a loading branch stops being stiff (:func:`find_yield`)."""

    force_N: float
    displacement_mm: float
    index: int
    stiffness_N_per_mm: float     # the initial stiffness the slope is compared with


def find_yield(displacement_mm, force_N, slope_fraction: float = 0.1, window_mm: float = 0.25,
               min_force_fraction: float = 0.2) -> Optional[YieldPoint]:
    """The yield point (rule in the module docstring); None when the slope never falls that low."""
    d, f = _as_curve(displacement_mm, force_N)
    if d.size < 3 or not f.max() > 0.0:
        return None
    k0 = initial_stiffness(d, f, up_to="peak")
    if not (np.isfinite(k0) and k0 > 0.0):
        return None
    ahead = np.searchsorted(d, d + window_mm)        # first row a window further on
    for i in np.flatnonzero(f >= min_force_fraction * f.max()):
        j = int(ahead[i])
        if j >= d.size:
            return None                               # no whole window left: not decided
        if (f[j] - f[i]) / (d[j] - d[i]) < slope_fraction * k0:
            return YieldPoint(float(f[i]), float(d[i]), int(i), float(k0))
    return None


def _median(a: np.ndarray) -> float:
    """np.median of a 1-d array, bit for bit (the mean of the two middle values of an even
    count, NaN if any value is), without its generic machinery: the loop's fits take the
    scalars of every packing seed at every step, and np.median's overhead was half their cost."""
    n = a.size
    if n == 0 or np.isnan(a).any():
        return float("nan")
    k = n // 2
    if n % 2:
        return float(np.partition(a, k)[k])
    p = np.partition(a, (k - 1, k))
    return float((p[k - 1] + p[k]) / 2.0)


def estimate_noise_sd(force_N) -> float:
    """Sd of white noise on a smooth, finely sampled signal, from second differences.

    For independent noise of sd s, x[i+1] - 2 x[i] + x[i-1] has sd s sqrt(6);
    a smooth curve adds only its (small) curvature. The median absolute
    deviation makes rupture drops and other isolated jumps irrelevant.
    NaN for fewer than 5 samples.
    """
    x = np.asarray(force_N, dtype=float).ravel()
    if x.size < 5:
        return float("nan")
    d2 = x[2:] - 2.0 * x[1:-1] + x[:-2]
    mad = _median(np.abs(d2 - _median(d2)))
    return float(1.4826 * mad / np.sqrt(6.0))


@functools.lru_cache(maxsize=512)
def _pairs(n: int) -> Tuple[np.ndarray, np.ndarray]:
    """Index pairs i < j of n points, kept: the loop's summary fits take a stiffness of every
    packing seed at every step, and building these was a fifth of their time."""
    i, j = np.triu_indices(n, k=1)
    i.flags.writeable = j.flags.writeable = False
    return i, j


def _theil_sen(x: np.ndarray, y: np.ndarray) -> float:
    if x.size > 400:  # pairwise slopes are O(n^2): thin evenly, the median hardly moves
        keep = np.linspace(0, x.size - 1, 400).round().astype(int)
        x, y = x[keep], y[keep]
    i, j = _pairs(x.size)
    dx = x[j] - x[i]
    ok = dx != 0
    if not np.any(ok):
        return float("nan")
    return _median((y[j] - y[i])[ok] / dx[ok])


def initial_stiffness(
    displacement_mm,
    force_N,
    up_to: Union[None, str, float] = None,
    lo_fraction: float = 0.10,
    hi_fraction: float = 0.60,
    band_fraction: float = 0.25,
    drop_fraction: float = RUPTURE_DROP_FRACTION,
    min_points: int = 4,
) -> float:
    """Slope of the linear-elastic stage in N/mm (rule in the module docstring).

    ``up_to`` sets the reference force: ``None`` or ``"rupture"`` (the
    rupture force from :func:`find_rupture`, or the peak force when there is
    none), ``"peak"`` (the global maximum), or a force in N. Only rows before
    the reference force is first reached are used. Returns NaN when fewer
    than ``min_points`` rows fall into every sub-band.
    """
    d, f = _as_curve(displacement_mm, force_N)
    if d.size < 2:
        return float("nan")
    if up_to is None or up_to == "rupture":
        r = find_rupture(d, f, drop_fraction=drop_fraction)
        if r is not None:
            f_ref, end = r.force_N, r.index
        else:
            end = int(np.argmax(f))
            f_ref = float(f[end])
    elif up_to == "peak":
        end = int(np.argmax(f))
        f_ref = float(f[end])
    else:
        f_ref = float(up_to)
        reached = np.nonzero(f >= f_ref)[0]
        end = int(reached[0]) if reached.size else f.size - 1
    if not f_ref > 0:
        return float("nan")
    d, f = d[: end + 1], f[: end + 1]

    best = float("nan")
    start = lo_fraction
    while start + band_fraction <= hi_fraction + 1e-12:
        sel = (f >= start * f_ref) & (f <= (start + band_fraction) * f_ref)
        if np.count_nonzero(sel) >= min_points:
            slope = _theil_sen(d[sel], f[sel])
            if np.isfinite(slope) and (np.isnan(best) or slope > best):
                best = slope
        start += 0.05
    return best


def post_peak_drop(
    displacement_mm,
    force_N,
    rupture: Optional[Rupture] = None,
    drop_fraction: float = RUPTURE_DROP_FRACTION,
) -> Optional[PostPeakDrop]:
    """Describe the fall after the rupture peak (``None`` without a rupture).

    The stretch examined runs from the peak until the force next climbs
    above the peak force (or the data end). ``recovers`` tells the paper's
    "decreasing and then increasing" curves (Figure 12, runs 3-6) from those
    that stay down.
    """
    d, f = _as_curve(displacement_mm, force_N)
    if rupture is None:
        rupture = find_rupture(d, f, drop_fraction=drop_fraction)
    if rupture is None:
        return None
    p = rupture.index
    after = f[p + 1:]
    above = np.nonzero(after > rupture.force_N)[0]
    stop = p + 1 + (above[0] if above.size else after.size)
    seg = f[p + 1: stop]
    if seg.size == 0:
        return None
    k = p + 1 + int(np.argmin(seg))
    drop = rupture.force_N - float(f[k])
    return PostPeakDrop(
        drop_N=drop,
        drop_fraction=drop / rupture.force_N,
        min_force_N=float(f[k]),
        min_displacement_mm=float(d[k]),
        recovers=bool(above.size),
    )


def resample(displacement_mm, force_N, grid_mm) -> np.ndarray:
    """Force interpolated linearly at the displacements ``grid_mm``.

    Rows are sorted by displacement first (stable, so repeated displacements
    keep their order and ``np.interp`` takes the last of them). Grid points
    outside the curve's displacement range get NaN: a curve is never
    extrapolated.
    """
    d, f = _as_curve(displacement_mm, force_N)
    g = np.asarray(grid_mm, dtype=float)
    if d.size == 0:
        return np.full(g.shape, np.nan)
    order = np.argsort(d, kind="stable")
    d, f = d[order], f[order]
    out = np.interp(g, d, f)
    out[(g < d[0]) | (g > d[-1])] = np.nan
    return out


def nrmse(a, b) -> float:
    """Root-mean-square of ``a - b`` divided by the range (max - min) of ``b``.

    ``b`` is the reference (usually the measured curve on a common grid).
    Pairs where either value is NaN are skipped, so curves resampled with
    :func:`resample` over different ranges compare on their overlap.
    """
    a = np.asarray(a, dtype=float).ravel()
    b = np.asarray(b, dtype=float).ravel()
    if a.shape != b.shape:
        raise ValueError(f"nrmse needs equal lengths ({a.size} vs {b.size})")
    ok = np.isfinite(a) & np.isfinite(b)
    if np.count_nonzero(ok) < 2:
        raise ValueError("nrmse needs at least two finite pairs")
    span = float(b[ok].max() - b[ok].min())
    if span == 0.0:
        raise ValueError("nrmse reference has zero range")
    return float(np.sqrt(np.mean((a[ok] - b[ok]) ** 2)) / span)


def contact_zero(displacement_mm, force_N, trigger_N: float) -> Tuple[int, float]:
    """First contact by the trigger rule (module docstring): (first row in contact, zero in mm).

    The first row in contact is the first row where the isotonic fit of the
    force up to its peak reaches ``trigger_N``; the zero is the displacement
    where that fit crosses ``trigger_N`` between the row before and it
    (linear interpolation). A curve that is at or above the trigger from its
    first row (an export that already starts at the instrument's own
    trigger) returns (0, its first displacement).
    """
    d, f = _as_curve(displacement_mm, force_N)
    if d.size == 0:
        return 0, 0.0
    return trigger_crossing(d, f, trigger_N)


def trigger_crossing(d: np.ndarray, f: np.ndarray, trigger_N: float) -> Tuple[int, float]:
    """:func:`contact_zero` on float arrays, without the checks (the loop's fits call it for
    every model curve they compare)."""
    top = int(np.argmax(f))
    rising = isotonic_regression(f[: top + 1]).x
    j = int(np.searchsorted(rising, trigger_N, side="left"))   # first row of the fit at or above F_t
    if j == 0:
        return 0, float(d[0])
    if j > top:   # the peak lies below the trigger: no contact before the last row after it
        j = min(top + 1, d.size - 1)
        return j, float(d[j])
    df = rising[j] - rising[j - 1]
    w = (trigger_N - rising[j - 1]) / df if df > 0 else 1.0
    return j, float(d[j - 1] + min(max(w, 0.0), 1.0) * (d[j] - d[j - 1]))


def first_contact(displacement_mm, force_N, trigger_N: float, n_bins: int = BIN_COUNT) -> Tuple[int, float]:
    """(first row in contact, zero in mm): the trigger rule applied to the binned curve.

    On raw samples with noise of sd s the force hovers about the trigger
    for ~4 s / slope of travel, and the last sample below it falls late in
    that stretch: a zero biased towards larger displacement. Bin means
    (:func:`bin_curve`) cut that noise by the square root of the samples per
    bin. The first row kept is the first raw row at or beyond the zero.
    """
    d, f = _as_curve(displacement_mm, force_N)
    if d.size == 0:
        return 0, 0.0
    db, fb = bin_curve(d, f, n_bins)
    _, zero = contact_zero(db, fb, trigger_N)
    if db is d:   # not binned: the rule's own row
        return contact_zero(d, f, trigger_N)
    ahead = np.nonzero(np.maximum.accumulate(d) >= zero)[0]
    return (int(ahead[0]) if ahead.size else d.size - 1), zero


def zero_at_contact(displacement_mm, force_N, trigger_N: float) -> Tuple[np.ndarray, np.ndarray]:
    """The curve from first contact on (:func:`first_contact`), displacement measured from it."""
    d, f = _as_curve(displacement_mm, force_N)
    start, zero = first_contact(d, f, trigger_N)
    return d[start:] - zero, f[start:]


def bin_curve(displacement_mm, force_N, n_bins: int = BIN_COUNT) -> Tuple[np.ndarray, np.ndarray]:
    """Bin means of displacement and force over ``n_bins`` equal displacement bins of the travel.

    Rows are taken in their order (a loading branch: displacement never
    falls by more than noise); a bin holds the consecutive rows whose
    displacement falls into it, and empty bins are skipped. A curve with no
    more rows than bins is returned unchanged: binning it would only move
    its samples.
    """
    d, f = _as_curve(displacement_mm, force_N)
    if d.size <= n_bins:
        return d, f
    lo, hi = float(d.min()), float(d.max())
    if hi <= lo:
        return d, f
    idx = np.clip(((d - lo) / (hi - lo) * n_bins).astype(int), 0, n_bins - 1)
    # consecutive runs of one bin index (a bin revisited after noise stays one bin: use the
    # running maximum of the index, as the platen only advances)
    idx = np.maximum.accumulate(idx)
    counts = np.bincount(idx, minlength=n_bins)
    has = counts > 0
    db = np.bincount(idx, weights=d, minlength=n_bins)[has] / counts[has]
    fb = np.bincount(idx, weights=f, minlength=n_bins)[has] / counts[has]
    return db, fb
