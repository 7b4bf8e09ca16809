"""Parallel bonds (Potyondy & Cundall 2004): breakage at the analytic load, beam statics, no force after breakage,
critical time step, validation, gradients.  Analytic tests run in float64 (a float32 position of 1.0 has a
resolution of 1.2e-7, which would bias a 1e-7 increment per step by 20%)."""

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.core.precision import precision
from particlejax.core.runner import rollout, run
from particlejax.dem.bonds import bond_forces, section
from particlejax.dem.step import compute_forces

R = 0.5
STEPS = 1200
DT = 1e-5
K_N, K_S = 1e6, 4e5  # per area
SIGMA_C, TAU_C = 1e3, 1.5e3


def _params(dim, tensile=SIGMA_C, shear=TAU_C, gravity=None, local_damping=0.0):
    contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, gravity=gravity or (0.0,) * dim,
                                       local_damping=local_damping)
    bond = dem.ParallelBond.create(normal_stiffness=K_N, shear_stiffness=K_S, tensile_strength=tensile, shear_strength=shear)
    return dem.DEMParams(contact, bond=bond)


def test_bond_parameters_on_a_state_without_bonds_are_refused():
    """They were accepted and ignored: the particles moved apart freely."""
    params = _params(3)
    state = dem.init(np.array([[0.0, 0, 0], [2 * R, 0, 0]]), R, params, dt=DT, rotation=True, box=[6.0] * 3, origin=[-3.0] * 3)
    with pytest.raises(ParameterError, match=r"the parameters carry a ParallelBond, but the state has no bonds, so it would be ignored.*bond_contacts"):
        run(dem.step, state, params, 10, save_every=10)


def _pair(dim, params, velocity_2, spin_1=None, spin_2=None, fixed=(True, True), local_damping=False, dt=DT):
    x = np.zeros((2, dim))
    x[1, 0] = 2 * R
    v = np.zeros((2, dim))
    v[1] = velocity_2
    spin = np.zeros((2, 3)) if dim == 3 else np.zeros(2)
    if spin_1 is not None:
        spin[0] = spin_1
    if spin_2 is not None:
        spin[1] = spin_2
    state = dem.init(x, R, params, dt=dt, velocity=v, angular_velocity=spin, fixed=list(fixed), rotation=True,
                     box=[6.0] * dim, origin=[-3.0] * dim, local_damping=local_damping)
    return dem.bond_contacts(state, params, gap=0.0)


