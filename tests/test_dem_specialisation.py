"""A scene pays only for the physics it uses: the step is specialised at trace time.

Checked twice: on the state (absent features are ``None`` fields) and on the traced
program (``jax.make_jaxpr(dem.step)(state, params)``): the inputs hold exactly the
arrays of the features that are on, no intermediate has the shape of an absent
feature, and every feature adds equations.  Shapes are chosen distinct (N = 8
particles, W = 5 walls, B = 6 bonds) so that a shape identifies its feature.
"""

import collections

import jax
import jax.extend.core as jex
import numpy as np
import pytest

from particlejax import dem

N, W, B = 8, 5, 6
POSITION = 0.99 * np.stack(np.meshgrid(*[np.arange(2.0)] * 3, indexing="ij"), -1).reshape(-1, 3)  # touching 2x2x2
BOND_PAIRS = [[0, 1], [2, 3], [4, 5], [6, 7], [0, 2], [4, 6]]


def _contact(friction=0.0):
    return dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3 if friction else 0.0, normal_damping=0.2,
                                    friction=friction, gravity=(0.0, 0.0, -9.81))


def _scene(feature):
    """(state, params) of the 2x2x2 cluster with one feature switched on (cumulative like the benchmark)."""
    kwargs = dict(dt=1e-4, box=[4.0, 4.0, 4.0], origin=[-1.5, -1.5, -1.5])
    if feature == "normal":
        params = _contact()
    elif feature == "rotation":  # spins traced, no tangential force (mu = 0)
        params = _contact()
        kwargs["rotation"] = True
    elif feature == "friction":
        params = _contact(0.5)
    elif feature == "rolling":
        params = dem.DEMParams(_contact(0.5), rolling=dem.RollingResistance.create(0.1))
    elif feature == "bonds":
        params = dem.DEMParams(_contact(0.5), bond=dem.ParallelBond.create(1e6, 4e5))
    elif feature == "walls":
        params = _contact()
        kwargs["walls"] = dem.box_walls([-1.0, -1.0, -0.51], [2.5, 2.5, 2.5], open_top=True)
    else:
        raise AssertionError(feature)
    state = dem.init(POSITION, 0.5, params, **kwargs)
    if feature == "bonds":
        state = dem.bond_contacts(state, params, pairs=BOND_PAIRS)
    return state, params


_PROGRAMS = {}


def _program(feature):
    """(state, params, closed jaxpr of one step) per feature, traced once per test session."""
    if feature not in _PROGRAMS:
        state, params = _scene(feature)
        _PROGRAMS[feature] = (state, params, jax.make_jaxpr(dem.step)(state, params))
    return _PROGRAMS[feature]


def _sub_jaxprs(eqn):
    for value in eqn.params.values():
        for item in value if isinstance(value, (tuple, list)) else (value,):
            if isinstance(item, jex.ClosedJaxpr):
                yield item.jaxpr
            elif isinstance(item, jex.Jaxpr):
                yield item


def _equations(jaxpr):
    """Every equation, sub-programs (cond branches, scans, pjit) included."""
    for eqn in jaxpr.eqns:
        yield eqn
        for sub in _sub_jaxprs(eqn):
            yield from _equations(sub)


def _size(feature) -> int:
    return sum(1 for _ in _equations(_program(feature)[2].jaxpr))


def _intermediate_shapes(feature) -> set:
    return {tuple(v.aval.shape) for eqn in _equations(_program(feature)[2].jaxpr) for v in eqn.outvars}


def _input_shapes(feature) -> collections.Counter:
    return collections.Counter(tuple(v.aval.shape) for v in _program(feature)[2].jaxpr.invars)


def test_absent_features_are_none_in_the_state():
    state, _, _ = _program("normal")
    for field in ("shear", "wall_shear", "angular_velocity", "angular_acceleration", "inertia", "walls", "rolling",
                  "wall_rolling", "bonds", "servo"):
        assert getattr(state, field) is None, field
    assert not state.config.rotation and not state.config.friction and not state.config.rolling
    m = state.neighbors.idx.shape[1]
    friction = _program("friction")[0]
    assert friction.shear.shape == (3, N, m) and friction.angular_velocity.shape == (N, 3)
    assert friction.rolling is None and friction.bonds is None and friction.walls is None
    assert _program("rolling")[0].rolling.shape == (3, N, m)
    assert _program("bonds")[0].bonds.count == B
    walls = _program("walls")[0]
    assert walls.walls.count == W and walls.wall_shear is None  # frictionless walls keep no history either
    # the step keeps them absent
    stepped = jax.eval_shape(dem.step, *_program("normal")[:2])  # the traced step's output, not run op by op
    assert stepped.shear is None and stepped.angular_velocity is None and stepped.bonds is None and stepped.rolling is None


def test_frictionless_mu_zero_with_shear_stiffness_traces_no_rotation():
    """k_s > 0 with mu = 0 exerts no tangential force (the Coulomb cap is 0): nothing to rotate."""
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, friction=0.0)
    state = dem.init(POSITION, 0.5, params, dt=1e-4)
    assert state.shear is None and state.angular_velocity is None and state.inertia is None


