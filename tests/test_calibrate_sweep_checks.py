"""Sweep checks: grid end points on the bounds, truth/initial tables, zero points, a config's left-out transform."""

import re
import types

import numpy as np
import pytest

from particlejax.calibrate import scenes, spaces, sweep
from particlejax.core import ParameterError


def _config(tmp_path, parameters, design=None, **options):
    return {"model": "bouncing_sphere", "model_options": {"duration": 0.05, **options},
            "design": design or {"kind": "grid", "n": 3}, "parameters": parameters,
            "output": {"dir": str(tmp_path / "out"), "name": "b", "plot": False}}


def test_grid_end_points_are_the_bounds_exactly(tmp_path):
    # low + (high - low) * 1 = 0.9950000000000001 and 0.815 * (0.914 / 0.815) ** 1 = 0.9140000000000001
    space = spaces.ParameterSpace([spaces.Parameter("e", 0.3, 0.995, "logit"),
                                   spaces.Parameter("q", 0.815, 0.914, "log_logit"),
                                   spaces.Parameter("a", 0.068, 0.878)])
    pts = sweep.design_points(space, "grid", 2)
    for p in space.parameters:
        assert pts[p.name].min() == p.low and pts[p.name].max() == p.high
    # a grid's own points handed back are inside the space's closed range (they were refused)
    res = sweep.sweep(lambda v: {"f": v["e"] + v["q"] + v["a"]}, space, points=pts, plot=False)
    assert res.n_points == 8
    # the model's (open) logit bound reached from a low whose sum rounds up: the dry run refused the grid
    _, plan = sweep.run_config(_config(tmp_path, {"restitution": {"low": 0.3, "high": 0.995, "transform": "logit"}}),
                               dry_run=True)
    assert plan["restitution"] == "0.3 .. 0.995"


@pytest.mark.parametrize("line", ["truth = 0.5", "truth = true", "truth = {}", "truth = 0", "truth = [0.7, 2e4]",
                                  "initial = 0", "initial = {}"])
def test_a_truth_or_initial_that_is_no_table_of_values_is_refused_by_file_and_key(tmp_path, line):
    key = line.split()[0]
    cfg = tmp_path / "s.toml"
    cfg.write_text(f'model = "bouncing_sphere"\n[model_options]\nduration = 0.05\n{line}\n[design]\nkind = "grid"\n'
                   f'n = 2\n[parameters.restitution]\nlow = 0.3\nhigh = 0.9\n[output]\ndir = "{tmp_path / "out"}"\n')
    # a raw TypeError for 0.5 / true; {} and 0 silently gave the scene's default
    with pytest.raises(ParameterError, match=rf"sweep config '{re.escape(str(cfg))}': \[model_options\] {key} must be a non-empty "
                                             rf"table of parameter values"):
        sweep.main_from_toml(cfg, dry_run=True)


def test_scenes_take_their_default_truth_and_initial_only_for_none():
    with pytest.raises(ParameterError, match=r"truth must give exactly the parameters \['restitution', 'normal_stiffness'\]"):
        scenes.bouncing_sphere(duration=0.05, truth={})  # was replaced by the default truth
    with pytest.raises(ParameterError, match=r"initial must give exactly the parameters"):
        scenes.bouncing_sphere(duration=0.05, initial={})
    with pytest.raises(ParameterError, match=r"truth must be a mapping of parameter values"):
        scenes.bouncing_sphere(duration=0.05, truth=0.5)  # TypeError: 'float' object is not iterable
    with pytest.raises(ParameterError, match=r"initial must give exactly the parameters \['normal_stiffness', 'friction'"):
        scenes.compression(n_side=2, initial={})  # refused before the sample is prepared
    from particlejax.calibrate import fluids

    with pytest.raises(ParameterError, match=r"initial must give exactly the parameters \['viscosity', 'pressure_gradient'\]"):
        fluids.lbm_channel(initial={})  # `initial or {...}` took the default start
    assert scenes.bouncing_sphere(duration=0.05).truth == {"restitution": 0.7, "normal_stiffness": 2e4}


