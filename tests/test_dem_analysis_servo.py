"""Servo-controlled box: holds the target stress, the Love-Weber stress equals the wall stress, bad gains refused."""

import math

import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.dem import analysis
from particlejax.dem.generate import random_packing
from particlejax.dem.preparation import compact, unbalanced_force_ratio
from particlejax.dem.servo import add_servo

TARGET = 100.0


def _loose_box(n=80):
    rng = np.random.default_rng(0)
    radii = rng.uniform(0.4, 0.6, n)
    side = math.sqrt(np.sum(np.pi * radii**2) / 0.5)
    pos = random_packing(radii, [0.0, 0.0], [side, side], seed=2)
    contact = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, friction=0.3, normal_damping=0.3,
                                       local_damping=0.5, gravity=(0.0, 0.0))
    walls = dem.box_walls([0.0, 0.0], [side, side])
    # frictionless platens: the wall stress is then the whole boundary traction
    state = dem.init(pos, radii, contact, dt=2e-3, walls=walls, local_damping=True, wall_friction=False)
    return state, contact


@pytest.fixture(scope="module")
def compacted():
    state, contact = _loose_box()
    state, steps = compact(state, contact, TARGET, relaxation=0.5, tolerance=0.005)
    return state, contact, steps


def test_servo_holds_the_target_stress_in_equilibrium(compacted):
    state, contact, steps = compacted
    np.testing.assert_allclose(np.asarray(state.servo.stress), TARGET, rtol=5e-3)
    assert unbalanced_force_ratio(state, contact) <= 1e-3
    assert 0.1 < analysis.porosity(state) < 0.3  # a dense random disc packing


def test_love_weber_stress_equals_the_wall_stress(compacted):
    """Static equilibrium, no body force: the average stress equals the boundary traction (divergence theorem); 2%."""
    state, contact, _ = compacted
    sigma = analysis.love_weber_stress(state, contact)
    np.testing.assert_allclose(np.diag(sigma), np.asarray(state.servo.stress)[[0, 2]], rtol=2e-2)
    # without the wall-contact arms (pair form only) it is short by ~ R / L: the reason walls are included
    internal = analysis.love_weber_stress(state, contact, include_walls=False)
    assert np.all(np.diag(internal) < 0.95 * TARGET)


def test_servo_refuses_unstable_settings(compacted):
    state, contact, _ = compacted
    with pytest.raises(ParameterError, match=r"servo relaxation \(alpha, stable for 0 < alpha <= 1\) must be in \(0, 1\]"):
        add_servo(state, contact, TARGET, relaxation=1.5)
    with pytest.raises(ParameterError, match=r"servo gain must be in \(0, .*stability limit"):
        add_servo(state, contact, TARGET, gain=1.0)
    stable = add_servo(state, contact, TARGET, gain=1e-9)
    assert np.isfinite(float(stable.servo.gain[0]))
    with pytest.raises(ParameterError, match="target_stress must be in"):
        add_servo(state, contact, -1.0)
    # a raw IndexError (7), numpy's (0.5), the last wall silently (-1), a raw broadcasting error (a (2,) gain)
    for walls in ([7], [0.5], [-1]):
        with pytest.raises(ParameterError, match=r"walls must hold wall indices, integers in \[0, 3\]"):
            add_servo(state, contact, TARGET, walls=walls)
    with pytest.raises(ParameterError, match=r"servo gain must be a scalar .*; got shape \(2,\)"):
        add_servo(state, contact, TARGET, gain=np.array([1e-9, 1e-9]))
    assert np.asarray(add_servo(state, contact, TARGET, walls=np.array([0, 2])).servo.active).tolist() == [True, False, True, False]


def test_an_extra_inclined_wall_is_not_put_under_servo_control():
    """A wall off the box axes (here an inclined plane outside the sample) was made active by the default and given
    the last axis's target: with no contact it was driven inward at max_speed (4.6 in 300 steps) into the sample.
    Now the default is the box walls, the wall's target 0, and naming it in ``walls`` is refused."""
    state, contact = _loose_box(n=20)
    box = state.walls
    extra = dem.make_walls([[-5.0, 0.0]], [[1.0, 1.0]])
    for walls, inclined in ((dem.make_walls(np.concatenate([box.point, extra.point]), np.concatenate([box.normal, extra.normal])), 4),
                            (dem.make_walls(np.concatenate([extra.point, box.point]), np.concatenate([extra.normal, box.normal])), 0)):
        start = dem.init(np.asarray(state.position), np.asarray(state.radius), contact, dt=2e-3, walls=walls,
                         local_damping=True, wall_friction=False)
        servo = add_servo(start, contact, np.array([100.0, 300.0])).servo
        active = np.asarray(servo.active)
        assert not active[inclined] and active.sum() == 4
        target = np.asarray(servo.target)
        assert target[inclined] == 0.0
        assert sorted(target[active].tolist()) == [100.0, 100.0, 300.0, 300.0]
        with pytest.raises(ParameterError, match=rf"walls must hold indices of the box walls .*wall {inclined} is not one of them"):
            add_servo(start, contact, 100.0, walls=[inclined])
