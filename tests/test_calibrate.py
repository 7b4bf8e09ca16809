"""particlejax.calibrate: spaces, targets, losses, optimisers, Laplace uncertainty, gradients of the scene losses."""

import dataclasses
import math
import re
import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.calibrate import losses, optimize, scenes, spaces, targets, uncertainty
from particlejax.core import ParameterError
from particlejax.core.precision import precision


def test_transforms_round_trip_and_stay_inside_bounds():
    space = spaces.ParameterSpace([
        spaces.Parameter("k", 0.0, math.inf, "log"),
        spaces.Parameter("mu", 0.0, 2.0, "logit"),
        spaces.Parameter("g", 1e3, 1e6, "log_logit"),
        spaces.Parameter("x", -1.0, 1.0, "linear"),
        spaces.Parameter("e", 0.5, 2.0, "logit"),  # low != 0: the logit maps (x - low) / (high - low)
    ])
    values = {"k": 2e4, "mu": 0.4, "g": 5e4, "x": 0.25, "e": 0.8}
    with precision("float64"):
        z = space.inverse(values)
        back = space.forward(z)
        for k, v in values.items():
            assert float(back[k]) == pytest.approx(v, rel=1e-12)
        extreme = space.forward(jnp.array([[60.0, 60.0, 60.0, 0.0, 60.0], [-60.0, -60.0, -60.0, 0.0, -60.0]]))
    assert np.all(np.asarray(extreme["mu"]) <= 2.0) and np.all(np.asarray(extreme["mu"]) >= 0.0)
    assert np.all(np.asarray(extreme["e"]) <= 2.0) and np.all(np.asarray(extreme["e"]) >= 0.5)
    assert np.all(np.asarray(extreme["g"]) <= 1e6 * (1 + 1e-12)) and np.all(np.asarray(extreme["g"]) >= 1e3 * (1 - 1e-12))
    assert np.all(np.asarray(extreme["k"]) > 0)


def test_space_rejects_bad_input_naming_the_parameter():
    with pytest.raises(ParameterError, match="mu"):
        spaces.Parameter("mu", 1.0, 0.5, "logit")
    with pytest.raises(ParameterError, match="transform"):
        spaces.Parameter("k", 1.0, 2.0, "cubic")
    space = spaces.ParameterSpace([spaces.Parameter("mu", 0.0, 1.0, "logit")])
    with pytest.raises(ParameterError, match=r"mu must be in \(0, 1\)"):
        space.inverse({"mu": 1.5})
    with pytest.raises(ParameterError, match="missing"):
        space.inverse({"nu": 0.5})


def test_initial_starts_broadcast_scalars_and_refuse_mismatched_shapes():
    """A scalar next to an (S,) array is the same value for every start; lengths 2 and 3, (S, 1) arrays, an empty
    array and non-numbers raised numpy's stack error or 'Gradient only defined for scalar-output'.  Parameter
    bounds that are not numbers raised float()'s error."""
    space = spaces.ParameterSpace([spaces.Parameter("a", -5.0, 5.0), spaces.Parameter("b", 0.1, 10.0, "log")])
    loss = lambda v: (v["a"] - 1.0) ** 2 + jnp.log(v["b"]) ** 2  # noqa: E731
    result = optimize.calibrate(loss, space, {"a": np.array([0.0, 1.0, 2.0]), "b": 2.0}, method="adam",
                                max_iterations=2, progress=False)
    np.testing.assert_allclose(result.history["params"][0, :, 1], 2.0, rtol=1e-6)
    assert result.start_loss.shape == (3,)
    for initial in ({"a": np.array([0.0, 1.0]), "b": np.array([1.0, 2.0, 3.0])},
                    {"a": np.array([[0.0], [1.0]]), "b": np.array([[1.0], [2.0]])},
                    {"a": np.array([]), "b": 1.0}):
        with pytest.raises(ParameterError, match=r"initial values must be scalars or 1-D arrays of one length S >= 1"):
            optimize.calibrate(loss, space, initial, method="adam", max_iterations=2, progress=False)
    with pytest.raises(ParameterError, match=r"initial values must be numbers"):
        optimize.calibrate(loss, space, {"a": "x", "b": 1.0}, method="adam", max_iterations=2, progress=False)
    for low, high in (("a", 1.0), (0.0, None), (True, 3.0)):
        with pytest.raises(ParameterError, match=r"p: bounds low and high must be numbers"):
            spaces.Parameter("p", low, high)


def test_a_start_that_rounds_onto_a_logit_bound_is_refused_and_works_in_float64():
    """0.99999999 is inside (0, 1) but 1.0 in float32: the inverse gave z = inf, and Adam and L-BFGS stopped on the
    bound "converged" at loss 0.25 against the optimum 0 of (e - 0.5)^2 (a float64 inverse alone still maps back
    onto the bound in float32, with zero slope)."""
    space = spaces.ParameterSpace([spaces.Parameter("e", 0.0, 1.0, "logit"), spaces.Parameter("m", 1.0, 10.0, "log_logit")])
    with pytest.raises(ParameterError, match=r"e: \[0.99999999\] is too close to a bound of \(0, 1\) for the logit "
                                             r"transform in float32 .*float64"):
        space.inverse({"e": 0.99999999, "m": 2.0})
    with pytest.raises(ParameterError, match=r"m: .* too close to a bound of \(1, 10\) for the log_logit"):
        space.inverse({"e": 0.5, "m": 1.0 + 1e-9})
    assert np.isfinite(np.asarray(space.inverse({"e": 0.9999, "m": 9.99}))).all()
    with precision("float64"):
        z = space.inverse({"e": 0.99999999, "m": 2.0})
        assert float(z[0]) == pytest.approx(math.log(0.99999999 / 1e-8), rel=1e-9)


