"""sph.total_energy: the self-gravity pair potential, and no potential for gravity along a periodic axis."""

import dataclasses

import jax
import numpy as np

from particlejax.core import precision, replace
from particlejax.sph import Scene, step, total_energy
from particlejax.sph.cases import polytrope
from particlejax.sph.model import internal_energy


def test_total_energy_includes_the_softened_self_gravity_potential():
    # the total left out W = -G sum_{a<b} m_a m_b / sqrt(r^2 + eps^2), the potential of self_gravity's force: a star
    # started with a radial velocity field then kept KE + U + W to 1e-6 while total_energy() moved by up to 39 %
    with precision("float64"):
        state, params = polytrope(particles_across=6, damping=0.0)
        params = dataclasses.replace(params, dt=0.25 * params.dt)
        nf = state.config.n_fluid
        state = replace(state, velocity=state.velocity.at[:nf].set(0.25 * state.position[:nf]))
        m, G, eps = np.asarray(state.mass[:nf]), float(params.gravitational_constant), float(params.softening)

        def pair_potential(s):  # numpy: the pair sum over a < b
            x = np.asarray(s.position[:nf])
            r = np.sqrt(np.sum((x[:, None] - x[None]) ** 2, -1) + eps**2)
            a, b = np.triu_indices(nf, 1)
            return -G * np.sum(m[a] * m[b] / r[a, b])

        def by_hand(s):  # kinetic + internal + pair potential
            kinetic = 0.5 * np.sum(m * np.sum(np.asarray(s.velocity[:nf]) ** 2, -1))
            internal = float(np.sum(m * np.asarray(internal_energy(s.density[:nf], params, s.config))))
            return kinetic + internal + pair_potential(s)

        e0 = float(total_energy(state, params))
        np.testing.assert_allclose(e0, by_hand(state), rtol=1e-12)
        advance = jax.jit(lambda s: jax.lax.fori_loop(0, 100, lambda _, x: step(x, params), s))
        moved = advance(state)
        e1 = float(total_energy(moved, params))
        np.testing.assert_allclose(e1, by_hand(moved), rtol=1e-12)
        # conserved to the integrator's error (measured 3e-5 relative), while the pair potential itself changed
        assert abs(e1 - e0) < 1e-4 * abs(e0), (e0, e1)
        changed = abs(pair_potential(moved) - pair_potential(state))
        assert changed > 1e-2 * abs(e0), changed  # measured 0.76 |e0| (drift 3e-5): a total without W would move by this


def test_gravity_along_a_periodic_axis_has_no_potential():
    # the potential -m g.x used the wrapped position and jumped by m g L each time a column crossed the seam
    with precision("float64"):
        n, side = 10, 1.0
        scene = Scene(side / n, 2, h_factor=1.3, kernel="wendland", periodic=True, domain=([0, 0], [side, side]))
        scene.add_fluid_block([0, 0], [side, side])
        state, params = scene.build(sound_speed=10.0, reference_density=1.0, gravity=[2.0, 0.0], dt=0.003,
                                    expected_max_velocity=1.0)
        nf = state.config.n_fluid
        m = np.asarray(state.mass[:nf])
        run = jax.jit(lambda s: jax.lax.fori_loop(0, 100, lambda _, x: step(x, params), s))
        moved = run(state)
        assert float(np.max(moved.velocity[:nf, 0])) * float(moved.time) > 0.1 * side  # some columns wrapped
        for s in (state, moved):  # kinetic + internal only: the periodic body force does work, it has no potential
            kinetic = 0.5 * np.sum(m * np.sum(np.asarray(s.velocity[:nf]) ** 2, -1))
            internal = float(np.sum(m * np.asarray(internal_energy(s.density[:nf], params, s.config))))
            np.testing.assert_allclose(float(total_energy(s, params)), kinetic + internal, rtol=1e-12, atol=1e-12)


def test_gravity_across_a_periodic_axis_keeps_its_potential():
    # a channel periodic in x with walls in y: the driving x component has no potential, the y component does (-m g_y y);
    # dropping the whole potential as soon as any axis was periodic passed the fully periodic test above
    with precision("float64"):
        n, side, g = 10, 1.0, np.array([2.0, -9.81])
        scene = Scene(side / n, 2, h_factor=1.3, kernel="wendland", periodic=(True, False), domain=([0, 0], [side, side]))
        scene.add_fluid_block([0, 0], [side, 0.5 * side]).add_tank([0, 0], [side, side])
        state, params = scene.build(sound_speed=20.0, reference_density=1.0, alpha=0.1, gravity=g.tolist(), dt=0.0015,
                                    expected_max_velocity=1.0)
        nf = state.config.n_fluid
        m = np.asarray(state.mass[:nf])
        x = np.asarray(state.position[:nf])  # the coordinates total_energy's potential uses (world minus a constant)
        state = replace(state, velocity=state.velocity.at[:nf].set(np.stack([0.5 + 0.2 * x[:, 1], 0.1 * x[:, 0]], -1)))
        kinetic = 0.5 * np.sum(m * np.sum(np.asarray(state.velocity[:nf]) ** 2, -1))
        internal = float(np.sum(m * np.asarray(internal_energy(state.density[:nf], params, state.config))))
        potential = -np.sum(m * g[1] * x[:, 1])  # the y axis only; nearly all of the total here (5.0 of 5.13)
        np.testing.assert_allclose(float(total_energy(state, params)), kinetic + internal + potential, rtol=1e-12)


def test_artificial_viscosity_acts_on_approaching_pairs_only():
    # Monaghan's Pi_ab is zero where v_ab . r_ab >= 0: a block expanding uniformly (every pair separating) must step
    # exactly as without it, a contracting one must not (a mutation applying it to receding pairs passed every
    # physics test; only the native-vs-XLA comparison caught it)
    with precision("float64"):
        n, side = 8, 1.0
        scene = Scene(side / n, 2, h_factor=1.3, kernel="wendland", periodic=False, domain=([-1, -1], [2, 2]))
        scene.add_fluid_block([0, 0], [side, side])
        state, params = scene.build(sound_speed=10.0, reference_density=1.0, alpha=0.1, dt=1e-3, use_gravity=False,
                                    expected_max_velocity=1.0)
        nf = state.config.n_fluid
        centre = state.position[:nf].mean(0)
        one = jax.jit(step)
        for rate, same in ((0.5, True), (-0.5, False)):
            s = replace(state, velocity=state.velocity.at[:nf].set(rate * (state.position[:nf] - centre)))
            with_av = np.asarray(one(s, params).velocity[:nf])
            without = np.asarray(one(s, dataclasses.replace(params, alpha=params.alpha * 0.0)).velocity[:nf])
            gap = float(np.max(np.abs(with_av - without)))
            assert (gap < 1e-14) if same else (gap > 1e-6), (rate, gap)
