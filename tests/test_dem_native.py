"""The fused C++ DEM step (particlejax.dem.native, backend="native") against the XLA step it replaces.

Reference: the XLA step (``backend="xla"``), itself verified against contact theory
(tests/test_dem_*.py, ``particlejax verify dem``).  The kernel does the same arithmetic
(no fused multiply-adds, the same operation order per slot, the same neighbour-table order),
except that the sums over a particle's slots run in a different order, so single steps agree
to a few float roundings (measured 4e-7 of the largest velocity after one step).  A granular
packing is chaotic: a roundoff difference in one contact grows at every collision, and the
Coulomb test (stick or slip) can flip on a roundoff, which changes that contact's stored
spring by its dashpot part.  Measured on the float32 scene below (125 spheres, 300 steps, 6
rebuilds; relative to each quantity's largest value): positions 2e-6, velocities 2e-5, shear
histories 6e-5; at 1.0 instead of 0.6 for the initial speed and 300 steps the velocities
differ by 3e-3 (chaos, not a defect: 150 steps give 1e-5).  Tolerances: positions 5e-5,
velocities 5e-4, histories 1e-3 (10-25x the measured).  float64 differs by ~1e-14 (measured
6e-15 in positions, 1e-11 of the shear force with Hertz): tolerance 1e-10 for every quantity.
"""


from __future__ import annotations

import dataclasses
import os
import shutil
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, precision
from particlejax.core.runner import rollout, run
from particlejax.dem import native

F32 = {"position": 5e-5, "velocity": 5e-4, "acceleration": 5e-4, "angular_velocity": 5e-4,
       "angular_acceleration": 5e-4, "shear": 1e-3, "wall_shear": 1e-3}


@pytest.fixture(scope="module", autouse=True)
def _built():
    if shutil.which(native.COMPILER) is None:
        pytest.skip(f"no C++ compiler ({native.COMPILER!r} not on PATH): the native DEM kernel cannot be built")
    if not native.available():  # a compiler that cannot build the kernel is a defect
        pytest.fail(f"native DEM kernel unavailable: {native._state['error']}")


def _scene(dim=3, side=4, contact="linear", damping="per_unit_mass", friction=0.5, predict=True, speed=1.0,
           backend="xla", fixed=False, spacing=1.02, **kw):
    """Polydisperse lattice in an open box, random velocities (rebuilds, wall hits, sliding contacts)."""
    rng = np.random.default_rng(3)
    xs = np.arange(side) * spacing + 0.6
    grid = np.stack(np.meshgrid(*([xs] * dim), indexing="ij"), -1).reshape(-1, dim)
    grid[:, 0] += rng.uniform(-0.02, 0.02, grid.shape[0])
    radius = 0.5 * (1 + 0.04 * rng.uniform(-1, 1, grid.shape[0]))
    velocity = speed * rng.standard_normal(grid.shape)
    gravity = (0.0,) * (dim - 1) + (-1.0,)
    if contact == "linear":
        strong = damping == "per_unit_mass"
        params = dem.LinearContact.create(2000.0, 2 / 7 * 2000.0, 50.0 if strong else 0.1, 25.0 if strong else 0.1,
                                          friction, gravity, damping=damping)
    else:
        params = dem.HertzMindlin.create(1e5, 0.3, 0.1, 0.1, friction, gravity, damping=damping)
    hi = [side * spacing + 0.2] * (dim - 1) + [side * 1.2 + 1.0]
    walls = dem.box_walls([0.0] * dim, hi, open_top=True)
    fixed_mask = (np.arange(grid.shape[0]) == 0) if fixed else None
    state = dem.init(grid, radius, params, dt=1e-3, density=1.0, walls=walls, damping=damping, skin=0.1,
                     velocity=velocity, predict_velocity=predict, backend=backend, fixed=fixed_mask, **kw)
    return state, params


def _with_backend(state, backend):
    return dataclasses.replace(state, config=dataclasses.replace(state.config, backend=backend))


def _roll(state, params, n):
    return jax.jit(lambda s, p: jax.lax.fori_loop(0, n, lambda _, x: dem.step(x, p), s))(state, params)


