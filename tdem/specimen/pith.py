"""Random dense packing of the pith: radii, region, and overlap relaxation.

The pith is the stalk's core inside the cortex ring. Its spheres follow two
normal radius distributions (each truncated to mean +- 3 sd) mixed by number
or by solid volume, in the amount that fills the region to a target solid
fraction. Two quenches:

- :func:`pack_region`, overlap-free: ends with (near) zero overlap inside
  the cortex, or fails past jamming (below);
- :func:`pack_compressed`, the paper's dense pith: grows the spheres among
  the fixed cortex spheres under Hertz repulsion, past jamming if asked,
  and ends force-balanced. An overlap left when the bonds form is a
  pre-load (physics.md, "Packing before bonding"); the stalk builder
  reports it.

Overlap-free method (a collective-rearrangement / soft-sphere quench):

1. draw the radii for the target solid volume;
2. place the centres uniformly at random in the region, with the radii
   scaled down so the start is loose;
3. minimise the harmonic overlap energy sum(overlap^2) / 2 with FIRE
   (Bitzek et al. 2006, Phys. Rev. Lett. 97, 170201) while the radii grow
   back to full size; the boundary is a hard constraint (centres projected
   back inside after every step);
4. stop when the largest overlap, over the smaller radius of the pair, is
   below the tolerance, and check that with a fresh neighbour search.

Below the jamming fraction (about 0.64 in bulk for these size ratios, less
in a narrow region, whose walls and ends pack loosely) the energy reaches
zero, so the quench ends overlap-free; above it the overlaps stop shrinking
and :class:`PackingFailed` is raised. Measured with the paper's stalk
(15 mm, 1.8 mm cortex, 19.8 mm long, pith radii 0.2/0.3 mm): 0.58 and 0.62
pack, 0.64 does not; with pith radii 0.45/0.65 mm, 0.60 packs and 0.61 does
not, and a 5.4 mm long piece is marginal at 0.58. The paper's pith
fraction near 0.7 (physics.md) is out of reach of any random packing.

The region is a cylinder of length L along local z, ``z in [0, L]``, whose
section is the part of the stalk ellipse (semi-axes a, b; a circle when
a == b) farther than ``inset`` from the stalk surface. A sphere of radius r
is inside when its centre is at least ``inset + r`` from the surface and
``r <= z <= L - r``. For the stalk, ``inset`` is the cortex thickness as
built (2 r3), so the region is exactly the space the cortex spheres leave
and no pith sphere can touch a cortex sphere.
"""
from __future__ import annotations

import math
import time
from dataclasses import dataclass

import numpy as np
from scipy import sparse

from tdem.specimen.bonds import pairs_within


class PackingFailed(Exception):
    """The quench stopped without reaching the overlap tolerance."""

    def __init__(self, message: str, max_overlap_ratio: float, iterations: int):
        super().__init__(message)
        self.max_overlap_ratio = max_overlap_ratio
        self.iterations = iterations


# --------------------------------------------------------------------------- radii


def truncated_normal(rng: np.random.Generator, mean: float, sd: float, n: int) -> np.ndarray:
    """n draws of N(mean, sd) truncated to [mean - 3 sd, mean + 3 sd] (by rejection)."""
    if sd <= 0.0:
        return np.full(n, float(mean))
    out = rng.normal(mean, sd, n)
    bad = np.abs(out - mean) > 3.0 * sd
    while np.any(bad):
        out[bad] = rng.normal(mean, sd, int(np.count_nonzero(bad)))
        bad = np.abs(out - mean) > 3.0 * sd
    return out


def _sphere_volume(r):
    return (4.0 / 3.0) * math.pi * np.asarray(r, dtype=np.float64) ** 3


def _take_until(volumes: np.ndarray, target: float) -> int:
    """How many leading spheres bring the volume closest to ``target``."""
    cum = np.cumsum(volumes)
    k = int(np.searchsorted(cum, target))  # cum[k] >= target
    if k >= len(cum):
        return len(cum)
    below = cum[k - 1] if k > 0 else 0.0
    return k if (target - below) < (cum[k] - target) else k + 1