def _advance(state, params, n=STEPS):
    # one compiled chunk shape (4 frames of STEPS / 4) for every run of a scene
    return run(dem.step, state, params, n, save_every=STEPS // 4, frames_per_chunk=4).state


def _at_rest(state):
    """Same configuration, zero velocities: compute_forces then adds no increment and shows the stored loads."""
    return dataclasses.replace(state, velocity=jnp.zeros_like(state.velocity), angular_velocity=jnp.zeros_like(state.angular_velocity),
                               acceleration=None if state.acceleration is None else jnp.zeros_like(state.acceleration),
                               angular_acceleration=None if state.angular_acceleration is None else jnp.zeros_like(state.angular_acceleration))


@pytest.mark.parametrize("dim", [2, 3])
def test_pulled_pair_breaks_at_the_analytic_force_and_carries_nothing_after(dim):
    with precision("float64"):
        params = _params(dim)
        speed = 0.1  # 1e-6 per step: sigma_c / k_n = 1e-3 is reached after 1000 steps
        state = _pair(dim, params, [speed] + [0.0] * (dim - 1))
        _, area, _, _ = section(params.bond, jnp.asarray(R), jnp.asarray(R), dim)
        area = float(area)
        out = _advance(state, params)
        b = out.bonds
        assert not bool(b.intact[0]) and int(b.broken_mode[0]) == 1, "the bond should break in tension"
        k = int(b.broken_step[0])
        # Step k is the first whose force k * increment reaches sigma_c A; the bond carried
        # (k - 1) * increment on the step before: within one increment (1e-3 here) of the strength.
        increment = K_N * area * speed * DT
        assert (k - 1) * increment <= SIGMA_C * area * (1 + 1e-9) and SIGMA_C * area <= k * increment * (1 + 1e-9)
        assert abs(k - SIGMA_C / (K_N * speed * DT)) <= 1
        # After breakage: no bond force, whatever the separation (tension or the original distance).
        for shift in (0.0, 5e-4):
            back = _at_rest(dataclasses.replace(out, position=state.position.at[1, 0].add(shift)))
            r = compute_forces(back, params)
            np.testing.assert_array_equal(np.asarray(r.force), 0.0)
            np.testing.assert_array_equal(np.asarray(r.torque), 0.0)
        frames = run(dem.step, state, params, STEPS, save_every=STEPS // 4, frames_per_chunk=4).frames  # same compiled chunk
        np.testing.assert_array_equal(frames["observables/bonds_intact"], [1, 1, 1, 1, 0])  # breaks at step 1000
        np.testing.assert_array_equal(frames["observables/bonds_broken_tensile"], [0, 0, 0, 0, 1])


@pytest.mark.parametrize("dim", [2, 3])
def test_pure_bending_and_twist_match_beam_theory(dim):
    """Opposite spins omega: relative rotation theta = 2 omega t, M = E I theta / L with E = k_n L (no shear)."""
    with precision("float64"):
        params = _params(dim, tensile=np.inf, shear=np.inf)
        omega = 1e-2
        axis = [0.0, 0.0, 1.0] if dim == 3 else None
        s1 = -omega * np.array(axis) if dim == 3 else -omega
        s2 = omega * np.array(axis) if dim == 3 else omega
        out = _advance(_pair(dim, params, [0.0] * dim, s1, s2), params)
        r_b, area, inertia, polar = (float(v) for v in section(params.bond, jnp.asarray(R), jnp.asarray(R), dim))
        theta = 2 * omega * STEPS * DT
        length = 2 * R
        e_mod = K_N * length
        torque = np.asarray(compute_forces(out, params).torque)  # at the final positions (+ the last move's increment)
        bend_1 = torque[0, 2] if dim == 3 else torque[0]
        np.testing.assert_allclose(bend_1, e_mod * inertia * theta / length, rtol=1e-6)
        np.testing.assert_allclose(torque[1], -torque[0], rtol=1e-9)
        np.testing.assert_allclose(np.asarray(out.bonds.shear_force), 0.0, atol=1e-9 * K_S * area * length * theta)
        if dim == 3:  # twist about the bond axis: M_t = G J theta / L with G = k_s L
            s1, s2 = -omega * np.array([1.0, 0, 0]), omega * np.array([1.0, 0, 0])
            out = _advance(_pair(dim, params, [0.0] * dim, s1, s2), params)
            torque = np.asarray(compute_forces(out, params).torque)  # at the final positions (+ the last move's increment)
            np.testing.assert_allclose(torque[0, 0], K_S * length * polar * theta / length, rtol=1e-6)


@pytest.mark.parametrize("dim", [2, 3])
def test_shear_of_a_bonded_pair(dim):
    """Transverse displacement delta without rotation: F_s = k_s A delta = G A delta / L, moment F_s L / 2 on each."""
    with precision("float64"):
        params = _params(dim, tensile=np.inf, shear=np.inf)
        speed = 1e-2
        out = _advance(_pair(dim, params, [0.0, speed] + [0.0] * (dim - 2)), params)
        _, area, _, _ = (float(v) for v in section(params.bond, jnp.asarray(R), jnp.asarray(R), dim))
        delta = speed * STEPS * DT
        r = compute_forces(out, params)  # at the final positions: the stored shear + the last move's increment
        force = np.asarray(r.force)
        np.testing.assert_allclose(force[0, 1], K_S * area * delta, rtol=1e-6)
        torque = np.asarray(r.torque)
        t1 = torque[0, 2] if dim == 3 else torque[0]
        np.testing.assert_allclose(t1, K_S * area * delta * R, rtol=1e-4)  # arm R (1e-4: the arm tilts by delta / L)


@pytest.mark.parametrize("dim, axis, mode", [(2, None, 1), (3, 2, 1), (3, 0, 2)], ids=["bend-2d", "bend-3d", "twist-3d"])
def test_a_bond_breaks_under_a_moment_at_the_analytic_rotation(dim, axis, mode):
    """Opposite spins omega, no force: at theta = 2 omega k dt the bending stress k_n I theta R_b / I (spin about z)
    reaches sigma_c, or in 3D the twisting stress k_s J theta R_b / J (spin about the bond axis x) reaches tau_c.
    Every other breakage test pulls or shears: the moment terms of both criteria were never exercised."""
    with precision("float64"):
        params = _params(dim)
        r_b = float(section(params.bond, jnp.asarray(R), jnp.asarray(R), dim)[0])
        strength, stiffness, omega = (SIGMA_C, K_N, 0.09) if mode == 1 else (TAU_C, K_S, 0.33)  # 1111 or 1136 steps < STEPS
        spin = omega * np.eye(3)[axis] if dim == 3 else omega
        out = _advance(_pair(dim, params, [0.0] * dim, -spin, spin), params)
        b = out.bonds
        assert int(b.broken_mode[0]) == mode, f"expected broken_mode {mode}, got {int(b.broken_mode[0])}"
        # the stress grows by stiffness * 2 omega dt * R_b per step: the first step at or past the strength
        steps = strength / (stiffness * 2 * omega * DT * r_b)
        assert abs(int(b.broken_step[0]) - steps) <= 1, (int(b.broken_step[0]), steps)


def test_shear_failure_at_the_shear_strength():
    with precision("float64"):
        params = _params(2, tensile=np.inf, shear=TAU_C)
        speed = 0.2  # K_S * speed * DT = 0.8 Pa per step: tau_c after ~1875 steps
        state = _pair(2, params, [0.0, speed])
        out = _advance(state, params, 2400)
        b = out.bonds
        assert int(b.broken_mode[0]) == 2
        assert abs(int(b.broken_step[0]) - TAU_C / (K_S * speed * DT)) <= 2


def test_cantilever_under_a_tip_load():
    """Particle 1 clamped, particle 2 loaded by its weight P: the bond's closed-form statics (module doc):
    tip rotation P L / (2 k_n I) = P L^2 / (2 E I) (Euler-Bernoulli), deflection P/(k_s A) + P L^2/(4 k_n I)."""
    with precision("float64"):
        g = 50.0
        params = _params(2, tensile=np.inf, shear=np.inf, gravity=(0.0, -g), local_damping=0.7)
        state = _pair(2, params, [0.0, 0.0], fixed=(True, False), local_damping=True, dt=2e-4)  # crit 1.2e-3
        out = _advance(state, params, 4800)
        _, area, inertia, _ = (float(v) for v in section(params.bond, jnp.asarray(R), jnp.asarray(R), 2))
        load = float(state.mass[1]) * g
        length = 2 * R
        rotation_ref = -load * length / (2 * K_N * inertia)
        deflection_ref = -(load / (K_S * area) + load * length**2 / (4 * K_N * inertia))
        deflection = float(out.position[1, 1] - state.position[1, 1])
        # the rotation is the integral of the spin: read it from the stored bending moment
        rotation = float(out.bonds.bend_moment[0, 0]) / (K_N * inertia)
        assert abs(float(out.velocity[1, 1])) < 1e-6 * abs(deflection_ref) / 2e-4, "not yet static"
        np.testing.assert_allclose(rotation, rotation_ref, rtol=2e-3)
        np.testing.assert_allclose(deflection, deflection_ref, rtol=2e-3)


def test_critical_time_step_accounts_for_bond_stiffness():
    with precision("float64"):
        params = _params(3, tensile=np.inf, shear=np.inf)
        free = _pair(3, params, [0.0, 0.0, 0.0], fixed=(False, False))
        crit = float(dem.critical_time_step(free, params))
        assert crit < float(dem.critical_time_step(free, params.contact))
        # Exact: largest eigenvalue of M^-1 K for the 12 degrees of freedom (translations, rotations).
        def generalized_force(q):
            x, theta = q[:6].reshape(2, 3), q[6:].reshape(2, 3)
            # small displacements and rotations applied through one step's increments
            s = dataclasses.replace(free, velocity=x / free.dt, angular_velocity=theta / free.dt,
                                    acceleration=jnp.zeros_like(x), angular_acceleration=jnp.zeros_like(theta))
            s = dataclasses.replace(s, position=free.position + x)
            r = compute_forces(s, params)
            return jnp.concatenate([r.force.ravel(), r.torque.ravel()])

        stiffness = -np.asarray(jax.jacfwd(generalized_force)(jnp.zeros(12)))
        masses = np.concatenate([np.repeat(np.asarray(free.mass), 3), np.repeat(np.asarray(free.inertia), 3)])
        scaled = stiffness / np.sqrt(np.outer(masses, masses))
        lam = np.max(np.linalg.eigvalsh(0.5 * (scaled + scaled.T)))
        exact = 2.0 / math.sqrt(lam)
        assert 0.3 * exact <= crit <= exact * (1 + 1e-9), (crit, exact)
        with pytest.raises(ParameterError, match="critical time step"):
            dem.bond_contacts(dataclasses.replace(free, bonds=None, dt=jnp.asarray(1.01 * crit / 0.3)), params)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: dem.ParallelBond.create(1e6, 1e5, radius_multiplier=0.0), r"radius_multiplier must be in \(0"),
        (lambda: dem.ParallelBond.create(1e6, 1e5, radius_multiplier=-1.0), r"radius_multiplier must be in \(0"),
        (lambda: dem.ParallelBond.create(1e6, 1e5, tensile_strength=-1.0), r"tensile_strength must be in \[0"),
        (lambda: dem.ParallelBond.create(1e6, 1e5, shear_strength=-1.0), r"shear_strength must be in \[0"),
        (lambda: dem.ParallelBond.create(0.0, 1e5), r"normal_stiffness \(per area\) must be in \(0"),
        (lambda: dem.ParallelBond.create(1e6, -1.0), r"shear_stiffness \(per area\) must be in \[0"),
    ],
)
def test_bad_bond_parameters_are_refused(make, match):
    with pytest.raises(ParameterError, match=match):
        make()


