"""Per-axis kinematic particles: ``dem.init(fixed=(N, dim))`` (state.fixed_axes), integration and refusals."""

from __future__ import annotations

import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.core.runner import run


def _pair(fixed, velocity=None, **kw):
    pos = np.array([[0.0, 0.0], [1.0, 0.0]])  # 1 m apart, radius 0.1: never in contact
    contact = dem.LinearContact.create(normal_stiffness=1e4, friction=0.0, gravity=(2.0, -9.81))
    return dem.init(pos, 0.1, contact, dt=1e-3, density=1.0, fixed=fixed, velocity=velocity, **kw), contact


def test_per_axis_fixed_particle_keeps_its_velocity_on_the_fixed_axis_only():
    v0 = np.array([[0.5, 0.3], [0.5, 0.3]])
    state, contact = _pair(np.array([[False, True], [False, False]]), velocity=v0)
    assert state.fixed_axes is not None and not bool(np.any(np.asarray(state.fixed)))  # it counts as moving
    n = 200
    out = run(dem.step, state, contact, n, save_every=n, keep_frames=False).state
    v = np.asarray(out.velocity)
    t = n * 1e-3
    # fixed axis (y): the prescribed velocity, exactly, and the position moves with it (float32 sums: 1e-5)
    assert v[0, 1] == pytest.approx(0.3, rel=1e-6)
    assert float(out.position[0, 1]) == pytest.approx(0.3 * t, rel=1e-4)
    # free axis (x): accelerated by gravity like the free particle, which falls on both axes
    np.testing.assert_allclose(v[:, 0], 0.5 + 2.0 * t, rtol=1e-5)
    assert v[1, 1] == pytest.approx(0.3 - 9.81 * t, rel=1e-5)


def test_full_rows_are_the_plain_fixed_mask():
    per_axis, contact = _pair(np.array([[True, True], [False, False]]))
    plain, _ = _pair(np.array([True, False]))
    assert per_axis.fixed_axes is None  # no partly fixed row: the (N,) state, same compiled step
    np.testing.assert_array_equal(np.asarray(per_axis.fixed), np.asarray(plain.fixed))
    a = run(dem.step, per_axis, contact, 50, save_every=50, keep_frames=False).state
    np.testing.assert_array_equal(np.asarray(a.velocity)[0], 0.0)  # fully fixed: keeps its (zero) velocity


def test_bad_fixed_shape_raises():
    with pytest.raises(ParameterError, match="fixed"):
        _pair(np.zeros((2, 3), bool))
    with pytest.raises(ParameterError, match="fixed"):
        _pair(np.zeros(3, bool))


def test_native_backend_refuses_per_axis_fixed():
    with pytest.raises(ParameterError, match="backend='native'.*per-axis"):
        _pair(np.array([[False, True], [False, False]]), backend="native")
    from particlejax.dem.native import unsupported

    state, _ = _pair(np.array([[False, True], [False, False]]))
    assert any("per-axis" in s for s in unsupported(state))


def test_preparation_re_init_keeps_the_per_axis_mask():
    # install_stress re-inits the sample for its grown radii (preparation._from_state): a membrane end that follows
    # its platen along one axis must stay per-axis fixed there (it used to come back with fixed_axes=None, free)
    from particlejax.dem import preparation

    state, contact = _pair(np.array([[False, True], [False, False]]), velocity=np.array([[0.5, 0.3], [0.5, 0.3]]))
    fresh = preparation._from_state(state, contact, cutoff_radius=0.12)
    assert fresh.fixed_axes is not None
    np.testing.assert_array_equal(np.asarray(fresh.fixed_axes), np.asarray(state.fixed_axes))
    np.testing.assert_array_equal(np.asarray(fresh.fixed), np.asarray(state.fixed))
    out = run(dem.step, fresh, contact, 20, save_every=20, keep_frames=False).state
    assert float(out.velocity[0, 1]) == pytest.approx(0.3, rel=1e-6)  # the fixed axis keeps its velocity
    assert float(out.velocity[1, 1]) < 0.3 - 9.81 * 0.015  # the free particle falls