def test_zero_points_are_refused_before_the_output_dir_is_made(tmp_path):
    space = spaces.ParameterSpace([spaces.Parameter("a", 1.0, 10.0, "log")])
    for kw in ({}, {"out_dir": tmp_path / "out", "name": "e"}):  # with out_dir: AttributeError after makedirs
        with pytest.raises(ParameterError, match=r"points must hold at least one point"):
            sweep.sweep(lambda v: {"f": 2 * v["a"]}, space, points={"a": np.array([])}, **kw)
    assert not (tmp_path / "out").exists()


def test_a_left_out_transform_is_the_models_in_a_model_sweep(tmp_path, monkeypatch):
    entries = {"normal_stiffness": {"low": 5e3, "high": 5e5}, "restitution": {"low": 0.3, "high": 0.9, "transform": "linear"}}
    _, plan = sweep.run_config(_config(tmp_path, entries), dry_run=True)
    assert plan["transforms"] == "normal_stiffness log (the model's), restitution linear"
    swept = []  # the space sweep_model hands to sweep, with nothing run
    monkeypatch.setattr(sweep, "sweep", lambda fn, space, *a, **k: swept.append(space) or types.SimpleNamespace(files={}))
    sweep.run_config(_config(tmp_path, entries))
    grid = sweep.design_points(swept[0], "grid", [3, 2])
    # log-uniform as the model's stiffness (it was 5e3, 2.525e5, 5e5: most Sobol points in the top decade)
    np.testing.assert_allclose(np.unique(grid["normal_stiffness"]), [5e3, 5e4, 5e5], rtol=1e-12)
    assert swept[0]["restitution"].transform == "linear"  # given: kept
    # without a model nothing says otherwise: linear, as before
    bare = spaces.ParameterSpace.from_config({"k": {"low": 5e3, "high": 5e5}})
    np.testing.assert_allclose(sweep.design_points(bare, "grid", 3)["k"], [5e3, 2.525e5, 5e5])


def test_params_for_fills_in_the_truth_and_names_a_bad_restitution():
    """A partial dict raised a bare KeyError; restitution = 1.2 was refused as a negative normal_damping."""
    model = scenes.bouncing_sphere(duration=0.05)
    contact = scenes.params_for(model, {"normal_stiffness": 3e4})
    assert float(contact.normal_stiffness) == pytest.approx(3e4)
    beta = float(scenes.restitution_to_damping_ratio(model.truth["restitution"]))
    assert float(contact.normal_damping) == pytest.approx(beta, rel=1e-6)
    with pytest.raises(ParameterError, match=r"restitution must be in \(0, 1\]; got 1\.2"):
        scenes.params_for(model, {"restitution": 1.2})
    with pytest.raises(ParameterError, match=r"\['friction'\] are not parameters of model 'bouncing_sphere'"):
        scenes.params_for(model, {"friction": 0.5})


def test_sweep_output_names_units_and_seed_are_checked_before_anything_is_written(tmp_path):
    """A unit for a misspelt output was dropped, an output name holding ',' wrote a header of more cells than the
    rows, and seed=None drew a different design in every process (rows mis-paired under jax.distributed)."""
    space = spaces.ParameterSpace([spaces.Parameter("a", 0.0, 1.0, "linear", "m")])
    fn = lambda v: {"height": 2.0 * v["a"]}  # noqa: E731
    with pytest.raises(ParameterError, match=r"units name no output: \['heigth'\] \(outputs: \['height'\]\)"):
        sweep.sweep(fn, space, "grid", 3, out_dir=tmp_path, name="u", plot=False, units={"heigth": "m"})
    with pytest.raises(ParameterError, match=r"units name no output: \['a'\].*a parameter's unit is its Parameter.unit"):
        sweep.sweep(fn, space, "grid", 3, plot=False, units={"a": "m"})
    with pytest.raises(ParameterError, match=r"column name 'u,v' cannot hold ','"):
        sweep.sweep(lambda v: {"u,v": v["a"]}, space, "grid", 3, out_dir=tmp_path, name="l", plot=False)
    assert not list(tmp_path.iterdir())
    for seed in (None, -1, 1.5, True):
        with pytest.raises(ParameterError, match=r"seed must be an integer >= 0"):
            sweep.design_points(space, "sobol", 4, seed=seed)
    assert sweep.sweep(fn, space, "grid", 3, plot=False, units={"height": "m"}).units == {"a": "m", "height": "m"}