def draw_bimodal_radii(rng, modes, fraction_by: str, target_volume_m3: float):
    """Radii and mode index (1, 2, ...) for ``target_volume_m3`` of solid.

    ``modes`` is a sequence of (mean_m, sd_m, fraction); fractions are
    normalised to sum 1. ``fraction_by`` "number": each sphere picks its
    mode with probability fraction; "volume": each mode gets that share of
    the solid volume. The total volume is the target to within one sphere.
    """
    fractions = np.array([m[2] for m in modes], dtype=np.float64)
    fractions = fractions / fractions.sum()
    mean_volumes = []
    for mean, sd, _ in modes:
        # E[r^3] of a normal, close enough for a batch size estimate
        mean_volumes.append((4.0 / 3.0) * math.pi * (mean**3 + 3.0 * mean * sd**2))
    if fraction_by == "number":
        v_mean = float(np.dot(fractions, mean_volumes))
        radii = np.empty(0)
        mode = np.empty(0, dtype=np.int8)
        while True:
            batch = max(16, int(1.1 * (target_volume_m3 - _sphere_volume(radii).sum()) / v_mean) + 16)
            pick = rng.choice(len(modes), size=batch, p=fractions)
            r = np.empty(batch)
            for k, (mean, sd, _) in enumerate(modes):
                sel = pick == k
                r[sel] = truncated_normal(rng, mean, sd, int(np.count_nonzero(sel)))
            radii = np.concatenate([radii, r])
            mode = np.concatenate([mode, (pick + 1).astype(np.int8)])
            if _sphere_volume(radii).sum() >= target_volume_m3:
                break
        n = _take_until(_sphere_volume(radii), target_volume_m3)
        return radii[:n], mode[:n]
    if fraction_by == "volume":
        parts_r, parts_m = [], []
        for k, (mean, sd, _) in enumerate(modes):
            goal = fractions[k] * target_volume_m3
            if goal <= 0.0:
                continue
            r = np.empty(0)
            while _sphere_volume(r).sum() < goal:
                batch = max(16, int(1.1 * (goal - _sphere_volume(r).sum()) / mean_volumes[k]) + 16)
                r = np.concatenate([r, truncated_normal(rng, mean, sd, batch)])
            n = _take_until(_sphere_volume(r), goal)
            parts_r.append(r[:n])
            parts_m.append(np.full(n, k + 1, dtype=np.int8))
        radii = np.concatenate(parts_r)
        mode = np.concatenate(parts_m)
        # interleave the modes so array order carries no size information
        order = rng.permutation(len(radii))
        return radii[order], mode[order]
    raise ValueError(f"fraction_by must be 'number' or 'volume', not {fraction_by!r}")


# --------------------------------------------------------------------------- region


def ellipse_perimeter(a: float, b: float) -> float:
    """Exact perimeter (Gauss-Kummer series, converged to machine precision)."""
    if a == b:
        return 2.0 * math.pi * a
    h = ((a - b) / (a + b)) ** 2
    total, term, n = 1.0, 1.0, 0
    while True:
        n += 1
        # binomial(1/2, n)^2 h^n
        c = math.comb(2 * n, n) / (4.0**n) / (2 * n - 1)
        term = c * c * h**n
        total += term
        if term < 1e-17 * total or n > 200:
            break
    return math.pi * (a + b) * total


def closest_point_on_ellipse(x, y, a: float, b: float):
    """Closest point (qx, qy) on the ellipse (a cos t, b sin t) and its t.

    A 64-angle scan picks the right branch (points near the centre see more
    than one normal), then Newton on d/dt |p - q(t)|^2 = 0 polishes it.
    """
    x = np.asarray(x, dtype=np.float64)
    y = np.asarray(y, dtype=np.float64)
    grid = np.linspace(0.0, 2.0 * math.pi, 64, endpoint=False)
    d2 = (a * np.cos(grid)[None, :] - x[:, None]) ** 2 + (b * np.sin(grid)[None, :] - y[:, None]) ** 2
    t = grid[np.argmin(d2, axis=1)]
    step_cap = 2.0 * math.pi / 64
    for _ in range(12):
        s, c = np.sin(t), np.cos(t)
        g = (b * b - a * a) * s * c + a * x * s - b * y * c
        gp = (b * b - a * a) * (c * c - s * s) + a * x * c + b * y * s
        gp = np.where(np.abs(gp) < 1e-300, 1e-300, gp)
        t = t - np.clip(g / gp, -step_cap, step_cap)
    return a * np.cos(t), b * np.sin(t), t


