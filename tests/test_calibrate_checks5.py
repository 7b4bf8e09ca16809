"""Checks of the calibration optimisers (fifth batch): the history file of staged runs, settings a method never
reads, unknown keys of ``initial``, the list form of ``calibrate_curves``'s ``initial``, ``progress``, the Laplace
correlation matrix and the loss plot of a loss <= 0.  Toy models only (each test a few seconds at most)."""

import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.calibrate import least_squares, optimize, spaces, uncertainty
from particlejax.calibrate.scenes import CurveModel
from particlejax.core import ParameterError

X = np.linspace(0.0, 1.0, 21)
SPACE_AB = spaces.ParameterSpace([spaces.Parameter("a", 0.1, 10.0, "log"), spaces.Parameter("b", 0.1, 10.0, "log")])
LINEAR = spaces.ParameterSpace([spaces.Parameter("a", -10.0, 10.0, "linear"), spaces.Parameter("b", -10.0, 10.0, "linear")])


def _decay(v):
    return {"y": v["a"] * jnp.exp(-v["b"] * jnp.asarray(X))}


MODEL = CurveModel("toy", SPACE_AB, X, "t", "s", {"y": "m"}, _decay, {"a": 2.0, "b": 3.0}, {"a": 1.0, "b": 1.5})
TARGET = {"y": np.asarray(_decay(MODEL.truth)["y"])}


def _quadratic(v):
    return (v["a"] - 1.0) ** 2 + 3 * (v["b"] + 2.0) ** 2


@pytest.fixture(scope="module")
def staged(tmp_path_factory):
    """Two stages (0.4, 1.0) of the toy decay with a history file: (result, stage_results, file contents)."""
    path = tmp_path_factory.mktemp("staged") / "h.h5"
    res, stages = optimize.calibrate_curves(MODEL, TARGET, stages=(0.4, 1.0), history_path=path, progress=False,
                                            max_iterations=40)
    return res, stages, optimize.load_history(path)


def test_calibrate_curves_writes_every_stage_to_the_history_file(staged):
    """history_path went to every stage, so each overwrote the file: two stages (16 + 17 evaluations, 10 + 2
    rows) left a file with stage 2's 2 rows and 17 evaluations."""
    res, stages, h = staged
    rows = [s.history["loss"].shape[0] for s in stages]
    assert h["loss"].shape[0] == sum(rows)
    np.testing.assert_array_equal(h["stage"], np.repeat([0, 1], rows))
    total = stages[0].evaluations + stages[1].evaluations
    np.testing.assert_array_equal(h["evaluations"][:rows[0]], stages[0].history["evaluations"])
    np.testing.assert_array_equal(h["evaluations"][rows[0]:], stages[1].history["evaluations"] + stages[0].evaluations)
    np.testing.assert_array_equal(h["evaluations"][-1], total)
    np.testing.assert_array_equal(h["result"]["evaluations"], total)
    assert h["result"]["iterations"] == stages[0].iterations + stages[1].iterations
    assert h["result"]["values"] == pytest.approx(res.values)


def test_calibrate_curves_returns_the_total_without_changing_the_last_stage(staged):
    """final.evaluations = sum(...) wrote the total into stage_results[-1] (its own 17 evaluations read 33)."""
    res, stages, _ = staged
    for stage in stages:  # each stage's result keeps its own count (the last row of its cumulative history)
        np.testing.assert_array_equal(stage.evaluations, stage.history["evaluations"][-1])
    np.testing.assert_array_equal(res.evaluations, stages[0].evaluations + stages[1].evaluations)
    assert res is not stages[-1] and res.values == stages[-1].values


def test_merge_stages_joins_two_runs_as_the_demo_writes_them(tmp_path):
    """The demo's history.h5 (two calibrate calls, the second from other starts) was saved under stage 2's result:
    evaluations restarted at the boundary, result/evaluations and result/iterations were stage 2's alone (quick
    demo: 850 of the 1084 simulations it printed, 10 of 22 iterations).  The demo now saves merge_stages."""
    # one start each: the same compiled program as the tests below
    first = optimize.calibrate(_quadratic, LINEAR, {"a": 4.0, "b": 4.0}, progress=False, max_iterations=20)
    second = optimize.calibrate(_quadratic, LINEAR, {"a": 1.5, "b": -1.0}, progress=False, max_iterations=20)
    kept = {k: v.copy() for k, v in second.history.items()}
    merged = optimize.merge_stages([first, second])
    optimize.save_history(tmp_path / "h.h5", merged)
    h = optimize.load_history(tmp_path / "h.h5")
    rows = [first.history["loss"].shape[0], second.history["loss"].shape[0]]
    np.testing.assert_array_equal(h["stage"], np.repeat([0, 1], rows))
    assert np.all(np.diff(h["evaluations"], axis=0) >= 0)  # cumulative across the boundary
    total = first.evaluations + second.evaluations
    np.testing.assert_array_equal(h["evaluations"][-1], total)
    np.testing.assert_array_equal(h["result"]["evaluations"], total)
    assert int(np.sum(h["result"]["evaluations"])) == int(np.sum(first.evaluations) + np.sum(second.evaluations))
    assert h["result"]["iterations"] == first.iterations + second.iterations
    np.testing.assert_allclose(h["params"], np.concatenate([first.history["params"], second.history["params"]]))
    for k, v in kept.items():  # the stage results are not changed
        np.testing.assert_array_equal(second.history[k], v)
    assert second.iterations < merged.iterations and np.all(second.evaluations < merged.evaluations)