def _assert_close(a, b, tolerances):
    """Each float quantity within its tolerance of its largest magnitude; the neighbour tables identical."""
    for name in ("position", "velocity", "acceleration", "angular_velocity", "angular_acceleration", "shear", "wall_shear"):
        rtol = tolerances if isinstance(tolerances, float) else tolerances[name]
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is None:
            continue
        x, y = np.asarray(x), np.asarray(y)
        assert x.dtype == y.dtype, name
        scale = max(float(np.max(np.abs(x))), 1e-30)
        err = float(np.max(np.abs(x - y))) / scale
        assert err <= rtol, f"{name}: max difference {err:.3g} of max |value| {scale:.3g} (allowed {rtol:g})"
    np.testing.assert_array_equal(np.asarray(a.neighbors.idx), np.asarray(b.neighbors.idx))
    # positions at the last rebuild: the same step's positions (a rebuild at another step would differ by ~skin/2)
    ref_a, ref_b = np.asarray(a.neighbors.reference_position), np.asarray(b.neighbors.reference_position)
    pos_tol = tolerances if isinstance(tolerances, float) else tolerances["position"]
    assert float(np.max(np.abs(ref_a - ref_b))) <= pos_tol * float(np.max(np.abs(ref_a)))
    assert int(a.neighbors.error.code) == int(b.neighbors.error.code)
    np.testing.assert_allclose(np.asarray(a.walls.point), np.asarray(b.walls.point), rtol=1e-6)
    assert int(a.step_count) == int(b.step_count)


def test_native_equals_xla_float32_3d_linear_friction_walls_rebuilds():
    state, params = _scene(speed=0.6)
    native.profile(reset=True)
    steps = 300
    ref = _roll(state, params, steps)
    before = native.profile()["rebuilds"]
    out = _roll(_with_backend(state, "native"), params, steps)
    rebuilds = native.profile()["rebuilds"] - before
    assert out.position.dtype == jnp.float32 and out.config.backend == "native"
    assert rebuilds >= 3, f"the scene must rebuild its neighbour list a few times (got {rebuilds})"
    assert float(jnp.max(jnp.abs(out.shear))) > 1.0 and float(jnp.max(jnp.abs(out.wall_shear))) > 0.1  # friction on both
    assert int(jnp.sum(out.neighbors.idx < state.n_particles)) > 0
    _assert_close(ref, out, F32)


# (dim, scene switches): friction, rotation and predicted velocities in 3D and 2D; and a frictionless,
# non-rotating Hertz scene without predicted velocities (the records' and cotangents' empty arrays)
_MANY_STEPS_CASES = [(3, {}), (2, {}),
                     (3, dict(contact="hertz", damping="ratio", friction=0.0, predict=False, rotation=False,
                              wall_friction=False))]