@dataclass(frozen=True)
class PithRegion:
    """Stalk section (semi-axes a, b) less an ``inset`` band, z in [0, length]."""

    a: float
    b: float
    inset: float
    length: float
    # True: only the centre must keep ``inset`` from the surface (the sphere
    # itself may reach past it, into the pockets between cortex spheres)
    centre_bound: bool = False

    @property
    def is_circle(self) -> bool:
        return self.a == self.b

    @property
    def section_area_m2(self) -> float:
        # Steiner's formula for the inner parallel set of a convex region,
        # exact while the inset is below the smallest radius of curvature
        p = ellipse_perimeter(self.a, self.b)
        return math.pi * self.a * self.b - p * self.inset + math.pi * self.inset**2

    @property
    def volume_m3(self) -> float:
        return self.section_area_m2 * self.length

    def depth(self, xy: np.ndarray) -> np.ndarray:
        """Distance of each point from the stalk surface, positive inside."""
        xy = np.asarray(xy, dtype=np.float64)
        if self.is_circle:
            return self.a - np.hypot(xy[:, 0], xy[:, 1])
        return self._ellipse_depth(xy[:, 0], xy[:, 1])[0]

    def _ellipse_depth(self, px: np.ndarray, py: np.ndarray):
        """(depth, positive inside; closest boundary point qx, qy; its angle t) on the ellipse."""
        qx, qy, t = closest_point_on_ellipse(px, py, self.a, self.b)
        d = np.hypot(px - qx, py - qy)
        inside = (px / self.a) ** 2 + (py / self.b) ** 2 <= 1.0
        return np.where(inside, d, -d), qx, qy, t

    def boundary_shell(self, x: np.ndarray, need: np.ndarray):
        """Centres of an ellipse that may lie within ``need`` of its surface, with their exact depth:
        (indices, depth, closest boundary point qx, qy, its angle t).

        (1 - F) min(a, b) is a lower bound of the depth of a point on the scaled
        ellipse F (the section holds the disc of radius min(a, b) and is convex),
        so only a thin shell needs the exact distance.
        """
        f = np.sqrt((x[:, 0] / self.a) ** 2 + (x[:, 1] / self.b) ** 2)
        cand = np.flatnonzero((1.0 - f) * min(self.a, self.b) < need)
        return (cand, *self._ellipse_depth(x[cand, 0], x[cand, 1]))

    def normal(self, t: np.ndarray):
        """Outward normal (nx, ny) of the ellipse at angle t, and its length nn."""
        nx, ny = self.b * np.cos(t), self.a * np.sin(t)
        return nx, ny, np.hypot(nx, ny)

    def project(self, x: np.ndarray, r: np.ndarray) -> np.ndarray:
        """Move centres that stick out back onto the boundary, in place.

        Returns the mask of moved centres.
        """
        need = self._need(r)
        if self.is_circle:
            rho = np.hypot(x[:, 0], x[:, 1])
            limit = self.a - need
            out = rho > limit
            if np.any(out):
                k = limit[out] / rho[out]
                x[out, 0] *= k
                x[out, 1] *= k
        else:
            cand, depth, qx, qy, t = self.boundary_shell(x, need)
            out = np.zeros(len(x), dtype=bool)
            bad = depth < need[cand]
            if np.any(bad):
                idx = cand[bad]
                nx, ny, nn = self.normal(t[bad])
                x[idx, 0] = qx[bad] - need[idx] * nx / nn
                x[idx, 1] = qy[bad] - need[idx] * ny / nn
                out[idx] = True
        low = x[:, 2] < r
        high = x[:, 2] > self.length - r
        x[low, 2] = r[low]
        x[high, 2] = self.length - r[high]
        return out | low | high

    def _need(self, r: np.ndarray) -> np.ndarray:
        r = np.asarray(r, dtype=np.float64)
        return np.full_like(r, self.inset) if self.centre_bound else self.inset + r

    def sample(self, rng: np.random.Generator, r: np.ndarray) -> np.ndarray:
        """Uniform random centres inside the region for radii r."""
        n = len(r)
        need = self._need(r)
        u = rng.random(n)
        phi = rng.random(n) * 2.0 * math.pi
        rad = np.sqrt(u)
        x = np.empty((n, 3))
        x[:, 0] = (self.a - need) * rad * np.cos(phi)
        x[:, 1] = (self.b - need) * rad * np.sin(phi)
        x[:, 2] = r + rng.random(n) * (self.length - 2.0 * r)
        self.project(x, r)
        return x


