"""float64 states used outside ``precision("float64")`` are refused, for every method.

Outside the scope JAX truncates every float64 constant and new array to float32, so a float64 state
would be advanced partly in float32 -- results that look like float64 but are not.  Each method's
step refuses it at trace time (``core.precision.require_scope``); inside the scope the same state runs (float32 states, which need no scope, are
stepped by every other test).
"""

import jax
import jax.numpy as jnp
import pytest

from particlejax import dem, lbm, md
from particlejax.core import ParameterError, precision


def _dem_state():
    params = dem.LinearContact.create(normal_stiffness=1e4, normal_damping=0.1, friction=0.0)
    return dem.init([[0.0, 0.0, 0.0], [0.98, 0.0, 0.0]], 0.5, params, dt=1e-4, box=(4.0, 4.0, 4.0),
                    origin=(-2.0, -2.0, -2.0)), params


def _md_state():
    pos, box = md.fcc_lattice(3, 0.8442)
    params = md.MDParams.create(md.LennardJones.create(), dt=0.004)
    return md.init(pos, box, params, kT=1.0, skin=None), params


def _lbm_state():
    return lbm.flows.cavity(8)


@pytest.mark.parametrize("make, step", [(_dem_state, dem.step), (_md_state, md.step), (_lbm_state, lbm.step)],
                         ids=["dem", "md", "lbm"])
def test_float64_state_outside_its_scope_is_refused(make, step):
    step = jax.jit(step)  # the x64 flag is part of jit's cache key: the call outside the scope retraces
    with precision("float64"):
        state, params = make()
        inside = step(state, params)  # runs inside the scope, in float64
        assert all(leaf.dtype == jnp.float64 for leaf in jax.tree_util.tree_leaves(inside)
                   if jnp.issubdtype(leaf.dtype, jnp.floating))
    with pytest.raises(ParameterError, match="precision must be 'float64'"):
        step(state, params)


def test_the_scope_ends_with_its_block_even_on_an_exception_and_nested_scopes_restore_the_outer_one():
    # The test above leaves the scope normally, at the outermost level: a scope that flipped x64 globally and
    # switched it off on a normal exit passed it, while an exception inside left float64 on for the rest of the
    # process and an inner precision("float32") block switched the enclosing float64 scope off.
    from particlejax.core.precision import default_float

    assert default_float() == jnp.float32
    with pytest.raises(RuntimeError, match="inside"):
        with precision("float64"):
            assert default_float() == jnp.float64
            raise RuntimeError("inside")
    assert default_float() == jnp.float32
    with precision("float64"):
        with precision("float32"):
            assert default_float() == jnp.float32
        assert default_float() == jnp.float64, "the inner scope ended the outer float64 scope"
    assert default_float() == jnp.float32
