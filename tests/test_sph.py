"""SPH tests: kernels, bad input, gradients vs finite differences, and every verification case at size "small"."""


import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.core import ParameterError, precision, replace
from particlejax.core.runner import rollout
from particlejax.sph import Scene, step
from particlejax.sph import verification

@pytest.mark.parametrize("case", verification.CASES, ids=lambda c: c.name)
def test_verification_small(case):
    rows = case.fn("small")
    assert rows, "a case must produce rows"
    for row in rows:
        assert np.isfinite(row.value), row
    failed = [r for r in rows if not r.passed]
    assert not failed, failed


def test_taylor_green_field_check_refuses_a_vortex_of_the_right_energy_but_the_wrong_field():
    """The jax-cfd field row sees what the kinetic-energy rows cannot: the analytic vortex at t passes (jax-cfd's
    own error, ~0.3%), the same speeds with the sign flipped, shifted by a quarter period, or decayed at twice
    the viscosity fail."""
    nu, t = 0.01, 0.46
    rng = np.random.default_rng(0)
    x = rng.uniform(0.0, 1.0, (400, 2))

    def vortex(p, viscosity):
        a = np.exp(-8 * np.pi**2 * viscosity * t)
        return a * np.stack([-np.cos(2 * np.pi * p[:, 0]) * np.sin(2 * np.pi * p[:, 1]),
                             np.sin(2 * np.pi * p[:, 0]) * np.cos(2 * np.pi * p[:, 1])], -1)

    check = verification.taylor_green_field_vs_jax_cfd
    tolerance = verification.TAYLOR_GREEN_FIELD_TOLERANCE
    assert check(x, vortex(x, nu), t, nu) < 0.01
    # the vortex's rms speed is amplitude / sqrt(2)
    assert check(x, -vortex(x, nu), t, nu) > 1.3  # sqrt(2)
    assert check(x, vortex(np.mod(x + [0.25, 0.0], 1.0), nu), t, nu) > 0.8  # orthogonal fields: 1
    assert check(x, vortex(x, 2 * nu), t, nu) > 2 * tolerance  # (1 - e^{-8 pi^2 nu t}) / sqrt(2) = 0.22


def test_continuity_density_energy_error_is_second_order_in_dt():
    """No viscosity, periodic box: the only energy error is the time integration's.  Kick-drift-kick is
    second order; the continuity density must not spoil it (it adds the change of the kernel sum over the
    drift, exact).  The flux at the drift's end alone, the update before, was first order (measured order
    0.98: 9.0e-4, 4.8e-4, 2.3e-4 at dt, dt/2, dt/4 below; now 5.0e-5, 1.6e-5, 3.9e-6, order 1.84 between dt
    and dt/4).  The XLA pass; the native pass's continuity density equals it (test_sph_native)."""
    from particlejax.core.runner import run
    from particlejax.sph import total_energy

    with precision("float64"):  # round-off far below the 4e-6 at dt/4
        state, params = verification.periodic_box(16, 0.0, np.random.default_rng(1))  # the small conservation case
        e0 = float(total_energy(state, params))
        errors = []
        for k in (1, 2, 4):  # the same end time; k runs of 200 steps share one compiled chunk
            p, s = replace(params, dt=params.dt / k), state
            for _ in range(k):
                s = run(step, s, p, int(s.step_count) + 200, save_every=200, keep_frames=False).state
            errors.append(abs(float(total_energy(s, p)) - e0) / e0)
    order = np.log2(errors[0] / errors[2]) / 2
    assert order > 1.6, (errors, order)
    assert errors[0] < 1e-4, errors


