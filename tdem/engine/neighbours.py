"""Neighbour search: spatial hash of cells and Verlet pair tables with a skin.

The hash maps integer cell coordinates to a bucket; several cells may share
a bucket, so every candidate is checked against its own cell coordinates.
Cells are sized for the bulk of the spheres; a larger sphere searches more
cells around itself (``reach``). A pair is found once, by its owner (the
larger sphere, ties to the lower index), whose search radius 2 r + skin
covers every smaller partner. Each particle searches once: the count keeps
its first partners, which the fill copies into the table.

All orders are fixed (buckets, each particle's partners and the reverse
tables are sorted), so a rebuild gives the same tables whatever the thread
count, the moment of the build, the skin or the cell size.

The phases are ``ti.func``s whose loops run (range) x gate times
(``scope.rebuild_gate``): the step kernel calls them every step and they do
nothing unless a particle has moved more than half the skin, so no host
round trip decides a rebuild.
Each replica of an ensemble has its own flag, buckets and pair segment and
rebuilds only when one of its own particles asks, exactly as it would alone.
"""
import taichi as ti

from tdem.engine.scope import bucket_span, clear_gate, particle_span, rebuild_gate, replica_span, slot_span, sync_if

# partners a search keeps per particle for the table's fill (count_pairs); a particle with more
# searches again. The paper stalk's spheres own 4.2 partners on average, its cortex spheres up to 29.
CANDIDATE_WIDTH = 16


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
def rebuild_neighbours(s: ti.template(), r0: ti.i32, mode: ti.template()):
    """New tables for the scope's replicas that asked for them (scope.py)."""
    save_old_pairs(s, r0, mode)
    bin_particles(s, r0, mode)
    count_pairs(s, r0, mode)
    fill_pairs(s, r0, mode)
    rep_lo, rep_hi = replica_span(s, r0, mode)
    for r in range(rep_lo, rep_hi):
        if s.flag_rebuild[r] == 1:
            s.n_rebuilds[r] += 1
        s.flag_rebuild[r] = 0
    clear_gate(s, r0, mode)


@ti.func
def bucket(s: ti.template(), r: ti.i32, c) -> ti.i32:
    return r * s.H + cell_hash(c, s.H - 1)


