"""MD verification cases (``particlejax verify md``; the tests run them at size "small")."""

from __future__ import annotations

import csv
import math
import os
from functools import partial

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_integer, check_positive, precision
from particlejax.core.verify import Case, Row
from particlejax.md import potentials as pot
from particlejax.md import system

METHOD = "md"
LAMMPS_MELT = "LAMMPS 2025.7.22 in.melt (shared/peers/lammps), thermo step 0"
LAMMPS_FCC_ENERGY = -6.773368  # E_pair/N at step 0 of in.melt
LAMMPS_DRIFT = 4.4e-4  # (E(1000) - E(100)) / |E(100)| from the thermo output
LAMMPS_FLUCTUATION = 4.9e-4  # std(E)/|<E>| over steps 100..1000 (every 10)


def _bound_row(case, quantity, bound, value, factor, source):
    """Row for an upper bound: passes when ``|value| <= factor * bound``; rel_error is ``|value|/bound``."""
    ratio = abs(float(value)) / abs(float(bound))
    return Row(METHOD, case, quantity, float(bound), float(value), float(factor), source, ratio, bool(math.isfinite(ratio) and ratio <= factor))


# ----------------------------------------------------------------------------- fcc lattice energy
def fcc_energy(size: str) -> list[Row]:
    cells = 10 if size == "full" else 6  # box must exceed 2 (rc + skin) = 5.6: 6 cells = 10.08
    brute_cells = 8 if size == "full" else 6
    rows = []
    for dtype, tol in (("float64", 1e-6), ("float32", 1e-5)):
        with precision(dtype):
            cut = pot.Cutoff(2.5, "truncate")
            params = system.MDParams.create(pot.LennardJones.create(), cutoff=cut)
            pos, box = system.fcc_lattice(cells, 0.8442)
            st = system.init(pos, box, params, kT=1.0, skin=0.3)
            n = pos.shape[0]
            rows.append(Row.compare(METHOD, "fcc_energy", f"U/N neighbour list, {n} atoms, {dtype}", LAMMPS_FCC_ENERGY, float(st.potential_energy) / n, tol, LAMMPS_MELT))
            pos, box = system.fcc_lattice(brute_cells, 0.8442)
            st = system.init(pos, box, params, kT=1.0, skin=None)
            n = pos.shape[0]
            rows.append(Row.compare(METHOD, "fcc_energy", f"U/N all pairs, {n} atoms, {dtype}", LAMMPS_FCC_ENERGY, float(st.potential_energy) / n, tol, LAMMPS_MELT))
    # jax-md's default LJ (smooth switch 2.0 -> 2.5 sigma): our "switch" mode must reproduce it.
    from jax_md import energy as jmd_energy
    from jax_md import space

    with precision("float64"):
        pos, box = system.fcc_lattice(6, 0.8442)
        disp, _ = space.periodic(jnp.asarray(box[0]))
        ref = float(jmd_energy.lennard_jones_pair(disp)(jnp.asarray(pos))) / pos.shape[0]
        params = system.MDParams.create(pot.LennardJones.create(), cutoff=pot.Cutoff(2.5, "switch", 2.0))
        st = system.init(pos, box, params, kT=1.0, skin=0.3)
        rows.append(Row.compare(METHOD, "fcc_energy", "U/N switch 2.0-2.5 vs jax-md lennard_jones_pair", ref, float(st.potential_energy) / pos.shape[0], 1e-10, "jax-md 0.2.29 energy.lennard_jones_pair, float64"))
    return rows


# ----------------------------------------------------------------------------- Mie minimum
@jax.jit
def _mie_energy(term, r):
    return term.pair_energy(r * r, pot.Pairs(0, 0, 0, 0, 1))


_mie_force = jax.jit(jax.grad(_mie_energy, argnums=1))


