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


def bond_statistics(pairs, n: int) -> dict:
    """Counts for a bond list over ``n`` particles.

    ``bonds_per_particle`` is 2 M / N, the quantity the paper calls the
    average coordination number (4.60 for 156,638 bonds on 34,054 spheres).
    """
    pairs = np.asarray(pairs, dtype=np.int64).reshape(-1, 2)
    n = int(n)
    degree = np.bincount(pairs.ravel(), minlength=n) if n > 0 else np.zeros(0, np.int64)
    return {
        "n_bonds": int(pairs.shape[0]),
        "n_particles": n,
        "bonds_per_particle": (2.0 * pairs.shape[0] / n) if n > 0 else 0.0,
        "n_isolated": int(np.count_nonzero(degree == 0)),
        "max_bonds_on_one_particle": int(degree.max()) if n > 0 else 0,
    }