# --------------------------------------------------------------------------- quench


class _PairList:
    """Candidate pairs with a sparse incidence matrix B (+1 at j, -1 at i).

    B @ x gives every pair's x_j - x_i and B.T @ f scatters pair forces to
    both spheres with opposite signs: two C-level sparse products instead
    of fancy indexing and bincounts, about twice as fast.
    """

    def __init__(self, pairs: np.ndarray, r: np.ndarray, n: int):
        m = len(pairs)
        rows = np.repeat(np.arange(m), 2)
        data = np.tile(np.array([-1.0, 1.0]), m)
        self.b = sparse.csr_matrix((data, (rows, pairs.ravel())), shape=(m, n))
        self.bt = self.b.T.tocsr()
        self.r_sum = r[pairs[:, 0]] + r[pairs[:, 1]]
        self.r_min = np.minimum(r[pairs[:, 0]], r[pairs[:, 1]])
        self.n = n

    def forces(self, x: np.ndarray, s: float):
        """Harmonic overlap forces (unit stiffness) and the largest overlap ratio."""
        if self.r_sum.size == 0:
            return np.zeros((self.n, 3)), 0.0
        dx = self.b @ x
        d = np.sqrt(np.einsum("ij,ij->i", dx, dx))
        delta = s * self.r_sum - d
        push = np.maximum(delta, 0.0) / np.where(d > 0.0, d, 1e-300)
        f = self.bt @ (dx * push[:, None])
        ratio = float(np.max(delta / (s * self.r_min)))
        return f, max(ratio, 0.0)


class _Fire:
    """FIRE minimisation steps (Bitzek et al. 2006, Phys. Rev. Lett. 97, 170201), unit mass."""

    n_min, f_inc, f_dec, alpha0, f_alpha = 5, 1.1, 0.5, 0.1, 0.99

    def __init__(self, dt_max: float, dt: float = 0.1):
        self.dt_max, self.dt = dt_max, dt
        self.alpha, self.since_negative = self.alpha0, 0

    def advance(self, x: np.ndarray, v: np.ndarray, f: np.ndarray) -> np.ndarray:
        """Mix v towards f (or stop it when going uphill), kick and drift x in place; returns v."""
        power = float(np.einsum("ij,ij->", f, v))
        if power > 0.0:
            vn = math.sqrt(float(np.einsum("ij,ij->", v, v)))
            fn = math.sqrt(float(np.einsum("ij,ij->", f, f)))
            if fn > 0.0:
                v = (1.0 - self.alpha) * v + (self.alpha * vn / fn) * f
            self.since_negative += 1
            if self.since_negative > self.n_min:
                self.dt = min(self.dt * self.f_inc, self.dt_max)
                self.alpha *= self.f_alpha
        else:
            v[:] = 0.0
            self.dt *= self.f_dec
            self.alpha = self.alpha0
            self.since_negative = 0
        v += f * self.dt
        x += v * self.dt
        return v


def max_overlap_ratio(x: np.ndarray, r: np.ndarray) -> tuple:
    """(largest overlap m, largest overlap over the smaller radius) among all pairs."""
    if len(r) < 2:
        return 0.0, 0.0
    pairs = pairs_within(x, r, 1.0, 0.0, sort=False)
    if pairs.size == 0:
        return 0.0, 0.0
    i, j = pairs[:, 0], pairs[:, 1]
    delta = r[i] + r[j] - np.linalg.norm(x[i] - x[j], axis=1)
    ratio = delta / np.minimum(r[i], r[j])
    return max(0.0, float(delta.max())), max(0.0, float(ratio.max()))