def test_bond_contacts_validates_its_input():
    params = _params(2)
    box = dict(box=[6.0, 6.0], origin=[-3.0, -3.0])  # the grid of _pair: no new compilation
    state = dem.init([[0.0, 0.0], [1.0, 0.0]], R, params.contact, dt=DT, rotation=True, **box)
    with pytest.raises(ParameterError, match="DEMParams"):
        dem.bond_contacts(state, params.contact)
    with pytest.raises(ParameterError, match=r"gap must be in \[0"):
        dem.bond_contacts(state, params, gap=-1.0)
    with pytest.raises(ParameterError, match="pairs must be"):
        dem.bond_contacts(state, params, pairs=[[0, 0]])
    assert dem.bond_contacts(state, params).bonds.count == 1
    far = dem.init([[0.0, 0.0], [1.05, 0.0]], R, params.contact, dt=DT, rotation=True, **box)
    assert dem.bond_contacts(far, params, gap=0.0).bonds.count == 0
    assert dem.bond_contacts(far, params, gap=0.06).bonds.count == 1


def test_bond_stiffness_gradients_match_finite_differences():
    """At lambda = 0.8 the first stored shear is exactly 0 (at lambda = 1 it rounded to -2e-17), where the tangent-plane
    rotation had a zero Jacobian and dropped d shear / d k_s (1.2 % off) and d / d lambda (5e-4 off)."""
    with precision("float64"):
        params = _params(2, tensile=np.inf, shear=np.inf)
        params = dataclasses.replace(params, bond=dataclasses.replace(params.bond, radius_multiplier=jnp.asarray(0.8)))
        state = _pair(2, params, [0.3, 0.2], spin_2=0.5, fixed=(True, False))

        def objective(p):
            s = rollout(dem.step, state, p, 200, save_every=20).state
            return s.position[1, 0] + s.position[1, 1] + 0.1 * s.angular_velocity[1]

        objective = jax.jit(objective)
        grad = jax.grad(objective)(params).bond
        for name in ("normal_stiffness", "shear_stiffness", "radius_multiplier"):
            value = getattr(params.bond, name)
            h = 1e-6 * float(value)
            shifted = lambda d: dataclasses.replace(params, bond=dataclasses.replace(params.bond, **{name: value + d}))  # noqa: E731
            fd = (float(objective(shifted(h))) - float(objective(shifted(-h)))) / (2 * h)
            assert fd != 0.0
            np.testing.assert_allclose(float(getattr(grad, name)), fd, rtol=1e-5, err_msg=name)


