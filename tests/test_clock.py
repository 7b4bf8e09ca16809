"""The simulated clock (particlejax.core.clock): a compensated sum, so long float32 runs keep their time.

A plain float32 ``time + dt`` per step loses the low-order bits of every add: 2e6 steps of dt = 5e-7 ended at
0.98136 s instead of 1 s, and a step smaller than half an ulp of the time does not move the clock at all.  Each
method's step must carry the Kahan compensation (``time_error``).
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import clock, replace
from particlejax.core.runner import run


def test_the_compensated_clock_matches_the_exact_sum_where_the_plain_one_drifts():
    def total(dt, n, compensated):
        def body(carry, _):
            t, e = clock.advance(carry[0], carry[1] if compensated else None, dt)
            return (t, carry[1] if e is None else e), None

        return float(jax.jit(lambda: jax.lax.scan(body, (jnp.zeros(()), jnp.zeros(())), None, length=n)[0][0])())

    n = 2_000_000
    assert abs(total(5e-7, n, False) - 1.0) > 1e-2  # the plain float32 sum: 0.98136
    # compensated: within a few roundings of 1.0 (float32 ulp(1) = 1.2e-7; dt itself is rounded to float32)
    assert total(5e-7, n, True) == pytest.approx(n * float(np.float32(5e-7)), abs=3e-7)
    t, e = clock.advance_repeated(jnp.zeros(()), jnp.zeros(()), 5e-7, 40)  # the native kernels' multi-step clock
    t1, e1 = jnp.zeros(()), jnp.zeros(())
    for _ in range(40):
        t1, e1 = clock.advance(t1, e1, 5e-7)
    assert float(t) == float(t1) and float(e) == float(e1)


def _below_half_an_ulp(time):
    """A step below half an ulp of ``time`` (float32): a plain add leaves the clock where it is."""
    return 0.3 * float(np.spacing(np.float32(time)))


def test_dem_runs_keep_their_time_over_many_steps():
    params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0))
    state = dem.init([[0.0, 0.0]], 0.5, params, dt=5e-7, box=[10.0, 10.0], origin=[-5.0, -5.0])
    result = run(dem.step, state, params, 2_000_000, save_every=500_000)
    np.testing.assert_allclose(result.times, [0.0, 0.25, 0.5, 0.75, 1.0], rtol=1e-6)
    # and a step below half an ulp of the clock still advances it
    dt = _below_half_an_ulp(1.0)
    late = replace(state, time=jnp.asarray(1.0, state.time.dtype), dt=jnp.asarray(dt, state.dt.dtype))
    final = jax.jit(lambda s: jax.lax.fori_loop(0, 100, lambda _, x: dem.step(x, params), s))(late)
    assert float(final.time) - 1.0 == pytest.approx(100 * dt, rel=0.02)


def test_the_clump_step_advances_the_compensated_clock():
    from particlejax.dem import clumps

    contact = dem.LinearContact.create(normal_stiffness=1e5, gravity=(0.0, 0.0, 0.0))
    dt = _below_half_an_ulp(1.0)
    state = clumps.init_clumps([[0.0, 0.0, 0.0]], [[-0.05, 0, 0], [0.05, 0, 0]], 0.05, contact, dt=dt,
                               density=2500.0, box=[1.0, 1.0, 1.0], origin=[-0.5, -0.5, -0.5])
    pebbles = replace(state.pebbles, time=jnp.asarray(1.0, state.pebbles.time.dtype))
    state = replace(state, pebbles=pebbles)
    final = jax.jit(lambda s: jax.lax.fori_loop(0, 100, lambda _, x: clumps.clump_step(x, contact), s))(state)
    assert float(final.time) - 1.0 == pytest.approx(100 * dt, rel=0.02)


def test_sph_steps_advance_the_clock_by_the_compensated_sum_of_their_steps():
    from particlejax.sph import Scene, step

    scene = Scene(0.1, 2, h_factor=1.3).add_fluid_block([0, 0], [0.5, 0.5]).add_tank([0, 0], [1.0, 1.0])
    state, params = scene.build(sound_speed=20.0, reference_density=1000.0, alpha=0.05, gravity=[0.0, -9.81],
                                dt=1e-3, expected_max_velocity=1.0)
    start = 1000.0  # ulp 6.1e-5: the CFL-limited steps (~1e-3) lose their low bits in a plain add
    state = replace(state, time=jnp.asarray(start, state.time.dtype))
    stepped = jax.jit(step)
    dts = []
    for _ in range(40):
        state = stepped(state, params)
        dts.append(float(state.dt_last))
    exact = start + float(np.sum(np.asarray(dts, np.float64)))
    assert abs(float(state.time) - exact) <= float(np.spacing(np.float32(exact)))


def test_the_lbm_lattice_time_keeps_counting_past_2_to_the_24_steps():
    """A float32 time + 1.0 per step stops at 2^24 = 16777216 (the next integer is not representable and the add
    rounds back); the lattice time is the step count."""
    from particlejax import lbm

    state, params, _, _ = lbm.flows.taylor_green(8, 0.01, 10.0)
    late = replace(state, step_count=jnp.asarray(2**24, jnp.int32), time=jnp.asarray(2.0**24, state.time.dtype))
    final = jax.jit(lambda s: jax.lax.fori_loop(0, 4, lambda _, x: lbm.step(x, params), s))(late)
    assert int(final.step_count) == 2**24 + 4 and float(final.time) == 2.0**24 + 4


def test_md_steps_advance_the_compensated_clock():
    from particlejax import md

    position, box = md.fcc_lattice(2, 0.8442)  # 32 atoms
    params = md.MDParams.create(md.LennardJones.create(), dt=_below_half_an_ulp(100.0), cutoff=md.Cutoff(2.5, "truncate"))
    state = md.init(position, box * 1.7, params, kT=0.5)  # dilute enough for the minimum-image rule
    state = replace(state, time=jnp.asarray(100.0, state.time.dtype))
    final = jax.jit(lambda s: jax.lax.fori_loop(0, 100, lambda _, x: md.step(x, params), s))(state)
    assert float(final.time) - 100.0 == pytest.approx(100 * float(params.dt), rel=0.02)
