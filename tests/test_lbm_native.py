"""The fused C++ D2Q9 kernel (particlejax.lbm.native) against the XLA step it replaces.

Reference: the XLA step (``backend="xla"``), itself verified against Ghia, Poiseuille,
Taylor-Green and jax-cfd (tests/test_lbm*.py).  The kernel does the same arithmetic in a
different order (one node at a time, 1/rho by a divide instead of Newton steps), so the
two agree to roundoff: float32 eps = 6e-8 times the ~10 roundings a population goes
through per step, accumulated over the steps, on deviations |h| <~ 0.06 -> atol 5e-7
(measured 3e-8 after 50 steps); float64 atol 1e-13 (measured 5e-17).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import lbm
from particlejax.core import ParameterError, precision, replace
from particlejax.core import runner as core_runner
from particlejax.lbm import lattice as L
from particlejax.lbm import native

ATOL = {"float32": 5e-7, "float64": 1e-13}


def _cavity(ny=18, nx=22):
    """Lid cavity with a round obstacle: bounce-back, moving wall, corners."""
    yy, xx = np.mgrid[:ny, :nx]
    solid = (yy - ny // 2) ** 2 + (xx - nx // 3) ** 2 < 9
    return lbm.make_geometry((ny, nx), solid=solid, walls=("left", "right", "bottom"), lid="top")


def _run(step_params, state, n):
    return jax.jit(lambda s: jax.lax.fori_loop(0, n, lambda _, x: lbm.step(x, step_params), s))(state)


def _planes(state):
    return np.asarray(L.stack(state.f))


def _runs_kernel(fn, *args):
    """True when ``fn`` at ``args`` lowers to the kernel's FFI call: a backend that silently ran the XLA step
    would pass every native-vs-XLA comparison.  Lowering traces without compiling (cheap), and reads the
    program itself, so a jit cache hit cannot hide it as a trace-time counter could."""
    return "particlejax_lbm_d2q9_" in jax.jit(fn).lower(*args).as_text()  # native.TARGETS: _f32 / _f64


@pytest.fixture(scope="module", autouse=True)
def _built():
    if not native.available():  # the CI image and this machine have g++: a missing one is a defect here
        pytest.fail(f"native LBM kernel unavailable: {native._state['error']}")


@pytest.mark.parametrize("collision, dtype", [("bgk", "float32"), ("trt", "float32"), ("bgk", "float64")])
def test_native_equals_xla_cavity_with_obstacle_and_forcing(collision, dtype):
    with precision(dtype):
        geo = _cavity()
        rng = np.random.default_rng(1)
        state = lbm.init(geo, 1.0, 0.02 * rng.standard_normal(geo.solid.shape + (2,)))
        kw = dict(wall_velocity=(0.1, 0.02), body_force=(1e-4, -2e-5), gravity=(0.0, -1e-4), collision=collision)
        ref = _run(lbm.make_params(0.7, **kw), state, 40)
        out = _run(lbm.make_params(0.7, backend="native", **kw), state, 40)
        assert _runs_kernel(lambda s: lbm.step(s, lbm.make_params(0.7, backend="native", **kw)), state), "lbm.step ran the XLA step"
        multi = jax.jit(lambda s: native.advance(s, lbm.make_params(0.7, backend="native", **kw), 40))(state)
        assert out.f[0].dtype == jnp.dtype(dtype)
        assert np.abs(_planes(ref)).max() > 1e-2  # a flow, not a resting lattice
        np.testing.assert_allclose(_planes(out), _planes(ref), rtol=0, atol=ATOL[dtype])
        np.testing.assert_allclose(_planes(multi), _planes(ref), rtol=0, atol=ATOL[dtype])
        assert int(multi.step_count) == 40 and float(multi.time) == 40.0
        np.testing.assert_array_equal(np.asarray(multi.forcing), np.asarray(ref.forcing))
        # solid nodes hold the rest state, as in the XLA step
        assert not np.abs(_planes(multi)[:, np.asarray(geo.solid)]).any()


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_native_equals_xla_periodic_forced_channel(dtype):
    """Fully periodic lattice (the kernel's no-solid path) with Guo forcing; walls are in the cavity test."""
    with precision(dtype):
        for geo in (lbm.make_geometry((8, 16)),):
            rng = np.random.default_rng(2)
            state = lbm.init(geo, 1.0 + 0.01 * rng.standard_normal(geo.solid.shape), 0.01 * rng.standard_normal(geo.solid.shape + (2,)))
            ref = _run(lbm.make_params(0.9, body_force=(2e-5, 0.0)), state, 30)
            out = _run(lbm.make_params(0.9, body_force=(2e-5, 0.0), backend="auto"), state, 30)
            np.testing.assert_allclose(_planes(out), _planes(ref), rtol=0, atol=ATOL[dtype])
            auto = lbm.make_params(0.9, body_force=(2e-5, 0.0), backend="auto")
            assert _runs_kernel(lambda s: lbm.step(s, auto), state), "backend='auto' ran the XLA step"
            assert not _runs_kernel(lambda s: lbm.step(s, lbm.make_params(0.9, body_force=(2e-5, 0.0))), state)


@pytest.mark.parametrize("walled", [False, True])
def test_native_equals_xla_with_gravity_alone(walled):
    """Gravity without a body force still forces the flow (F = rho g): the kernel must not take its unforced path."""
    with precision("float32"):
        geo = _cavity() if walled else lbm.make_geometry((8, 16))
        rng = np.random.default_rng(5)
        shape = geo.solid.shape
        state = lbm.init(geo, 1.0 + 0.01 * rng.standard_normal(shape), 0.01 * rng.standard_normal(shape + (2,)))
        ref = _run(lbm.make_params(0.9, gravity=(1e-4, -2e-4)), state, 30)
        out = _run(lbm.make_params(0.9, gravity=(1e-4, -2e-4), backend="native"), state, 30)
        still = _run(lbm.make_params(0.9), state, 30)
        # gravity moves the populations by ~30 steps x |g| (measured 2e-3 and 4e-3), 4e3 x the tolerance below
        assert np.abs(_planes(ref) - _planes(still)).max() > 100 * ATOL["float32"]
        np.testing.assert_allclose(_planes(out), _planes(ref), rtol=0, atol=ATOL["float32"])


def test_native_equals_xla_on_a_lattice_big_enough_for_threads():
    """512 x 520: the kernel splits it between threads (one per 128 K cells, up to the cores here)."""
    with precision("float32"):
        geo = _cavity(520, 512)
        rng = np.random.default_rng(3)
        state = lbm.init(geo, 1.0, 0.02 * rng.standard_normal(geo.solid.shape + (2,)))
        kw = dict(wall_velocity=(0.1, 0.0), body_force=(1e-5, 0.0), collision="trt")
        ref = _run(lbm.make_params(0.7, **kw), state, 3)
        out = jax.jit(lambda s: native.advance(s, lbm.make_params(0.7, **kw), 3))(state)
        assert native.threads((520, 512)) == min(2, native.threads())
        np.testing.assert_allclose(_planes(out), _planes(ref), rtol=0, atol=ATOL["float32"])


def test_runner_and_vmap_through_native():
    """lbm.run (core runner, chunked scan) and a vmapped tau sweep give the XLA results."""
    with precision("float32"):
        geo = _cavity(12, 12)
        state = lbm.init(geo)
        p_x = lbm.make_params(0.8, wall_velocity=(0.05, 0.0))
        p_n = lbm.make_params(0.8, wall_velocity=(0.05, 0.0), backend="native")
        a = lbm.run(state, p_x, 20, save_every=10).state
        b = lbm.run(state, p_n, 20, save_every=10).state
        np.testing.assert_allclose(_planes(b), _planes(a), rtol=0, atol=ATOL["float32"])
        # the runner's chunk program (what lbm.run compiles) holds the kernel
        assert _runs_kernel(lambda s: core_runner._chunk(lbm.step, s, p_n, 2, 10), state), "lbm.run ran the XLA step"

        taus = jnp.array([0.6, 0.9, 1.3])

        def final_ke(tau, backend):
            p = lbm.make_params(0.8, wall_velocity=(0.05, 0.0), backend=backend)
            p = _with(p, tau=tau)
            s = jax.lax.fori_loop(0, 15, lambda _, x: lbm.step(x, p), state)
            return jnp.sum(lbm.macroscopic(s)[1] ** 2)

        ke_n = jax.jit(jax.vmap(lambda t: final_ke(t, "native")))(taus)
        ke_x = jax.vmap(lambda t: final_ke(t, "xla"))(taus)
        assert _runs_kernel(jax.vmap(lambda t: final_ke(t, "native")), taus), "vmap ran the XLA step"
        np.testing.assert_allclose(np.asarray(ke_n), np.asarray(ke_x), rtol=1e-5)
        assert len(set(np.round(np.asarray(ke_n), 9))) == 3  # the batch members differ


def test_grad_through_native_equals_xla_and_finite_differences():
    """d(kinetic energy after 15 steps)/d(tau, lid speed, body force) in float64: native = XLA = central FD."""
    with precision("float64"):
        geo = _cavity(10, 12)
        state = lbm.init(geo)

        def loss(theta, backend):
            tau, lid, force = theta[0], theta[1], theta[2]
            p = lbm.make_params(0.8, collision="trt", backend=backend)
            p = _with(p, tau=tau, wall_velocity=jnp.stack([lid, 0.0 * lid]), body_force=jnp.stack([force, 0.0 * force]))
            s = jax.lax.fori_loop(0, 15, lambda _, x: lbm.step(x, p), state)
            return jnp.sum(lbm.macroscopic(s, p)[1] ** 2)

        theta = jnp.array([0.8, 0.06, 2e-4])
        g_nat = np.asarray(jax.jit(jax.grad(lambda t: loss(t, "native")))(theta))
        g_xla = np.asarray(jax.jit(jax.grad(lambda t: loss(t, "xla")))(theta))
        assert _runs_kernel(jax.grad(lambda t: loss(t, "native")), theta), "grad ran the XLA step"  # forward: the kernel
        f_nat = jax.jit(lambda t: loss(t, "native"))
        fd = []
        for k, h in enumerate((1e-5, 1e-6, 1e-7)):
            e = np.zeros(3)
            e[k] = h
            fd.append((float(f_nat(theta + e)) - float(f_nat(theta - e))) / (2 * h))
        assert np.all(np.abs(g_nat) > 0)
        np.testing.assert_allclose(g_nat, g_xla, rtol=1e-10)
        np.testing.assert_allclose(g_nat, fd, rtol=1e-6)


def _with(p, **changes):
    return replace(p, **changes)


def test_unsupported_features_refused_or_fall_back():
    with precision("float32"):
        geo = lbm.make_geometry((10, 20), walls=("bottom", "top"), velocity_side="left", pressure_side="right")
        state = lbm.init(geo)
        kw = dict(inlet_velocity=(0.02, 0.0))
        with pytest.raises(ParameterError, match="Zou-He velocity side"):
            lbm.step(state, lbm.make_params(0.8, backend="native", **kw))
        with pytest.raises(ParameterError, match="Zou-He"):
            native.advance(state, lbm.make_params(0.8, **kw), 3)
        ref = _run(lbm.make_params(0.8, **kw), state, 2)
        auto = _run(lbm.make_params(0.8, backend="auto", **kw), state, 2)
        np.testing.assert_array_equal(_planes(auto), _planes(ref))  # the XLA step itself
        sc = lbm.init(lbm.make_geometry((8, 8)), 1.0 + 0.1 * np.random.default_rng(0).random((8, 8)), shan_chen="single")
        with pytest.raises(ParameterError, match="Shan-Chen"):
            lbm.step(sc, lbm.make_params(1.0, sc_coupling=-4.0, backend="native"))
    with pytest.raises(ParameterError, match="backend"):
        lbm.make_params(0.8, backend="cuda")
    with pytest.raises(ParameterError, match="steps"):
        native.advance(state, lbm.make_params(0.8), 0)


def test_missing_compiler_falls_back_with_one_warning(monkeypatch, tmp_path):
    """No compiler: backend='auto' runs the XLA step with one RuntimeWarning, 'native' raises NativeBuildError."""
    monkeypatch.setattr(native, "COMPILER", "particlejax-no-such-compiler")
    monkeypatch.setenv("PARTICLEJAX_CACHE", str(tmp_path))
    monkeypatch.setitem(native._state, "lib", None)  # as in a fresh process
    monkeypatch.setitem(native._state, "error", None)
    monkeypatch.setitem(native._state, "warned", False)
    with precision("float32"):
        state = lbm.init(lbm.make_geometry((8, 8)), 1.0, (0.01, 0.0))
        with pytest.warns(RuntimeWarning, match="no C\\+\\+ compiler.*particlejax-no-such-compiler"):
            out = lbm.step(state, lbm.make_params(0.8, backend="auto"))
        np.testing.assert_array_equal(_planes(out), _planes(lbm.step(state, lbm.make_params(0.8))))
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # only one warning per process
            lbm.step(state, lbm.make_params(0.8, backend="auto"))
        with pytest.raises(native.NativeBuildError, match="no C\\+\\+ compiler"):
            lbm.step(state, lbm.make_params(0.8, backend="native"))
    assert not list(tmp_path.iterdir())  # nothing was built


def test_compile_error_is_reported(monkeypatch, tmp_path):
    monkeypatch.setattr(native, "FLAGS", native.FLAGS + ("-DPJX_BROKEN=1", "-include", "particlejax_missing_header.h"))
    monkeypatch.setenv("PARTICLEJAX_CACHE", str(tmp_path))
    with pytest.raises(native.NativeBuildError, match="building the LBM kernel failed"):
        native.build()
    assert not list(tmp_path.glob("*.so"))  # no half-written library left behind