def test_a_3d_bond_turned_rigidly_about_its_axis_carries_its_shear_load_round():
    """The stored shear force was only projected onto the tangent plane: a pair sheared along +y and then turned
    rigidly by 90 degrees about the bond axis kept its force along +y (PFC's twirl turns it to +z).  The stored
    bending moment (here bent about +z) turns with it, to -y."""
    with precision("float64"):
        params = _params(3, tensile=np.inf, shear=np.inf)
        # both fixed: particle 2 slides along +y, and opposite spins about z (no relative surface motion) bend the bond
        bend_spin = np.array([0.0, 0.0, 1e-2])
        state = _pair(3, params, [0.0, 0.1, 0.0], spin_1=-bend_spin, spin_2=bend_spin)
        state = jax.jit(lambda s: dem.step.advance(s, params, 100))(state)
        shear = np.asarray(state.bonds.shear_force[:, 0])
        assert shear[1] > 0 and abs(shear[2]) < 1e-12 * shear[1]
        bend = np.asarray(state.bonds.bend_moment[:, 0])
        assert bend[2] > 0 and np.all(np.abs(bend[:2]) < 1e-12 * bend[2])
        axis = np.array(state.position[1] - state.position[0])
        axis /= np.linalg.norm(axis)
        spin = 10.0  # rad/s about the axis
        n_turn = int(round(0.5 * np.pi / (spin * DT)))
        state = dataclasses.replace(state, velocity=jnp.zeros_like(state.velocity),
                                    angular_velocity=jnp.asarray(np.stack([spin * axis, spin * axis])))
        state = jax.jit(lambda s: dem.step.advance(s, params, n_turn))(state)
        turned = np.asarray(state.bonds.shear_force[:, 0])
        angle = n_turn * DT * spin  # the turn the pair made
        expected = np.linalg.norm(shear) * np.array([0.0, np.cos(angle), np.sin(angle)])
        np.testing.assert_allclose(turned, expected, atol=1e-4 * np.linalg.norm(shear))
        # +z turned by +angle about x is (0, -sin, cos); no relative spin in the turn, so no new bending increment
        expected = np.linalg.norm(bend) * np.array([0.0, -np.sin(angle), np.cos(angle)])
        np.testing.assert_allclose(np.asarray(state.bonds.bend_moment[:, 0]), expected, atol=1e-4 * np.linalg.norm(bend))