def mie_minimum(size: str) -> list[Row]:
    rows = []
    with precision("float64"):
        for n, m in ((12.0, 6.0), (9.0, 6.0), (8.0, 4.0), (20.0, 10.0), (14.0, 7.0)):
            eps, sig = 1.3, 0.9
            term = pot.Mie.create(eps, sig, n, m)
            u = partial(_mie_energy, term)  # one compilation for all (n, m): they are leaves
            r_star = pot.mie_minimum(n, m, sig)
            # Numerical minimum by golden-section search on [0.9 sigma, 2 sigma].
            lo, hi = 0.9 * sig, 2.0 * sig
            g = (math.sqrt(5) - 1) / 2
            for _ in range(200):
                a, b = hi - g * (hi - lo), lo + g * (hi - lo)
                if float(u(a)) < float(u(b)):
                    hi = b
                else:
                    lo = a
            r_num = 0.5 * (lo + hi)
            src = "seed eq. 49: minimum at (n/m)^(1/(n-m)) sigma, depth -eps"
            rows.append(Row.compare(METHOD, "mie_minimum", f"r_min n={n:g} m={m:g} (golden search)", r_star, r_num, 1e-7, src))
            rows.append(Row.compare(METHOD, "mie_minimum", f"U(r_min) n={n:g} m={m:g}", -eps, float(u(r_star)), 1e-12, src))
            rows.append(Row.compare(METHOD, "mie_minimum", f"dU/dr(r_min) n={n:g} m={m:g}", 0.0, float(_mie_force(term, jnp.asarray(r_star))), 1e-10, src, scale=eps / sig))
    return rows


