"""Force kernels: pair contacts, bonds, walls, and the per-particle gather.

One call of :func:`compute_forces` runs three phases, each one parallel loop:
(1) :func:`pair_phase`, every owned contact pair; (2) :func:`bond_phase`,
every intact bond; (3) :func:`gather_phase`, per particle the sum of its pair
and bond contributions, its wall contacts (:func:`wall_contacts`), gravity,
external load and local damping, followed by the second half-kick of
velocity Verlet. No phase writes a float that another thread also writes.
The phases are ``ti.func``s, inlined into the step kernels: splitting them
costs nothing at run time.
"""
import taichi as ti

from tdem.engine.bond import MODE_INTACT, bond_stresses, bond_update, damping_force, failure_mode
from tdem.engine.bond_law import BC
from tdem.engine.contact import hertz_mindlin, rolling_torque
from tdem.engine.neighbours import pair_end
from tdem.engine.scope import for_each_bond, for_each_particle, sync


@ti.func
def compute_forces(s: ti.template(), r0: ti.i32, mode: ti.template(), step_share: float):
    """Forces of the scope's active replicas (scope.py); history advances by step_share x dt (0 at set-up)."""
    # pairs and bonds write separate arrays and read only positions and velocities
    pair_phase(s, r0, mode, step_share)
    bond_phase(s, r0, mode, step_share)
    sync(s, mode)
    gather_phase(s, r0, mode, step_share)
    sync(s, mode)


@ti.func
def pair_phase(s: ti.template(), r0: ti.i32, mode: ti.template(), step_share: float):
    """Hertz-Mindlin force and torques of each contact pair, once per pair at its owner i."""
    for_each_particle(s, r0, mode, pairs_of, step_share)


@ti.func
def pairs_of(s: ti.template(), i: ti.i32, step_share: float):
    """The contact pairs that particle i owns."""
    r = s.rep[i]
    if s.active[r] == 1:
        dt_hist = s.dt[r] * step_share
        for k in range(s.own_off[i], ti.min(s.own_off[i] + s.own_cnt[i], pair_end(s, r))):
            j = s.pair_j[k]
            d = s.x[j] - s.x[i]
            dist = d.norm()
            delta = s.r[i] + s.r[j] - dist
            if delta > 0.0 and dist > 0.0:
                n = d / dist
                v_rel = s.v[j] - s.v[i] + s.w[j].cross(-s.r[j] * n) - s.w[i].cross(s.r[i] * n)
                mi = s.mat[i]
                mj = s.mat[j]
                r_star = s.r[i] * s.r[j] / (s.r[i] + s.r[j])
                m_star = s.m[i] * s.m[j] / (s.m[i] + s.m[j])
                f_i, h, fn = hertz_mindlin(n, delta, v_rel, s.hist[k], s.e_star[r, mi, mj], s.g_star[r, mi, mj],
                                           r_star, m_star, s.beta[r, mi, mj], s.mu_s[r, mi, mj], dt_hist)
                s.hist[k] = h
                s.pair_f[k] = f_i
                s.pair_ti[k] = (s.r[i] * n).cross(f_i) + rolling_torque(s.mu_r[r, mi, mj], fn, s.r[i], s.w[i])
                s.pair_tj[k] = (-s.r[j] * n).cross(-f_i) + rolling_torque(s.mu_r[r, mi, mj], fn, s.r[j], s.w[j])
            else:
                s.hist[k] = ti.Vector([0.0, 0.0, 0.0])
                s.pair_f[k] = ti.Vector([0.0, 0.0, 0.0])
                s.pair_ti[k] = ti.Vector([0.0, 0.0, 0.0])
                s.pair_tj[k] = ti.Vector([0.0, 0.0, 0.0])


@ti.func
def bond_phase(s: ti.template(), r0: ti.i32, mode: ti.template(), step_share: float):
    """Each intact bond: increment, stresses and failure ratios, breakage, then its force and torques."""
    for_each_bond(s, r0, mode, bond_step, step_share)