@pytest.mark.parametrize("scene, kwargs, message", [
    ("compression", dict(n_side=1), r"n_side must be an integer >= 2"),
    ("compression", dict(n_side=2.5), r"n_side must be an integer >= 2"),
    ("compression", dict(n_packings=0), r"n_packings must be an integer >= 1"),
    ("compression", dict(strain=0.0), r"strain must be in \(0, 1\)"),
    ("compression", dict(unload=-1.0), r"unload \(fraction of the strain taken back\) must be in \(0, 1\]"),
    ("compression", dict(load_time=0.0), r"load_time must be in \(0, inf\)"),
    ("compression", dict(save_every=0), r"save_every must be an integer >= 1"),
    ("compression", dict(pressure=-1.0), r"pressure must be in \(0, inf\)"),
    ("compression", dict(shear_ratio=-1.0), r"shear_ratio must be in \(0, inf\)"),
    ("compression", dict(shear_ratio=0.0), r"shear_ratio must be in \(0, inf\)"),  # friction had no effect
    ("compression", dict(n_points=1), r"n_points must be an integer >= 2"),
    ("compression", dict(truth={"normal_stiffness": 2e3, "friction": 0.4}), r"truth must give exactly.*missing \['normal_damping'\]"),
    ("compression", dict(initial={"normal_stiffness": 2e3, "friction": 2.5, "normal_damping": 0.3}), r"initial: friction must be in \(0, 2\)"),
    ("bouncing_sphere", dict(dt=0.0), r"dt must be in \(0, inf\)"),
    ("bouncing_sphere", dict(save_every=0), r"save_every must be an integer >= 1"),
    ("bouncing_sphere", dict(duration=-1.0), r"duration must be in \(0, inf\)"),
    ("bouncing_sphere", dict(drop_height=-1.0), r"drop_height must be in \[0.1, inf\)"),  # named the box before
    ("bouncing_sphere", dict(radius=0.0), r"radius must be in \(0, inf\)"),
    ("bouncing_sphere", dict(truth={"restitution": 1.5, "normal_stiffness": 2e4}), r"truth: restitution must be in \(0.05, 0.995\)"),
])
def test_scenes_refuse_bad_settings_naming_the_parameter_and_range(scene, kwargs, message):
    # each is refused before any preparation runs (these used to raise ZeroDivisionError, IndexError,
    # UnboundLocalError, or to build a meaningless scene: no discs, strain 0, restitution 1.5)
    with pytest.raises(ParameterError, match=message):
        scenes.MODELS[scene](**kwargs)


def test_csv_target_round_trip_with_units_and_resampling(tmp_path):
    path = tmp_path / "t.csv"
    x = np.linspace(0, 1, 11)
    targets.save_csv(path, x, {"height": x**2, "speed": 2 * x}, x_name="time", x_unit="s", units={"height": "m", "speed": "m/s"},
                     comments=["true: a=1"])
    curves = targets.load_curves(path)
    assert set(curves) == {"height", "speed"}
    h = curves["height"]
    assert (h.x_name, h.x_unit, h.y_name, h.y_unit) == ("time", "s", "height", "m")
    assert h.comments == ("true: a=1",)
    np.testing.assert_allclose(h.y, x**2, rtol=1e-8)
    # linear interpolation of a parabola at a midpoint: exact chord value
    assert h.resample([0.05])[0] == pytest.approx(0.5 * (0.0 + 0.01))
    assert float(targets.interpolate(jnp.asarray(x), jnp.asarray(x**2), 0.05)) == pytest.approx(0.005, rel=1e-6)
    for outside in (1.5, -0.5):  # above and below the target's x range [0, 1]
        with pytest.raises(ParameterError, match="range"):
            h.resample([outside])
    # y= picks a column by name (not the first one); the default is the second column of the file
    speed = targets.load_csv(path, y="speed")
    assert (speed.y_name, speed.y_unit) == ("speed", "m/s")
    np.testing.assert_allclose(speed.y, 2 * x, rtol=1e-12)
    assert targets.load_csv(path).y_name == "height"
    with pytest.raises(ParameterError, match=r"column y must be one of \['height', 'speed'\]; got 'velocity'"):
        targets.load_csv(path, y="velocity")
    with pytest.raises(ParameterError, match="does not exist"):
        targets.load_csv(tmp_path / "missing.csv")
    with pytest.raises(ParameterError, match="increasing"):
        targets.TargetCurve([0.0, 2.0, 1.0], [0.0, 1.0, 2.0])


def test_losses_match_hand_computed_values():
    p, t, w = jnp.array([1.0, 2.0, 4.0]), jnp.array([1.0, 1.0, 2.0]), jnp.array([1.0, 0.0, 1.0])
    assert float(losses.mse(p, t)) == pytest.approx((0 + 1 + 4) / 3)
    assert float(losses.mse(p, t, w)) == pytest.approx(4 / 2)
    assert float(losses.relative_mse(p, t)) == pytest.approx((5 / 3) / (6 / 3))
    curve = targets.TargetCurve(np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 2.0]))
    # simulated curve on a finer grid, interpolated onto the target's x
    assert float(losses.curve_loss(jnp.linspace(0, 2, 5), jnp.linspace(0, 2, 5) + 1, curve)) == pytest.approx((0 + 1 + 1) / 3)
    pair = {"a": targets.TargetCurve([0, 1, 2], [1, 1, 2]), "b": targets.TargetCurve([0, 1, 2], [1, 1, 2])}
    total = losses.multi_curve_loss({"a": p, "b": p}, pair, {"a": 1.0, "b": 0.5}, kind="mse")
    assert float(total) == pytest.approx(1.5 * 5 / 3)
    # the default kind is the relative MSE (the docstring's): each curve's MSE over its target's mean square, 2 here
    assert float(losses.multi_curve_loss({"a": p, "b": p}, pair, {"a": 1.0, "b": 0.5})) == pytest.approx(1.5 * (5 / 3) / 2)
    # per-point target weights: w = [1, 0, 1] drops the middle point (unweighted these are 2/3 and 5/3)
    weighted = targets.TargetCurve([0, 1, 2], [1, 1, 2], weight=[1.0, 0.0, 1.0])
    assert float(losses.curve_loss(jnp.linspace(0, 2, 5), jnp.linspace(0, 2, 5) + 1, weighted)) == pytest.approx((0 + 1) / 2)
    assert float(losses.multi_curve_loss({"a": p}, {"a": weighted}, kind="mse")) == pytest.approx((0 + 4) / 2)


@pytest.mark.parametrize("method", ["lbfgs", "adam"])
def test_optimisers_find_the_minimum_from_several_vmapped_starts(method):
    space = spaces.ParameterSpace([spaces.Parameter("k", 0.0, math.inf, "log"), spaces.Parameter("mu", 0.0, 1.0, "logit")])

    def loss(v):  # minimum at k = 300, mu = 0.3, curvature very different in the two directions
        return (jnp.log(v["k"] / 300.0)) ** 2 + 10.0 * (v["mu"] - 0.3) ** 2

    starts = {"k": np.array([30.0, 3000.0, 450.0]), "mu": np.array([0.1, 0.9, 0.15])}
    res = optimize.calibrate(loss, space, starts, method=method, max_iterations=400 if method == "adam" else 60,
                             loss_tol=1e-12, patience=20 if method == "lbfgs" else 100, progress=False)
    assert res.history["loss"].shape[1] == 3
    rel = 1e-3 if method == "lbfgs" else 2e-2  # Adam with a fixed step only gets close
    for k in range(3):
        assert res.start_values["k"][k] == pytest.approx(300.0, rel=rel)
        assert res.start_values["mu"][k] == pytest.approx(0.3, rel=rel)
    # vmapped starts: each line-search trial is evaluated in both branches of the zoom's cond
    assert np.all(res.evaluations > 0) and np.all(res.evaluations <= res.iterations * 2 * 16 + 1)


