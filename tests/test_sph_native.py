"""The fused C++ SPH pass (backend="native") against the XLA step: same states to round-off, same gradients,
clean refusals (features it lacks, no compiler)."""

import dataclasses
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.core import ParameterError, precision, replace
from particlejax.core.runner import advance as advance_steps
from particlejax.sph import Scene, native, step
from particlejax.sph.cases import dam_break, poiseuille, toy_star

pytestmark = pytest.mark.skipif(not native.available(), reason="no C++ compiler for the native SPH kernel")


def _native(state):
    """The same scene on the native pass (one scene build instead of two; Scene.build(backend="native") is
    the user's way, exercised in test_native_equals_xla_dam_break_float32)."""
    native.load()
    return replace(state, config=dataclasses.replace(state.config, backend="native"))


def _run(state, params, n):
    return jax.jit(lambda s, p: advance_steps(step, s, p, n))(state, params)


def _runs_native(state, params):
    """Whether the compiled step calls the FFI kernel: a native state silently stepping through the XLA pass agreed
    with the XLA state to round-off, so every comparison below passed without the C++ running."""
    return "particlejax_sph_pass" in jax.jit(step).lower(state, params).as_text()


def _close(a, b, fields=("position", "velocity", "density", "pressure", "acceleration"), rtol=1e-5):
    for f in fields:
        x, y = np.asarray(getattr(a, f)), np.asarray(getattr(b, f))
        finite = np.isfinite(x)  # closest_wall is inf for a particle that never saw a wall: the same ones on both
        assert np.array_equal(finite, np.isfinite(y)), (f, int((finite != np.isfinite(y)).sum()))
        x, y = x[finite], y[finite]
        scale = np.abs(x).max() + 1e-30
        assert np.abs(x - y).max() <= rtol * scale, (f, np.abs(x - y).max(), scale)


def test_native_equals_xla_dam_break_float32():
    # continuity density, Tait, artificial viscosity, delta-SPH with the hydrostatic correction, free-slip walls
    sx, params = dam_break(10)
    sn, _ = dam_break(10, backend="native")
    assert sn.config.backend == "native" and sx.config.backend == "xla"
    assert _runs_native(sn, params) and not _runs_native(sx, params)
    # closest_wall is a running minimum from the build's (XLA) initial pass: start both from inf so that the
    # compared values are the native kernel's own wall distances
    inf = jnp.full_like(sx.closest_wall, jnp.inf)
    sx, sn = replace(sx, closest_wall=inf), replace(sn, closest_wall=inf)
    one = jax.jit(step)  # one compilation per backend
    a, b = one(sx, params), one(sn, params)
    # One step: round-off.  The continuity density is ρ + S_new - S_old with kernel sums S ~ ρ0 = 1000 that
    # the two backends add in different orders: a few float32 ulps of ρ0 (measured 2.4e-7 of it), which the
    # Tait EOS turns into ρ0 c0² 2.4e-7 ≈ 0.9 Pa, 4.8e-5 of the largest pressure ρ g 2a (measured); the
    # accelerations and velocities follow (3.2e-5, 1.6e-5).
    _close(a, b, fields=("position", "density", "kernel_sum", "closest_wall"), rtol=1e-6)  # closest_wall: as position
    assert np.isfinite(np.asarray(a.closest_wall)).sum() > 0  # the column stands on the floor and the left wall
    _close(a, b, fields=("velocity", "pressure", "acceleration"), rtol=1e-4)
    for _ in range(39):  # 40 steps: the walls push back and the rows start to slide; round-off growth only
        a, b = one(a, params), one(b, params)
    _close(a, b, fields=("position", "density", "closest_wall"), rtol=1e-5)  # measured 7.9e-8, 1.7e-6
    _close(a, b, fields=("velocity",), rtol=1e-3)  # measured 1.2e-4


def test_native_equals_xla_periodic_no_slip_summation_float64():
    # summation density, linear EOS, Morris viscosity with no-slip ghost velocities, a periodic axis
    with precision("float64"):
        sx, params, _ = poiseuille(10)
        sn = _native(sx)
        assert _runs_native(sn, params)
        a, b = _run(sx, params, 30), _run(sn, params, 30)
        _close(a, b, rtol=1e-9)  # pressure = c0^2 (rho - rho0): cancellation
        assert float(jnp.max(jnp.abs(a.velocity))) > 1e-3  # it moved


def _small_scene(dim, kernel, **kw):
    """A random-velocity block in a closed tank, 0.1 spacing: tens (1D) to hundreds (3D) of fluid particles."""
    sc = Scene(0.1, dim, h_factor=1.3, kernel=kernel)
    upper = [0.5] * (dim - 1) + [0.6]
    rng = np.random.default_rng(0)
    sc.add_fluid_block([0.0] * dim, upper, velocity=lambda x: 0.3 * rng.standard_normal(x.shape))
    sc.add_tank([0.0] * dim, [0.8] * dim)
    return sc.build(sound_speed=20.0, reference_density=1000.0, dt=1e-3, expected_max_velocity=1.0, **kw)