@ti.func
def bond_step(s: ti.template(), b: ti.i32, step_share: float):
    """One bond's step, when it is intact."""
    if s.b_state[b] == MODE_INTACT and s.active[s.rep[s.b_i[b]]] == 1:
        i = s.b_i[b]
        j = s.b_j[b]
        r = s.rep[i]
        c = s.b_const[b]
        dt_hist = s.dt[r] * step_share
        d = s.x[j] - s.x[i]
        dist = d.norm()
        n = d / dist
        ci = n * (dist * c[BC["branch_share_i"]])
        cj = -n * (dist * c[BC["branch_share_j"]])
        v_rel = s.v[j] + s.w[j].cross(cj) - s.v[i] - s.w[i].cross(ci)
        w_rel = s.w[j] - s.w[i]
        w_mean_n = 0.5 * (s.w[i] + s.w[j]).dot(n)
        fn, ft, mn, mt = bond_update(n, v_rel, w_rel, w_mean_n, s.b_fn[b], s.b_ft[b], s.b_mn[b], s.b_mt[b],
                                     c[BC["normal_stiffness_N_per_m"]], c[BC["shear_stiffness_N_per_m"]],
                                     c[BC["twist_stiffness_N_m"]], c[BC["bend_stiffness_N_m"]], dt_hist)
        s.b_fn[b] = fn
        s.b_ft[b] = ft
        s.b_mn[b] = mn
        s.b_mt[b] = mt
        sigma_c = c[BC["critical_normal_stress_Pa"]]
        tau_c = c[BC["critical_shear_stress_Pa"]]
        sigma, tau = bond_stresses(fn, ft, mn, mt, c[BC["inverse_area_per_m2"]],
                                   c[BC["radius_over_polar_per_m3"]], c[BC["radius_over_bend_per_m3"]])
        s.b_sig_ratio[b] = sigma / sigma_c
        s.b_tau_ratio[b] = tau / tau_c
        s.b_sep_ratio[b] = (dist - c[BC["length_at_formation_m"]]) * c[BC["inverse_separation_span_per_m"]]
        separated = 0
        if s.break_on_separation[r] == 1 and dist > c[BC["separation_distance_m"]]:
            separated = 1
        failure = failure_mode(sigma, tau, sigma_c, tau_c, separated)
        if failure != MODE_INTACT:
            s.b_state[b] = failure
            s.b_time[b] = s.time[r]
            s.b_f[b] = ti.Vector([0.0, 0.0, 0.0])
            s.b_ti[b] = ti.Vector([0.0, 0.0, 0.0])
            s.b_tj[b] = ti.Vector([0.0, 0.0, 0.0])
        else:
            f_j = -fn * n + ft + damping_force(v_rel, n, c[BC["normal_damping_N_s_per_m"]],
                                               c[BC["shear_damping_N_s_per_m"]])
            s.b_f[b] = -f_j
            s.b_tj[b] = mn * n + mt + cj.cross(f_j)
            s.b_ti[b] = -(mn * n + mt) + ci.cross(-f_j)


@ti.func
def wall_contacts(s: ti.template(), i: ti.i32, r: ti.i32, dt_hist: float, f_in, t_in):
    """Particle i against its replica's walls: (f, t) with the wall forces and torques added, wall by wall."""
    f = f_in
    t = t_in
    for wi in range(s.n_walls):
        g = r * s.W + wi
        # n points from the particle into the wall
        n = -s.wn[g]
        gap = (s.x[i] - s.wp[g]).dot(s.wn[g])
        delta = s.r[i] - gap
        fw = ti.Vector([0.0, 0.0, 0.0])
        if delta > 0.0:
            mi = s.mat[i]
            mw = s.wmat[g]
            v_rel = s.wv[g] - s.v[i] - s.w[i].cross(s.r[i] * n)
            fw, h, fn = hertz_mindlin(n, delta, v_rel, s.hw[i, wi], s.e_star[r, mi, mw], s.g_star[r, mi, mw],
                                      s.r[i], s.m[i], s.beta[r, mi, mw], s.mu_s[r, mi, mw], dt_hist)
            s.hw[i, wi] = h
            t += (s.r[i] * n).cross(fw) + rolling_torque(s.mu_r[r, mi, mw], fn, s.r[i], s.w[i])
            if s.w_touched[g] == 0:
                s.w_touch_point[g] = s.wp[g]
                s.w_touched[g] = 1
        else:
            s.hw[i, wi] = ti.Vector([0.0, 0.0, 0.0])
        s.fw[i, wi] = fw
        f += fw
    return f, t


@ti.func
def gather_phase(s: ti.template(), r0: ti.i32, mode: ti.template(), step_share: float):
    """Per particle: owned and partner pairs, bonds, walls, body forces, local damping, second half-kick."""
    for_each_particle(s, r0, mode, gather_one, step_share)


@ti.func
def gather_one(s: ti.template(), i: ti.i32, step_share: float):
    r = s.rep[i]
    if s.active[r] == 1:
        dt_hist = s.dt[r] * step_share
        dt_kick = 0.5 * s.dt[r] * step_share
        end = pair_end(s, r)
        f = s.m[i] * s.gravity[r] + s.f_ext[i]
        t = ti.Vector([0.0, 0.0, 0.0])
        for k in range(s.own_off[i], ti.min(s.own_off[i] + s.own_cnt[i], end)):
            f += s.pair_f[k]
            t += s.pair_ti[k]
        for q in range(s.dn_off[i], ti.min(s.dn_off[i] + s.dn_cnt[i], end)):
            k = s.dn_pair[q]
            f -= s.pair_f[k]
            t += s.pair_tj[k]
        for q in range(s.bond_off[i], s.bond_off[i + 1]):
            ref = s.bond_ref[q]
            b = ref // 2
            if ref % 2 == 0:
                f += s.b_f[b]
                t += s.b_ti[b]
            else:
                f -= s.b_f[b]
                t += s.b_tj[b]
        f, t = wall_contacts(s, i, r, dt_hist, f, t)
        alpha = s.local_damping[r]
        if alpha > 0.0:
            # PFC local damping: removes a share of the force that does work, no effect at rest
            for c in ti.static(range(3)):
                f[c] -= alpha * ti.abs(f[c]) * ti.math.sign(s.v[i][c])
                t[c] -= alpha * ti.abs(t[c]) * ti.math.sign(s.w[i][c])
        s.f[i] = f
        s.t[i] = t
        if s.kinematic[i] == 0:
            s.v[i] += (dt_kick / s.m[i]) * f
            s.w[i] += (dt_kick / s.inertia[i]) * t