# ----------------------------------------------------------------------------- NVE melt
@partial(jax.jit, static_argnums=(2, 3))
def _nve_energies(state, params, n_steps, every):
    def body(s, _):
        s = jax.lax.fori_loop(0, every, lambda i, c: system.step(c, params), s)
        return s, system.total_energy(s)

    return jax.lax.scan(body, state, None, length=n_steps // every)


def nve_melt(size: str) -> list[Row]:
    cells = 10 if size == "full" else 6
    drift_factor = 3.0 if size == "full" else 5.0  # the drift of one run is noisy (float32: 1.6-2x LAMMPS's)
    rows = []
    for dtype in ("float32", "float64"):
        with precision(dtype):
            params = system.MDParams.create(pot.LennardJones.create(), dt=0.005, cutoff=pot.Cutoff(2.5, "truncate"))
            pos, box = system.fcc_lattice(cells, 0.8442)
            st = system.init(pos, box, params, kT=3.0, skin=0.3, seed=87287)
            final, e = _nve_energies(st, params, 1000, 10)
            e = np.asarray(e, float)  # e[k] is after step 10 (k + 1)
            e100, e1000 = e[9], e[-1]
            window = e[9:]
            drift = (e1000 - e100) / abs(e100)
            fluct = np.std(window) / abs(np.mean(window))
            n = pos.shape[0]
            src = "LAMMPS in.melt 4000 atoms (steps 100-1000); different random velocities, so a bound, not an equality"
            rows.append(_bound_row("nve_melt", f"drift E(100->1000) (bound on its size), {n} atoms, {dtype}", LAMMPS_DRIFT,
                                   drift, drift_factor, src))
            # std(E)/|E| falls as 1/sqrt(N) (measured 3.6e-4 at 864 atoms, 2.0e-4 at 4000): LAMMPS's 4000-atom figure
            # scaled to N.  Measured 0.4x (4000) and 0.7-0.9x (864) of it; a first-order integrator (symplectic Euler
            # in place of velocity Verlet) gives 3.8-4.6x at 864 atoms and fails, where the old 5x bound passed it.
            rows.append(_bound_row("nve_melt", f"fluctuation std(E)/|E|, {n} atoms, {dtype}", LAMMPS_FLUCTUATION, fluct,
                                   math.sqrt(4000.0 / n), src))
            if bool(final.overflow):
                rows.append(Row(METHOD, "nve_melt", f"neighbour overflow {dtype}", 0.0, 1.0, 0.0, "capacity", 1.0, False))
    return rows


# ----------------------------------------------------------------------------- NIST SRSW
def nist_table() -> list[dict]:
    path = os.path.join(os.path.dirname(os.path.dirname(__file__)), "data", "nist_lj_mc_t085.csv")
    with open(path) as fh:
        lines = [ln for ln in fh if not ln.startswith("#")]
    return [{k: float(v) for k, v in row.items()} for row in csv.DictReader(lines)]


@partial(jax.jit, static_argnums=(2, 3))
def _sample(state, params, n_samples, every):
    rc2 = params.cutoff.r_cut**2

    def body(s, _):
        s = jax.lax.fori_loop(0, every, lambda i, c: system.step(c, params), s)
        _, r2 = system._pair_r2(s.position, s.neighbors.idx, s.box)
        within = 0.5 * jnp.sum((s.neighbors.idx < s.position.shape[0]) & (r2 < rc2))
        return s, (s.potential_energy, within, s.virial)

    return jax.lax.scan(body, state, None, length=n_samples)


def _sample_retry(state, params, n_samples, every):
    """:func:`_sample`, redone with a larger neighbour capacity whenever the list overflowed."""
    for _ in range(8):
        out = _sample(state, params, n_samples, every)
        if not bool(out[0].overflow):
            return out
        state = system.reallocate(state, capacity_multiplier=state.capacity_multiplier * 1.5)
    raise RuntimeError("neighbour list kept overflowing during the NIST run")


def _sample_chunked(state, params, n_samples, every, chunk):
    """``n_samples`` (a multiple of ``chunk``) samples in scans of ``chunk``; an overflow redoes one chunk only."""
    parts = []
    for _ in range(n_samples // chunk):
        state, out = _sample_retry(state, params, chunk, every)
        parts.append([np.asarray(x, float) for x in out])
    return state, [np.concatenate(col) for col in zip(*parts)]


def block_standard_error(x, weights=None, n_blocks=(5, 10, 20)):
    """Standard error of the (weighted) mean of a correlated series: the largest block estimate over ``n_blocks``.

    With ``weights`` each block contributes its ratio estimate ``sum(w x) / sum(w)`` (the weight noise then
    cancels within the block).  Blocks must be longer than the correlation time for the estimate to hold;
    taking the largest over several block counts guards against blocks that are still correlated.
    """
    x = np.asarray(x, float)
    w = np.ones_like(x) if weights is None else np.asarray(weights, float)
    out = 0.0
    for nb in n_blocks:
        L = len(x) // nb
        if L < 2:
            continue
        xs, ws = x[: nb * L].reshape(nb, L), w[: nb * L].reshape(nb, L)
        means = np.sum(xs * ws, 1) / np.sum(ws, 1)
        out = max(out, float(np.std(means, ddof=1) / math.sqrt(nb)))
    return out


def nist_run(density, kT, n_cells, n_equil, n_prod, every=10, seed=1, dtype="float32", *, r_cut=3.0, dt=0.005, skin=None, chunk=100):
    """Langevin NVT (BAOAB, gamma = 1) of the r_cut-truncated LJ with tail corrections.

    Returns a dict: ``u`` (U/N incl. the long-range correction), ``u_se`` (block standard error), ``p``, ``p_se``,
    ``atoms``, ``steps``, ``wall_s``.  MD with ``lj/cut`` forces samples the truncated-and-*shifted* potential
    (the force has no delta function at rc); NIST's MC samples the truncated one, so every sample is reweighted by
    ``exp(-beta U(rc) N_within)`` (exact).  The vapour (rho* < 0.1) uses a 1 sigma skin: its atoms fly far between
    collisions, and a thin skin would rebuild the list every few steps.
    """
    import time as _time

    check_integer("n_equil", n_equil, 0)
    check_integer("n_prod", n_prod, 1)  # (0 raised a raw unpacking ValueError)
    check_integer("every", every, 1)
    if skin is None:
        skin = 1.0 if density < 0.1 else 0.4
    # whole chunks of samples (one compilation): rounded up
    n_equil_s = -(-(n_equil // every) // chunk) * chunk
    n_prod_s = -(-(n_prod // every) // chunk) * chunk
    t0 = _time.perf_counter()
    with precision(dtype):
        cut = pot.Cutoff(float(r_cut), "truncate", tail_correction=True)
        lj = pot.LennardJones.create()
        params = system.MDParams.create(lj, dt=dt, cutoff=cut, integrator="langevin", kT=kT, gamma=1.0)
        pos, box = system.fcc_lattice(n_cells, density)
        # a vapour from a lattice starts with no pair inside the list: leave room for the clusters it forms
        st = system.init(pos, box, params, kT=kT, skin=skin, capacity_multiplier=1.5, seed=seed, min_capacity=16, min_cell_capacity=8)
        st, _ = _sample_chunked(st, params, n_equil_s, every, chunk)
        st = system.reallocate(st)  # capacity from the fluid, not the lattice
        st, (u, n_within, w) = _sample_chunked(st, params, n_prod_s, every, chunk)
        N = pos.shape[0]
        V = float(np.prod(box))
        e_tail, p_tail = (float(x) for x in pot.tail_corrections((lj,), cut, [N], V))
    wall = _time.perf_counter() - t0
    u_rc = 4.0 * (float(r_cut) ** -12 - float(r_cut) ** -6)
    logw = -(u_rc * n_within) / kT
    wt = np.exp(logw - logw.max())
    # Reweighted averages <A>_trunc = <A w>_shift / <w>_shift (ratio estimator, per block for the errors).
    u_s = (u + e_tail) / N
    p_s = density * kT + w / (3 * V) + p_tail
    mean = lambda a: float(np.sum(a * wt) / np.sum(wt))  # noqa: E731
    return {
        "u": mean(u_s), "u_se": block_standard_error(u_s, wt), "p": mean(p_s), "p_se": block_standard_error(p_s, wt),
        "atoms": int(N), "steps": int(n_equil_s + n_prod_s) * every, "wall_s": wall,
    }


# Independent per-density runs: (density, fcc cells, equilibration steps, production steps).
# Vapour: atoms need ~50 tau (10,000 steps) to leave the lattice and build the equilibrium dimer and
# trimer population; its U/N fluctuates by ~30 % (a few bound pairs among 500 atoms) with a correlation
# time of a few tau, so it needs ~10x the liquid's production.  Small size (the test): 256 atoms in both
# phases; the vapour's 8000 + 24000 steps take half the time of 500 atoms x 40,000 steps (measured 30 vs 55 s on
# 2 cores) and its block SE grows from 1.3e-3 to 1.9e-3, which the 3-SE tolerance follows (measured deviation:
# 0.30 of the tolerance; 500 atoms: 0.22).
NIST_RUNS = {
    "full": [(0.776, 5, 10000, 40000), (0.86, 5, 10000, 40000), (0.005, 5, 20000, 200000)],
    "small": [(0.776, 4, 1000, 4000), (0.005, 4, 8000, 24000)],
}


def nist_lj(size: str) -> list[Row]:
    table = {round(r["density"], 4): r for r in nist_table()}
    rows = []
    for density, n_cells, n_eq, n_prod in NIST_RUNS["full" if size == "full" else "small"]:
        ref = table[round(density, 4)]
        res = nist_run(density, 0.85, n_cells, n_eq, n_prod)
        # 3 combined standard errors (ours from blocks, NIST's stated uncertainty)
        tol_abs = 3.0 * math.hypot(res["u_se"], ref["u_std"])
        n = res["atoms"]
        src = "NIST SRSW LJ NVT MC, T*=0.85, rc=3 sigma + LRC, N=500 (particlejax/data/nist_lj_mc_t085.csv)"
        rows.append(Row.compare(METHOD, "nist_lj", f"U/N rho*={density:g} ({n} atoms, {n_eq}+{n_prod} steps, SE {res['u_se']:.1e})",
                                ref["u"], res["u"], tol_abs / abs(ref["u"]), src))
    return rows


# ----------------------------------------------------------------------------- trade-off API (issue 8)
def nve_drift(dt, r_cut=2.5, dtype="float32", *, n_cells=4, t_sim=5.0, mode="truncate", kT=3.0, seed=87287, skin=0.3) -> dict:
    """NVE energy conservation of the LAMMPS melt protocol (fcc rho* = 0.8442 at kT = 3, LJ) at time step ``dt``.

    Runs ``round(t_sim / dt)`` velocity-Verlet steps of ``4 n_cells^3`` atoms (n_cells >= 4: box >= 2 (rc + skin))
    in ``dtype``.  Returns ``drift`` = (E(t_sim) - E(0.5)) / |E(0.5)| (after the 0.5 tau melt, like LAMMPS's steps
    100 -> 1000), ``max_error`` = max |E(t) - E(0.5)| / |E(0.5)|, ``fluctuation`` = std(E)/|<E>|, ``atoms``, ``steps``,
    ``rebuilds``, ``wall_s`` (compile excluded).  ``mode="shift"`` removes the energy jumps of pairs crossing rc.
    """
    import time as _time

    check_positive("dt", dt)
    check_positive("t_sim", t_sim)
    n_steps = int(round(t_sim / dt))
    if n_steps < 1:  # (dt = 20 or t_sim = 0 raised a raw IndexError)
        raise ParameterError(f"t_sim / dt must be at least 1 step; got t_sim = {t_sim:g}, dt = {dt:g}")
    every = max(1, n_steps // 200)
    n_steps = (n_steps // every) * every
    with precision(dtype):
        params = system.MDParams.create(pot.LennardJones.create(), dt=dt, cutoff=pot.Cutoff(float(r_cut), mode))
        pos, box = system.fcc_lattice(n_cells, 0.8442)
        st = system.init(pos, box, params, kT=kT, skin=skin, seed=seed, max_energy_drift=None)
        compiled = _nve_energies.lower(st, params, n_steps, every).compile()
        t0 = _time.perf_counter()
        final, e = compiled(st, params)
        jax.block_until_ready(e)
        wall = _time.perf_counter() - t0
    e = np.asarray(e, float)
    t = (np.arange(len(e)) + 1) * every * dt
    k0 = int(np.searchsorted(t, 0.5)) if t[-1] > 0.5 else 0
    ref = e[k0]
    window = e[k0:]
    return {
        "drift": float((e[-1] - ref) / abs(ref)), "max_error": float(np.max(np.abs(window - ref)) / abs(ref)),
        "fluctuation": float(np.std(window) / abs(np.mean(window))), "atoms": int(pos.shape[0]), "steps": n_steps,
        "rebuilds": int(final.rebuilds), "overflow": bool(final.overflow), "wall_s": wall,
    }


def nist_error(r_cut=3.0, dt=0.005, dtype="float32", *, density=0.776, n_cells=4, n_equil=1000, n_prod=4000, seed=1) -> dict:
    """U/N of the r_cut-truncated LJ (+ long-range correction) at T* = 0.85 against the NIST SRSW MC value.

    NIST's reference is for rc = 3 sigma + LRC, so at other ``r_cut`` the error measures the cut-off (the LRC
    assumes g(r) = 1 beyond rc).  Returns ``u``, ``u_se`` (block standard error), ``reference``, ``reference_std``,
    ``rel_error`` = (u - ref)/|ref|, ``rel_se`` = u_se/|ref| (errors below ~2 rel_se are not resolved), ``atoms``,
    ``steps``, ``wall_s`` (compile included).  Densities: those of ``particlejax/data/nist_lj_mc_t085.csv``.
    """
    table = {round(r["density"], 4): r for r in nist_table()}
    if round(density, 4) not in table:
        raise ParameterError(f"density must be one of the NIST T*=0.85 rows {sorted(table)}; got {density}")
    ref = table[round(density, 4)]
    res = nist_run(density, 0.85, n_cells, n_equil, n_prod, seed=seed, dtype=dtype, r_cut=r_cut, dt=dt)
    res.update(reference=ref["u"], reference_std=ref["u_std"], rel_error=(res["u"] - ref["u"]) / abs(ref["u"]), rel_se=res["u_se"] / abs(ref["u"]))
    return res


CASES = [
    Case(METHOD, "fcc_energy", fcc_energy),
    Case(METHOD, "mie_minimum", mie_minimum),
    Case(METHOD, "nve_melt", nve_melt),
    Case(METHOD, "nist_lj", nist_lj),
]