@pytest.mark.parametrize("dim, switches", _MANY_STEPS_CASES)
def test_many_steps_in_one_call_equal_single_steps_bit_for_bit(dim, switches):
    """``dem.advance`` on the native backend runs n steps in one kernel call (the runner's and
    rollout's segments).  Reference: n single native steps, which the tests above check against the
    XLA step.  The kernel does the same arithmetic in the same order, and moves the walls between
    steps as the state update does, so every leaf must be identical, with moving walls, friction on
    pairs and walls (the first two cases), and the neighbour table rebuilt inside the call.  Reverse mode: one C++ reverse
    call for the n steps; the law's cotangent is summed over the steps in C++ instead of by XLA,
    which may round differently, so the cotangents are compared to 1e-5 of their largest value
    in float32 (measured identical)."""
    state, params = _scene(dim=dim, side=4 if dim == 3 else 6, speed=1.0, backend="native", **switches)
    friction = state.shear is not None
    assert friction == (not switches)
    walls = state.walls
    velocity = np.zeros(walls.velocity.shape, np.float32)
    velocity[0, 0] = 0.7  # the first side wall pushes in
    state = dataclasses.replace(state, walls=dataclasses.replace(walls, velocity=jnp.asarray(velocity)))
    n = 100
    singly = jax.jit(lambda s, p: jax.lax.scan(lambda c, _: (native.native_step(c, p), None), s, None, length=n)[0])
    fused = jax.jit(lambda s, p: dem.step.advance(s, p, n))
    assert fused.lower(state, params).as_text().count("particlejax_dem_step") == 1  # the call below reuses this trace
    ref = singly(state, params)
    native.profile(reset=True)
    out = fused(state, params)
    prof = native.profile()
    assert prof["calls"] == n and prof["rebuilds"] >= 2, prof  # the profile counts steps
    if friction:
        assert float(jnp.max(jnp.abs(out.wall_shear))) > 0 and float(jnp.max(jnp.abs(out.shear))) > 0
    assert float(out.walls.point[0, 0]) > float(state.walls.point[0, 0])
    for (path, a), b in zip(jax.tree_util.tree_leaves_with_path(ref), jax.tree.leaves(out)):
        np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=jax.tree_util.keystr(path))

    def loss(advance_fn):
        def f(stiffness, damping, position, velocity):
            p = dataclasses.replace(params, **{elastic: stiffness, "normal_damping": damping})
            final = advance_fn(dataclasses.replace(state, position=position, velocity=velocity), p)
            return (jnp.sum(final.position * jnp.arange(final.position.size).reshape(final.position.shape))
                    + jnp.sum(final.velocity ** 2) + (jnp.sum(final.shear ** 2) if friction else 0.0))
        return jax.jit(jax.grad(f, argnums=(0, 1, 2, 3)))

    elastic = "shear_modulus" if switches.get("contact") == "hertz" else "normal_stiffness"
    args = (getattr(params, elastic), params.normal_damping, state.position, state.velocity)
    fused_grad = loss(lambda s, p: dem.step.advance(s, p, n))  # one function: its trace is reused by the call
    assert _reverse_uses_kernel(fused_grad, *args)
    g_fused = fused_grad(*args)
    g_single = loss(lambda s, p: jax.lax.scan(lambda c, _: (native.native_step(c, p), None), s, None, length=n)[0])(*args)
    for a, b in zip(g_fused, g_single):
        scale = float(np.max(np.abs(np.asarray(b))))
        assert scale > 0
        assert float(np.max(np.abs(np.asarray(a) - np.asarray(b)))) <= 1e-5 * scale
    # the XLA backend's advance is the scan of its step; bad counts are refused, naming n_steps
    xla_state = _with_backend(state, "xla")
    xla_roll = jax.jit(lambda s, k: jax.lax.fori_loop(0, k, lambda _, x: dem.step(x, params), s))  # k traced: one compile
    np.testing.assert_array_equal(np.asarray(jax.jit(lambda s: dem.step.advance(s, params, 3))(xla_state).position),
                                  np.asarray(xla_roll(xla_state, 3).position))
    # and the kernel's n steps are the XLA step's (with the moving wall; in the last case frictionless
    # walls and pairs without rotation): F32 tolerances, measured 20-80x below them after 100 steps
    # (positions <= 6e-7, velocities <= 1.5e-5, histories <= 2.3e-5; chaos needs ~300 steps)
    _assert_close(xla_roll(xla_state, n), out, F32)
    assert dem.step.advance(state, params, 0) is state
    with pytest.raises(ParameterError, match="n_steps"):
        dem.step.advance(state, params, -1)


_THREADED = """
import sys
import numpy as np
sys.path.insert(0, {tests!r})
import test_dem_native as T
from particlejax.dem import native
state, params = T._scene(side=13, speed=0.6)  # 2197 spheres
out = T._roll(T._with_backend(state, "native"), params, 100)
print("threads", native.threads(state.n_particles), "rebuilds", native.profile()["rebuilds"])
np.savez({path!r}, **{{k: np.asarray(getattr(out, k)) for k in ("position", "velocity", "angular_velocity", "shear", "wall_shear")}},
         idx=np.asarray(out.neighbors.idx))
"""