def test_lbfgs_evaluations_count_the_loss_evaluations_that_ran():
    """One start ran vmapped (a batch of 1), so the zoom line search's cond became a select that evaluated both
    branches: 94 loss evaluations for 48 counted.  One start now runs un-vmapped (each trial once, counted once);
    vmapped starts count both branches for as many trials as the slowest start (the batch runs them all)."""
    space = spaces.ParameterSpace([spaces.Parameter("x", -5.0, 5.0, "linear"), spaces.Parameter("y", -5.0, 5.0, "linear")])
    calls = []

    def rosenbrock(v):
        jax.debug.callback(lambda x: calls.append(np.size(x)), v["x"])
        return (1 - v["x"]) ** 2 + 100 * (v["y"] - v["x"] ** 2) ** 2

    with precision("float64"):
        one = optimize.calibrate(rosenbrock, space, {"x": -1.2, "y": 1.0}, max_iterations=200, progress=False)
        assert one.values["x"] == pytest.approx(1.0, abs=1e-6)
        jax.effects_barrier()
        assert int(one.evaluations[0]) == sum(calls)  # the initial value-and-gradient included
        calls.clear()
        three = optimize.calibrate(rosenbrock, space, {"x": np.array([-1.2, 1.5, 0.0]), "y": np.array([1.0, 1.5, 0.0])},
                                   max_iterations=200, progress=False)
        jax.effects_barrier()
        assert int(np.max(three.evaluations)) == len(calls) // 3  # a vmapped callback runs once per start


def test_calibrate_reuses_its_compiled_programs_for_the_same_loss():
    # the stages of calibrate_curves call calibrate again with the same loss and a new traced loss_args:
    # the second call must not trace (hence not compile) the loss again, and must use the new loss_args
    space = spaces.ParameterSpace([spaces.Parameter("k", 0.0, math.inf, "log")])
    traces = []

    def loss(v, centre):
        traces.append(1)  # runs only while JAX traces
        return (jnp.log(v["k"]) - centre) ** 2

    first = optimize.calibrate(loss, space, {"k": 1.0}, max_iterations=30, loss_tol=1e-14, progress=False,
                               loss_args=jnp.asarray(np.log(5.0)))
    traced = len(traces)
    second = optimize.calibrate(loss, space, {"k": 1.0}, max_iterations=30, loss_tol=1e-14, progress=False,
                                loss_args=jnp.asarray(np.log(50.0)))
    assert traced > 0 and len(traces) == traced
    assert first.values["k"] == pytest.approx(5.0, rel=1e-4) and second.values["k"] == pytest.approx(50.0, rel=1e-4)


def test_history_is_saved_and_plotted(tmp_path):
    space = spaces.ParameterSpace([spaces.Parameter("a", -10.0, 10.0, "linear")])
    res = optimize.calibrate(lambda v: (v["a"] - 2.0) ** 2, space, {"a": 0.0}, method="lbfgs", max_iterations=20,
                             loss_tol=1e-12, progress=False, history_path=tmp_path / "h.h5")
    h = optimize.load_history(tmp_path / "h.h5")
    assert h["names"] == ["a"] and h["loss"].shape[0] == res.history["loss"].shape[0]
    assert h["result"]["values"]["a"] == pytest.approx(2.0, abs=1e-5)
    optimize.plot_history(res, tmp_path / "loss.png", truth={"a": 2.0})
    assert (tmp_path / "loss.png").stat().st_size > 1000
    with pytest.raises(ParameterError, match="method"):
        optimize.calibrate(lambda v: v["a"] ** 2, space, {"a": 0.0}, method="sgd")


def test_history_file_keeps_a_parameter_named_like_a_result_field_and_the_per_start_results(tmp_path):
    """Parameter values were attributes next to loss/method/iterations (a parameter 'loss' overwrote the loss), and
    load_history read only those attributes, dropping converged, valid, start_loss and evaluations."""
    space = spaces.ParameterSpace([spaces.Parameter("loss", 0.1, 10.0, "log"), spaces.Parameter("b", -5.0, 5.0)])
    res = optimize.calibrate(lambda v: jnp.log(v["loss"]) ** 2 + (v["b"] - 2.0) ** 2, space,
                             {"loss": np.array([2.0, 0.5]), "b": np.array([-3.0, 3.0])}, method="lbfgs",
                             max_iterations=50, progress=False, history_path=tmp_path / "h.h5")
    h = optimize.load_history(tmp_path / "h.h5")["result"]
    assert h["loss"] == pytest.approx(res.loss) and res.loss < 1e-8
    assert h["values"] == pytest.approx(res.values) and h["values"]["loss"] == pytest.approx(1.0, rel=1e-4)
    for key in ("converged", "valid", "start_loss", "evaluations"):
        np.testing.assert_array_equal(h[key], np.asarray(getattr(res, key)))
    for name in space.names:
        np.testing.assert_array_equal(h["start_values"][name], res.start_values[name])
    assert h["method"] == "lbfgs" and h["iterations"] == res.iterations


def test_laplace_standard_errors_equal_ordinary_least_squares():
    """For a linear model y = a x + b, Gauss-Newton is exact: Cov = s^2 (X^T X)^-1 (OLS formula)."""
    with precision("float64"):
        rng = np.random.default_rng(1)
        x = np.linspace(0.0, 1.0, 50)
        y = 3.0 * x + 1.5 + 0.05 * rng.normal(size=x.size)
        design = np.stack([x, np.ones_like(x)], 1)
        coef, res, *_ = np.linalg.lstsq(design, y, rcond=None)
        s2 = float(res[0]) / (x.size - 2)
        cov = s2 * np.linalg.inv(design.T @ design)
        space = spaces.ParameterSpace([spaces.Parameter("a", 0.0, 10.0), spaces.Parameter("b", 0.0, 10.0)])
        u = uncertainty.laplace(lambda v: v["a"] * jnp.asarray(x) + v["b"] - jnp.asarray(y), space, {"a": coef[0], "b": coef[1]})
        h = uncertainty.laplace(lambda v: v["a"] * jnp.asarray(x) + v["b"] - jnp.asarray(y), space, {"a": coef[0], "b": coef[1]},
                                method="hessian")
    for i, n in enumerate(["a", "b"]):
        assert u.std_errors[n] == pytest.approx(math.sqrt(cov[i, i]), rel=1e-8)
        assert h.std_errors[n] == pytest.approx(math.sqrt(cov[i, i]), rel=1e-6)
    assert u.correlation[0, 1] == pytest.approx(cov[0, 1] / math.sqrt(cov[0, 0] * cov[1, 1]), rel=1e-8)
    assert u.sigma == pytest.approx(math.sqrt(s2), rel=1e-10)