def test_continuity_state_without_its_kernel_sums_is_refused():
    from particlejax.sph import initialise_forces

    state, params = _tiny_dam(density="summation")
    assert state.kernel_sum.shape == (0,)  # summation density carries none
    switched = replace(state, config=dataclasses.replace(state.config, density="continuity"))
    with pytest.raises(ParameterError, match=r"kernel_sum has shape \(0,\); continuity density needs"):
        jax.eval_shape(step, switched, params)  # refused while tracing: nothing compiles
    ready = jax.jit(initialise_forces)(switched, params)
    nf = state.config.n_fluid
    # the kernel sums at the built positions are the summation densities
    assert ready.kernel_sum.shape == (nf,)
    np.testing.assert_allclose(np.asarray(ready.kernel_sum), np.asarray(state.density[:nf]), rtol=1e-6)
    jax.eval_shape(step, ready, params)  # accepted
    # ... and they are densities: rho0 where the lattice fills the support (the cubic spline's 2D lattice factor at
    # h = 1.3 dx: 1.0105).  Without the self term m_a W(0) they were 0.68 rho0; with dW/dr (eq. 33 as printed) < 0.
    x = np.asarray(state.position[:nf]) + np.asarray(state.config.origin)
    full = (x[:, 0] < 0.3) & (x[:, 1] < 0.7)  # support (2h = 0.325) inside the fluid and the walls
    np.testing.assert_allclose(np.asarray(ready.kernel_sum)[full], 1000.0, rtol=0.02)


def _tiny_dam(**kw):
    sc = Scene(0.125, 2, h_factor=1.3)
    sc.add_fluid_block([0, 0], [0.5, 1.0]).add_tank([0, 0], [1.5, 1.5])
    base = dict(sound_speed=50.0, reference_density=1000.0, alpha=0.05, gravity=[0.0, -9.81], dt=1e-4)
    base.update(kw)
    return sc.build(**base)


# --------------------------------------------------------------------------- bad input
def test_bad_smoothing_length_and_spacing():
    with pytest.raises(ParameterError, match="h_factor"):
        Scene(0.1, 2, h_factor=0.8)
    with pytest.raises(ParameterError, match="h_factor"):
        Scene(0.1, 2, h_factor=0.0)
    with pytest.raises(ParameterError, match="dx"):
        Scene(-0.1, 2)


def test_dt_above_cfl_is_refused():
    with pytest.raises(ParameterError, match="dt must be in"):
        _tiny_dam(dt=1e-2)


def test_low_sound_speed_warns():
    with pytest.warns(UserWarning, match="sound_speed"):
        _tiny_dam(sound_speed=5.0, dt=1e-4)


def test_fluid_inside_wall_is_refused():
    sc = Scene(0.1, 2)
    sc.add_fluid_block([0, 0], [1, 1]).add_obstacle_box([0.4, 0.0], [0.6, 0.3])
    with pytest.raises(ParameterError, match="inside walls"):
        sc.build(sound_speed=50.0, gravity=[0, -9.81], dt=1e-4)


def test_unknown_parameter_and_bad_ranges():
    with pytest.raises(ParameterError, match="unknown SPH parameter"):
        _tiny_dam(speed_of_sound=3.0)
    with pytest.raises(ParameterError, match="alpha"):
        _tiny_dam(alpha=-1.0)
    with pytest.raises(ParameterError, match="reference_density"):
        _tiny_dam(reference_density=0.0)
    # each range's bounds, checked by make_params (no build): refused just outside, accepted on an inclusive bound
    from particlejax.sph.model import make_params

    for name, bad, edge in (("dt", 0.0, 1e-6), ("sound_speed", 0.0, 1e-3), ("viscosity", -1e-6, 0.0), ("delta", 1.01, 1.0),
                            ("delta", -0.01, 0.0), ("xsph_epsilon", 1.01, 1.0), ("xsph_epsilon", -0.01, 0.0),
                            ("transport_pressure", -1.0, 0.0), ("gravitational_constant", -1.0, 0.0), ("softening", 0.0, 1e-3),
                            ("polytropic_constant", 0.0, 1e-3), ("confinement", -1.0, 0.0), ("damping", -1.0, 0.0)):
        with pytest.raises(ParameterError, match=rf"{name} must be in"):
            make_params(2, **{name: bad})
        make_params(2, **{name: edge})


def test_features_are_static_and_traced_only_when_used():
    state, _ = _tiny_dam()
    cfg = state.config
    assert cfg.artificial_viscosity and cfg.gravity and not cfg.laminar_viscosity and not cfg.self_gravity
    leaves = jax.tree_util.tree_leaves(state)
    assert all(isinstance(leaf, jax.Array) for leaf in leaves)


def _periodic_box(velocity):
    sc = Scene(0.125, 2, h_factor=1.3, periodic=(True, True), domain=([0.0, 0.0], [1.0, 1.0]))
    sc.add_fluid_block([0.0, 0.0], [1.0, 1.0], velocity=velocity)
    return sc.build(sound_speed=10.0, reference_density=1000.0, alpha=0.1, dt=1e-3)