def test_two_threads_give_the_one_thread_trajectory_bit_for_bit(tmp_path):
    """The particle loops split over threads (one per 1000 particles at most) write each particle's
    sums from one thread, in the same order as one thread would: the results must be identical."""
    if native.threads(2197) < 2:
        pytest.skip("one OpenMP thread on this machine: the threaded path cannot run")
    state, params = _scene(side=13, speed=0.6)
    native.profile(reset=True)
    threaded = _roll(_with_backend(state, "native"), params, 100)  # this process: two threads or more
    assert native.profile()["rebuilds"] >= 1  # the threaded rebuild ran too
    path = str(tmp_path / "one_thread.npz")
    tests = os.path.dirname(os.path.abspath(__file__))
    done = subprocess.run([sys.executable, "-c", _THREADED.format(tests=tests, path=path)],
                          env=dict(os.environ, OMP_NUM_THREADS="1"), capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stderr[-2000:]
    line = [w for w in done.stdout.splitlines() if w.startswith("threads")][-1].split()
    assert int(line[1]) == 1 and int(line[3]) >= 1, line
    one = np.load(path)
    for key in one.files:
        mine = threaded.neighbors.idx if key == "idx" else getattr(threaded, key)
        np.testing.assert_array_equal(np.asarray(mine), one[key], err_msg=key)
    assert float(np.max(np.abs(one["shear"]))) > 0.1  # contacts with friction took place


@pytest.mark.parametrize("dim, contact, damping, predict", [(3, "hertz", "ratio", True), (2, "linear", "ratio", False)])
def test_native_equals_xla_float64(dim, contact, damping, predict):
    with precision("float64"):
        state, params = _scene(dim=dim, side=4 if dim == 3 else 6, contact=contact, damping=damping, predict=predict,
                               fixed=True)
        ref = _roll(state, params, 150)
        native.profile(reset=True)
        out = _roll(_with_backend(state, "native"), params, 150)
        # the kernel ran every step (a silent fallback to the XLA step would match trivially)
        assert native.profile()["calls"] == 150
        assert out.position.dtype == jnp.float64
        # the fixed particle keeps its prescribed velocity
        assert np.array_equal(np.asarray(out.velocity[0]), np.asarray(state.velocity[0]))
        _assert_close(ref, out, 1e-10)


def _grad_scene():
    """Eight spheres pressed together and sliding on the floor (contacts all along the rollout)."""
    pos = np.array([[x, y, 0.5] for x in (0.5, 1.46) for y in (0.5, 1.46)] + [[x, y, 1.46] for x in (0.55, 1.51) for y in (0.5, 1.46)])
    vel = np.tile([[0.3, -0.1, -0.2]], (8, 1)) + 0.05 * np.arange(24).reshape(8, 3) / 24
    params = dem.LinearContact.create(2000.0, 600.0, 0.2, 0.1, 0.4, (0.0, 0.0, -1.0))
    walls = dem.box_walls([0.0, 0.0, 0.0], [3.0, 3.0, 3.0], open_top=True)
    state = dem.init(pos, 0.5, params, dt=1e-3, walls=walls, velocity=vel, skin=0.1)
    return state, params


def _loss_fn(state, n_steps=40):
    weights = jnp.linspace(0.5, 1.5, state.position.size).reshape(state.position.shape)

    def loss(kn, beta, mu, params):
        p = dataclasses.replace(params, normal_stiffness=kn, normal_damping=beta, friction=mu)
        final = rollout(dem.step, state, p, n_steps, save_every=10).state
        return jnp.sum(weights * final.position) + 0.1 * jnp.sum(final.angular_velocity * weights)

    return loss


def test_native_gradient_equals_xla_and_finite_differences_float64():
    with precision("float64"):
        state, params = _grad_scene()
        x = (params.normal_stiffness, params.normal_damping, params.friction)
        loss_native = _loss_fn(_with_backend(state, "native"))
        loss_xla = _loss_fn(state)
        grad_native = jax.grad(loss_native, argnums=(0, 1, 2))  # one function: its trace is reused by the call
        assert _reverse_uses_kernel(grad_native, *x, params)
        g_native = jax.jit(grad_native)(*x, params)
        g_xla = jax.jit(jax.grad(loss_xla, argnums=(0, 1, 2)))(*x, params)
        f = jax.jit(loss_native)
        for k, name in enumerate(("normal_stiffness", "normal_damping", "friction")):
            h = 1e-5 * float(x[k])
            up = list(x)
            down = list(x)
            up[k] = x[k] + h
            down[k] = x[k] - h
            fd = (float(f(*up, params)) - float(f(*down, params))) / (2 * h)
            gn, gx = float(g_native[k]), float(g_xla[k])
            assert abs(gn) > 1e-6, f"{name}: the loss must depend on it (gradient {gn})"
            assert gn == pytest.approx(gx, rel=1e-9), f"{name}: native {gn} vs XLA {gx}"
            assert gn == pytest.approx(fd, rel=1e-5), f"{name}: native {gn} vs central difference {fd}"


def _reverse_uses_kernel(fn, *args) -> bool:
    """Whether the compiled gradient calls the C++ reverse pass (not autodiff of the XLA step)."""
    return "particlejax_dem_step_vjp" in jax.jit(fn).lower(*args).as_text()


# (dim, contact, damping, predict, friction, rotation, wall_friction, fixed): each branch of the reverse pass
_REVERSE_CASES = [
    (3, "linear", "ratio", True, 0.5, None, True, False),
    (3, "linear", "per_unit_mass", False, 0.5, None, False, True),
    (2, "linear", "ratio", True, 0.3, None, True, True),
    (2, "linear", "per_unit_mass", True, 0.0, None, True, False),  # frictionless, rotation kept
    (3, "linear", "ratio", True, 0.0, False, True, False),  # no rotation, no friction
    (3, "hertz", "ratio", True, 0.5, None, True, False),
    (2, "hertz", "per_unit_mass", False, 0.3, None, True, True),
]


@pytest.mark.parametrize("dim, contact, damping, predict, mu, rotation, wall_friction, fixed", _REVERSE_CASES)
def test_native_reverse_pass_equals_autodiff_of_the_xla_step_float64(dim, contact, damping, predict, mu, rotation,
                                                                      wall_friction, fixed):
    """One step's VJP, for every dynamic input and every law parameter, against autodiff of the XLA step.

    The state is taken mid-run (contacts touching, sticking and sliding, histories loaded), and the
    reference positions are moved so that this step rebuilds the table and remaps the histories.
    The loss also reads the reference positions after the step (the input positions at a rebuild),
    so their cotangent's path through the reverse pass is checked, with and without a rebuild.
    Tolerance 1e-9 of each cotangent's largest magnitude: the two passes are the same derivative in
    float64, differing by the order of sums over slots (~1e-14 here)."""
    with precision("float64"):
        state, params = _scene(dim=dim, side=4 if dim == 3 else 6, contact=contact, damping=damping, friction=mu,
                               predict=predict, speed=0.6, fixed=fixed, rotation=rotation, wall_friction=wall_friction)
        assert (state.shear is not None) == (mu > 0)
        state = _roll(state, params, 40)
        if mu > 0:
            assert float(jnp.max(jnp.abs(state.shear))) > 0, "the histories must be loaded"
        # this step rebuilds (reference positions moved) from a table whose rows list their partners in
        # reverse order (histories with them), so the remap is a true permutation of the slots
        nb = state.neighbors
        idx = np.asarray(nb.idx)
        valid = idx < state.n_particles
        order = np.argsort(~valid, axis=1, kind="stable")  # valid slots first, in their order
        counts = valid.sum(axis=1)
        for i, k in enumerate(counts):
            order[i, :k] = order[i, :k][::-1]
        assert np.any(counts > 1)
        rows = np.arange(idx.shape[0])[:, None]
        nb = dataclasses.replace(nb, idx=jnp.asarray(idx[rows, order]), reference_position=nb.reference_position + 1.0)
        shear = None if state.shear is None else state.shear[:, rows, order]
        state = dataclasses.replace(state, neighbors=nb, shear=shear)
        fields = ["position", "velocity", "acceleration", "angular_velocity", "angular_acceleration", "shear", "wall_shear"]
        fields = [f for f in fields if getattr(state, f) is not None]
        elastic = ["normal_stiffness", "shear_stiffness"] if contact == "linear" else ["shear_modulus", "poisson_ratio"]
        law = elastic + ["normal_damping", "shear_damping", "friction", "gravity"]
        rng = np.random.default_rng(7)
        out_weights = {f: jnp.asarray(rng.standard_normal(getattr(state, f).shape)) for f in fields}
        out_weights["reference"] = jnp.asarray(rng.standard_normal(state.position.shape))

        def make(backend, start):
            base = _with_backend(start, backend)

            def f(dynamic, values):
                dynamic = dict(dynamic)
                nb = dataclasses.replace(base.neighbors, reference_position=dynamic.pop("reference"))
                s = dataclasses.replace(base, neighbors=nb, **dynamic)
                p = dataclasses.replace(params, **values)
                new = dem.step(s, p)
                # the reference positions after the step are the input positions where it rebuilds
                return (sum(jnp.sum(out_weights[k] * getattr(new, k)) for k in fields)
                        + jnp.sum(out_weights["reference"] * new.neighbors.reference_position))
            return f

        values = {k: getattr(params, k) for k in law}
        # this step rebuilds; the first case also takes a step that does not (the reference cotangent's
        # other branch: it passes to the old reference positions)
        starts = [state]
        if (dim, contact, damping, predict, mu) == _REVERSE_CASES[0][:5]:
            kept = dataclasses.replace(nb, reference_position=nb.reference_position - 1.0)
            starts.append(dataclasses.replace(state, neighbors=kept))
        # the starts differ only in the reference positions, which f takes as an argument: one program per backend
        native_grad = jax.jit(jax.grad(make("native", state), argnums=(0, 1)))
        xla_grad = jax.jit(jax.grad(make("xla", state), argnums=(0, 1)))
        for start in starts:
            dynamic = {f: getattr(start, f) for f in fields}
            dynamic["reference"] = start.neighbors.reference_position
            assert _reverse_uses_kernel(native_grad, dynamic, values)
            g_native = native_grad(dynamic, values)
            g_xla = xla_grad(dynamic, values)
            for part_n, part_x in zip(g_native, g_xla):
                for key in part_x:
                    a, b = np.asarray(part_n[key]), np.asarray(part_x[key])
                    scale = max(float(np.max(np.abs(b))), 1e-300)
                    assert float(np.max(np.abs(a - b))) <= 1e-9 * scale, f"{key}: {a} vs {b}"
            rebuilt = start is state
            # at a rebuild the reference cotangent flows into the positions' and none to the old references
            assert (float(np.max(np.abs(np.asarray(g_native[0]["reference"])))) == 0) == rebuilt
        assert float(jnp.max(jnp.abs(g_native[0]["position"]))) > 0
        read = elastic if (mu > 0 or contact == "hertz") else elastic[:1]  # k_s acts only with friction
        assert all(abs(float(g_native[1][k])) > 0 for k in read), "the loss must depend on the stiffnesses"
        if mu > 0:
            assert float(jnp.max(jnp.abs(g_native[0]["shear"]))) > 0
            assert abs(float(g_native[1]["friction"])) > 0, "some contact must slide"


def test_native_gradient_of_a_constant_falls_back_to_autodiff_float64():
    """A cotangent asked of a radius is autodiff of the XLA step, not the kernel's pass."""
    with precision("float64"):
        state, params = _grad_scene()
        native_state = _with_backend(state, "native")

        def loss(radius, s):
            final = rollout(dem.step, dataclasses.replace(s, radius=radius), params, 20, save_every=10).state
            return jnp.sum(final.position * jnp.arange(final.position.size).reshape(final.position.shape))

        grad = jax.jit(jax.grad(loss))  # one function: the lowering's trace is reused by the native call
        assert not _reverse_uses_kernel(grad, state.radius, native_state)
        g_native = grad(state.radius, native_state)
        g_xla = grad(state.radius, state)
        np.testing.assert_allclose(np.asarray(g_native), np.asarray(g_xla), rtol=1e-9)
        assert float(jnp.max(jnp.abs(g_native))) > 0


def test_native_reverse_pass_under_vmap_equals_the_loop():
    """Gradients of a batch of parameter sets (as calibrate's vmapped starts take them): the C++ reverse
    pass once per member, the same as member by member."""
    state, params = _grad_scene()
    loss = _loss_fn(_with_backend(state, "native"), n_steps=20)
    grad = jax.grad(loss, argnums=(0, 1, 2))
    kn = jnp.asarray([1500.0, 2000.0, 2600.0], jnp.float32)
    beta = jnp.asarray([0.1, 0.2, 0.3], jnp.float32)
    mu = jnp.asarray([0.2, 0.4, 0.6], jnp.float32)
    assert _reverse_uses_kernel(jax.vmap(grad, in_axes=(0, 0, 0, None)), kn, beta, mu, params)
    batched_fn = jax.jit(jax.vmap(grad, in_axes=(0, 0, 0, None)))
    batched_fn.lower(kn, beta, mu, params).compile()
    native.profile(reset=True)
    batched = batched_fn(kn, beta, mu, params)
    assert native.profile()["reverse_calls"] == 3 * 20, "one reverse pass per member and step"
    single = jax.jit(grad)
    for k in range(3):
        one = single(kn[k], beta[k], mu[k], params)
        for b, o in zip(batched, one):
            np.testing.assert_allclose(float(b[k]), float(o), rtol=1e-5)


def test_native_vmap_over_params_equals_loop():
    state, params = _scene(side=3)
    state = _with_backend(state, "native")
    frictions = jnp.asarray([0.1, 0.4, 0.8], jnp.float32)
    batched = jax.tree_util.tree_map(lambda v: jnp.broadcast_to(v, (3,) + jnp.shape(v)), params)
    batched = dataclasses.replace(batched, friction=frictions)
    go = jax.jit(lambda s, p: jax.lax.fori_loop(0, 120, lambda _, x: dem.step(x, p), s))
    native.profile(reset=True)
    out = jax.vmap(go, in_axes=(None, 0))(state, batched)
    assert native.profile()["calls"] == 3 * 120, "the kernel steps each member (not the XLA step)"
    for b in range(3):
        one = go(state, dataclasses.replace(params, friction=frictions[b]))
        np.testing.assert_array_equal(np.asarray(out.position[b]), np.asarray(one.position))
        np.testing.assert_array_equal(np.asarray(out.shear[b]), np.asarray(one.shear))
    assert float(jnp.max(jnp.abs(out.position[0] - out.position[2]))) > 1e-4  # friction matters


def test_runner_overflow_reallocates_and_redoes_with_native():
    # A loose lattice (no pair within reach) gets a table two slots wide, which the collisions
    # overflow; the runner must reallocate and redo the chunk.  Reference: the same run in one
    # loop from a table allocated wide enough at the start.  The table's width only pads its
    # rows (same slots, same order, same sums), so the two must agree bit for bit -- a chunk
    # continued with a list that missed contacts would not.
    kw = dict(side=3, speed=1.0, spacing=1.2, capacity_multiplier=1.0, backend="native")
    state, params = _scene(min_neighbours=0, **kw)
    assert state.neighbors.idx.shape[1] == 2
    res = run(dem.step, state, params, 400, save_every=100, frames_per_chunk=1, progress=False)
    assert res.reallocations >= 1
    assert not bool(res.state.overflowed())
    assert res.state.config.backend == "native"
    width = res.state.neighbors.idx.shape[1]
    wide, _ = _scene(min_neighbours=width, **kw)
    ref = _roll(wide, params, 400)
    assert not bool(ref.overflowed()) and ref.neighbors.idx.shape[1] == width
    for name in ("position", "velocity", "angular_velocity", "shear", "wall_shear"):
        np.testing.assert_array_equal(np.asarray(getattr(res.state, name)), np.asarray(getattr(ref, name)), err_msg=name)
    np.testing.assert_array_equal(np.asarray(res.state.neighbors.idx), np.asarray(ref.neighbors.idx))


def test_native_refuses_unsupported_features():
    with pytest.raises(ParameterError, match="backend"):
        _scene(backend="cuda")
    with pytest.raises(ParameterError, match="backend='native'.*local damping"):
        _scene(backend="native", local_damping=True)
    pos = np.array([[0.5, 0.5, 0.5], [1.6, 0.5, 0.5]])
    params = dem.LinearContact.create(1000.0)
    with pytest.raises(ParameterError, match="backend='native'.*periodic"):
        dem.init(pos, 0.5, params, dt=1e-3, periodic=True, box=4.0, backend="native")
    rolling = dem.DEMParams(dem.LinearContact.create(1000.0, 300.0, friction=0.5),
                            rolling=dem.RollingResistance.create(0.1))
    with pytest.raises(ParameterError, match="backend='native'.*rolling"):
        dem.init(pos, 0.5, rolling, dt=1e-3, backend="native")
    # a state switched to native by hand is refused at the step, naming the feature
    state = dem.init(pos, 0.5, params, dt=1e-3, local_damping=True)
    with pytest.raises(ParameterError, match="backend='native'.*local damping"):
        dem.step(_with_backend(state, "native"), params)


def test_missing_compiler_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "COMPILER", "no-such-compiler-xyz")
    with pytest.raises(native.NativeBuildError, match="no C\\+\\+ compiler"):
        native.build()