def test_gauss_newton_refine_lands_on_the_least_squares_optimum():
    """Linear model: one Gauss-Newton step from an early-stopped point reaches the OLS solution exactly."""
    with precision("float64"):
        rng = np.random.default_rng(2)
        x = np.linspace(0.0, 1.0, 40)
        y = 3.0 * x + 1.5 + 0.05 * rng.normal(size=x.size)
        coef = np.linalg.lstsq(np.stack([x, np.ones_like(x)], 1), y, rcond=None)[0]
        space = spaces.ParameterSpace([spaces.Parameter("a", 0.0, 10.0), spaces.Parameter("b", 0.0, 10.0)])
        values, steps = uncertainty.gauss_newton_refine(lambda v: v["a"] * jnp.asarray(x) + v["b"] - jnp.asarray(y), space,
                                                        {"a": 2.0, "b": 2.0})
    assert values["a"] == pytest.approx(coef[0], rel=1e-8) and values["b"] == pytest.approx(coef[1], rel=1e-8)
    assert steps[0] > 3 and steps[-1] <= 0.1 and len(steps) == 2  # several std errors off (measured 6.1), then converged


def test_restitution_damping_map_is_the_analytic_linear_spring_dashpot():
    for e in (0.3, 0.7, 0.95):
        beta = float(scenes.restitution_to_damping_ratio(e))
        # e = exp(-pi beta / sqrt(1 - beta^2)) for the linear spring-dashpot (seed eq. 5-7)
        assert math.exp(-math.pi * beta / math.sqrt(1 - beta**2)) == pytest.approx(e, rel=1e-6)


def _fd(fn, values, name, h_rel=1e-6):
    h = h_rel * abs(values[name])
    plus = float(fn(dict(values, **{name: values[name] + h})))
    minus = float(fn(dict(values, **{name: values[name] - h})))
    return (plus - minus) / (2 * h)


def test_bouncing_sphere_loss_gradient_matches_finite_differences():
    with precision("float64"):
        model = scenes.bouncing_sphere(duration=0.4, save_every=8)
        target = np.asarray(jax.jit(model.curves)(model.truth)["height"])
        vg = jax.jit(jax.value_and_grad(lambda v: losses.relative_mse(model.curves(v)["height"], target)))
        point = {"restitution": 0.6, "normal_stiffness": 2.6e4}
        grad = vg(point)[1]
        for name in point:
            fd = _fd(lambda v: vg(v)[0], point, name)
            assert fd != 0.0
            assert float(grad[name]) == pytest.approx(fd, rel=1e-4), name


def test_compression_loss_gradient_matches_finite_differences():
    with precision("float64"):
        model = scenes.compression(n_side=3, load_time=0.2, n_points=20)
        # one compiled program (value, gradient and the curves as aux) makes the target, the gradient and
        # the finite differences (the target is an argument: the curves at the truth)
        def loss(v, target):
            c = model.curves(v)
            return sum(losses.relative_mse(c[k], target[k]) for k in target), c

        vg = jax.jit(jax.value_and_grad(loss, has_aux=True))
        ones = {k: jnp.ones(len(model.x)) for k in model.units}
        target = vg(dict(model.truth), ones)[0][1]
        point = {"normal_stiffness": 2.4e3, "friction": 0.3, "normal_damping": 0.35}
        grad = vg(point, target)[1]
        for name in point:
            fd = _fd(lambda v: vg(v, target)[0][0], point, name)
            assert fd != 0.0
            assert float(grad[name]) == pytest.approx(fd, rel=1e-3), name


def _check_the_compression_time_step(model):
    """The compression scene checks each point's time step with its own damping (CurveModel.check_values).

    Called from the overflow test below, which builds the same scene (a second build costs ~15 s)."""
    model.check_values(model.truth)
    state, dt = model.setup["state"], model.setup["dt"]
    limit = lambda values: 0.5 * float(dem.critical_time_step(state, scenes.params_for(model, values)))  # noqa: E731
    k_max = model.truth["normal_stiffness"] * (limit(model.truth) / dt) ** 2  # dt_crit ~ 1 / sqrt(k)
    model.check_values(dict(model.truth, normal_stiffness=0.99 * k_max))
    with pytest.raises(ParameterError, match="compression: 1 of 1 parameter points would run unstable"):
        model.check_values(dict(model.truth, normal_stiffness=1.01 * k_max))
    # per point, not per bound: more damping lowers the limit (2 (sqrt(1 + 4 b^2) - 2 b): 1.13 at b = 0.3, 0.52 at 0.9)
    with pytest.raises(ParameterError, match="normal_damping = 0.9"):
        model.check_values(dict(model.truth, normal_stiffness=0.99 * k_max, normal_damping=0.9))


def test_compression_checks_each_points_time_step_and_gives_nan_curves_after_an_overflow(monkeypatch):
    # A 2D jammed sample never outgrows its table at these sizes (a disc has at most ~8 listed partners), so
    # the overflow is injected: every test state starts with the sticky flag set, as after a step that overflowed.
    kw = dict(n_side=3, load_time=0.2, n_points=20)
    _check_the_compression_time_step(scenes.compression(**kw))  # prepares (and caches) the packing with the real dem.init
    real_init = scenes.dem.init
    monkeypatch.setattr(scenes.dem, "init", lambda *a, **k: dataclasses.replace(real_init(*a, **k), overflow=jnp.array(True)))
    model = scenes.compression(**kw, capacity_multiplier=2.0)
    two = {k: jnp.full(2, v) for k, v in model.truth.items()}
    for curves in (jax.jit(model.curves)(model.truth), jax.jit(model.batch_curves)(two)):
        assert set(curves) == set(model.units)
        assert all(np.all(np.isnan(np.asarray(c))) for c in curves.values())
    # (the same scene's curves without the flag are finite: every other compression test evaluates them)
    with pytest.raises(ParameterError, match=r"capacity_multiplier must be in \[1, inf\)"):
        scenes.compression(**kw, capacity_multiplier=0.5)


def test_an_ensemble_of_compression_packings_starts_each_under_its_own_top_wall():
    """n_packings > 1 put every packing's top wall at packing 0's prepared height, squeezing or releasing the
    others before the test (sigma_yy 3.5 -> 5.0 and 5.5 -> 3.2 at the start, from an audit)."""
    model = scenes.compression(n_side=3, n_packings=2, load_time=0.1, n_points=12)
    truth = model.truth
    tops = [scenes._prepare(3, p, 0.5, 0.1, truth["normal_stiffness"], model.setup["dt"], 5.0, radius_seed=0)[3]
            for p in range(2)]
    walls = np.asarray(model.setup["state"].walls.point)  # (packings, 4 walls, 2): the top wall is the last
    np.testing.assert_allclose(walls[:, 3, 1], tops, rtol=1e-6)
    assert np.ptp(tops) > 1e-3  # the packings' heights differ: a shared wall would not sit on all of them
    assert model.setup["height"] == pytest.approx(np.mean(tops)) and model.setup["heights"] == pytest.approx(tops)