@pytest.mark.parametrize("steps", [0, -3, 2.7, True])
def test_calibrate_refuses_a_line_search_cap_that_is_not_an_integer_ge_1(steps):
    """Unchecked: 0 and -3 ran as 1 trial per iteration, 2.7 as 3."""
    with pytest.raises(ParameterError, match=r"max_linesearch_steps must be an integer >= 1; got"):
        optimize.calibrate(_quadratic, LINEAR, {"a": 4.0, "b": 4.0}, progress=False, max_iterations=30,
                           max_linesearch_steps=steps)


def test_calibrate_refuses_a_setting_the_chosen_method_never_reads():
    """L-BFGS ignored learning_rate (1e-9 and 1e9 gave the same run as the default) and Adam
    max_linesearch_steps (-7 ran)."""
    start = {"a": 4.0, "b": 4.0}
    with pytest.raises(ParameterError, match=r"learning_rate is a setting of method='adam'.*got 1e-09"):
        optimize.calibrate(_quadratic, LINEAR, start, progress=False, max_iterations=30, learning_rate=1e-9)
    with pytest.raises(ParameterError, match=r"max_linesearch_steps is a setting of method='lbfgs'.*got -7"):
        optimize.calibrate(_quadratic, LINEAR, start, method="adam", progress=False, max_iterations=30,
                           learning_rate=0.1, max_linesearch_steps=-7)
    # the defaults are unchanged: Adam's step 0.05, L-BFGS's 15 line-search trials
    default = optimize.calibrate(_quadratic, LINEAR, start, method="adam", progress=False, max_iterations=20)
    given = optimize.calibrate(_quadratic, LINEAR, start, method="adam", progress=False, max_iterations=20,
                               learning_rate=0.05)
    np.testing.assert_array_equal(default.history["loss"], given.history["loss"])
    default = optimize.calibrate(_quadratic, LINEAR, start, progress=False, max_iterations=20)
    given = optimize.calibrate(_quadratic, LINEAR, start, progress=False, max_iterations=20, max_linesearch_steps=15)
    np.testing.assert_array_equal(default.history["loss"], given.history["loss"])


def test_initial_with_a_key_that_is_no_parameter_is_refused_in_every_form():
    """{"a", "b", "c": 123} fitted a and b and dropped c (calibrate and levenberg_marquardt); the list form skipped
    the key check (a missing key's message did not say which start) and a dict of arrays in it was a raw numpy
    ValueError ("Cannot stack arrays")."""
    with pytest.raises(ParameterError, match=r"initial has keys \['c'\] that are not parameters of the space "
                                             r"\(allowed: \['a', 'b'\]\)"):
        optimize.calibrate(_quadratic, LINEAR, {"a": 4.0, "b": 4.0, "c": 123.0}, progress=False)
    with pytest.raises(ParameterError, match=r"initial has keys \['c'\]"):
        least_squares.levenberg_marquardt(lambda v: jnp.stack([v["a"] - 1, v["b"] + 2]), LINEAR,
                                          {"a": 4.0, "b": 4.0, "c": 1.0})
    with pytest.raises(ParameterError, match=r"initial\[1\] has keys \['typo'\]"):
        optimize.calibrate(_quadratic, LINEAR, [{"a": 4.0, "b": 4.0}, {"a": 3.0, "b": 1.0, "typo": 9.0}], progress=False)
    with pytest.raises(ParameterError, match=r"initial\[1\] is missing parameters \['b'\]"):
        optimize.calibrate(_quadratic, LINEAR, [{"a": 4.0, "b": 4.0}, {"a": 3.0}], progress=False)
    with pytest.raises(ParameterError, match=r"initial\[1\]\['a'\] must be one number"):
        optimize.calibrate(_quadratic, LINEAR, [{"a": 4.0, "b": 4.0}, {"a": [3.0, 2.0], "b": [1.0, 1.0]}], progress=False)