class _Verlet:
    """When the candidate pairs of a quench must be found again.

    Two spheres that move d_i and d_j and grow by g each close their gap by
    at most d_i + d_j + 2 g; the list holds every pair closer than ``skin``,
    so it stays complete until twice the largest move plus twice the largest
    growth passes the skin.
    """

    def __init__(self, skin: float, r_max: float = 0.0):
        self.skin = skin
        self.r_max = r_max
        self.x_ref = None
        self.s_ref = 1.0
        self.rebuilds = 0

    def stale(self, x: np.ndarray, s: float = 1.0) -> bool:
        if self.x_ref is None:
            return True
        moved = 2.0 * float(np.sqrt(np.max(np.einsum("ij,ij->i", x - self.x_ref, x - self.x_ref))))
        return moved + 2.0 * self.r_max * (s - self.s_ref) > self.skin

    def candidates(self, x: np.ndarray, rs: np.ndarray, s: float = 1.0) -> np.ndarray:
        self.x_ref = x.copy()
        self.s_ref = s
        self.rebuilds += 1
        return pairs_within(x, rs, 1.0, self.skin, sort=False)


class _OverlapFreeGrowth:
    """The growth schedule of :func:`pack_region`: grow while the overlaps are small, then settle.

    ``update`` returns True when the packing is done and raises
    :class:`PackingFailed` on a jam (overlaps stuck above the gate while
    growing) or a stall (overlaps no longer shrinking at full size).
    """

    def __init__(self, s: float, phi_target: float, goal: float, growth_gate: float, growth: float,
                 stall_window: int):
        self.s, self.phi_target, self.goal = s, phi_target, goal
        self.gate, self.growth, self.window = growth_gate, growth, stall_window
        self.last_growth = 0
        self.best_ratio, self.best_at = math.inf, 0

    def update(self, it: int, ratio: float) -> bool:
        if self.s >= 1.0:
            if ratio <= self.goal:
                return True
            if ratio < 0.98 * self.best_ratio:
                self.best_ratio, self.best_at = ratio, it
            elif it - self.best_at > self.window:
                raise PackingFailed(f"overlaps stopped shrinking at {ratio:.3g} of the smaller radius", ratio, it)
        elif ratio < self.gate:
            self.s = min(1.0, self.s * (1.0 + self.growth))
            self.last_growth = it
            if self.s >= 1.0:
                self.best_ratio, self.best_at = math.inf, it
        elif it - self.last_growth > self.window // 4:
            # overlaps stuck above the growth gate mean a jam, not slow
            # relaxation, which the wider window at full size allows for
            raise PackingFailed(
                f"the spheres jammed near a solid fraction of {self.phi_target * self.s**3:.3f}, overlaps "
                f"still {ratio:.2g} of the smaller radius, while growing to {self.phi_target:.3f}",
                ratio,
                it,
            )
        return False


def pack_region(
    region: PithRegion,
    radius: np.ndarray,
    rng: np.random.Generator,
    tolerance: float,
    start_fraction: float = 0.35,
    max_iterations: int = 40000,
    stall_window: int = 6000,
    growth_gate: float = 0.05,
    growth: float = 2e-3,
    progress=None,
):
    """Overlap-free (within ``tolerance`` x smaller radius) centres for ``radius``.

    Returns ``(positions (N, 3), stats dict)``; raises :class:`PackingFailed`.
    """
    r = np.asarray(radius, dtype=np.float64)
    n = len(r)
    t0 = time.perf_counter()
    if n == 0:
        return np.zeros((0, 3)), {"iterations": 0, "pack_time_s": 0.0}
    phi_target = float(_sphere_volume(r).sum() / region.volume_m3)
    s = min(1.0, (start_fraction / phi_target) ** (1.0 / 3.0)) if phi_target > 0 else 1.0
    x = region.sample(rng, r)
    v = np.zeros_like(x)
    # the pair list holds every overlapping pair, so the ratio seen here is
    # exact; the margin only absorbs rounding before the final check
    schedule = _OverlapFreeGrowth(s, phi_target, 0.95 * tolerance, growth_gate, growth, stall_window)
    verlet = _Verlet(0.4 * float(r.min()), float(r.max()))
    # the unit "mass" and unit stiffness per contact make the stable step about 2 / sqrt(2 z) ~ 0.4
    fire = _Fire(dt_max=0.35)
    pairs = None
    ratio = math.inf
    it = 0
    for it in range(1, max_iterations + 1):
        s = schedule.s
        if verlet.stale(x, s):
            pairs = _PairList(verlet.candidates(x, s * r, s), r, n)
        f, ratio = pairs.forces(x, s)
        if schedule.update(it, ratio):
            break
        v = fire.advance(x, v, f)
        moved = region.project(x, schedule.s * r)
        v[moved] = 0.0
        if progress is not None and it % 500 == 0:
            progress(it, schedule.s, ratio)
    else:
        raise PackingFailed(
            f"no overlap-free packing after {max_iterations} iterations "
            f"(largest overlap {ratio:.3g} of the smaller radius)",
            ratio,
            it,
        )

    region.project(x, r)
    final_m, final_ratio = max_overlap_ratio(x, r)
    if final_ratio > tolerance:
        raise PackingFailed(
            f"final check found an overlap of {final_ratio:.3g} of the smaller radius", final_ratio, it
        )
    return x, {
        "iterations": it,
        "neighbour_rebuilds": verlet.rebuilds,
        "pack_time_s": time.perf_counter() - t0,
        "max_overlap_m": final_m,
        "max_overlap_ratio": final_ratio,
    }