def test_a_start_whose_loss_is_nan_stops_unconverged_and_says_why():
    space = spaces.ParameterSpace([spaces.Parameter("k", 0.0, math.inf, "log")])
    loss = lambda v: jnp.where(v["k"] > 5.0, jnp.nan, jnp.log(v["k"] / 2.0) ** 2)  # noqa: E731
    res = optimize.calibrate(loss, space, {"k": np.array([8.0, 1.0])}, max_iterations=30, progress=False)
    assert list(res.converged) == [False, True]
    assert "NaN/Inf" in res.reason[0] and "neighbour table overflowed" in res.reason[0]
    assert res.start_values["k"][1] == pytest.approx(2.0, rel=1e-4)


def test_sweep_warns_of_nan_outputs_and_keeps_their_rows():
    from particlejax.calibrate import sweep

    space = spaces.ParameterSpace([spaces.Parameter("k", 1.0, 10.0, "linear", "")])
    fn = lambda v: {"y": jnp.where(v["k"] > 5.0, jnp.nan, v["k"]) * jnp.ones(3)}  # noqa: E731
    with pytest.warns(RuntimeWarning, match=r"2 of 4 points gave NaN/Inf outputs.*neighbour table overflowed"):
        res = sweep.sweep(fn, space, points={"k": np.array([1.0, 6.0, 2.0, 9.0])}, chunk_size=2, plot=False)
    assert res.outputs["y"].shape == (4, 3)
    np.testing.assert_array_equal(np.isnan(res.outputs["y"][:, 0]), [False, True, False, True])


@pytest.mark.parametrize("method", ["lbfgs", "adam"])
def test_the_optimiser_step_compiles_once(method):
    # optax's init makes some state leaves weakly typed and the step returns them strongly typed: unless
    # init strips the weak types, the second iteration compiles the whole step (loss, gradient, line
    # search: ~9 s for a DEM loss) a second time
    space = spaces.ParameterSpace([spaces.Parameter("k", 0.0, math.inf, "log")])

    def loss(v):
        return (jnp.log(v["k"]) - 1.0) ** 2

    res = optimize.calibrate(loss, space, {"k": np.asarray([1.0, 7.0])}, method=method, max_iterations=4,
                             progress=False)
    assert res.iterations >= 2  # the second call of the step is the one that recompiled
    step = optimize._programs(loss, None, space, method, 0.05, 15)[0]  # calibrate's defaults: the cached programs
    assert step._cache_size() == 1


def test_a_negative_loss_neither_stops_early_nor_defeats_the_patience_criterion():
    space = spaces.ParameterSpace([spaces.Parameter("a", -10.0, 10.0)])
    # a slope too gentle to count: each Adam step improves the loss by 5e-8, far below rtol * |loss| = 5e-6
    loss = lambda v, shift: 1e-7 * v["a"] + shift  # noqa: E731  (one compiled program for both shifts)
    runs = [optimize.calibrate(loss, space, {"a": 0.0}, method="adam", learning_rate=0.5, max_iterations=50,
                               grad_tol=0.0, patience=5, progress=False, loss_args=jnp.asarray(shift))
            for shift in (5.0, -5.0)]
    # loss_tol is off by default (it was 0: the shifted run stopped at once, "loss <= loss_tol (0)"), and the
    # relative-improvement test uses |best loss| (with best * (1 - rtol) a negative best "improved" every step)
    assert runs[0].iterations == runs[1].iterations < 50
    assert all(r.reason[0].startswith("no relative improvement") and r.converged[0] for r in runs)
    assert runs[1].values["a"] == runs[0].values["a"]


def test_calibrate_checks_initial_and_history_path_before_optimising(tmp_path):
    space = spaces.ParameterSpace([spaces.Parameter("k", 1.0, 10.0, "log")])
    traced = []

    def loss(v):
        traced.append(1)
        return jnp.log(v["k"] / 3.0) ** 2

    with pytest.raises(ParameterError, match=r"initial is missing parameters \['k'\].*unknown keys: \['kk'\]"):
        optimize.calibrate(loss, space, {"kk": 5.0}, progress=False)
    with pytest.raises(ParameterError, match=r"history_path .*directory .*nowhere.* does not exist"):
        optimize.calibrate(loss, space, {"k": 5.0}, progress=False, history_path=tmp_path / "nowhere" / "h.h5")
    with pytest.raises(ParameterError, match=r"history_path .* is a directory"):
        optimize.calibrate(loss, space, {"k": 5.0}, progress=False, history_path=tmp_path)
    assert not traced  # refused before anything was computed


def _toy_curve_model():
    x = np.linspace(0.0, 1.0, 11)
    space = spaces.ParameterSpace([spaces.Parameter("a", 0.1, 10.0, "log")])
    return scenes.CurveModel("toy", space, x, "t", "s", {"y": "m"}, lambda v: {"y": v["a"] * jnp.asarray(x)},
                             {"a": 2.0}, {"a": 1.0})


def test_curve_and_weight_names_are_checked():
    model = _toy_curve_model()
    with pytest.raises(ParameterError, match=r"targets \['Y'\] are not curves of model 'toy' \(allowed: \['y'\]\)"):
        optimize.calibrate_curves(model, {"Y": 2 * model.x}, progress=False)
    with pytest.raises(ParameterError, match=r"weights \['yy'\] name no target curve \(allowed: \['y'\]\)"):
        optimize.calibrate_curves(model, {"y": 2 * model.x}, weights={"yy": 0.0}, progress=False)
    curve = targets.TargetCurve([0.0, 1.0, 2.0], [1.0, 1.0, 2.0])
    with pytest.raises(ParameterError, match=r"weights \['b'\] name no target curve \(allowed: \['a'\]\)"):
        losses.multi_curve_loss({"a": jnp.ones(3)}, {"a": curve}, {"b": 2.0})


def test_curve_loss_refuses_to_extrapolate_a_concrete_simulated_x():
    curve = targets.TargetCurve(np.array([0.0, 1.0, 2.0]), np.array([1.0, 1.0, 2.0]))
    with pytest.raises(ParameterError, match=r"x_sim\) range \[0, 1\] must cover the target x range \[0, 2\]"):
        losses.curve_loss(jnp.linspace(0, 1, 5), jnp.ones(5), curve)
    with pytest.raises(ParameterError, match=r"x_sim\) range \[0.5, 2\] must cover the target x range \[0, 2\]"):
        losses.curve_loss(jnp.linspace(0.5, 2, 5), jnp.ones(5), curve)  # short at the lower end
    with pytest.raises(ParameterError, match=r"x_sim\) must be increasing; it decreases at index 2"):
        losses.curve_loss(jnp.array([0.0, 1.5, 1.0, 2.0]), jnp.ones(4), curve)
    # float32 rounding of the end point is no extrapolation; traced x_sim is not checked
    assert np.isfinite(float(targets.interpolate(np.float32([0.0, 0.1]), np.float32([0.0, 1.0]), [0.1])[0]))
    traced = jax.jit(lambda xs: targets.interpolate(xs, jnp.ones(3), jnp.array([5.0])))(jnp.array([0.0, 1.0, 2.0]))
    assert float(traced[0]) == 1.0