@ti.func
def bin_particles(s: ti.template(), r0: ti.i32, mode: ti.template()):
    gate = rebuild_gate(s, r0, mode)
    h_lo, h_hi = bucket_span(s, r0, mode)
    p_lo, p_hi = particle_span(s, r0, mode)
    rep_lo, rep_hi = replica_span(s, r0, mode)
    for h in range(h_lo, h_lo + (h_hi - h_lo) * gate):
        if s.flag_rebuild[h // s.H] == 1:
            s.cell_count[h] = 0
            s.cell_fill[h] = 0
    sync_if(s, mode, gate)
    for i in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        r = s.rep[i]
        if s.flag_rebuild[r] == 1:
            c = ti.floor((s.x[i] - s.origin[r]) / s.cell_size[r]).cast(ti.i32)
            s.cell_of[i] = c
            ti.atomic_add(s.cell_count[bucket(s, r, c)], 1)
            s.x_ref[i] = s.x[i]
    sync_if(s, mode, gate)
    # a replica's buckets index its own particles' slots p_lo:p_hi of cell_items; one serial
    # prefix sum per replica, the replicas in parallel
    for r in range(rep_lo, rep_lo + (rep_hi - rep_lo) * gate):
        if s.flag_rebuild[r] == 1:
            first = r * s.H
            s.cell_start[first] = s.p_lo[r]
            for h in range(first, first + s.H):
                s.cell_start[h + 1] = s.cell_start[h] + s.cell_count[h]
    sync_if(s, mode, gate)
    for i in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        r = s.rep[i]
        if s.flag_rebuild[r] == 1:
            h = bucket(s, r, s.cell_of[i])
            slot = ti.atomic_add(s.cell_fill[h], 1)
            s.cell_items[s.cell_start[h] + slot] = i
    sync_if(s, mode, gate)
    # fixed order inside each bucket
    for h in range(h_lo, h_lo + (h_hi - h_lo) * gate):
        if s.flag_rebuild[h // s.H] == 1:
            sort_segment(s.cell_items, s.cell_start[h], s.cell_start[h + 1])
    sync_if(s, mode, gate)


@ti.func
def save_old_pairs(s: ti.template(), r0: ti.i32, mode: ti.template()):
    gate = rebuild_gate(s, r0, mode)
    p_lo, p_hi = particle_span(s, r0, mode)
    for i in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        if s.flag_rebuild[s.rep[i]] == 1:
            s.old_cnt[i] = s.own_cnt[i]
            s.old_off[i] = s.own_off[i]
            for k in range(s.own_off[i], s.own_off[i] + s.own_cnt[i]):
                s.old_j[k] = s.pair_j[k]
                s.old_hist[k] = s.hist[k]


@ti.func
def found_in_cell(s: ti.template(), i: ti.i32, j: ti.i32, c, x_i, r_i: float, cut_base: float) -> ti.i32:
    """1 when j is in cell c (not only in its bucket), i (at x_i, radius r_i) owns the pair and
    they are within r_i + r_j + skin (cut_base = r_i + skin), else 0.

    Every test is evaluated and combined as integers, with no branch: about a third of the
    spheres a search looks at pass the cell and owner tests, at random, so a branch per
    test was mispredicted often enough to take most of a rebuild's time (1.7x on the
    paper stalk's search, docs/benchmarks.md).
    """
    cj = s.cell_of[j]
    rj = s.r[j]
    cut = cut_base + rj
    d2 = (s.x[j] - x_i).norm_sqr()
    same_cell = ti.cast(cj[0] == c[0], ti.i32) & ti.cast(cj[1] == c[1], ti.i32) & ti.cast(cj[2] == c[2], ti.i32)
    owned = ti.cast(r_i > rj, ti.i32) | (ti.cast(r_i == rj, ti.i32) & ti.cast(i < j, ti.i32))
    return same_cell & owned & ti.cast(d2 < cut * cut, ti.i32)


@ti.func
def search_partners(s: ti.template(), i: ti.i32, r: ti.i32, into_table: ti.template(), k0: ti.i32) -> ti.i32:
    """Particle i's partners in search order, and how many: the first CANDIDATE_WIDTH kept in
    found_j (into_table False), or all written to the pair table from slot k0 (True)."""
    ci = s.cell_of[i]
    nc = s.reach[i]
    x_i = s.x[i]
    r_i = s.r[i]
    cut_base = r_i + s.skin[r]
    cnt = 0
    for dx in range(-nc, nc + 1):
        for dy in range(-nc, nc + 1):
            for dz in range(-nc, nc + 1):
                c = ci + ti.Vector([dx, dy, dz])
                h = bucket(s, r, c)
                for q in range(s.cell_start[h], s.cell_start[h + 1]):
                    j = s.cell_items[q]
                    # a branch on the combined test is well predicted (few are found)
                    if found_in_cell(s, i, j, c, x_i, r_i, cut_base) == 1:
                        if ti.static(into_table):
                            s.pair_j[k0 + cnt] = j
                        else:
                            if cnt < CANDIDATE_WIDTH:
                                s.found_j[i, cnt] = j
                        cnt += 1
    return cnt


@ti.func
def count_pairs(s: ti.template(), r0: ti.i32, mode: ti.template()):
    """Search each particle's cells once: its pair count, and its first CANDIDATE_WIDTH partners
    kept in found_j, so that fill_pairs copies them instead of searching again."""
    gate = rebuild_gate(s, r0, mode)
    p_lo, p_hi = particle_span(s, r0, mode)
    rep_lo, rep_hi = replica_span(s, r0, mode)
    for i in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        r = s.rep[i]
        if s.flag_rebuild[r] == 1:
            s.own_cnt[i] = search_partners(s, i, r, False, 0)
    sync_if(s, mode, gate)
    # offsets inside each replica's segment, which starts at q_lo: serial per replica
    for r in range(rep_lo, rep_lo + (rep_hi - rep_lo) * gate):
        if s.flag_rebuild[r] == 1:
            run = s.q_lo[r]
            for i in range(s.p_lo[r], s.p_hi[r]):
                s.own_off[i] = run
                run += s.own_cnt[i]
            need = run - s.q_lo[r]
            s.n_pairs[r] = ti.min(need, s.q_cap[r])
            if need > s.q_cap[r]:
                # the host aborts this replica after the step; its tables are not filled
                s.overflow[r] = need
                s.flag_rebuild[r] = 0
    sync_if(s, mode, gate)


@ti.func
def fill_pairs(s: ti.template(), r0: ti.i32, mode: ti.template()):
    """Each particle's pairs in its slots of the table, sorted by partner, with their history.

    A particle with more than CANDIDATE_WIDTH pairs (a few large spheres) searches again.
    """
    # an overflowing replica has cleared its flag in count_pairs: its tables are not filled
    gate = rebuild_gate(s, r0, mode)
    p_lo, p_hi = particle_span(s, r0, mode)
    for i in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        r = s.rep[i]
        if s.flag_rebuild[r] == 1:
            k0 = s.own_off[i]
            cnt = s.own_cnt[i]
            if cnt <= CANDIDATE_WIDTH:
                for q in range(cnt):
                    s.pair_j[k0 + q] = s.found_j[i, q]
            else:
                search_partners(s, i, r, True, k0)
            # partners in index order, not in search order: the order in which a particle's
            # forces are summed is then the same whenever the table is built and whatever the
            # skin or the cell size, so neither changes a run's bits (tests/test_neighbours.py)
            sort_segment(s.pair_j, k0, k0 + cnt)
            for k in range(k0, k0 + cnt):
                # carry the tangential history of a pair that persists
                j = s.pair_j[k]
                hist = ti.Vector([0.0, 0.0, 0.0])
                for m in range(s.old_off[i], s.old_off[i] + s.old_cnt[i]):
                    if s.old_j[m] == j:
                        hist = s.old_hist[m]
                s.hist[k] = hist
    sync_if(s, mode, gate)
    fill_reverse(s, r0, mode)


@ti.func
def fill_reverse(s: ti.template(), r0: ti.i32, mode: ti.template()):
    """The reverse table dn_off/dn_pair: for each particle, the pair slots it belongs to without owning.

    Built from the filled pair table with one flat loop over the slots, so every
    atomic sits at the top of a parallel loop. An atomic inside a loop whose trip
    count differs between threads (the cell search above) lost iterations on
    lavapipe (Mesa 22.3's software Vulkan): whole pair tables went missing on the
    GPU code path (docs/gpu.md). The result is the one the search-time count gave:
    the counts are the same and each particle's slots are sorted.
    """
    gate = rebuild_gate(s, r0, mode)
    p_lo, p_hi = particle_span(s, r0, mode)
    k_lo, k_hi = slot_span(s, r0, mode)
    rep_lo, rep_hi = replica_span(s, r0, mode)
    for j in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        if s.flag_rebuild[s.rep[j]] == 1:
            s.dn_cnt[j] = 0
            s.dn_fill[j] = 0
    sync_if(s, mode, gate)
    for k in range(k_lo, k_lo + (k_hi - k_lo) * gate):
        if s.flag_rebuild[s.q_rep[k]] == 1 and k < s.q_lo[s.q_rep[k]] + s.n_pairs[s.q_rep[k]]:
            ti.atomic_add(s.dn_cnt[s.pair_j[k]], 1)
    sync_if(s, mode, gate)
    for r in range(rep_lo, rep_lo + (rep_hi - rep_lo) * gate):
        if s.flag_rebuild[r] == 1:
            run_dn = s.q_lo[r]
            for i in range(s.p_lo[r], s.p_hi[r]):
                s.dn_off[i] = run_dn
                run_dn += s.dn_cnt[i]
    sync_if(s, mode, gate)
    for k in range(k_lo, k_lo + (k_hi - k_lo) * gate):
        if s.flag_rebuild[s.q_rep[k]] == 1 and k < s.q_lo[s.q_rep[k]] + s.n_pairs[s.q_rep[k]]:
            j = s.pair_j[k]
            slot = ti.atomic_add(s.dn_fill[j], 1)
            s.dn_pair[s.dn_off[j] + slot] = k
    sync_if(s, mode, gate)
    for j in range(p_lo, p_lo + (p_hi - p_lo) * gate):
        if s.flag_rebuild[s.rep[j]] == 1:
            sort_segment(s.dn_pair, s.dn_off[j], s.dn_off[j] + s.dn_cnt[j])
    sync_if(s, mode, gate)


@ti.func
def pair_end(s: ti.template(), r: ti.i32) -> ti.i32:
    """End of replica r's pair segment: no loop reads or writes past it, even after an overflow."""
    return s.q_lo[r] + s.q_cap[r]