def _turn_bond(state, bond, n, positions=None):
    """n force passes of bond_forces alone (no motion integrated), the bonds carried from each to the next; the
    position of particle 2 at pass i is positions(i) when given.  Cheaper to compile than dem.step."""
    def one(i, bonds):
        s = dataclasses.replace(state, bonds=bonds)
        if positions is not None:
            s = dataclasses.replace(s, position=s.position.at[1].set(positions(i)))
        return bond_forces(s, bond)[2]

    return jax.jit(lambda b: jax.lax.fori_loop(1, n + 1, one, b))(state.bonds)


def test_a_3d_bond_shear_turns_by_the_mean_spin_of_the_pair_about_its_axis():
    """Only particle 2 spins about the bond axis: the stored shear turns by the pair's mean spin (module doc,
    PFC's twirl), i.e. half of particle 2's turn -- not by particle 1's spin alone (0) nor by particle 2's (all)."""
    with precision("float64"):
        params = _params(3, tensile=np.inf, shear=np.inf)
        state = _at_rest(_pair(3, params, [0.0, 0.0, 0.0]))
        load = 1.0
        loaded = dataclasses.replace(state.bonds, shear_force=state.bonds.shear_force.at[1, 0].set(load))  # along +y
        state = dataclasses.replace(state, bonds=loaded,
                                    angular_velocity=jnp.asarray([[0.0, 0.0, 0.0], [100.0, 0.0, 0.0]]))  # axis x
        n_turn = 1571  # particle 2 turns by 100 rad/s * n_turn * DT = pi / 2
        turned = np.asarray(_turn_bond(state, params.bond, n_turn).shear_force[:, 0])
        half = 0.5 * 100.0 * n_turn * DT
        # spin about the axis moves no contact point (arms along it): the shear is only turned, exactly per step
        np.testing.assert_allclose(turned, load * np.array([0.0, np.cos(half), np.sin(half)]), atol=1e-9 * load)


