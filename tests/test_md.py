"""Molecular dynamics: potentials, forces, neighbour lists, integrators, gradients, verification cases."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import md
from particlejax.core import ParameterError, precision
from particlejax.core.runner import rollout, run
from particlejax.md import potentials as pot
from particlejax.md import system, verification


def _liquid(n_cells=3, density=0.8442, jitter=0.05, seed=0):
    pos, box = md.fcc_lattice(n_cells, density)
    rng = np.random.default_rng(seed)
    return np.mod(pos + rng.normal(0, jitter, pos.shape), box), box


# ---------------------------------------------------------------- verification cases at size "small"
@pytest.mark.parametrize("case", verification.CASES, ids=lambda c: c.name)
def test_verification_case_small(case):
    rows = case.fn("small")
    assert rows
    bad = [r for r in rows if not r.passed]
    assert not bad, "\n".join(f"{r.quantity}: {r.value} vs {r.reference} (err {r.rel_error:.3g} > {r.tolerance:.3g})" for r in bad)


# ---------------------------------------------------------------- forces
def test_forces_autodiff_match_grad_of_energy_and_closed_form_eq53():
    with precision("float64"):
        pos, box = _liquid(3, 0.8442, 0.08)  # 108 atoms, box 5.04 > 2 rc
        R = jnp.asarray(pos)
        boxj = jnp.asarray(box)
        N = R.shape[0]
        idx = system.brute_force_idx(N)
        species = jnp.zeros(N, jnp.int32)
        params = md.MDParams.create(md.LennardJones.create(1.3, 0.95), cutoff=md.Cutoff(2.5, "truncate"))
        f_pair, e, _ = system.forces_energy_virial(R, idx, boxj, species, params)
        f_grad = -jax.grad(system.energy)(R, idx, boxj, species, params)
        np.testing.assert_allclose(f_pair, f_grad, rtol=1e-10, atol=1e-10)
        # Seed eq. 53 with r_ij = R_j - R_i (minimum image), pairs inside rc.
        d = R[None, :, :] - R[:, None, :]
        d = d - boxj * jnp.round(d / boxj)
        r2 = jnp.sum(d * d, -1) + jnp.eye(N)
        s6 = (0.95**2 / r2) ** 3
        inside = (r2 < 2.5**2) & ~jnp.eye(N, dtype=bool)
        coef = jnp.where(inside, 24 * 1.3 / r2 * s6 * (1 - 2 * s6), 0.0)
        f_eq53 = jnp.sum(coef[..., None] * d, 1)
        np.testing.assert_allclose(f_pair, f_eq53, rtol=1e-10, atol=1e-10)


def test_virial_pressure_matches_volume_derivative():
    # P_conf = -dU/dV under uniform scaling: W/(3V) = -dU/dV.
    with precision("float64"):
        pos, box = _liquid(3, 0.8442, 0.08)
        params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, "shift"))
        idx = system.brute_force_idx(pos.shape[0])
        sp = jnp.zeros(pos.shape[0], jnp.int32)

        def u_of_scale(s):
            return system.energy(jnp.asarray(pos) * s, idx, jnp.asarray(box) * s, sp, params)

        _, _, w = system.forces_energy_virial(jnp.asarray(pos), idx, jnp.asarray(box), sp, params)
        V = float(np.prod(box))
        dU_ds = float(jax.grad(u_of_scale)(1.0))  # dU/dV = dU/ds / (3 V) at s = 1
        assert abs(float(w) / (3 * V) - (-dU_ds / (3 * V))) < 1e-10 * abs(float(w))
        # and md.pressure / the saved frame combine it as P = 2 KE / (3 V) - dU/dV: the checks above read the
        # virial only, so a flipped virial sign or a lost 1/(3 V) in pressure() passed them (float64: 1e-10)
        st = md.init(pos, box, params, kT=1.0, skin=None)
        expected = 2.0 * float(md.kinetic_energy(st)) / (3 * V) - dU_ds / (3 * V)
        assert float(md.pressure(st)) == pytest.approx(expected, rel=1e-10)
        assert float(st.frame()["observables/pressure"]) == pytest.approx(expected, rel=1e-10)


def test_shift_mode_subtracts_the_energy_at_rc_and_truncate_does_not():
    # LAMMPS pair_modify shift yes: U(r) - U(rc) inside rc, 0 beyond; the other tests with "shift" read only
    # derivatives (or a gradient against differences of the same code), where the constant does not show
    with precision("float64"):
        u = lambda r: 4 * ((1 / r) ** 12 - (1 / r) ** 6)  # noqa: E731
        R = jnp.array([[0.0, 0, 0], [1.5, 0, 0], [0.0, 2.6, 0]])  # pairs at 1.5 (inside) and 2.6, 3.0 (beyond)
        idx, sp = md.brute_force_idx(3), jnp.zeros(3, int)
        for mode, ref in (("shift", u(1.5) - u(2.5)), ("truncate", u(1.5))):
            params = md.MDParams.create(md.LennardJones.create(), cutoff=md.Cutoff(2.5, mode))
            assert float(md.energy(R, idx, 10.0, sp, params)) == pytest.approx(ref, rel=1e-12), mode


def test_velocity_verlet_step_matches_the_hand_formula():
    # LAMMPS's order (kick dt/2 with F(x0), drift dt, new forces, kick dt/2 with F(x1)):
    # x1 = x0 + dt v0 + dt^2/2 a0, v1 = v0 + dt/2 (a0 + a1); a kick with the old force after the drift, a full
    # kick before it or a half drift each change v1 or x1 at O(dt^2) = 1e-4 relative (float64: 1e-12)
    with precision("float64"):
        f = lambda r: 24 * (2 / r**13 - 1 / r**7)  # noqa: E731  -dU/dr of 12-6, repulsive > 0
        dt, r0, v0, m = 0.01, 1.05, 0.7, 1.3
        params = md.MDParams.create(md.LennardJones.create(), dt=dt, cutoff=md.Cutoff(2.5, "truncate"))
        R = np.array([[1.0, 1.0, 1.0], [1.0 + r0, 1.0, 1.0]])
        V = np.array([[v0, 0.0, 0.0], [-v0, 0.0, 0.0]])  # approaching along x, zero momentum
        st = md.init(R, 10.0, params, velocity=V, mass=m, skin=None)
        out = jax.jit(md.step)(st, params)
        a0 = f(r0) / m  # on particle 1 (+x), particle 0 gets -a0
        x1 = (1.0 + r0) - v0 * dt + 0.5 * dt**2 * a0
        r1 = r0 - 2 * v0 * dt + dt**2 * a0
        v1 = -v0 + 0.5 * dt * (a0 + f(r1) / m)
        assert float(out.position[1, 0]) == pytest.approx(x1, rel=1e-12)
        assert float(out.velocity[1, 0]) == pytest.approx(v1, rel=1e-12)
        assert float(out.velocity[0, 0]) == pytest.approx(-v1, rel=1e-12)


def test_neighbour_list_keeps_every_pair_within_rc_through_a_hot_run():
    # The melt at kT = 3 moves atoms past half the skin within ~10 steps: a list not rebuilt (skin threshold
    # ignored) misses pairs that came within rc, one rebuilt every step (skin not used) costs a build a step.
    # The state's energy must equal the all-pairs energy at its positions (float64 round-off: 1e-9 relative).
    with precision("float64"):
        pos, box = md.fcc_lattice(4, 0.8442)  # 256 atoms, box 6.72 >= 2 (rc + skin)
        params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "truncate"))
        st = md.init(pos, box, params, kT=3.0, skin=0.3, capacity_multiplier=1.5, seed=5)
        n = 150
        out = rollout(md.step, st, params, n, save_every=n).state
        assert not bool(out.overflow)
        assert 1 <= int(out.rebuilds) < n // 3, int(out.rebuilds)
        every = md.energy(out.position, md.brute_force_idx(pos.shape[0]), out.box, out.species, params)
        assert float(out.potential_energy) == pytest.approx(float(every), rel=1e-9)


# ---------------------------------------------------------------- neighbour lists
def test_neighbor_list_matches_jax_md_and_brute_force():
    from jax_md import partition, space

    from particlejax.core import neighbors as core_neighbors

    pos, box = _liquid(6, 0.8442, 0.15)  # 864 atoms, 3 cells per side
    R = jnp.asarray(pos, jnp.float32)
    disp, _ = space.periodic(jnp.asarray(box[0]))
    ours = core_neighbors.neighbor_list(disp, box, 2.5, 0.3, periodic=True).allocate(R)
    theirs = partition.neighbor_list(disp, jnp.asarray(box[0]), 2.5, 0.3, format=partition.NeighborListFormat.Dense).allocate(R)
    assert not bool(ours.did_buffer_overflow)
    to_sets = lambda idx: [set(r[r < len(r_)].tolist()) for r_ in [np.asarray(idx)] for r in r_]  # noqa: E731
    assert to_sets(ours.idx) == to_sets(theirs.idx)
    # Small box (< 3 cells per side): each neighbouring cell once, checked against numpy.
    pos2, box2 = _liquid(4, 0.8442, 0.15)
    nb = core_neighbors.neighbor_list(disp, box2, 2.5, 0.3, periodic=True).allocate(jnp.asarray(pos2, jnp.float32))
    d = pos2[:, None] - pos2[None]
    d -= box2 * np.round(d / box2)
    r = np.sqrt((d**2).sum(-1))
    ref = [set(np.nonzero((row < 2.8) & (np.arange(len(pos2)) != i))[0].tolist()) for i, row in enumerate(r)]
    assert to_sets(nb.idx) == ref


def test_runner_reallocates_on_overflow_and_redoes_chunk(tmp_path):
    pos, box = md.fcc_lattice(6, 0.8442)
    params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "truncate"))
    good = md.init(pos, box, params, kT=3.0, skin=0.3, capacity_multiplier=1.5, seed=3)
    tight = md.init(pos, box, params, kT=3.0, skin=0.3, capacity_multiplier=1.0, seed=3)
    # A list 30 slots short of what the melt needs: the first chunk overflows.  (Cut by hand: allocate refuses a
    # negative extra_capacity, which returned such a table with its overflow flag clear.)
    fns = system.make_neighbor_fns(box, 2.5, 0.3, 1.0, "particlejax")
    full = fns.allocate(tight.position)
    from particlejax.core import replace

    small = replace(full, idx=full.idx[:, : full.max_occupancy - 30], max_occupancy=full.max_occupancy - 30)

    tight = replace(tight, neighbors=small)
    res_tight = run(md.step, tight, params, 200, save_every=50, frames_per_chunk=4)
    res_good = run(md.step, good, params, 200, save_every=50, frames_per_chunk=4)
    assert res_tight.reallocations >= 1
    assert not bool(res_tight.state.overflow)
    e1 = res_tight.frames["observables/potential_energy"]
    e2 = res_good.frames["observables/potential_energy"]
    # frame 0 is the start's energy from its own (hand-cut, unflagged) table, which run recomputes for its params
    # (MDState.with_params); the frames after the redone chunk agree
    np.testing.assert_allclose(e1[1:], e2[1:], rtol=2e-4)
    assert e1[0] > e2[0] + 100.0  # the missing pairs
    # resume: a checkpoint's table width (here one that replaying reallocated() from `tight` does not reach)
    # is restored exactly, with the list's max_occupancy
    import dataclasses

    from particlejax.core.io import H5MDWriter, read_checkpoint_into

    nbrs = res_tight.state.neighbors
    idx = jnp.pad(nbrs.idx, ((0, 0), (0, 7)), constant_values=nbrs.idx.shape[0])
    wide = replace(res_tight.state, neighbors=dataclasses.replace(nbrs, idx=idx, max_occupancy=idx.shape[1]))
    with H5MDWriter(tmp_path / "c.h5", dimension=3, xdmf=False) as writer:
        writer.write_checkpoint(wide)
    back = read_checkpoint_into(tmp_path / "c.h5", tight)
    assert back.neighbors.max_occupancy == back.neighbors.idx.shape[1] == idx.shape[1]
    np.testing.assert_array_equal(np.asarray(back.neighbors.idx), np.asarray(idx))


# ---------------------------------------------------------------- potentials
def test_the_public_energy_functions_infer_the_species_and_check_the_terms():
    """md.energy / forces_energy_virial defaulted to n_species = 1, which read every pair from the (0, 0) entry
    (-0.3203 for a 0-1 pair at r = sigma_01 = 1.5, where U = 0), took 2 charges for 3 particles (JAX clamps the
    gather) and raised a raw TypeError for a scalar box."""
    sig, eps = md.lorentz_berthelot([1.0, 2.0], [1.0, 1.0])
    params = md.MDParams.create(md.LennardJones.create(eps, sig), cutoff=md.Cutoff(4.0))
    R, box, species, idx = jnp.array([[0.0, 0, 0], [1.5, 0, 0]]), 10.0, jnp.array([0, 1]), md.brute_force_idx(2)
    assert float(md.energy(R, idx, box, species, params)) == pytest.approx(0.0, abs=1e-6)
    assert float(md.forces_energy_virial(R, idx, box, species, params)[1]) == pytest.approx(0.0, abs=1e-6)
    with pytest.raises(ParameterError, match=r"species must be in \[0, 0\] \(n_species = 1\)"):
        md.energy(R, idx, box, species, params, n_species=1)
    charges = md.MDParams.create(md.Coulomb.create([1.0, -1.0]), cutoff=md.Cutoff(4.0))
    R3 = jnp.array([[0.0, 0, 0], [1.5, 0, 0], [0, 1.5, 0]])
    with pytest.raises(ParameterError, match=r"Coulomb charge must have one value per particle, shape \(N,\) = \(3,\)"):
        md.energy(R3, md.brute_force_idx(3), box, jnp.zeros(3, int), charges)


def test_lorentz_berthelot_two_species_energy():
    with precision("float64"):
        sig, eps = md.lorentz_berthelot([1.0, 1.4], [1.0, 0.5])
        assert float(sig[0, 1]) == pytest.approx(1.2)
        assert float(eps[0, 1]) == pytest.approx(math.sqrt(0.5))
        lj = md.LennardJones.create(eps, sig)
        params = md.MDParams.create(lj, cutoff=md.Cutoff(4.0, "truncate"))
        R = jnp.array([[1.0, 1.0, 1.0], [2.3, 1.0, 1.0], [1.0, 2.5, 1.0]])
        st = md.init(R, 10.0, params, kT=1.0, species=[0, 1, 1], skin=None)
        u = lambda r, e, s: 4 * e * ((s / r) ** 12 - (s / r) ** 6)  # noqa: E731
        r13 = 1.5
        r23 = math.hypot(1.3, 1.5)
        ref = u(1.3, math.sqrt(0.5), 1.2) + u(r13, math.sqrt(0.5), 1.2) + u(r23, 0.5, 1.4)
        assert float(st.potential_energy) == pytest.approx(ref, rel=1e-12)


def test_tail_correction_matches_numerical_integral():
    with precision("float64"):
        rc, rho = 3.0, 0.8
        mie = md.Mie.create(1.0, 1.0, 10.0, 5.0)
        # Integrate in x = 1/r over (0, 1/rc]: no truncation of the slowly decaying tail.
        x = np.linspace(1e-9, 1 / rc, 200001)
        r = 1 / x
        pairs = pot.Pairs(0, 0, 0, 0, 1)
        u = np.asarray(mie.pair_energy(jnp.asarray(r * r), pairs))
        du = np.asarray(jax.vmap(jax.grad(lambda rr: mie.pair_energy(rr * rr, pairs)))(jnp.asarray(r)))
        N = 1000
        V = N / rho
        e, p = pot.tail_corrections((mie,), md.Cutoff(rc, "truncate", tail_correction=True), [N], V)
        e_num = 2 * math.pi * rho * np.trapezoid(r**2 * u * r**2, x)  # per particle; dr = -r^2 dx
        p_num = -2 * math.pi / 3 * rho**2 * np.trapezoid(r**3 * du * r**2, x)
        assert float(e) / N == pytest.approx(e_num, rel=1e-5)
        assert float(p) == pytest.approx(p_num, rel=1e-4)
        # 12-6 closed form (Allen & Tildesley): U/N = 8/3 pi rho [1/3 rc^-9 - rc^-3]
        e_lj, _ = pot.tail_corrections((md.LennardJones.create(),), md.Cutoff(rc, "truncate", tail_correction=True), [N], V)
        assert float(e_lj) / N == pytest.approx(8 / 3 * math.pi * rho * (rc**-9 / 3 - rc**-3), rel=1e-12)


@pytest.mark.parametrize("method", ["shifted_force", "reaction_field"])
def test_coulomb_cutoff_methods_vanish_at_rc(method):
    with precision("float64"):
        c = md.Coulomb.create(jnp.array([1.0, -2.0]), method=method, **(dict(dielectric_rf=1e9) if method == "reaction_field" else {}))
        pairs = pot.Pairs(0, 1, 0, 0, 1)
        rc = 2.0
        e = lambda r: c.pair_energy(r * r, pairs, rc)  # noqa: E731
        assert abs(float(e(rc))) < 1e-12
        if method == "shifted_force":
            assert abs(float(jax.grad(e)(rc))) < 1e-12
        else:  # conducting boundary (eps_rf -> inf): k_rf = 1/(2 rc^3)
            assert float(jax.grad(e)(rc)) == pytest.approx(-2.0 * (-1 / rc**2 + 2 * rc / (2 * rc**3)), abs=1e-6)
            # and at a finite eps_rf (Tironi et al. 1995), where the conducting limit alone let eps_rf go unread
            water = md.Coulomb.create(jnp.array([1.0, -2.0]), method=method, dielectric_rf=78.5)
            k_rf = (78.5 - 1.0) / ((2 * 78.5 + 1.0) * rc**3)
            hand = -2.0 * (1.0 + k_rf * 1.0 - (1 / rc + k_rf * rc**2))
            assert float(water.pair_energy(jnp.asarray(1.0), pairs, rc)) == pytest.approx(hand, rel=1e-12)
        # Far inside rc the plain Coulomb force dominates: F = k q1 q2 / r^2 to leading order.
        assert float(-jax.grad(e)(0.01)) == pytest.approx(-2.0 / 0.01**2, rel=1e-3)


def test_morse_and_gravity_shapes():
    with precision("float64"):
        m = md.Morse.create(2.0, 1.5, 1.2)
        pairs = pot.Pairs(0, 1, 0, 0, 1)
        assert float(m.pair_energy(jnp.asarray(1.44), pairs)) == pytest.approx(-2.0)
        # away from r0, where the width acts: D ((1 - exp(-a (r - r0)))^2 - 1) at r = 1.5 (at r0 any width gives -D)
        assert float(m.pair_energy(jnp.asarray(1.5**2), pairs)) == pytest.approx(2.0 * ((1 - math.exp(-1.5 * 0.3))**2 - 1), rel=1e-12)
        g = md.SoftenedGravity.create(jnp.array([2.0, 3.0]), 1.0, 0.1)
        assert float(g.pair_energy(jnp.asarray(4.0), pairs)) == pytest.approx(-6.0 / math.sqrt(4.01))


def test_mie_12_6_prefactor_is_4():
    assert float(md.mie_prefactor(12.0, 6.0)) == pytest.approx(4.0, rel=1e-6)


def test_bad_inputs_raise_parameter_error():
    with pytest.raises(ParameterError, match="epsilon"):
        md.LennardJones.create(-1.0)
    with pytest.raises(ParameterError, match="n \\(repulsive"):
        md.Mie.create(1.0, 1.0, 6.0, 6.0)
    with pytest.raises(ParameterError, match="mode"):
        md.Cutoff(2.5, "smooth")
    with pytest.raises(ParameterError, match="dt"):
        md.MDParams.create(md.LennardJones.create(), dt=0.0)
    with pytest.raises(ParameterError, match="integrator"):
        md.MDParams.create(md.LennardJones.create(), integrator="npt")
    with pytest.raises(ParameterError, match="box edge"):
        pos, box = md.fcc_lattice(2, 0.8442)
        md.init(pos, box, md.MDParams.create(md.LennardJones.create()), kT=1.0, skin=0.3)


# ---------------------------------------------------------------- gradients vs finite differences (float64)
def _fd(f, x, h):
    return (f(x + h) - f(x - h)) / (2 * h)


def test_grad_wrt_epsilon_sigma_through_nve_rollout():
    with precision("float64"):
        pos, box = _liquid(3, 0.8442, 0.05)
        base = md.MDParams.create(md.LennardJones.create(), dt=0.004, cutoff=md.Cutoff(2.5, "shift"))
        state = md.init(pos, box, base, kT=1.0, skin=None)

        @jax.jit  # one program for the value, one for the gradient
        def loss(eps, sig):
            p = md.MDParams.create(md.LennardJones(jnp.reshape(eps, (1, 1)), jnp.reshape(sig, (1, 1))), dt=0.004, cutoff=md.Cutoff(2.5, "shift"))
            out = rollout(md.step, state, p, 20, save_every=10)
            return md.kinetic_energy(out.state)

        def consistent(eps, sig):  # each trajectory from a state built with its own parameters
            p = md.MDParams.create(md.LennardJones.create(epsilon=eps, sigma=sig), dt=0.004, cutoff=md.Cutoff(2.5, "shift"))
            return float(md.kinetic_energy(rollout(md.step, md.init(pos, box, p, kT=1.0, skin=None), p, 20, save_every=10).state))

        # rollout recomputes the forces of the params it is given (MDState.with_params): the state built at eps = 1
        # gave d/d(eps, sigma) of a trajectory whose first half-kick used eps = 1's forces (0.8 % off at eps = 1.2;
        # the old finite differences, from the same stale start, agreed with it and could not see it)
        g_eps, g_sig = jax.jit(jax.grad(loss, argnums=(0, 1)))(1.2, 1.0)
        assert float(g_eps) == pytest.approx(_fd(lambda e: consistent(e, 1.0), 1.2, 1e-5), rel=1e-5)
        assert float(g_sig) == pytest.approx(_fd(lambda s: consistent(1.2, s), 1.0, 1e-5), rel=1e-5)
        # run() too: frame 0 and the NVE reference are those of the run's params, not init's
        p2 = md.MDParams.create(md.LennardJones.create(epsilon=2.0), dt=0.004, cutoff=md.Cutoff(2.5, "shift"))
        frames = run(md.step, state, p2, 10, save_every=5, progress=False).frames
        np.testing.assert_allclose(frames["observables/potential_energy"][0], 2.0 * float(state.potential_energy), rtol=1e-12)


def test_grad_wrt_mie_exponents_and_charges():
    with precision("float64"):
        pos, box = _liquid(3, 0.8442, 0.08)
        R, boxj = jnp.asarray(pos), jnp.asarray(box)
        N = R.shape[0]
        idx = system.brute_force_idx(N)
        sp = jnp.zeros(N, jnp.int32)
        q0 = jnp.asarray(np.random.default_rng(1).normal(0, 0.5, N))

        @jax.jit
        def u(n, m, q):
            mie = md.Mie(jnp.ones((1, 1)), jnp.ones((1, 1)), jnp.reshape(n, (1, 1)), jnp.reshape(m, (1, 1)))
            cou = md.Coulomb(q, jnp.asarray(1.0), jnp.asarray(78.5), "shifted_force")
            p = md.MDParams.create((mie, cou), cutoff=md.Cutoff(2.5, "truncate"))
            f, e, _ = system.forces_energy_virial(R, idx, boxj, sp, p)
            return e + 0.1 * jnp.sum(f[0] ** 2)  # energy and a force: second-order autodiff too

        gn, gm, gq = jax.jit(jax.grad(u, argnums=(0, 1, 2)))(12.0, 6.0, q0)
        assert float(gn) == pytest.approx(_fd(lambda n: float(u(n, 6.0, q0)), 12.0, 1e-5), rel=1e-6)
        assert float(gm) == pytest.approx(_fd(lambda m: float(u(12.0, m, q0)), 6.0, 1e-5), rel=1e-6)
        e3 = jnp.zeros(N).at[3].set(1.0)
        fd_q = _fd(lambda h: float(u(12.0, 6.0, q0 + h * e3)), 0.0, 1e-5)
        assert float(gq[3]) == pytest.approx(fd_q, rel=1e-6)


# ---------------------------------------------------------------- thermostats
@pytest.mark.parametrize("integrator", ["langevin", "nose_hoover"])
def test_thermostats_reach_target_temperature(integrator):
    pos, box = md.fcc_lattice(4, 0.8442)
    coupling = dict(gamma=2.0) if integrator == "langevin" else dict(tau=0.25)
    params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "shift"), integrator=integrator, kT=1.5, **coupling)
    state = md.init(pos, box, params, kT=0.5, skin=0.3, capacity_multiplier=1.5)
    res = run(md.step, state, params, 2000, save_every=50, frames_per_chunk=20)
    T = res.frames["observables/temperature"][20:]
    # 256 atoms: instantaneous T fluctuates by sqrt(2/(3N)) T ~ 5 %; the mean of 20 frames to ~3 %.
    assert np.mean(T) == pytest.approx(1.5, rel=0.05)
    if integrator == "nose_hoover":
        assert np.isfinite(float(md.nose_hoover_invariant(res.state, params)))


@pytest.mark.parametrize("integrator, names", [("nose_hoover", ("tau", "kT")), ("langevin", ("gamma", "kT"))])
def test_thermostat_parameter_gradients_match_finite_differences(integrator, names):
    """d KE / d (tau, kT) and d KE / d (gamma, kT) through a 20-step thermostatted rollout, float64, against
    central differences (a two-link chain, the shortest jax-md supports: the same gradient path in a smaller program).  tau is taken from the
    params at every step: jax-md's chain masses came from the tau frozen at init, so a changed tau was a no-op
    (the same trajectory, a gradient of exactly 0)."""
    import dataclasses

    with precision("float64"):
        pos, box = _liquid(3, 0.8442, 0.05)
        coupling = dict(gamma=2.0) if integrator == "langevin" else dict(tau=0.1, chain_length=2)
        base = md.MDParams.create(md.LennardJones.create(), dt=0.004, cutoff=md.Cutoff(2.5, "shift"),
                                  integrator=integrator, kT=1.0, **coupling)
        state = md.init(pos, box, base, kT=2.0, skin=None)

        # one jitted rollout of (state, params) for every run below (eager, the pieces compiled one by one)
        final = jax.jit(lambda s, p: rollout(md.step, s, p, 20, save_every=10).state)

        def loss(values):
            changed = dataclasses.replace(base, **{n: jnp.asarray(v) for n, v in zip(names, values)})
            return md.kinetic_energy(final(state, changed))

        # one program for the value and the gradient; the finite differences evaluate it too (its value only)
        value_and_grad = jax.jit(jax.value_and_grad(loss))
        x0 = [float(getattr(base, n)) for n in names]
        value, grads = value_and_grad(x0)
        for i, name in enumerate(names):
            h = 1e-5 * x0[i]
            fd = _fd(lambda v: float(value_and_grad([v if j == i else x for j, x in enumerate(x0)])[0]), x0[i], h)
            assert abs(float(grads[i])) > 1e-3 * float(value), name  # the parameter acts (tau's was exactly 0)
            assert float(grads[i]) == pytest.approx(fd, rel=1e-5), name
        if integrator == "nose_hoover":  # stepping a state with a changed tau is stepping one built with it
            changed = dataclasses.replace(base, tau=jnp.asarray(0.5, base.tau.dtype))  # base's dtype: the same program
            fresh = md.init(pos, box, changed, kT=2.0, skin=None)
            a = final(state, changed)
            b = final(fresh, changed)
            np.testing.assert_array_equal(np.asarray(a.velocity), np.asarray(b.velocity))
            # the chain masses are those of the run's kT and tau, Q_0 = dof kT tau^2, Q_i = kT tau^2 (Martyna et al.
            # 1996): stale and fresh states alike would pass the checks above with kT frozen in the masses
            # (20 steps, the same rollout program as above; the masses are rebuilt from the params every step)
            warm = dataclasses.replace(base, kT=jnp.asarray(1.7, base.kT.dtype))
            chain = final(state, warm).chain
            dof = 3 * pos.shape[0] - 3
            np.testing.assert_allclose(np.asarray(chain.mass), 1.7 * 0.1**2 * np.array([dof, 1.0]), rtol=1e-12)


def test_states_from_separate_inits_share_one_compilation():
    # The neighbour updater is a static field compared by value (PeriodicDisplacement), not a cached object.
    # Counted by traces, not by the jit's C++ cache size: once md.step has been jitted earlier in the process (by
    # test_velocity_verlet_step_matches_the_hand_formula when one worker runs this whole file), a fresh jit of it
    # keeps a second C++ entry even for the same state called twice, without tracing or compiling again (JAX 0.10.2)
    pos, box = md.fcc_lattice(4, 0.8442)
    params = md.MDParams.create(md.LennardJones.create(), dt=0.005, cutoff=md.Cutoff(2.5, "truncate"))
    a = md.init(pos, box, params, kT=1.0, seed=1)
    b = md.init(pos, box, params, kT=2.0, seed=2)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    traces = []

    def traced_step(state, params):
        traces.append(1)  # runs only while JAX traces
        return md.step(state, params)

    stepped = jax.jit(traced_step)
    stepped(a, params)
    stepped(b, params)
    assert len(traces) == 1