def test_calibrate_curves_takes_a_list_of_starts_as_calibrate_does():
    """dict([dict, dict]) turned the first two keys of each start into a dict and failed with "initial is missing
    parameters ['a', 'b'] ... unknown keys: ['a', 'b']"."""
    starts = [{"a": 1.0, "b": 1.5}, {"a": 5.0, "b": 0.5}]
    res, _ = optimize.calibrate_curves(MODEL, TARGET, initial=starts, progress=False, max_iterations=15)
    assert res.start_loss.shape == (2,)  # two starts, from the two dicts
    np.testing.assert_allclose(res.history["params"][0], [[1.0, 1.5], [5.0, 0.5]], rtol=1e-6)
    with pytest.raises(ParameterError, match=r"initial\[0\] has keys \['c'\]"):
        optimize.calibrate_curves(MODEL, TARGET, initial=[{"a": 1.0, "b": 1.5, "c": 0.0}], progress=False)
    with pytest.raises(ParameterError, match=r"initial must be a dict .* or a non-empty list of dicts; got float"):
        optimize.calibrate_curves(MODEL, TARGET, initial=1.0, progress=False)


@pytest.mark.parametrize("progress", ["no", 1, 0.0])
def test_calibrate_refuses_a_progress_that_is_not_a_bool(progress):
    """Any truthy value drew a bar ("no" included)."""
    with pytest.raises(ParameterError, match=r"progress must be a bool or None"):
        optimize.calibrate(_quadratic, LINEAR, {"a": 4.0, "b": 4.0}, progress=progress, max_iterations=5)


def test_laplace_correlation_is_symmetric_with_a_unit_diagonal_and_nan_for_a_parameter_without_effect():
    """cov / outer(std, std) after pinv of a (round-off) non-symmetric matrix: diagonal 1 +- 2e-16, corr - corr.T
    up to 9e-11; a parameter with no effect (std inf) had a correlation diagonal of 0 and a row of zeros."""
    rng = np.random.default_rng(0)
    for _ in range(10):
        jac = rng.normal(size=(40, 4)) @ np.diag(10.0 ** rng.uniform(-3, 3, 4))
        jac[:, 1] += 0.9 * jac[:, 0]
        theta = 10.0 ** rng.uniform(-2, 4, 4)
        u = uncertainty.laplace_from_jacobian([f"p{i}" for i in range(4)], theta, rng.normal(size=40) * 1e-2, jac)
        c = u.correlation
        assert np.all(np.diag(c) == 1.0)
        assert np.array_equal(c, c.T)
        assert np.all(np.abs(c) <= 1.0 + 1e-12)
    jac = rng.normal(size=(30, 2))
    jac[:, 1] = 0.0
    with pytest.warns(RuntimeWarning, match="ill-conditioned"):
        u = uncertainty.laplace_from_jacobian(["a", "dead"], np.array([1.0, 2.0]), rng.normal(size=30), jac)
    assert u.std_errors["dead"] == np.inf and np.isfinite(u.std_errors["a"])
    assert u.correlation[0, 0] == 1.0
    assert np.all(np.isnan(u.correlation[1])) and np.all(np.isnan(u.correlation[:, 1]))


def _result(loss):
    loss = np.asarray(loss, np.float32)[:, None]
    params = np.linspace(0.0, 1.0, loss.shape[0])[:, None, None]
    history = {"loss": loss, "z": params, "params": params, "grad_norm": np.ones_like(loss),
               "evaluations": np.arange(1, loss.shape[0] + 1)[:, None]}
    return optimize.CalibrationResult(values={"a": 1.0}, loss=float(loss[-1, 0]), start_values={"a": np.ones(1)},
                                      start_loss=loss[-1], history=history, evaluations=np.array([loss.shape[0]]),
                                      iterations=loss.shape[0] - 1, converged=np.array([True]), reason=["x"],
                                      names=["a"], method="lbfgs")


@pytest.mark.parametrize("loss, scale", [([0.5, -0.2, -0.8, -1.0], "linear"), ([0.0, 0.0], "linear"),
                                         ([1.0, 1e-3, 1e-6], "log")])
def test_plot_history_draws_a_loss_that_is_not_positive(tmp_path, monkeypatch, loss, scale):
    """np.maximum(float32 loss, 1e-300) is 0 in float32: on the log axis a loss <= 0 (allowed: loss_tol may be
    negative) drew nothing.  Such a history now gets a linear axis."""
    import matplotlib.figure

    seen = {}
    save = matplotlib.figure.Figure.savefig

    def spy(fig, *args, **kwargs):
        ax = fig.axes[0]
        seen["scale"], seen["y"] = ax.get_yscale(), np.asarray(ax.get_lines()[0].get_ydata(), float)
        return save(fig, *args, **kwargs)

    monkeypatch.setattr(matplotlib.figure.Figure, "savefig", spy)
    optimize.plot_history(_result(loss), tmp_path / "loss.png")
    assert (tmp_path / "loss.png").stat().st_size > 0
    assert seen["scale"] == scale
    np.testing.assert_allclose(seen["y"], np.asarray(loss, np.float32).astype(float), rtol=0, atol=0)
