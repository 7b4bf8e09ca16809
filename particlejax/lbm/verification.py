"""Verification cases of the D2Q9 lattice Boltzmann package (``particlejax verify lbm``).

Each case compares with an analytical solution, a published table or an
independent solver (jax-cfd); ``size="small"`` is what the test suite runs.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import precision
from particlejax.core.verify import Case, Row, jax_cfd_taylor_green
from particlejax.lbm import flows
from particlejax.lbm import lattice as L
from particlejax.lbm import model as M

METHOD = "lbm"


def _row(case, quantity, reference, value, tolerance, source, scale=None):
    return Row.compare(METHOD, case, quantity, reference, value, tolerance, source, scale=scale)


# --- conservation, equilibrium moments, streaming ---------------------------------


def conservation(size: str) -> list[Row]:
    case = "conservation"
    rows = []
    n = 16 if size == "small" else 64
    with precision("float64"):
        key = jax.random.PRNGKey(0)
        rho = 1.0 + 0.1 * jax.random.uniform(key, (n, n))
        vel = jnp.clip(0.05 * jax.random.normal(jax.random.PRNGKey(1), (n, n, 2)), -0.1, 0.1)  # Ma < 0.3: no warning
        feq = jnp.stack(L.equilibrium(rho, vel[..., 0], vel[..., 1]))
        # equilibrium moments (eq. 45-46): sum f = rho, sum f e = rho u, sum f e e = rho/3 I + rho u u
        e = jnp.asarray(L.E)
        m0 = feq.sum(0)
        m1 = jnp.einsum("iyx,ia->yxa", feq, e)
        m2 = jnp.einsum("iyx,ia,ib->yxab", feq, e, e)
        m2_ref = rho[..., None, None] * (jnp.eye(2) / 3 + vel[..., :, None] * vel[..., None, :])
        rows.append(_row(case, "max|sum f_eq - rho|", 0.0, float(jnp.max(jnp.abs(m0 - rho))), 1e-13, "eq. 45-46"))
        rows.append(_row(case, "max|sum f_eq e - rho u|", 0.0, float(jnp.max(jnp.abs(m1 - rho[..., None] * vel))), 1e-13, "eq. 45-46"))
        rows.append(_row(case, "max|Pi_eq - (rho/3 I + rho u u)|", 0.0, float(jnp.max(jnp.abs(m2 - m2_ref))), 1e-13, "second moment of eq. 45"))
        # streaming == jnp.roll of each population plane by e_i
        f = jax.random.uniform(jax.random.PRNGKey(2), (9, n, n))
        streamed = L.stack(L.stream(L.unstack(f)))
        ref = jnp.stack([jnp.roll(f[i], (L.EY[i], L.EX[i]), axis=(0, 1)) for i in range(9)])
        rows.append(_row(case, "stream vs jnp.roll", 0.0, float(jnp.max(jnp.abs(streamed - ref))), 0.0, "definition, eq. 44 left side"))
        # mass and momentum through full steps: periodic box (both conserved),
        # closed box with a moving lid (mass conserved by bounce-back)
        for coll in ("bgk", "trt"):
            geo = M.make_geometry((n, n))
            s = M.init(geo, rho, vel)
            p = M.make_params(0.7, collision=coll)
            s1 = flows.advance_jit(s, p, 50)
            r0, jx0, jy0 = L.moments(s.f)
            r1, jx1, jy1 = L.moments(s1.f)
            rows.append(_row(case, f"periodic {coll}: rel. mass change", 0.0, float(abs(r1.sum() - r0.sum()) / (n * n)), 1e-13, "collision conserves mass"))
            rows.append(_row(case, f"periodic {coll}: momentum change", 0.0, float(abs(jx1.sum() - jx0.sum()) + abs(jy1.sum() - jy0.sum())) / (n * n), 1e-13, "collision conserves momentum"))
            if coll == "trt" or size != "small":  # moving-wall bounce-back does not depend on the collision
                s, p = flows.cavity(n - 2, 100.0, 0.1, coll)
                s1 = flows.advance_jit(s, p, 200)
                rows.append(_row(case, f"lid cavity {coll}: rel. mass change", 0.0, float(abs(L.moments(s1.f)[0].sum() - L.moments(s.f)[0].sum()) / (n * n)), 1e-12, "bounce-back conserves mass"))
        # Shan-Chen forces are pairwise antisymmetric (w_i = w_opp): total momentum and each
        # component's mass are conserved exactly, in one- and two-component systems
        rng = np.random.default_rng(4)
        geo = M.make_geometry((n, n))
        ra = 1.0 + 0.2 * rng.random((n, n))
        two = M.init(geo, ra, density_2=2.0 - ra, shan_chen="two")
        one = M.init(geo, 0.5 + 0.5 * rng.random((n, n)), shan_chen="single")
        # couplings below the spinodal of these mixtures: forces act, nothing blows up
        for label, s, p in (("two-component G=0.9", two, M.make_params(1.0, sc_coupling=0.9)), ("single-component G=-3", one, M.make_params(1.0, sc_coupling=-3.0))):
            s1 = flows.advance_jit(s, p, 50)
            m0 = [L.moments(c) for c in (s.f, s.g) if c is not None]
            m1 = [L.moments(c) for c in (s1.f, s1.g) if c is not None]
            dmass = max(abs(float(a[0].sum() - b[0].sum())) for a, b in zip(m0, m1)) / (n * n)
            # momentum: Guo-shifted total, sum_x (j + F/2), equals sum_x j because sum_x F = 0
            _, u0 = M.macroscopic(s, p)
            rho0 = sum(1.0 + m[0] for m in m0)
            _, u1 = M.macroscopic(s1, p)
            rho1 = sum(1.0 + m[0] for m in m1)
            dmom = float(jnp.max(jnp.abs((rho1[..., None] * u1).sum((0, 1)) - (rho0[..., None] * u0).sum((0, 1))))) / (n * n)
            rows.append(_row(case, f"Shan-Chen {label}: rel. mass change per component", 0.0, dmass, 1e-13, "pairwise forces conserve mass"))
            rows.append(_row(case, f"Shan-Chen {label}: total momentum change", 0.0, dmom, 1e-13, "sum_x F_SC = 0 (w_i = w_opp)"))
        # Guo forcing: momentum grows by exactly F per node and step
        geo = M.make_geometry((n, n))
        s = M.init(geo)
        p = M.make_params(0.8, body_force=(1e-4, -2e-4))
        s1 = flows.advance_jit(s, p, 10)
        _, jx, jy = L.moments(s1.f)
        rows.append(_row(case, "Guo: sum j_x after 10 steps / (10 F_x N)", 1.0, float(jx.sum() / (10 * 1e-4 * n * n)), 1e-10, "Guo et al. 2002: d(rho u)/dt = F"))
    return rows


# --- Poiseuille ----------------------------------------------------------------------


def poiseuille(size: str) -> list[Row]:
    case = "poiseuille"
    rows = []
    widths = (8, 16, 32) if size == "small" else (8, 16, 32, 64)
    tau, force = 0.8, 1e-6
    nu = float(M.viscosity(tau))
    with precision("float64"):
        errs = []
        for h in widths:
            n_steps = int(6 * h * h / (np.pi**2 * nu)) + 200  # 6 diffusion times: transient < 1e-3 of the error
            errs.append(flows.poiseuille_error(h, tau, force, "bgk", n_steps))
        slope = np.polyfit(np.log(widths), np.log(errs), 1)[0]
        rows.append(_row(case, f"BGK tau={tau}, Guo forcing: convergence order (widths {widths})", 2.0, -slope, 0.05, "halfway bounce-back is 2nd order (He, Zou, Luo & Dembo 1997)"))
        rows.append(_row(case, f"BGK tau={tau}: rel. L2 error at H={widths[-1]}", 0.0, errs[-1], 1e-3, "analytic parabola u = F y (H-y) / (2 rho nu)"))
        h = 16
        n_steps = int(40 * h * h / (np.pi**2 * nu))  # exact steady state: let the transient die to round-off
        e64 = flows.poiseuille_error(h, tau, force, "trt", n_steps)
        rows.append(_row(case, "TRT Lambda=3/16 float64: rel. L2 error (exact for a parabola)", 0.0, e64, 1e-10, "Ginzburg 2008: Lambda=3/16 puts the wall exactly halfway"))
    e32 = flows.poiseuille_error(16, tau, 1e-5, "trt", int(6 * 256 / (np.pi**2 * nu)) + 200)
    rows.append(_row(case, "TRT Lambda=3/16 float32: rel. L2 error", 0.0, e32, 1e-4, "as above; float32 round-off with shifted populations"))
    return rows


def zou_he_channel(size: str) -> list[Row]:
    """Pressure-driven channel between a Zou-He velocity inlet and a Zou-He pressure outlet."""
    case = "zou_he_channel"
    width, length = (16, 32) if size == "small" else (32, 96)
    u_max, tau = 0.02, 0.8
    state, params = flows.inflow_channel(width, length, u_max, tau)
    nu = float(M.viscosity(tau))
    steps = int(4 * length * length / (np.pi**2 * nu)) + int(3 * length / u_max)
    final = flows.advance_jit(state, params, steps)
    rho, u = M.macroscopic(final, params)
    rho, u = np.asarray(rho, float), np.asarray(u, float)
    y = np.arange(1, width + 1) - 0.5
    ref = 4 * u_max * y * (width - y) / width**2
    mid = length // 2
    err = float(np.max(np.abs(u[1:-1, mid, 0] - ref)))
    # Poiseuille pressure gradient: dp/dx = -8 rho nu u_max / H^2, p = rho / 3
    grad_ref = -8 * nu * u_max / width**2
    xs = np.arange(length // 4, 3 * length // 4)
    grad = np.polyfit(xs, rho[1 + width // 2, xs] / 3.0, 1)[0]
    return [
        _row(case, "max|u_x - parabola|/u_max at mid-channel", 0.0, err / u_max, 1e-2, "Poiseuille parabola (Zou & He 1997 boundaries)"),
        _row(case, "pressure gradient dp/dx", grad_ref, grad, 2e-2, "Poiseuille: dp/dx = -8 rho nu u_max / H^2"),
        _row(case, "max|u_y|/u_max", 0.0, float(np.max(np.abs(u[1:-1, :, 1]))) / u_max, 1e-2, "unidirectional flow"),
    ]


# --- Taylor-Green vortex -------------------------------------------------------------


def taylor_green(size: str) -> list[Row]:
    """Decay vs exp(-2 nu k^2 t) and the velocity field vs jax-cfd at the same Re and time."""
    case = "taylor_green"
    rows = []
    n = 32 if size == "small" else 64
    u0, reynolds, t_end = 0.04, 20.0, 5.0  # jax-cfd units: U = 1, k = 1; t_end = Re/4
    state, params, nu, k = flows.taylor_green(n, u0, reynolds, offset=(1.0, 0.5))  # nodes on jax-cfd's u faces
    steps = int(round(t_end / (u0 * k)))
    t_phys = steps * u0 * k
    final = flows.advance_jit(state, params, steps)
    _, u = M.macroscopic(final, params)
    u_lbm = np.asarray(u[..., 0], float) / u0
    amp_ref = np.exp(-2.0 * t_phys / reynolds)
    # decay: amplitude from projection on the initial mode
    shape0 = np.asarray(M.macroscopic(state, params)[1][..., 0], float) / u0
    amp = float(np.sum(u_lbm * shape0) / np.sum(shape0 * shape0))
    # lattice error ~ (k dx)^2 = (2 pi / n)^2: measured 0.6 % at n = 32, 0.14 % at n = 64
    tol = 1e-2 if n < 64 else 3e-3
    rows.append(_row(case, f"amplitude at t = Re/4 (n={n}, Ma={u0 * np.sqrt(3):.3f})", amp_ref, amp, tol, "analytic exp(-2 nu k^2 t)"))
    # jax-cfd: semi-implicit finite-volume Navier-Stokes on a staggered grid, same Re
    computed, exact, _ = jax_cfd_taylor_green(n, 1.0 / reynolds, t_phys)
    u_cfd = computed[0].T  # jax-cfd arrays are [x, y]
    diff = float(np.max(np.abs(u_lbm - u_cfd)))
    cfd_err = float(np.max(np.abs(u_cfd - exact[0].T)))
    rows.append(
        _row(case, "max|u_LBM - u_jax-cfd| / amplitude", 0.0, diff / amp_ref, 1.5e-2,
             f"jax-cfd 0.2.1 semi_implicit_navier_stokes, dt=0.01 (its own error vs analytic {cfd_err / amp_ref:.2%})")
    )
    return rows


# --- lid-driven cavity ------------------------------------------------------------------


def cavity(size: str) -> list[Row]:
    case = "cavity_re100"
    rows = []
    runs = [(32, "trt", 15)] if size == "small" else [(128, "trt", 20), (64, "bgk", 20)]
    src = "Ghia, Ghia & Shin 1982, J. Comput. Phys. 48:387, Tables I-II"
    for n, coll, lid_times in runs:
        state, params = flows.cavity(n, 100.0, 0.1, coll)
        final = flows.advance_jit(state, params, int(lid_times * n / 0.1))
        eu, ev = flows.cavity_error_vs_ghia(final, params)
        rows.append(_row(case, f"max|u - u_Ghia|/U, vertical centreline ({n}^2, {coll})", 0.0, eu, 0.02, src))
        rows.append(_row(case, f"max|v - v_Ghia|/U, horizontal centreline ({n}^2, {coll})", 0.0, ev, 0.02, src))
    return rows


# --- Shan-Chen --------------------------------------------------------------------------


def shan_chen(size: str) -> list[Row]:
    case = "shan_chen"
    rows = []
    g = -5.0
    rl_ref, rv_ref = flows.shan_chen_coexistence(g, 0.0)
    src = "generalised Maxwell rule, epsilon=0 for Guo forcing (Li, Luo & Li 2012 PRE 86:016709)"
    state, params = flows.flat_interface(64, g)
    final = flows.advance_jit(state, params, 6000)
    rho = np.asarray(M.macroscopic(final, params)[0][:, 0])
    rows.append(_row(case, f"flat interface liquid density (G={g})", rl_ref, float(rho.max()), 1e-2, src))
    rows.append(_row(case, f"flat interface vapour density (G={g})", rv_ref, float(rho.min()), 2e-2, src))
    # Laplace: dp = sigma / R, linear in 1/R through the origin
    n = 64 if size == "small" else 96
    radii = (8.0, 12.0, 16.0) if size == "small" else (10.0, 15.0, 20.0, 25.0, 30.0)
    steps = 5000 if size == "small" else 15000
    inv_r, dps = [], []
    for radius in radii:
        s, p = flows.droplet(n, radius, g)
        s = flows.advance_jit(s, p, steps)
        rho = np.asarray(M.macroscopic(s, p)[0], float)
        pr = np.asarray(M.shan_chen_pressure(rho, g))
        c = n // 2
        p_in = pr[c - 2 : c + 2, c - 2 : c + 2].mean()
        p_out = pr[:3, :3].mean()
        lo, hi = rho.min(), rho.max()
        r_eq = np.sqrt(((rho - lo) / (hi - lo)).sum() / np.pi)  # equimolar radius
        inv_r.append(1.0 / r_eq)
        dps.append(p_in - p_out)
    inv_r, dps = np.array(inv_r), np.array(dps)
    sigma, intercept = np.polyfit(inv_r, dps, 1)
    fit = sigma * inv_r + intercept
    r2 = 1.0 - np.sum((dps - fit) ** 2) / np.sum((dps - dps.mean()) ** 2)
    rows.append(_row(case, f"Laplace: 1 - R^2 of dp vs 1/R ({len(radii)} radii)", 0.0, 1.0 - r2, 1e-3, "Young-Laplace dp = sigma/R"))
    # the intercept is the curvature correction of the equimolar radius (Tolman length
    # ~ 1 lu against an interface ~ 4 lu wide): a few % of the largest dp
    rows.append(_row(case, "Laplace: |intercept| / dp(smallest R)", 0.0, abs(intercept) / dps.max(), 0.1, "Young-Laplace: zero intercept"))
    rows.append(_row(case, "Laplace: sigma from the fit (> 0)", 1.0, float(sigma > 0), 0.0, "Young-Laplace"))
    return rows


CASES = [
    Case(METHOD, "conservation", conservation),
    Case(METHOD, "poiseuille", poiseuille),
    Case(METHOD, "zou_he_channel", zou_he_channel),
    Case(METHOD, "taylor_green", taylor_green),
    Case(METHOD, "cavity_re100", cavity),
    Case(METHOD, "shan_chen", shan_chen),
]