# --------------------------------------------------------------------------- compressed pith


def _hertz_forces(b, bt, i, j, x, rs, movable):
    """Hertz overlap forces sqrt(R*) delta^1.5 (unit modulus) on every sphere.

    Returns (forces (N, 3), pair overlap delta, pair force magnitude).
    """
    dx = b @ x
    d = np.sqrt(np.einsum("ij,ij->i", dx, dx))
    delta = rs[i] + rs[j] - d
    pos = np.maximum(delta, 0.0)
    r_star = rs[i] * rs[j] / (rs[i] + rs[j])
    fmag = np.sqrt(r_star) * pos * np.sqrt(pos)
    f = bt @ (dx * (fmag / np.where(d > 0.0, d, 1e-300))[:, None])
    f[~movable] = 0.0
    return f, delta, fmag


def _soft_boundary(reg: PithRegion, x: np.ndarray, r: np.ndarray):
    """Hertz-like push back into the section: sqrt(r) e^1.5 for a sphere e past the bound.

    A hard projection would pin the outer spheres with an unbalanced net
    force, so the quench could never call the pith balanced; a soft wall
    balances them like any contact. On an ellipse the push is along the
    section's inward normal at the closest boundary point (only the thin
    shell that can reach the bound needs that point). Returns (forces,
    magnitudes of the wall contacts that push).
    """
    f = np.zeros_like(x)
    mags = []
    need = reg._need(r)
    if reg.is_circle:
        rho = np.hypot(x[:, 0], x[:, 1])
        side = rho - (reg.a - need)
        hit = side > 0.0
        if np.any(hit):
            m = np.sqrt(r[hit]) * side[hit] ** 1.5
            f[hit, 0] -= m * x[hit, 0] / rho[hit]
            f[hit, 1] -= m * x[hit, 1] / rho[hit]
            mags.append(m)
    else:
        shell, depth, _, _, t = reg.boundary_shell(x, need)
        side = need[shell] - depth
        hit = side > 0.0
        if np.any(hit):
            idx = shell[hit]
            nx, ny, nn = reg.normal(t[hit])
            m = np.sqrt(r[idx]) * side[hit] ** 1.5
            f[idx, 0] -= m * nx / nn
            f[idx, 1] -= m * ny / nn
            mags.append(m)
    for excess, sign in ((r - x[:, 2], 1.0), (x[:, 2] - (reg.length - r), -1.0)):
        hit = excess > 0.0
        if np.any(hit):
            m = np.sqrt(r[hit]) * excess[hit] ** 1.5
            f[hit, 2] += sign * m
            mags.append(m)
    return f, (np.concatenate(mags) if mags else np.zeros(0))