def test_scenes_built_separately_share_one_compilation():
    # The neighbour-list holder and its displacement function compare by value: with a fresh closure
    # per build, the static part of the state differed, so every build recompiled initialise_forces and
    # the runner's chunk for the same shapes (~2 s and ~5 s here).  Equal structure and avals = one jit cache entry.
    def key(built):
        leaves, tree = jax.tree_util.tree_flatten(built)
        return tree, [(leaf.shape, leaf.dtype) for leaf in leaves]

    assert key(_tiny_dam()) == key(_tiny_dam(alpha=0.1))
    assert key(_periodic_box([0.1, 0.0])) == key(_periodic_box([0.0, 0.2]))
    assert key(_tiny_dam())[0] != key(_periodic_box([0.1, 0.0]))[0]


def _widened(state, field, extra):
    """``state`` with ``extra`` more (empty) columns in its neighbour table ``field``: a width that replaying
    ``reallocated()`` (x 1.5 each) from the initial table does not reach, as the runner's growth to what the
    positions of an overflowing chunk needed does not."""
    nbrs = getattr(state, field)
    idx = jnp.pad(nbrs.idx, ((0, 0), (0, extra)), constant_values=nbrs.idx.shape[0])
    return replace(state, **{field: dataclasses.replace(nbrs, idx=idx, max_occupancy=idx.shape[1])})


def _check_start_walls_and_delta(state, params):
    """At the hydrostatic start (surface y = 1, p = rho0 g (1 - y)) of ``_tiny_dam``:

    * Adami et al.'s wall pressure p_w = (sum p_f W + g . sum rho_f r_wf W) / sum W continues the hydrostatic line
      into the wall (measured within 0.1 % of rho0 g H).  With the g term's sign flipped (the seed's eq. 15 slip) it
      is short by 2 rho0 g (y_f - y_w) >= 12 % of rho0 g H.
    * The delta-SPH rate (Fourtakas' hydrostatic part removed) is ~0 there, and diffuses a bump: negative on the
      bumped particle, positive on its neighbours.  Anti-diffusion (the term's sign flipped) raised the bump."""
    from particlejax.sph.model import _kernel_sum_and_delta

    cfg, nf = state.config, state.config.n_fluid
    x = np.asarray(state.position) + np.asarray(cfg.origin)
    rho_g_h = 1000.0 * 9.81 * 1.0
    gap = np.min(np.linalg.norm(x[nf:, None] - x[None, :nf], axis=-1), 1)
    wet = gap < cfg.cutoff  # walls with a fluid neighbour (the others hold the background pressure)
    assert wet.sum() >= 20, wet.sum()
    p_w = np.asarray(state.pressure[nf:])[wet]
    np.testing.assert_allclose(p_w, rho_g_h * (1.0 - x[nf:][wet, 1]), atol=0.01 * rho_g_h)
    delta_cfg, delta_params = dataclasses.replace(cfg, delta_sph=True), replace(params, delta=0.1)
    rest = np.asarray(_kernel_sum_and_delta(state.position, state.density, state.mass, state.nbrs.idx, delta_params, delta_cfg)[1])
    k = int(np.argmin(np.linalg.norm(x[:nf] - [0.1875, 0.4375], axis=1)))  # an interior particle
    bumped = state.density.at[k].multiply(1.01)
    rate = np.asarray(_kernel_sum_and_delta(state.position, bumped, state.mass, state.nbrs.idx, delta_params, delta_cfg)[1])
    assert rate[k] < 0 and np.sum(np.delete(rate, k)) > 0, (rate[k], np.sum(np.delete(rate, k)))
    # the start's residual (float32 densities) is 3e-4 of the bump's rate (measured 0.45 against 1365)
    assert np.max(np.abs(rest)) < 1e-2 * abs(rate[k]), (np.max(np.abs(rest)), rate[k])