@pytest.mark.parametrize("dim, kernel, kw", [
    # the wall-pressure floor with a background pressure (the linear EOS goes below it where the block expands)
    (1, "gaussian", dict(alpha=0.1, delta=0.1, gravity=[-9.81], damping=2.0, eos="linear", background_pressure=100.0,
                         wall_pressure_floor=True)),
    # laminar viscosity without the walls' term (free slip)
    (3, "cubic_spline", dict(alpha=0.1, delta=0.1, gravity=[0.0, 0.0, -9.81], damping=2.0, viscosity=0.05, wall="free_slip")),
], ids=["1d-gaussian-background-pressure-floor", "3d-cubic-free-slip-laminar"])
def test_native_equals_xla_across_configurations(dim, kernel, kw):
    # the dimensions, kernels and terms the two scenes above leave out (damping, free-slip laminar viscosity, the
    # wall-pressure floor with a background pressure): a sign error in any of them passed every other test
    with precision("float64"):
        sx, params = _small_scene(dim, kernel, **kw)
        sn = _native(sx)
        assert _runs_native(sn, params)
        inf = jnp.full_like(sx.closest_wall, jnp.inf)  # the kernel's own wall distances (see the dam break)
        a, b = _run(replace(sx, closest_wall=inf), params, 10), _run(replace(sn, closest_wall=inf), params, 10)
        # float64 round-off after 10 steps (sums in a different order): measured below 4e-14 of each field's largest
        # value; 1e-9 leaves room and is far below what a wrong term gives (damping's sign: 1e-4 of the positions)
        _close(a, b, fields=("position", "velocity", "density", "pressure", "acceleration", "closest_wall"), rtol=1e-9)
        assert np.isfinite(np.asarray(a.closest_wall)).any()


def test_grad_through_native_equals_xla():
    # the backward pass is the XLA pass's VJP: gradients agree to round-off (the forward states do too)
    with precision("float64"):
        sx, params = dam_break(10)
        sn = _native(sx)
        assert _runs_native(sn, params)

        def loss(state, alpha, c0):
            p = replace(params, alpha=alpha, sound_speed=c0)
            s = step(step(state, p), p)  # two steps: the second pass's backward gets cotangents of x, v, rho too
            return jnp.sum(s.velocity[: state.config.n_fluid, 0] ** 2) + 1e-6 * jnp.sum(s.pressure)

        gx = jax.jit(jax.grad(loss, argnums=(1, 2)))(sx, params.alpha, params.sound_speed)
        gn = jax.jit(jax.grad(loss, argnums=(1, 2)))(sn, params.alpha, params.sound_speed)
        for u, w in zip(gx, gn):
            assert abs(float(u)) > 0 and np.isclose(float(u), float(w), rtol=1e-8), (gx, gn)


def test_unsupported_features_refused_or_fall_back():
    with pytest.raises(ParameterError, match="polytropic"):
        toy_star(12, backend="native")  # refused before anything is allocated
    cfg = dam_break(10)[0].config
    for feature in (dict(eos="polytropic"), dict(xsph=True), dict(transport_velocity=True), dict(self_gravity=True),
                    dict(confinement=True)):  # the C++ pass has no confinement force: it would drop it silently
        assert native.unsupported(dataclasses.replace(cfg, **feature))
        assert native.resolve("auto", dataclasses.replace(cfg, **feature)) == "xla"
    assert native.resolve("auto", cfg) == "native"
    assert not native.unsupported(dataclasses.replace(cfg, damping=True))  # implemented (compared below)
    with pytest.raises(ParameterError, match="backend must be one of"):
        native.resolve("fortran", cfg)


_CFG = None


@pytest.fixture(autouse=True, scope="module")
def _config():
    global _CFG
    _CFG = dam_break(10)[0].config
    yield


def test_missing_compiler_falls_back_with_one_warning(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "COMPILER", "particlejax-no-such-compiler")
    monkeypatch.setenv("PARTICLEJAX_CACHE", str(tmp_path))
    monkeypatch.setitem(native._state, "lib", None)  # as in a fresh process
    monkeypatch.setitem(native._state, "error", None)
    monkeypatch.setitem(native._state, "warned", False)
    with pytest.raises(native.NativeBuildError, match="no C\\+\\+ compiler"):
        native.build()
    cfg = _CFG
    with pytest.raises(native.NativeBuildError):
        native.resolve("native", cfg)
    with pytest.warns(RuntimeWarning, match="XLA step"):
        assert native.resolve("auto", cfg) == "xla"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert native.resolve("auto", cfg) == "xla"  # warned once per process