def test_traced_inputs_are_exactly_the_features_that_are_on():
    state = _program("normal")[0]
    m = state.neighbors.idx.shape[1]
    added = lambda feature, base: _input_shapes(feature) - _input_shapes(base)  # noqa: E731
    assert not (_input_shapes("normal") - _input_shapes("rotation"))
    # rotation: angular velocity, its last acceleration (velocity predictor), the moments of inertia
    assert added("rotation", "normal") == collections.Counter({(N, 3): 2, (N,): 1})
    # friction: the shear history (3, N, M) and the shear stiffness/damping leaves only
    assert added("friction", "rotation") == collections.Counter({(3, N, m): 1})
    assert (3, N, m) not in _input_shapes("normal") and (3, N, m) not in _input_shapes("rotation")
    # rolling resistance: one more (3, N, M) history and its two parameters
    assert added("rolling", "friction") == collections.Counter({(3, N, m): 1, (): 2})
    # walls: point, normal, velocity (W, 3)
    assert added("walls", "normal") == collections.Counter({(W, 3): 3})
    bonded = added("bonds", "friction")
    assert bonded[(B,)] >= 5 and bonded[(3, B)] == 2  # indices, rest length, intact, ... ; shear force, bend moment


@pytest.mark.parametrize(
    "feature, absent_shapes",
    [
        ("normal", [(N, W), (3, N, W), (B,), (3, B)]),
        ("friction", [(N, W), (3, N, W), (B,), (3, B)]),
        ("walls", [(B,), (3, B)]),
    ],
)
def test_no_intermediate_has_the_shape_of_an_absent_feature(feature, absent_shapes):
    shapes = _intermediate_shapes(feature)
    for shape in absent_shapes:
        assert shape not in shapes, (feature, shape)
    # the checks can fail: the shapes do appear when the feature is on
    assert (N, W) in _intermediate_shapes("walls")
    assert {(B,), (3, B)} <= _intermediate_shapes("bonds")


def test_every_feature_adds_equations():
    sizes = {f: _size(f) for f in ("normal", "rotation", "friction", "rolling", "bonds", "walls")}
    assert sizes["normal"] < sizes["rotation"] < sizes["friction"] < sizes["rolling"], sizes
    assert sizes["friction"] < sizes["bonds"], sizes
    assert sizes["normal"] < sizes["walls"], sizes
    # friction (history remap on rebuilds, rotation into the tangent plane, Coulomb cap) is the
    # largest single addition to a contact step: a frictionless program is markedly smaller
    assert sizes["friction"] > 1.3 * sizes["normal"], sizes


def test_one_particle_traces_no_pair_kernel_nor_neighbour_list():
    """A lone sphere (the bouncing-sphere calibration scene) has no partner: its step holds no gather, no
    neighbour-list branch, and gives what the pair kernel gives it (nothing: zero force, moment, histories)."""
    from importlib import import_module

    engine = import_module("particlejax.dem.step")
    params = dem.DEMParams(_contact(0.5), rolling=dem.RollingResistance.create(0.1))
    walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    one = dem.init([[0.0, 0.0, 0.48]], 0.5, params, dt=1e-4, walls=walls, box=[2.0, 2.0, 2.0], origin=[-1.0, -1.0, 0.0],
                   velocity=[[0.3, 0.0, -0.2]])
    primitives = collections.Counter(e.primitive.name for e in _equations(jax.make_jaxpr(dem.step)(one, params).jaxpr))
    assert primitives["gather"] == 0 and primitives["cond"] == 0, primitives
    # the check can fail: two spheres gather their partners' values and keep the rebuild branch
    two = dem.init([[0.0, 0.0, 0.48], [0.97, 0.0, 0.48]], 0.5, params, dt=1e-4, walls=walls, box=[2.0, 2.0, 2.0],
                   origin=[-1.0, -1.0, 0.0])
    both = collections.Counter(e.primitive.name for e in _equations(jax.make_jaxpr(dem.step)(two, params).jaxpr))
    assert both["gather"] > 0 and both["cond"] > 0, both
    # the short cut returns exactly what the general pair kernel returns for a lone particle
    contact, rolling, _ = engine.split(params)
    general = engine.particle_contacts(one, contact, one.shear, one.rolling, rolling)
    short = engine._no_pair_contacts(one)
    for a, b in zip(general, short):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b))
    # and the lone sphere still feels its wall (the floor it overlaps): the step is not a free fall
    stepped = jax.jit(dem.step)(one, params)
    assert float(stepped.velocity[0, 2]) > -0.19


def test_the_specialised_kernels_give_the_general_kernels_physics():
    """The checks above read shapes and counts only: a frictionless short cut that dropped a term (the normal
    dashpot, say) kept every field and equation count.  The frictionless kernel (no shear history, no spins) must
    give the forces of the general one with friction and rotation on at a negligible mu = 1e-9 (its tangential
    force <= mu |F_n|), on the moving cluster, with the walls."""
    rng = np.random.default_rng(4)
    velocity = rng.uniform(-0.5, 0.5, (N, 3))  # closing and opening pairs: the dashpot acts
    walls = dem.box_walls([-1.0, -1.0, -0.51], [2.5, 2.5, 2.5], open_top=True)  # the floor touches the lower layer
    kwargs = dict(dt=1e-4, box=[4.0, 4.0, 4.0], origin=[-1.5, -1.5, -1.5], velocity=velocity, walls=walls)
    plain = _contact()
    general = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, normal_damping=0.2, friction=1e-9,
                                       gravity=(0.0, 0.0, -9.81))
    short = dem.init(POSITION, 0.5, plain, **kwargs)
    full = dem.init(POSITION, 0.5, general, **kwargs)
    assert short.shear is None and short.angular_velocity is None and full.shear is not None
    forces = jax.jit(lambda s, p: dem.forces(s, p)[0])
    f_short, f_full = np.asarray(forces(short, plain)), np.asarray(forces(full, general))
    scale = np.max(np.abs(f_short))
    assert scale > 10.0  # contacts (k delta ~ 1e4 x 0.01) and their dashpots are in the sum
    # float32 round-off of sums of ~1e2 terms, and the 1e-9 mu: 1e-5 of the largest force
    np.testing.assert_allclose(f_short, f_full, rtol=0, atol=1e-5 * scale)