def test_runner_protocol_and_walls_hold(tmp_path):
    from particlejax.core.io import H5MDWriter, read_checkpoint_into
    from particlejax.core.runner import run

    state, params = _tiny_dam()
    _check_start_walls_and_delta(state, params)
    res = run(step, state, params, 200, save_every=100)
    assert set(res.state.health()) == {"position", "velocity", "density", "positive_density", "fluid_inside_wall"}
    assert float(np.min(res.state.closest_wall)) > 0.25 * res.state.config.dx
    x = res.frames["position"]
    assert np.all(x[..., 0] > 0) and np.all(x[..., 1] > 0) and np.all(x[..., 0] < 1.5)
    assert "observables/time" in res.frames
    assert "dt=" in res.state.instability_hint(params)
    grown = res.state.reallocated()
    assert grown.nbrs.max_occupancy > res.state.nbrs.max_occupancy
    # resume: a checkpoint's table width is restored exactly, from the initial state as the template
    wide = _widened(grown, "nbrs", 7)
    with H5MDWriter(tmp_path / "c.h5", dimension=2, xdmf=False) as writer:
        writer.write_checkpoint(wide)
    back = read_checkpoint_into(tmp_path / "c.h5", state)
    assert back.nbrs.max_occupancy == wide.nbrs.max_occupancy == back.nbrs.idx.shape[1]
    np.testing.assert_array_equal(np.asarray(back.nbrs.idx), np.asarray(wide.nbrs.idx))


def test_float32_default_and_float64_scope():
    state, params = _tiny_dam()
    assert state.position.dtype == jnp.float32 and params.alpha.dtype == jnp.float32
    jstep = jax.jit(step)
    s32 = state
    for _ in range(30):
        s32 = jstep(s32, params)
    with precision("float64"):
        s64, p64 = _tiny_dam()
        assert s64.position.dtype == jnp.float64 and p64.sound_speed.dtype == jnp.float64
        start64 = s64
        for _ in range(30):
            s64 = jstep(s64, p64)
        assert s64.velocity.dtype == jnp.float64 and s64.time.dtype == jnp.float64
        frame = s64.frame()
        assert frame["position"].dtype == jnp.float64
        x64 = np.asarray(frame["position"])
        # Mixed precisions are refused, not promoted half-way (a float32 state with float64 params).
        with pytest.raises(ParameterError, match="params.dt must have the state's dtype float32"):
            jax.jit(step)(s32, p64)
    x32 = np.asarray(s32.frame()["position"], np.float64)
    # Same start, same physics: the two runs differ at float32 round-off (~1e-7 of the 1.5 m tank, grown over
    # 30 steps), neither identical (a silently float32 "float64" run) nor by more than 1e-4.
    diff = float(np.max(np.abs(x64 - x32)))
    assert 0.0 < diff < 1e-4, diff
    # A float64 state used outside its scope would be truncated to float32 by JAX: refused (even though the
    # jitted step was compiled for these shapes inside the scope), for the step and the frame.
    with pytest.raises(ParameterError, match="precision must be 'float64'"):
        jstep(start64, p64)
    with pytest.raises(ParameterError, match="precision must be 'float64'"):
        s64.frame()


# --------------------------------------------------------------------------- gradients
GRAD_PARAMS = ["alpha", "sound_speed", "reference_density", "delta", "viscosity", "confinement", "damping"]


def test_grad_matches_central_differences_float64():
    with precision("float64"):
        sc = Scene(0.125, 2, h_factor=1.3)
        sc.add_fluid_block([0, 0], [0.5, 1.0]).add_tank([0, 0], [1.5, 1.5])
        state, params = sc.build(
            sound_speed=50.0, reference_density=1000.0, alpha=0.05, delta=0.1, viscosity=1e-3, wall="no_slip",
            gravity=[0.0, -9.81], dt=2e-4, skin_factor=1.0, confinement=5.0, damping=2.0,  # toy-star terms, here only for their gradients
        )
        nf = state.config.n_fluid
        # Make the state move first so that every term (viscosity, AV, δ) is active.
        jstep = jax.jit(step)
        for _ in range(20):
            state = jstep(state, params)

        def loss(p):
            out = rollout(step, state, p, 8, save_every=4)
            s = out.state
            return jnp.sum(s.position[:nf, 0] * s.velocity[:nf, 0]) + 1e-6 * jnp.sum(s.pressure[:nf])

        # one compiled program for the gradient and the finite-difference values (its primal output)
        value_and_grad = jax.jit(jax.value_and_grad(loss))
        grads = value_and_grad(params)[1]
        f = lambda p: value_and_grad(p)[0]  # noqa: E731
        for name in GRAD_PARAMS:
            value = getattr(params, name)
            # Central differences at 1e-4 of each value: truncation O(eps²) ~ 1e-8 of the gradient; the loss's
            # round-off (~1e-14: the continuity density is ρ + S_new - S_old with kernel sums S ~ ρ0 = 1000)
            # over eps stays below 1e-7 of it.  At 1e-6 of the value that round-off reaches 1e-4 (viscosity).
            # Measured: all seven within 3e-7 of jax.grad.
            eps = 1e-4 * max(abs(float(value)), 1e-3)
            plus = f(replace(params, **{name: value + eps}))
            minus = f(replace(params, **{name: value - eps}))
            fd = float(plus - minus) / (2 * eps)
            g = float(getattr(grads, name))
            assert abs(g - fd) <= 1e-5 * max(abs(fd), 1e-8) + 1e-9, (name, g, fd)
            assert g != 0.0, name