class _ConfinedPith:
    """The forces of :func:`pack_compressed` (lengths in units of the median pith radius).

    Free spheres after ``n_fixed`` fixed ones; pairs of two fixed spheres are
    left out (nothing moves them), the soft boundary confines the free ones.
    """

    def __init__(self, region: PithRegion, r_free: np.ndarray, fixed_x: np.ndarray, fixed_r: np.ndarray,
                 overlap_free: float):
        self.region = region
        self.r_free, self.fixed_x, self.n_fixed = r_free, fixed_x, len(fixed_r)
        self.movable = np.concatenate([np.zeros(self.n_fixed, bool), np.ones(len(r_free), bool)])
        self.r_all = np.concatenate([fixed_r, r_free])
        self.overlap_free = overlap_free
        self.verlet = _Verlet(0.4 * float(r_free.min()), float(r_free.max()))
        self.pairs = self.pi = self.pj = None

    def forces(self, x: np.ndarray, s: float):
        """(forces on every sphere, force imbalance) with the free radii scaled by ``s``."""
        rs = self.r_all.copy()
        rs[self.n_fixed:] *= s
        if self.verlet.stale(x, s):
            cand = self.verlet.candidates(x, rs, s)
            cand = cand[self.movable[cand[:, 0]] | self.movable[cand[:, 1]]]
            self.pairs = _PairList(cand, self.r_all, len(self.r_all))
            self.pi, self.pj = cand[:, 0], cand[:, 1]
        pi, pj = self.pi, self.pj
        f, delta, fmag = _hertz_forces(self.pairs.b, self.pairs.bt, pi, pj, x, rs, self.movable)
        f_wall, wall_mag = _soft_boundary(self.region, x[self.n_fixed:], s * self.r_free)
        f[self.n_fixed:] += f_wall
        return f, _imbalance(f, fmag, wall_mag, delta / np.minimum(rs[pi], rs[pj]), self.overlap_free)


def pack_compressed(
    region: PithRegion,
    radius: np.ndarray,
    rng: np.random.Generator,
    fixed_position: np.ndarray,
    fixed_radius: np.ndarray,
    start_fraction: float = 0.35,
    growth: float = 2e-3,
    growth_balance: float = 0.1,
    final_balance: float = 0.01,
    max_iterations: int = 60000,
    start_inset: float = None,
    overlap_free: float = 1e-4,
    growth_patience: int = 200,
    progress=None,
):
    """Grow ``radius`` spheres inside ``region`` and among fixed spheres, past jamming.

    The paper's pith is denser than any overlap-free random packing
    (physics.md): its spheres must overlap. The quench is the one of
    :func:`pack_region`, with two changes: the repulsion is Hertz's
    (force sqrt(R*) delta^1.5, energy ~ delta^2.5), so the overlaps that
    remain at the end are those of a Hertzian pith at rest; and growth does
    not wait for the overlaps to vanish, only for the forces to balance
    (largest net force on a sphere below ``growth_balance`` x the mean contact
    force), so the spheres keep growing after they jam. The fixed spheres (the
    cortex) are obstacles that confine the pith; at full size the quench goes
    on until the imbalance is below ``final_balance`` or ``max_iterations``.
    The centres start in the region inset by ``start_inset``, clear of the
    cortex: one drawn on a cortex ring's plane stays wedged there.

    Returns ``(positions (N, 3), stats)``; lengths are scaled by the median
    radius inside, so the FIRE step is the same for any sphere size.
    """
    r = np.asarray(radius, dtype=np.float64)
    n = len(r)
    t0 = time.perf_counter()
    if n == 0:
        return np.zeros((0, 3)), {"iterations": 0, "pack_time_s": 0.0}
    unit = float(np.median(r))
    reg = PithRegion(region.a / unit, region.b / unit, region.inset / unit, region.length / unit,
                     centre_bound=region.centre_bound)
    pith = _ConfinedPith(reg, r / unit, np.asarray(fixed_position, dtype=np.float64).reshape(-1, 3) / unit,
                         np.asarray(fixed_radius, dtype=np.float64) / unit, overlap_free)
    r_free, n_fixed, fixed_x = pith.r_free, pith.n_fixed, pith.fixed_x
    solid = float(_sphere_volume(r_free).sum())
    s = min(1.0, (start_fraction * reg.volume_m3 / solid) ** (1.0 / 3.0)) if solid > 0 else 1.0
    start = reg if start_inset is None else PithRegion(reg.a, reg.b, start_inset / unit, reg.length)
    x = np.concatenate([fixed_x, start.sample(rng, s * r_free)])
    v = np.zeros_like(x)
    fire = _Fire(dt_max=0.5)
    imbalance, last_growth, it = math.inf, 0, 0
    for it in range(1, max_iterations + 1):
        f, imbalance = pith.forces(x, s)
        if s >= 1.0:
            if imbalance <= final_balance:
                break
        elif imbalance <= growth_balance or it - last_growth >= growth_patience:
            # past jamming the balance comes ever slower: grow on after a while
            # anyway (a slow, steady compression); the final quench balances it
            s = min(1.0, s * (1.0 + growth))
            last_growth = it
        v = fire.advance(x, v, f)
        x[:n_fixed] = fixed_x
        v[:n_fixed] = 0.0
        if progress is not None and it % 500 == 0:
            progress(it, s, imbalance)
    if s < 1.0:
        raise PackingFailed(
            f"the pith grew only to {s:.4f} of its radii in {max_iterations} iterations "
            f"(force imbalance {imbalance:.3g} of the mean contact force)", imbalance, it)
    return x[n_fixed:] * unit, {
        "iterations": it,
        "neighbour_rebuilds": pith.verlet.rebuilds,
        "pack_time_s": time.perf_counter() - t0,
        "force_imbalance": float(imbalance),
    }