@pytest.mark.parametrize("text, match", [
    ("0,0.5\n0.1,0.4\n0.2,0.3\n", r"line 1: expected a header line"),
    ("time [s],height [m],height [mm]\n0,0.5,500\n0.1,0.4,400\n", r"line 1: duplicate column names \['height'\]"),
    ("# c\ntime [s],height [m]\n0,0.5\n0.1,0.4,9\n", r"line 4: row has 3 columns, header has 2"),
    ("time [s]\n0\n1\n", r"line 1: needs an x column and at least one y column"),
    ("time [s],height [m]\n0,0.5\n0.1,abc\n", r"line 3: non-numeric row"),
    # NaN and a non-increasing x were refused without the file's name or the row
    ("time [s],height [m]\n0,0.5\n0.1,nan\n0.2,0.3\n", r"data row 2: target curve 'height' contains NaN or Inf"),
    ("time [s],height [m]\n0,0.5\n0.2,0.4\n0.1,0.3\n", r"data row 3: target curve x \(time\) must be strictly increasing"),
])
def test_bad_target_csv_files_name_the_file_and_line(tmp_path, text, match):
    path = tmp_path / "t.csv"
    path.write_text(text)
    with pytest.raises(ParameterError, match=r"t\.csv, " + match):
        targets.load_csv(path)


def test_laplace_and_gauss_newton_handle_a_parameter_exactly_zero():
    """theta (1 + delta) froze a parameter at 0 (zero Jacobian column, zero std error); the bound width steps it."""
    with precision("float64"):
        x = np.linspace(0.0, 1.0, 30)
        y = 3.0 * x + 0.02 * np.sin(7.0 * x)
        design = np.stack([x, np.ones_like(x)], 1)
        ols_std = 0.05 * np.sqrt(np.diag(np.linalg.inv(design.T @ design)))
        coef = np.linalg.lstsq(design, y, rcond=None)[0]
        space = spaces.ParameterSpace([spaces.Parameter("a", -10.0, 10.0), spaces.Parameter("b", -1.0, 1.0)])
        residual = lambda v: v["a"] * jnp.asarray(x) + v["b"] - jnp.asarray(y)  # noqa: E731
        u = uncertainty.laplace(residual, space, {"a": 3.0, "b": 0.0}, sigma=0.05)
        values, unc, _ = uncertainty.gauss_newton(residual, space, {"a": 3.0, "b": 0.0})
    assert u.std_errors["a"] == pytest.approx(ols_std[0], rel=1e-8)
    assert u.std_errors["b"] == pytest.approx(ols_std[1], rel=1e-8)
    assert values["b"] == pytest.approx(coef[1], rel=1e-6) and values["a"] == pytest.approx(coef[0], rel=1e-8)


@pytest.mark.parametrize("intercept", [1e-9, -7.7e-9])
def test_laplace_and_gauss_newton_handle_a_parameter_near_zero(intercept):
    """theta* (1 + delta) scaled the Jacobian column of a parameter fitted at 1e-9 by 1e-9: pinv cut it off as
    round-off (std 3.5e-21 against the exact 0.025, correlation +1, "not identifiable").  Equilibrating J^T J
    gives the linear least-squares covariance sigma^2 (X^T X)^-1 (to 1e-6: float64 round-off)."""
    x = np.linspace(0.0, 1.0, 40)
    design = np.stack([np.ones_like(x), x], 1)
    y = design @ np.array([intercept, 3.0]) + 0.1 * np.sin(17.0 * x)
    y = y - design @ (np.linalg.lstsq(design, y, rcond=None)[0] - [intercept, 3.0])  # the optimum is (intercept, 3)
    inverse = np.linalg.inv(design.T @ design)
    corr_exact = inverse[0, 1] / np.sqrt(inverse[0, 0] * inverse[1, 1])
    space = spaces.ParameterSpace([spaces.Parameter("a", -10.0, 10.0), spaces.Parameter("b", -10.0, 10.0)])
    with precision("float64"):
        residual = lambda v: v["a"] + v["b"] * jnp.asarray(x) - jnp.asarray(y)  # noqa: E731
        with warnings.catch_warnings():
            warnings.simplefilter("error")  # no false "not identifiable" warning
            u = uncertainty.laplace(residual, space, {"a": intercept, "b": 3.0}, sigma=0.1)
            values, polished, _ = uncertainty.gauss_newton(residual, space, {"a": intercept, "b": 3.3})
    for result, sigma in ((u, 0.1), (polished, polished.sigma)):
        assert result.std_errors["a"] == pytest.approx(sigma * np.sqrt(inverse[0, 0]), rel=1e-6)
        assert result.std_errors["b"] == pytest.approx(sigma * np.sqrt(inverse[1, 1]), rel=1e-6)
        assert result.correlation[0, 1] == pytest.approx(corr_exact, rel=1e-6)
    assert values["a"] == pytest.approx(intercept, abs=1e-12) and values["b"] == pytest.approx(3.0, rel=1e-10)


def test_laplace_warns_when_parameters_are_not_identifiable():
    x = np.linspace(0.0, 1.0, 20)
    space = spaces.ParameterSpace([spaces.Parameter("a", 0.1, 10.0, "log"), spaces.Parameter("b", 0.1, 10.0, "log")])
    with pytest.warns(RuntimeWarning, match=r"ill-conditioned .*not identifiable"):  # only a * b matters
        uncertainty.laplace(lambda v: v["a"] * v["b"] * jnp.asarray(x) - 2.0 * jnp.asarray(x) - 0.01, space, {"a": 1.0, "b": 2.0})
    with pytest.warns(RuntimeWarning, match="ill-conditioned"):  # b has no effect: unbounded, not exact
        u = uncertainty.laplace(lambda v: v["a"] * jnp.asarray(x) - 2.0 * jnp.asarray(x) + 0.01 * jnp.cos(9 * jnp.asarray(x)),
                                space, {"a": 2.0, "b": 2.0})
    assert u.std_errors["b"] == math.inf and math.isfinite(u.std_errors["a"])