def test_self_gravity_gradients_match_central_differences_float64():
    """G and the softening ε enter only the direct sum: its gradient against central differences (float64)."""
    from particlejax.sph.model import make_params, self_gravity

    with precision("float64"):
        rng = np.random.default_rng(3)
        x = jnp.asarray(rng.uniform(-1.0, 1.0, (40, 3)))
        m = jnp.asarray(rng.uniform(0.5, 1.5, 40))
        params = make_params(3, gravitational_constant=0.7, softening=0.2)

        def loss(p):
            a = self_gravity(x, m, p, None)
            return jnp.sum(a * x) + jnp.sum(a**2)

        grads = jax.grad(loss)(params)
        for name in ("gravitational_constant", "softening"):
            value = getattr(params, name)
            eps = 1e-6 * float(value)
            fd = (loss(replace(params, **{name: value + eps})) - loss(replace(params, **{name: value - eps}))) / (2 * eps)
            g = float(getattr(grads, name))
            assert g != 0.0 and abs(g - float(fd)) <= 1e-6 * abs(float(fd)), (name, g, float(fd))


def test_time_step_limits_have_finite_derivatives_for_a_fluid_at_rest():
    # A fluid at rest has max |v| = 0, where d sqrt/dx is infinite: forward-mode Jacobians through the
    # CFL limit were NaN (the calibration's start-up channel had to start from a 1e-9 plug).
    from particlejax.sph.model import time_step_limits

    sc = Scene(0.125, 2, h_factor=1.3)
    sc.add_fluid_block([0, 0], [0.5, 0.5]).add_tank([0, 0], [1.0, 1.0])
    state, params = sc.build(sound_speed=20.0, reference_density=1000.0, viscosity=1e-3, gravity=[0.0, 0.0], dt=1e-4)
    assert float(jnp.max(jnp.abs(state.velocity))) == 0.0

    def cfl(sound_speed, velocity_scale):
        s = replace(state, velocity=state.velocity * velocity_scale)
        return time_step_limits(s, replace(params, sound_speed=sound_speed))["cfl"]

    value, tangent = jax.jvp(cfl, (params.sound_speed, jnp.float32(1.0)), (jnp.float32(1.0), jnp.float32(1.0)))
    grad = jax.grad(cfl, argnums=(0, 1))(params.sound_speed, jnp.float32(1.0))
    assert np.isfinite(float(tangent)) and all(np.isfinite(float(g)) for g in grad)
    # at rest the CFL limit is cfl h / c0 (Config.cfl = 0.25, h = 1.3 dx): its c0-derivative is -limit / c0
    np.testing.assert_allclose(float(value), 0.25 * 1.3 * 0.125 / float(params.sound_speed), rtol=1e-6)
    assert state.config.cfl == 0.25
    np.testing.assert_allclose(float(grad[0]), -float(value) / float(params.sound_speed), rtol=1e-5)