def _imbalance(f: np.ndarray, fmag: np.ndarray, wall_mag: np.ndarray, overlap_ratio: np.ndarray,
               overlap_free: float) -> float:
    """Largest net force on a sphere over the mean contact force (spheres and walls)."""
    touching = fmag > 0.0
    mean_contact = float(np.concatenate([fmag[touching], wall_mag]).mean()) if np.any(touching) else 0.0
    net = float(np.sqrt(np.max(np.einsum("ij,ij->i", f, f))))
    if overlap_ratio.size and float(np.max(overlap_ratio)) < overlap_free:
        return 0.0   # a few contacts at round-off overlap: nothing to balance
    return net / mean_contact if mean_contact > 0.0 else 0.0


def release_to_rest(
    position: np.ndarray,
    radius: np.ndarray,
    overlap_free: float = 1e-4,
    max_iterations: int = 20000,
    progress=None,
):
    """Let a packed stalk go, every sphere free and no walls, until its overlaps are gone.

    A pith grown past jamming among fixed cortex spheres is pre-loaded: the
    moment the cortex and the moulds are gone, it pushes outward. The
    paper's bonds (88 N/m each) cannot hold that, and any motion at all parts
    the bonds formed at the edge of the contact radius, which have no margin
    to the separation limit. Released first, the stalk is at rest when the
    bonds form: nothing pushes, nothing moves. The relaxation is FIRE on the
    Hertz repulsion with no confinement; a sphere with no contact left is
    stopped rather than left to coast away. It ends when the largest overlap
    over the smaller radius is below ``overlap_free``.

    Returns ``(positions (N, 3), stats)``.
    """
    r = np.asarray(radius, dtype=np.float64)
    n = len(r)
    t0 = time.perf_counter()
    if n < 2:
        return np.array(position, dtype=np.float64), {"release_iterations": 0}
    unit = float(np.median(r))
    x = np.array(position, dtype=np.float64) / unit
    x_start = x.copy()
    rs = r / unit
    movable = np.ones(n, bool)
    v = np.zeros_like(x)
    fire = _Fire(dt_max=0.5)
    verlet = _Verlet(0.4 * float(rs.min()))
    largest = math.inf
    it = 0
    for it in range(1, max_iterations + 1):
        if verlet.stale(x):
            cand = verlet.candidates(x, rs)
            pairs = _PairList(cand, rs, n)
            pi, pj = cand[:, 0], cand[:, 1]
        f, delta, _ = _hertz_forces(pairs.b, pairs.bt, pi, pj, x, rs, movable)
        largest = float(np.max(delta / np.minimum(rs[pi], rs[pj]))) if delta.size else 0.0
        if largest < overlap_free:
            break
        v = fire.advance(x, v, f)
        v[~np.any(f != 0.0, axis=1)] = 0.0
        if progress is not None and it % 500 == 0:
            progress(it, 1.0, largest)
    if largest >= overlap_free:
        raise PackingFailed(
            f"the released stalk still overlaps by {largest:.3g} of a radius after {max_iterations} iterations",
            largest, it)
    moved = np.sqrt(np.einsum("ij,ij->i", x - x_start, x - x_start)) * unit
    return x * unit, {
        "release_iterations": it,
        "release_time_s": time.perf_counter() - t0,
        "release_max_displacement_m": float(moved.max()),
        "release_mean_displacement_m": float(moved.mean()),
    }