def test_a_2d_bond_turned_rigidly_by_a_large_angle_keeps_its_shear_magnitude():
    """The stored shear is rotated into each new tangent direction with its magnitude kept: a projection alone
    shrinks it by cos(dphi) per pass (4 % over 30 passes of 3 degrees).  Particle 2 is carried round particle 1
    by 90 degrees at rest: no relative surface motion, as in a rigid turn, so no increment either."""
    with precision("float64"):
        params = _params(2, tensile=np.inf, shear=np.inf)
        state = _at_rest(_pair(2, params, [0.0, 0.0]))
        load = 1.0
        loaded = dataclasses.replace(state.bonds, shear_force=state.bonds.shear_force.at[1, 0].set(load))  # along +y
        state = dataclasses.replace(state, bonds=loaded)
        n, step = 30, 0.5 * np.pi / 30
        turned = _turn_bond(state, params.bond, n, lambda i: 2 * R * jnp.stack([jnp.cos(i * step), jnp.sin(i * step)]))
        # +y (the tangent at normal +x) turned by 90 degrees is -x, of the same magnitude (to rounding)
        np.testing.assert_allclose(np.asarray(turned.shear_force[:, 0]), [-load, 0.0], atol=1e-9 * load)


def test_bond_pairs_must_be_distinct_whole_indices():
    """pairs = [[0, 1], [1, 0], [0, 1]] made three stacked bonds (three times the stiffness), [[0.7, 1.2]] was
    truncated to [[0, 1]]: both refused (make_bonds is not reached, nothing is compiled)."""
    params = _params(2)
    box = dict(box=[6.0, 6.0], origin=[-3.0, -3.0])
    state = dem.init([[0.0, 0.0], [1.0, 0.0]], R, params.contact, dt=DT, rotation=True, **box)
    with pytest.raises(ParameterError, match=r"pairs must not repeat a pair: \[1, 0\] \(row 1\) bonds the same particles as row 0"):
        dem.bond_contacts(state, params, pairs=[[0, 1], [1, 0], [0, 1]])
    with pytest.raises(ParameterError, match=r"pairs must be whole particle indices; got \[\[0.7, 1.2\]\]"):
        dem.bond_contacts(state, params, pairs=[[0.7, 1.2]])
    assert dem.bond_contacts(state, params, pairs=np.array([[1.0, 0.0]])).bonds.count == 1