def test_pair_viscosities_and_xsph_match_their_formulae():
    """One approaching pair at r = h/4 (p = 0, rho = rho0), against the formulae the docstrings cite:
    Monaghan's Pi_ab = -alpha c mu / rho, mu = h v_ab.r_ab / (r^2 + 0.01 h^2) (dropping the 0.01 h^2 gives 1.16x here);
    Morris' m nu (rho_a + rho_b)/(rho_a rho_b) (r.grad W)/(r^2 + 0.01 h^2) v_ab (a factor 2 slip gives 2x);
    XSPH eps m/rho W (v_b - v_a) (eps = 0.3: ignoring it gives 3.3x).  float32 round-off: rtol 1e-5."""
    from particlejax.sph.kernels import Kernel
    from particlejax.sph.model import Config, forces, make_params

    dx, h, rho0, c0, alpha, nu, eps = 0.1, 0.13, 1000.0, 10.0, 0.1, 1e-3, 0.3
    kernel = Kernel("wendland", 2)
    cfg = Config(dim=2, n_fluid=2, n_total=2, dx=dx, h=h, box=(1.0, 1.0), periodic=(False, False), kernel=kernel,
                 gravity=False, artificial_viscosity=True, laminar_viscosity=False, xsph=True)
    params = make_params(2, sound_speed=c0, reference_density=rho0, alpha=alpha, viscosity=nu, xsph_epsilon=eps)
    r = 0.25 * h
    x = jnp.asarray([[0.5, 0.5], [0.5 + 0.6 * r, 0.5 + 0.8 * r]])
    v = jnp.asarray([[1.0, 0.5], [-0.5, 0.0]])
    m = rho0 * dx**2
    args = (x, v, jnp.full(2, rho0), jnp.zeros(2), jnp.full(2, m), jnp.zeros((0, 2)), jnp.asarray([[1], [0]], jnp.int32))
    d, vab = np.asarray(x[0] - x[1]), np.asarray(v[0] - v[1])
    assert vab @ d < 0  # approaching: the artificial viscosity acts
    grad = float(kernel.dw(r, h)) / r * d
    eta2 = 0.01 * h * h
    pi = -alpha * c0 * (h * (vab @ d) / (r * r + eta2)) / rho0
    acc, corr, _ = forces(*args, params, cfg)
    np.testing.assert_allclose(np.asarray(acc[0]), -m * pi * grad, rtol=1e-5)
    np.testing.assert_allclose(np.asarray(acc[1]), m * pi * grad, rtol=1e-5)  # antisymmetric
    np.testing.assert_allclose(np.asarray(corr[0]), eps * m / rho0 * float(kernel.w(r, h)) * -vab, rtol=1e-5)
    lam = dataclasses.replace(cfg, artificial_viscosity=False, laminar_viscosity=True, xsph=False)
    acc = forces(*args, params, lam)[0]
    morris = m * nu * 2 * rho0 / rho0**2 * (d @ grad) / (r * r + eta2) * vab
    np.testing.assert_allclose(np.asarray(acc[0]), morris, rtol=1e-5)


def test_tait_pressure_has_sound_speed_c0_for_any_gamma():
    """Tait p = B ((rho/rho0)^gamma - 1), B = rho0 c0^2 / gamma: dp/drho = c0^2 at rho0 whatever gamma, and the
    power law itself (gamma 7 hard-coded gave 7/3 c0^2 at gamma = 3; B = rho0 c0^2 gave gamma c0^2)."""
    from particlejax.sph.kernels import Kernel
    from particlejax.sph.model import Config, make_params, pressure_of

    params = make_params(2, sound_speed=10.0, reference_density=1000.0)
    for gamma in (7.0, 3.0):
        cfg = Config(dim=2, n_fluid=1, n_total=1, dx=0.1, h=0.13, box=(1.0, 1.0), periodic=(False, False),
                     kernel=Kernel("wendland", 2), gamma=gamma)
        rho = jnp.asarray([999.0, 1001.0, 1100.0])
        p = np.asarray(pressure_of(rho, params, dataclasses.replace(cfg, eos="tait")), float)
        # central difference over +-1 kg/m^3: truncation (gamma-1)(gamma-2)/6 (1e-3)^2 ~ 1e-6 of c0^2; float32 p ~ 1e-4
        np.testing.assert_allclose((p[1] - p[0]) / 2.0, 100.0, rtol=1e-3, err_msg=gamma)
        np.testing.assert_allclose(p[2], 1000.0 * 100.0 / gamma * (1.1**gamma - 1.0), rtol=1e-5, err_msg=gamma)
