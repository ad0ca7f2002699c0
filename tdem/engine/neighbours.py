"""Neighbour search: spatial hash of cells and Verlet pair tables with a skin.

The hash maps integer cell coordinates to a bucket; several cells may share
a bucket, so every candidate is checked against its own cell coordinates.
Cells are sized for the bulk of the spheres; a larger sphere searches more
cells around itself (``reach``). A pair is found once, by its owner (the
larger sphere, ties to the lower index), whose search radius 2 r + skin
covers every smaller partner.

All orders are fixed (buckets and reverse tables are sorted), so a rebuild
gives the same tables whatever the thread count.

The phases are ``ti.func``s whose loops run ``N * flag_rebuild`` times: the
step kernel calls them every step and they do nothing unless a particle has
moved more than half the skin, so no host round trip decides a rebuild.
"""
import taichi as ti


@ti.func
def cell_hash(c, mask: ti.i32) -> ti.i32:
    h = (ti.cast(c[0], ti.u32) * ti.u32(73856093)) ^ (ti.cast(c[1], ti.u32) * ti.u32(19349663)) ^ (
        ti.cast(c[2], ti.u32) * ti.u32(83492791))
    return ti.cast(h & ti.cast(mask, ti.u32), ti.i32)


@ti.func
def sort_segment(arr: ti.template(), a: ti.i32, b: ti.i32):
    """Insertion sort of arr[a:b] (segments are short: a bucket, a particle's pairs)."""
    for k in range(a + 1, b):
        key = arr[k]
        m = k - 1
        while m >= a and arr[m] > key:
            arr[m + 1] = arr[m]
            m -= 1
        arr[m + 1] = key


@ti.func
def owns(s: ti.template(), i: ti.i32, j: ti.i32) -> ti.i32:
    return (s.r[i] > s.r[j]) or (s.r[i] == s.r[j] and i < j)


@ti.func
def rebuild_neighbours(s: ti.template()):
    save_old_pairs(s)
    bin_particles(s)
    count_pairs(s)
    fill_pairs(s)
    if s.flag_rebuild[None] == 1:
        s.n_rebuilds[None] += 1
    s.flag_rebuild[None] = 0


@ti.func
def bin_particles(s: ti.template()):
    for h in range(s.H * s.flag_rebuild[None]):
        s.cell_count[h] = 0
        s.cell_fill[h] = 0
    for i in range(s.N * s.flag_rebuild[None]):
        c = ti.floor((s.x[i] - s.origin[None]) / s.cell_size[None]).cast(ti.i32)
        s.cell_of[i] = c
        ti.atomic_add(s.cell_count[cell_hash(c, s.H - 1)], 1)
        s.x_ref[i] = s.x[i]
    ti.loop_config(serialize=True)
    for h in range(s.H * s.flag_rebuild[None]):
        if h == 0:
            s.cell_start[0] = 0
        s.cell_start[h + 1] = s.cell_start[h] + s.cell_count[h]
    for i in range(s.N * s.flag_rebuild[None]):
        h = cell_hash(s.cell_of[i], s.H - 1)
        slot = ti.atomic_add(s.cell_fill[h], 1)
        s.cell_items[s.cell_start[h] + slot] = i
    # fixed order inside each bucket
    for h in range(s.H * s.flag_rebuild[None]):
        sort_segment(s.cell_items, s.cell_start[h], s.cell_start[h + 1])


@ti.func
def save_old_pairs(s: ti.template()):
    for i in range(s.N * s.flag_rebuild[None]):
        s.old_cnt[i] = s.own_cnt[i]
        s.old_off[i] = s.own_off[i]
    for k in range(s.n_pairs[None] * s.flag_rebuild[None]):
        s.old_j[k] = s.pair_j[k]
        s.old_hist[k] = s.hist[k]


@ti.func
def count_pairs(s: ti.template()):
    for i in range(s.N * s.flag_rebuild[None]):
        s.dn_cnt[i] = 0
        s.dn_fill[i] = 0
    for i in range(s.N * s.flag_rebuild[None]):
        ci = s.cell_of[i]
        nc = s.reach[i]
        cnt = 0
        for dx in range(-nc, nc + 1):
            for dy in range(-nc, nc + 1):
                for dz in range(-nc, nc + 1):
                    c = ci + ti.Vector([dx, dy, dz])
                    h = cell_hash(c, s.H - 1)
                    for q in range(s.cell_start[h], s.cell_start[h + 1]):
                        j = s.cell_items[q]
                        if j != i and all(s.cell_of[j] == c) and owns(s, i, j):
                            cut = s.r[i] + s.r[j] + s.skin[None]
                            if (s.x[j] - s.x[i]).norm_sqr() < cut * cut:
                                cnt += 1
                                ti.atomic_add(s.dn_cnt[j], 1)
        s.own_cnt[i] = cnt
    ti.loop_config(serialize=True)
    for i in range(s.N * s.flag_rebuild[None]):
        if i == 0:
            s.own_off[0] = 0
            s.dn_off[0] = 0
        s.own_off[i + 1] = s.own_off[i] + s.own_cnt[i]
        s.dn_off[i + 1] = s.dn_off[i] + s.dn_cnt[i]
    if s.flag_rebuild[None] == 1:
        s.n_pairs[None] = ti.min(s.own_off[s.N], s.P)
        if s.own_off[s.N] > s.P:
            # the host raises after the step; until then keep the old tables
            s.overflow[None] = s.own_off[s.N]
            s.flag_rebuild[None] = 0


@ti.func
def fill_pairs(s: ti.template()):
    for i in range(s.N * s.flag_rebuild[None]):
        ci = s.cell_of[i]
        nc = s.reach[i]
        k = s.own_off[i]
        for dx in range(-nc, nc + 1):
            for dy in range(-nc, nc + 1):
                for dz in range(-nc, nc + 1):
                    c = ci + ti.Vector([dx, dy, dz])
                    h = cell_hash(c, s.H - 1)
                    for q in range(s.cell_start[h], s.cell_start[h + 1]):
                        j = s.cell_items[q]
                        if j != i and all(s.cell_of[j] == c) and owns(s, i, j):
                            cut = s.r[i] + s.r[j] + s.skin[None]
                            if (s.x[j] - s.x[i]).norm_sqr() < cut * cut:
                                s.pair_j[k] = j
                                # carry the tangential history of a pair that persists
                                hist = ti.Vector([0.0, 0.0, 0.0])
                                for m in range(s.old_off[i], s.old_off[i] + s.old_cnt[i]):
                                    if s.old_j[m] == j:
                                        hist = s.old_hist[m]
                                s.hist[k] = hist
                                slot = ti.atomic_add(s.dn_fill[j], 1)
                                s.dn_pair[s.dn_off[j] + slot] = k
                                k += 1
    for j in range(s.N * s.flag_rebuild[None]):
        sort_segment(s.dn_pair, s.dn_off[j], s.dn_off[j + 1])
