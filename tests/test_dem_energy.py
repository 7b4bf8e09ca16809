"""dem.energy: the shear spring term of each contact law, and gravity in a periodic box."""

import dataclasses

import jax.numpy as jnp
import numpy as np

from particlejax import dem
from particlejax.core import precision


def _sheared_pair_on_floor(params):
    """Two spheres R = 1 cm overlapping each other by 1e-4 m, the lower one the floor by 2e-4 m, with hand-set shear
    forces: (0.3, 0, 0) N on particle 0 from particle 1 (and its opposite), (0, 0.2, 0) N on particle 0 from the floor."""
    radius = 0.01
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    state = dem.init([[0.0, 0.0, radius - 2e-4], [0.0, 0.0, 3 * radius - 3e-4]], radius, params, dt=1e-7, walls=floor,
                     density=2500.0, friction=True, max_initial_overlap=0.1)
    idx = np.asarray(state.neighbors.idx)
    shear = np.zeros(state.shear.shape)
    shear[0, 0, list(idx[0]).index(1)] = 0.3
    shear[0, 1, list(idx[1]).index(0)] = -0.3
    wall_shear = np.zeros(state.wall_shear.shape)
    wall_shear[1, 0, 0] = 0.2
    return radius, dataclasses.replace(state, shear=jnp.asarray(shear, state.shear.dtype),
                                       wall_shear=jnp.asarray(wall_shear, state.wall_shear.dtype))


def test_shear_spring_energy_is_counted_for_both_contact_laws():
    """|F_t|^2 / (2 k_s) per contact; for Hertz-Mindlin k_s = 4 G a / (2 - nu), a = sqrt(R* u). The Hertz term was
    left out: an undamped sticking oblique Hertz impact lost 8 % of its total energy mid-contact (1 % with it)."""
    with precision("float64"):
        g, nu = 1e7, 0.3
        hertz = dem.HertzMindlin.create(g, nu, friction=10.0, gravity=(0.0, 0.0, 0.0))
        radius, state = _sheared_pair_on_floor(hertz)
        k_pair = 4 * g * np.sqrt(0.5 * radius * 1e-4) / (2 - nu)  # R* = R/2 for the pair, R for the floor
        k_wall = 4 * g * np.sqrt(radius * 2e-4) / (2 - nu)
        hand = 0.3**2 / (2 * k_pair) + 0.2**2 / (2 * k_wall)
        unsheared = dataclasses.replace(state, shear=0 * state.shear, wall_shear=0 * state.wall_shear)
        stored = float(dem.energy(state, hertz)["elastic"] - dem.energy(unsheared, hertz)["elastic"])
        np.testing.assert_allclose(stored, hand, rtol=1e-6)  # overlaps as placed (float64 positions)
        linear = dem.LinearContact.create(normal_stiffness=1e5, shear_stiffness=3e4, friction=0.5, gravity=(0.0, 0.0, 0.0))
        _, state = _sheared_pair_on_floor(linear)
        unsheared = dataclasses.replace(state, shear=0 * state.shear, wall_shear=0 * state.wall_shear)
        stored = float(dem.energy(state, linear)["elastic"] - dem.energy(unsheared, linear)["elastic"])
        np.testing.assert_allclose(stored, (0.3**2 + 0.2**2) / (2 * 3e4), rtol=1e-12)


def test_gravity_has_no_potential_in_a_periodic_box():
    """-m g.x of the wrapped position jumped by m g L when a falling sphere crossed the periodic boundary (total 53.4
    -> 94.5 in a 1 m box, the jump m g L = 41.1)."""
    with precision("float64"):
        params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -9.81))
        kw = dict(dt=1e-4, periodic=True, box=1.0, origin=(0.0, 0.0, 0.0), velocity=[[0.0, 0.0, -3.0]] * 2)
        near_bottom = dem.init([[0.2, 0.5, 1e-3], [0.7, 0.5, 0.5]], 0.05, params, **kw)
        wrapped = dem.init([[0.2, 0.5, 1.0 - 1e-3], [0.7, 0.5, 0.5]], 0.05, params, **kw)  # the same sphere a moment later
        e0, e1 = dem.energy(near_bottom, params), dem.energy(wrapped, params)
        assert float(e0["gravitational"]) == 0.0 == float(e1["gravitational"])
        np.testing.assert_allclose(float(e1["total"]), float(e0["total"]), rtol=1e-12)
        free = dem.init([[0.2, 0.5, 0.5]], 0.05, params, dt=1e-4)  # not periodic: -m g z as before
        np.testing.assert_allclose(float(dem.energy(free, params)["gravitational"]),
                                   float(free.mass[0]) * 9.81 * 0.5, rtol=1e-12)