def _two_minima(v):
    # minima at k = 2 and k = 8 (the deeper one, tilted by -0.01 log k), the barrier between them at k = 4
    u = jnp.log(v["k"])
    return (u - math.log(2.0)) ** 2 * (u - math.log(8.0)) ** 2 - 0.01 * u


def test_adam_returns_the_best_point_each_start_visited():
    """Adam's patience rule stops `patience` iterations after the best point, so its last iterate was returned:
    |a - 1| from 0.93 with steps of 0.5 ended at a = 0.85, loss 0.15, worse than the start's own 0.07."""
    space = spaces.ParameterSpace([spaces.Parameter("a", -50.0, 50.0)])
    result = optimize.calibrate(lambda v: jnp.abs(v["a"] - 1.0), space, {"a": np.array([0.93, 6.0])}, method="adam",
                                learning_rate=0.5, max_iterations=100, patience=5)
    losses = result.history["loss"]
    assert losses[-1, 0] > 0.1  # the final iterate of the first start is worse than where it began
    np.testing.assert_allclose(result.start_loss, np.min(losses, axis=0), rtol=1e-6)
    assert result.start_values["a"][0] == pytest.approx(0.93, abs=1e-6) and result.start_loss[0] == pytest.approx(0.07, abs=1e-6)
    best = int(np.argmin(np.min(losses, axis=0)))
    assert result.loss == pytest.approx(float(np.min(losses)), rel=1e-6)
    assert result.values["a"] == pytest.approx(float(result.start_values["a"][best]))
    assert abs(result.values["a"] - 1.0) == pytest.approx(result.loss, abs=1e-6)


def test_a_result_outside_the_bounds_is_flagged_and_not_taken_as_best():
    # a log parameter is kept positive by its transform, not below its high bound: the start beyond the barrier
    # runs to k ~ 8, outside [1, 6].  It used to read "converged" and, having the lower loss, be the result.
    space = spaces.ParameterSpace([spaces.Parameter("k", 1.0, 6.0, "log")])
    adam = dict(method="adam", learning_rate=0.02, max_iterations=300, progress=False)  # small steps: no jump over the barrier
    res = optimize.calibrate(_two_minima, space, {"k": np.array([1.5, 5.0])}, **adam)
    k = res.start_values["k"]
    assert 1.5 < k[0] < 3.0 and k[1] > 7.0 and res.start_loss[1] < res.start_loss[0]
    assert list(res.valid) == [True, False] and list(res.converged) == [True, False]
    assert "not valid: k must be in [1, 6]" in res.reason[1]
    assert res.values["k"] == k[0] and res.loss == res.start_loss[0]  # the best valid start
    with pytest.warns(RuntimeWarning, match="no start ended at a valid parameter set"):
        alone = optimize.calibrate(_two_minima, space, {"k": 5.0}, **adam)
    assert not alone.valid[0] and not alone.converged[0]


def test_a_model_check_refuses_the_start_and_flags_the_result():
    space = spaces.ParameterSpace([spaces.Parameter("k", 0.0, math.inf, "log")])

    def check(values):
        if values["k"] > 6.0:
            raise ParameterError(f"k = {values['k']:.3g} is unstable (allowed: k <= 6)")

    adam = dict(method="adam", learning_rate=0.02, max_iterations=300, progress=False)
    with pytest.raises(ParameterError, match=r"initial: k = 7 is unstable"):
        optimize.calibrate(_two_minima, space, {"k": 7.0}, check=check, **adam)
    with pytest.warns(RuntimeWarning, match="no start ended at a valid parameter set"):
        res = optimize.calibrate(_two_minima, space, {"k": 5.0}, check=check, **adam)
    found = re.search(r"not valid: k = ([0-9.]+) is unstable", res.reason[0])  # at the deeper minimum, k ~ 8
    assert found and float(found.group(1)) == pytest.approx(8.0, rel=5e-3) and not res.converged[0]


def test_the_bouncing_sphere_refuses_points_that_sink_it_through_the_floor():
    # the damped oscillator's deepest overlap (scenes.deepest_wall_overlap) is the simulated one: measured within
    # 2e-4 m of the runs below (the leapfrog's discretisation); a point whose overlap reaches the radius puts the
    # centre below the floor plane, so it is refused; one at 0.92 of it runs and stays above the floor
    model = scenes.bouncing_sphere(duration=0.6, save_every=1)  # every step: the deepest frame; first contact ends by 0.5 s
    run = jax.jit(model.curves)
    mass, speed = float(model.setup["state"].mass[0]), math.sqrt(2 * 9.81 * 0.4)
    for e, k, sinks in ((0.7, 3000.0, True), (0.7, 3500.0, False), (0.995, 3500.0, True), (0.3, 2e4, False)):
        deepest = float(scenes.deepest_wall_overlap(mass, k, e, speed, 9.81))
        lowest = float(np.min(run({"restitution": e, "normal_stiffness": k})["height"]))
        assert abs((0.1 - lowest) - deepest) < 2e-4, (e, k, deepest, lowest)
        assert (lowest <= 0.0) == sinks == (deepest >= 0.1)
        if sinks:
            with pytest.raises(ParameterError, match=r"bouncing_sphere: 1 of 1 parameter points would push the sphere "
                                                     r"through the floor.*reaches its radius 0.1 m.*normal_stiffness > 41\d\d N/m"):
                model.check_values({"restitution": e, "normal_stiffness": k})
        else:
            model.check_values({"restitution": e, "normal_stiffness": k})


def test_the_dem_scenes_refuse_points_their_time_step_cannot_run():
    # bouncing sphere: one sphere on a wall (m* = m), so dem.init's rule dt <= 0.5 * 2 (sqrt(1 + 4 b^2) - 2 b) / sqrt(k / m)
    # (the predicted dashpot velocity doubles the damping ratio b of the restitution) gives
    # k_max = m (sqrt(1 + 4 b^2) - 2 b)^2 / dt^2
    model = scenes.bouncing_sphere(duration=0.1, save_every=20)
    dt, mass = model.setup["dt"], float(model.setup["state"].mass[0])
    beta = float(scenes.restitution_to_damping_ratio(0.3))
    k_max = mass * (math.sqrt(1 + 4 * beta**2) - 2 * beta) ** 2 / dt**2
    model.check_values({"restitution": 0.3, "normal_stiffness": 0.99 * k_max})
    with pytest.raises(ParameterError, match=r"1 of 2 parameter points would run unstable.*lower normal_stiffness"):
        model.check_values({"restitution": [0.3, 0.3], "normal_stiffness": [0.99 * k_max, 1.01 * k_max]})
    for factor, ok in ((0.99, True), (1.01, False)):  # the same limit as dem.init's
        contact = scenes.params_for(model, {"restitution": 0.3, "normal_stiffness": factor * k_max})
        state = model.setup["state"]
        build = lambda: dem.init(np.asarray(state.position), 0.1, contact, dt=dt, density=1000.0, walls=state.walls)  # noqa: E731
        if ok:
            build()
        else:
            with pytest.raises(ParameterError, match="critical time step"):
                build()
    model.check_values({"restitution": 0.9})  # normal_stiffness: the truth
    with pytest.raises(ParameterError, match="restitution must be in"):
        model.check_values({"restitution": 1.2})
    with pytest.raises(ParameterError, match=r"\['friction'\] are not parameters of model 'bouncing_sphere'"):
        model.check_values({"friction": 0.3})
    # calibrate_curves passes the check on: a start above the limit is refused before any simulation
    with pytest.raises(ParameterError, match="initial: bouncing_sphere: 1 of 1 parameter points would run unstable"):
        optimize.calibrate_curves(model, {"height": np.zeros(model.x.size)},
                                  {"restitution": 0.3, "normal_stiffness": 2 * k_max}, progress=False)