def test_bond_contacts_finds_a_pair_that_approached_since_the_last_list_rebuild():
    """gap <= skin was read off the state's neighbour list, which is up to skin/2 per particle out of date: two discs
    that each moved 0.09 < skin/2 = 0.1 towards each other (gap 0.25 -> 0.07) got no bond at gap = 0.1."""
    with precision("float64"):
        params = _params(2)
        state = dem.init(np.array([[0.0, 0.0], [2 * R + 0.25, 0.0]]), R, params, dt=1e-3, skin=0.2, rotation=True,
                         velocity=np.array([[0.9, 0.0], [-0.9, 0.0]]), box=[6.0, 6.0], origin=[-3.0, -3.0])
        step = jax.jit(dem.step)  # one compiled step: 100 eager calls cost ~0.8 s each on a 2-core CPU
        for _ in range(100):
            state = step(state, params.contact)
        gap = float(jnp.linalg.norm(state.position[1] - state.position[0])) - 2 * R
        assert 0.06 < gap < 0.08
        assert dem.bond_contacts(state, params, gap=0.1, allow_unstable_dt=True).bonds.count == 1


def test_a_bond_made_on_a_sliding_pair_carries_only_the_shear_of_the_motion_since_bonding():
    """The first force pass after bond_contacts added k_s A v dt of the motion that brought the pair there (before
    the bond existed), an offset the bond kept for good; now the shear is k_s A u_t with u_t the tangential
    displacement since bonding, at each force pass (0 at the bonding positions)."""
    with precision("float64"):
        params = _params(2)
        speed = 0.3
        state = dem.init(np.array([[0.0, 0.0], [2 * R, 0.0]]), R, params, dt=DT, rotation=True, fixed=[True, True],
                         velocity=np.array([[0.0, 0.0], [0.0, speed]]), box=[6.0, 6.0], origin=[-3.0, -3.0])
        step = jax.jit(dem.step)  # compiled once per pytree structure (contact only, then with the bond)
        for _ in range(10):  # sliding before it is bonded
            state = step(state, params.contact)
        state = dem.bond_contacts(state, params, gap=1e-6)
        start = float(state.position[1, 1])
        area = 2 * R  # 2D: unit-thickness slab of width 2 R
        for _ in range(3):
            state = step(state, params)
            # the force pass of this step ran at the positions before its move
            displacement = float(state.position[1, 1] - speed * DT) - start
            np.testing.assert_allclose(float(state.bonds.shear_force[1, 0]), K_S * area * displacement, atol=1e-9)


def test_bond_table_reports_the_shear_at_the_current_positions_like_the_normal_force():
    """bond_table gave the normal force at the current positions but the stored shear of the last force pass, one
    move behind (and analysis.contact_list evaluates contacts at the current positions)."""
    from particlejax.dem import analysis
    from particlejax.dem.bonds import bond_table

    with precision("float64"):
        params = _params(2, tensile=np.inf, shear=np.inf)
        speed = 0.3
        state = _pair(2, params, [0.0, speed])
        start = float(state.position[1, 1])
        step = jax.jit(dem.step)
        for _ in range(5):
            state = step(state, params)
        area = 2 * R
        expected = K_S * area * (float(state.position[1, 1]) - start)
        assert float(bond_table(state, params)["shear_force"][0, 1]) == pytest.approx(expected, rel=1e-9)
        assert float(analysis.bond_list(state, params)["shear_force"][0, 1]) == pytest.approx(-expected, rel=1e-9)
