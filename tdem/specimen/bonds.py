"""Bond pairs: which spheres are bonded when the bonds form.

EDEM bonds every pair whose *contact-radius* spheres overlap at the bond
formation time; the contact radius is ``contact_radius_factor`` times the
physical radius. So a pair (i, j) is bonded when

    |x_i - x_j| <= factor * (r_i + r_j).

The search uses scipy's cKDTree. A single cutoff of ``factor * 2 r_max``
would make every small sphere look at all neighbours within reach of the
largest one (the paper's 0.9 mm cortex spheres beside 0.2 mm pith spheres
give ~50x more candidates than bonds), so the spheres are split into radius
classes and each pair of classes is searched with its own cutoff; every
candidate is then filtered with the exact criterion in numpy.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree

# radius classes are at most this ratio wide (max / min radius in a class)
_CLASS_RATIO = 2.0
# the tree's cutoff is padded so rounding in its distance cannot drop a pair
# that the exact numpy test accepts
_CUTOFF_PAD = 1e-9


def _radius_classes(radius: np.ndarray) -> list:
    r_min = float(radius.min())
    cls = np.floor(np.log(radius / r_min) / np.log(_CLASS_RATIO)).astype(np.int64)
    return [np.flatnonzero(cls == c) for c in np.unique(cls)]


def pairs_within(position, radius, factor: float = 1.0, margin: float = 0.0, sort: bool = True) -> np.ndarray:
    """Every pair (i < j) with |x_i - x_j| <= factor (r_i + r_j) + margin, as (M, 2) int64."""
    x = np.ascontiguousarray(position, dtype=np.float64)
    r = np.ascontiguousarray(radius, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] != 3 or r.shape != (x.shape[0],):
        raise ValueError("position must be (N, 3) and radius (N,)")
    f = float(factor)
    if x.shape[0] < 2:
        return np.empty((0, 2), dtype=np.int64)

    classes = _radius_classes(r)
    trees = [cKDTree(x[idx]) for idx in classes]
    r_max = [float(r[idx].max()) for idx in classes]
    chunks = []
    for a in range(len(classes)):
        for b in range(a, len(classes)):
            cutoff = (f * (r_max[a] + r_max[b]) + margin) * (1.0 + _CUTOFF_PAD)
            if a == b:
                local = trees[a].query_pairs(cutoff, output_type="ndarray")
                if local.size == 0:
                    continue
                i = classes[a][local[:, 0]]
                j = classes[a][local[:, 1]]
            else:
                sdm = trees[a].sparse_distance_matrix(trees[b], cutoff, output_type="ndarray")
                if sdm.size == 0:
                    continue
                i = classes[a][sdm["i"]]
                j = classes[b][sdm["j"]]
            d = np.sqrt(np.sum((x[i] - x[j]) ** 2, axis=1))
            keep = d <= f * (r[i] + r[j]) + margin
            chunks.append(np.stack([np.minimum(i, j)[keep], np.maximum(i, j)[keep]], axis=1))
    if not chunks:
        return np.empty((0, 2), dtype=np.int64)
    pairs = np.concatenate(chunks).astype(np.int64)
    if sort:
        pairs = pairs[np.lexsort((pairs[:, 1], pairs[:, 0]))]
    return np.ascontiguousarray(pairs)


def find_bond_pairs(position, radius, contact_radius_factor: float) -> np.ndarray:
    """Every pair (i < j) with |x_i - x_j| <= factor (r_i + r_j).

    Returns an (M, 2) int64 array sorted lexicographically.
    """
    return pairs_within(position, radius, contact_radius_factor, 0.0, sort=True)


def bond_statistics(pairs, n: int, region=None) -> dict:
    """Counts for a bond list over ``n`` particles.

    ``bonds_per_particle`` is B / N, the paper's "4.60" (156,638 bonds on
    34,054 spheres); ``coordination_number`` is 2 B / N, the bonds meeting
    at a particle on average (9.20 for the paper). With ``region`` (per
    particle: 1 cortex, 2 pith) the bonds are also counted by the regions
    they join.
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    n = int(n)
    m = int(pairs.shape[0])
    degree = np.bincount(pairs.ravel(), minlength=n) if n > 0 else np.zeros(0, np.int64)
    out = {
        "n_bonds": m,
        "n_particles": n,
        "bonds_per_particle": (m / n) if n > 0 else 0.0,
        "coordination_number": (2.0 * m / n) if n > 0 else 0.0,
        "n_isolated": int(np.count_nonzero(degree == 0)),
        "max_bonds_on_one_particle": int(degree.max()) if n > 0 else 0,
    }
    if region is not None:
        reg = np.asarray(region)
        ri, rj = reg[pairs[:, 0]], reg[pairs[:, 1]]
        cortex_i, cortex_j = ri == 1, rj == 1
        pith_i, pith_j = ri == 2, rj == 2
        out["n_bonds_cortex_cortex"] = int(np.count_nonzero(cortex_i & cortex_j))
        out["n_bonds_cortex_pith"] = int(np.count_nonzero((cortex_i & pith_j) | (pith_i & cortex_j)))
        out["n_bonds_pith_pith"] = int(np.count_nonzero(pith_i & pith_j))
    return out


def contact_radius_factor_for(position, radius, target_bonds_per_particle: float, hi: float = 2.0) -> float:
    """The contact radius factor at which the packing has B / N = the target.

    A pair bonds when d / (r_i + r_j) <= factor, so any factor from the
    k-th smallest such ratio (k = ceil(target x N)) up to the next gives
    exactly k bonds (ties aside); the midpoint of the two is returned. Never below 1, so every
    touching pair is bonded. Raises ValueError when even ``hi`` gives too few.
    """
    x = np.asarray(position, dtype=np.float64)
    r = np.asarray(radius, dtype=np.float64)
    n = len(r)
    k = int(np.ceil(float(target_bonds_per_particle) * n - 1e-9))
    pairs = pairs_within(x, r, hi, 0.0, sort=False)
    if len(pairs) < k:
        raise ValueError(f"even a contact radius factor of {hi:g} gives only {len(pairs) / n:.3f} bonds per "
                         f"particle")
    if k <= 0:
        return 1.0
    i, j = pairs[:, 0], pairs[:, 1]
    ratio = np.linalg.norm(x[i] - x[j], axis=1) / (r[i] + r[j])
    if len(ratio) == k:
        return float(max(1.0, np.max(ratio) * (1.0 + 1e-12)))
    kth, next_ = np.partition(ratio, [k - 1, k])[[k - 1, k]]
    # every factor in [k-th, (k+1)-th) gives k bonds; the middle leaves the last bond formed a
    # margin to the separation limit (the same factor), so a specimen at rest does not part it
    # at the first nanometre of motion
    return float(max(1.0, 0.5 * (kth + next_)))