def test_relative_residuals_match_the_relative_mse_and_survive_a_zero_target():
    """residuals(relative=True) squared and summed over sum(w) is relative_mse, weighted or not; an all-zero target
    gave inf in float32 (the 1e-300 floor underflowed) where relative_mse is finite."""
    t = jnp.array([0.0, 1.0, 2.0, 4.0])
    p = jnp.array([0.5, 1.5, 1.0, 4.0])
    w = jnp.array([0.0, 1.0, 3.0, 0.5])
    for weight, total in ((None, 4.0), (w, float(jnp.sum(w)))):
        r = losses.residuals(p, t, weight, relative=True)
        assert float(jnp.sum(r**2)) / total == pytest.approx(float(losses.relative_mse(p, t, weight)), rel=1e-6)
    zero = jnp.zeros(4)
    r = losses.residuals(p, zero, relative=True)
    assert np.all(np.isfinite(np.asarray(r)))
    assert float(jnp.mean(r**2)) == pytest.approx(float(losses.relative_mse(p, zero)), rel=1e-6)


def test_losses_refuse_shapes_that_would_broadcast_and_bad_weights():
    t = targets.TargetCurve([0.0, 1.0, 2.0], [1.0, 2.0, 3.0])
    # a (3, 1) prediction equal to the target broadcast to (3, 3): MSE 1.333 instead of 0; a scalar broadcast too
    for bad in (jnp.array([[1.0], [2.0], [3.0]]), jnp.array(2.0), jnp.ones(4)):
        with pytest.raises(ParameterError, match=rf"prediction for curve 'h' has shape {re.escape(str(bad.shape))}; "
                                                 r"expected \(3,\), the shape of the target's y"):
            losses.multi_curve_loss({"h": bad}, {"h": t}, kind="mse")
        with pytest.raises(ParameterError, match=r"prediction has shape .* must equal the target's shape \(3,\)"):
            losses.mse(bad, t.y)
        with pytest.raises(ParameterError, match=r"prediction has shape .* must equal the target's shape \(3,\)"):
            losses.residuals(bad, t.y)
    with pytest.raises(ParameterError, match=r"weight has shape \(2,\); it must equal the target's shape \(3,\)"):
        losses.mse(t.y, t.y, jnp.ones(2))
    for w, match in [(-1.0, r"weights\['h'\] must be in \[0, inf\); got -1"), (float("nan"), r"weights\['h'\] must be finite"),
                     ("2", r"weights\['h'\] must be a number >= 0; got '2'"), (True, r"weights\['h'\] must be a number >= 0; got True")]:
        with pytest.raises(ParameterError, match=match):
            losses.multi_curve_loss({"h": jnp.zeros(3)}, {"h": t}, weights={"h": w})
    with pytest.raises(ParameterError, match=r"curve weights are all zero"):
        losses.multi_curve_loss({"h": jnp.zeros(3)}, {"h": t}, weights={"h": 0.0})
    for w, match in [([1.0, -1.0, 1.0], r"weight must be in \[0, inf\)"), ([0.0, 0.0, 0.0], r"weight .*at least one point > 0")]:
        with pytest.raises(ParameterError, match=match):
            losses.mse(t.y, t.y, jnp.asarray(w))
    # the exact shapes still work, also under jit, grad and vmap (per-member shapes) with traced weights
    assert float(losses.multi_curve_loss({"h": jnp.array([1.0, 2.0, 3.0])}, {"h": t}, kind="mse")) == 0.0
    assert float(losses.multi_curve_loss({"h": jnp.zeros(3)}, {"h": t}, weights={"h": 0.5, }, kind="mse")) == pytest.approx(7 / 3)
    batch = jax.jit(jax.vmap(losses.mse, in_axes=(0, None, None)))(jnp.zeros((4, 3)), jnp.asarray(t.y), jnp.ones(3))
    np.testing.assert_allclose(batch, 14 / 3, rtol=1e-6)
    g = jax.grad(lambda p, w: losses.relative_mse(p, jnp.asarray(t.y), w))(jnp.zeros(3), jnp.ones(3))
    assert g.shape == (3,) and np.all(np.isfinite(g))


def _recording_toy_model(calls):
    x = np.linspace(0.0, 1.0, 11)
    space = spaces.ParameterSpace([spaces.Parameter("a", 0.1, 10.0, "log")])

    def curves(v):
        calls.append(1)  # runs while JAX traces: the calibration got as far as simulating
        return {"y": v["a"] * jnp.asarray(x)}

    return scenes.CurveModel("toy", space, x, "t", "s", {"y": "m"}, curves, {"a": 2.0}, {"a": 1.0})


def test_calibrate_curves_checks_the_targets_and_weights_before_simulating():
    calls = []
    model = _recording_toy_model(calls)
    good = 2 * model.x
    nan = good.copy()
    nan[3] = np.nan
    for tgt, weights, match in [
        (good[:-1], None, r"targets\['y'\] has shape \(10,\); expected \(11,\): one value per point of model.x \(11 points, 0 .. 1\)"),
        (good[:, None], None, r"targets\['y'\] has shape \(11, 1\); expected \(11,\)"),  # was broadcast: a wrong loss
        (nan, None, r"targets\['y'\] must be finite; got nan at index 3"),  # was a NaN loss blamed on the simulation
        (["a"] * 11, None, r"targets\['y'\] must be an array of numbers"),
        (targets.TargetCurve(model.x, good), None, r"targets\['y'\] is a TargetCurve; pass its values on model.x: "
                                                   r"curve.resample\(model.x\)"),
        (good, {"y": -1.0}, r"weights\['y'\] must be in \[0, inf\); got -1"),  # the loss went negative
        (good, {"y": float("nan")}, r"weights\['y'\] must be finite"),
    ]:
        with pytest.raises(ParameterError, match=match):
            optimize.calibrate_curves(model, {"y": tgt}, weights=weights, progress=False)
    assert not calls
