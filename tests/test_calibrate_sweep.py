"""Sweeps: designs, chunked vmap equals a loop, 4 emulated devices and 2 jax.distributed processes equal 1 device."""

import json
import os
import socket
import subprocess
import sys
import textwrap

import jax
import numpy as np
import pytest

from particlejax.calibrate import scenes, spaces, sweep
from particlejax.core import ParameterError

SPACE = spaces.ParameterSpace([spaces.Parameter("restitution", 0.3, 0.95, "logit"),
                               spaces.Parameter("normal_stiffness", 5e3, 1e5, "log", "N/m")])


def test_designs_cover_the_space_as_specified():
    grid = sweep.design_points(SPACE, "grid", [3, 4])
    assert grid["restitution"].size == 12
    np.testing.assert_allclose(np.unique(grid["restitution"]), [0.3, 0.625, 0.95])
    np.testing.assert_allclose(np.unique(grid["normal_stiffness"]), np.geomspace(5e3, 1e5, 4))  # log-uniform axis
    lhs = sweep.design_points(SPACE, "lhs", 16, seed=3)
    # Latin hypercube: exactly one point in each of the 16 strata of every axis
    u = (lhs["restitution"] - 0.3) / 0.65
    assert sorted(np.floor(u * 16).astype(int)) == list(range(16))
    v = np.log(lhs["normal_stiffness"] / 5e3) / np.log(20.0)
    assert sorted(np.floor(v * 16).astype(int)) == list(range(16))
    sob = sweep.design_points(SPACE, "sobol", 32)
    assert np.all((sob["restitution"] >= 0.3) & (sob["restitution"] <= 0.95))
    assert np.all((sob["normal_stiffness"] >= 5e3) & (sob["normal_stiffness"] <= 1e5))
    # a scrambled Sobol net of 2^5 points: one point in each of the 32 strata of every axis (a uniform draw is not)
    u = (sob["restitution"] - 0.3) / 0.65
    assert sorted(np.floor(u * 32).astype(int)) == list(range(32))
    v = np.log(sob["normal_stiffness"] / 5e3) / np.log(20.0)
    assert sorted(np.floor(v * 32).astype(int)) == list(range(32))
    with pytest.raises(ParameterError, match="design"):
        sweep.design_points(SPACE, "random", 4)


@pytest.mark.parametrize("kind, n, match", [
    ("grid", 2.5, r"grid n must be an integer >= 1; got 2.5"),  # was truncated to 2 points per axis
    ("grid", [3, 0], r"grid n\[1\] must be an integer >= 1; got 0"),
    ("grid", [3, 4, 5], r"one per axis for 2 parameters"),
    ("lhs", 16.7, r"n \(points of the lhs design\) must be an integer >= 1; got 16.7"),
    ("sobol", 0, r"n \(points of the sobol design\) must be an integer >= 1; got 0"),
    ("sobol", [4, 4], r"n must be an integer >= 1 for a sobol design"),
])
def test_bad_design_sizes_are_refused(kind, n, match):
    with pytest.raises(ParameterError, match=match):
        sweep.design_points(SPACE, kind, n)


def _model():
    return scenes.bouncing_sphere(duration=0.1, save_every=20)


def test_chunked_vmapped_sweep_equals_a_python_loop(tmp_path):
    model = _model()
    fn = sweep._model_fn(model)
    res = sweep.sweep(fn, SPACE, "lhs", 7, chunk_size=3, seed=1, out_dir=tmp_path, name="s",  # 7 = 3 + 3 + 1 (padded)
                      units=sweep._model_units(model))
    assert res.outputs["height"].shape == (7, model.x.size)
    single = jax.jit(fn)
    for i in (0, 4, 6):
        ref = single({k: res.params[k][i] for k in SPACE.names})
        np.testing.assert_allclose(res.outputs["height_final"][i], np.asarray(ref["height_final"]), rtol=1e-5)
    loaded = sweep.load(tmp_path / "s.h5")
    np.testing.assert_array_equal(loaded.outputs["height"], res.outputs["height"])
    # units: the parameters' (restitution has none) and the outputs', in the target CSV's "name [unit]" form
    assert res.units == {"normal_stiffness": "N/m", "height": "m", "height_max": "m", "height_final": "m", "height_mean": "m"}
    assert loaded.units == res.units
    header = (tmp_path / "s.csv").read_text().splitlines()[0].split(",")
    assert header[:2] == ["restitution", "normal_stiffness [N/m]"]
    assert sorted(header[2:]) == ["height_final [m]", "height_max [m]", "height_mean [m]"]
    assert (tmp_path / "s.png").exists()


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_the_csv_holds_each_value_as_its_shortest_exact_text(tmp_path, dtype):
    """The CSV reads back to the HDF5's values in their own dtype, in numpy's shortest form: ``.9g`` wrote a
    float32 0.1 as 0.100000001 and cut float64 values to 9 digits (0.123456789012 read back as 0.123456789)."""
    from particlejax.core import precision

    space = spaces.ParameterSpace([spaces.Parameter("a", 0.1, 0.123456789012, "linear")])
    with precision(dtype):
        res = sweep.sweep(lambda p: {"twice": 2 * p["a"], "above": p["a"] > 0.11}, space, "grid", 3,
                          out_dir=tmp_path, name="s", plot=False)
    rows = [r.split(",") for r in (tmp_path / "s.csv").read_text().splitlines()]
    assert rows[0] == ["a", "above", "twice"]  # the outputs in jax's (sorted) dict order
    a, twice = res.params["a"], res.outputs["twice"]  # the design points stay float64, the outputs are the run's
    assert a.dtype == np.float64 and twice.dtype == np.dtype(dtype)
    for i, (text_a, text_above, text_twice) in enumerate(rows[1:]):
        assert np.float64(text_a) == a[i] and twice.dtype.type(text_twice) == twice[i]
        assert text_twice == str(twice[i]) and text_above == str(int(res.outputs["above"][i]))
    assert rows[1][0] == "0.1" and rows[3][0] == "0.123456789012"


# The swept model of the sharding test: a sphere (radius 0.1 m, dropped from 0.12 m) bouncing on a linear
# spring-dashpot floor, semi-implicit Euler in a lax.scan (400 steps of 2.5e-4 s, every 20th saved).  Pure jax,
# so the workers import neither particlejax.dem nor jax_md (jax_md's import alone took ~4 s of each worker's ~8 s on
# one core); what the test checks, the batch axis sharded over the devices and processes, is the fn-independent part
# of sweep.sweep.  It hits the floor at 0.064 s, so every point's curve depends on both parameters (a mis-paired or
# mis-gathered row changes the heights; the scenes.bouncing_sphere(duration=0.1) used before never reached the floor).
MODEL = textwrap.dedent("""
    import jax, jax.numpy as jnp

    def bounce(values):
        e, k = values["restitution"], values["normal_stiffness"]
        m, r, dt = 1000.0 * 4.0 / 3.0 * jnp.pi * 0.1**3, 0.1, 2.5e-4
        damping = -2.0 * jnp.log(e) / jnp.sqrt(jnp.pi**2 + jnp.log(e) ** 2) * jnp.sqrt(k * m)
        def step(zv, _):
            z, v = zv
            overlap = r - z
            f = -9.81 * m + jnp.where(overlap > 0, k * overlap - damping * v, 0.0)
            v = v + dt * f / m
            return (z + dt * v, v), None
        def frame(zv, _):
            zv, _ = jax.lax.scan(step, zv, None, length=20)
            return zv, zv[0]
        z0 = jnp.full(jnp.shape(e), 0.12, jnp.result_type(e))
        _, z = jax.lax.scan(frame, (z0, jnp.zeros_like(z0)), None, length=20)
        return {"height": jnp.concatenate([z0[None], z])}
""")

WORKER = MODEL + textwrap.dedent("""
    import sys, json
    import jax
    mode = sys.argv[1]
    if mode == "dist":
        jax.distributed.initialize(coordinator_address="127.0.0.1:" + sys.argv[2], num_processes=2, process_id=int(sys.argv[3]))
    import numpy as np
    from particlejax.calibrate import spaces, sweep
    space = spaces.ParameterSpace([spaces.Parameter("restitution", 0.3, 0.95, "logit"),
                                   spaces.Parameter("normal_stiffness", 5e3, 1e5, "log")])
    res = sweep.sweep(bounce, space, "sobol", 16, chunk_size=int(sys.argv[-1]))
    if jax.process_index() == 0:
        print("RESULT" + json.dumps({"n_devices": res.n_devices, "n_processes": res.n_processes,
                                     "height": np.asarray(res.outputs["height"]).tolist()}))
""")


def _run(args, devices, timeout=240):
    env = dict(os.environ, XLA_FLAGS=f"--xla_force_host_platform_device_count={devices}", JAX_PLATFORMS="cpu")
    return subprocess.Popen([sys.executable, "-c", WORKER, *args], env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _result(proc, timeout=240):
    out, err = proc.communicate(timeout=timeout)
    assert proc.returncode == 0, err[-3000:]
    line = [ln for ln in out.splitlines() if ln.startswith("RESULT")]
    return json.loads(line[0][6:]) if line else None


def _free_port():
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_sharded_over_4_devices_and_2_processes_equals_one_device():
    # Same per-device batch (2 points) everywhere.  Measured: the sharded programs differ from the
    # single-device one by at most 1 float32 ulp (1.2e-7 m on a 0.5 m height) with the DEM sphere, by 0 with MODEL:
    # XLA's SPMD partitioner compiles a separately fused program.  Tolerance: 4 ulp relative, nothing looser.
    four = _run(["local", "8"], 4)
    port = str(_free_port())
    dist = [_run(["dist", port, str(i), "8"], 2) for i in range(2)]
    # the 1-device reference runs here, on this process's first device, as the workers run it
    # (same space, model, design and per-device batch), while they start: one interpreter less to import
    model = {}
    exec(MODEL, model)  # the workers' bounce function, from the same source
    one = sweep.sweep(model["bounce"], SPACE, "sobol", 16, chunk_size=2, devices=jax.devices()[:1])
    r1 = {"n_devices": one.n_devices, "height": np.asarray(one.outputs["height"], np.float64)}
    r4 = _result(four)
    rd = [_result(p) for p in dist]
    assert r1["n_devices"] == 1 and r4["n_devices"] == 4
    np.testing.assert_allclose(np.array(r4["height"]), np.array(r1["height"]), rtol=4.8e-7, atol=0)
    r0 = rd[0]
    assert r0["n_processes"] == 2 and r0["n_devices"] == 4
    np.testing.assert_allclose(np.array(r0["height"]), np.array(r1["height"]), rtol=4.8e-7, atol=0)
    np.testing.assert_array_equal(np.array(r0["height"]), np.array(r4["height"]))  # same sharded program: identical


def test_toml_front_end_writes_results_and_rejects_bad_configs(tmp_path):
    cfg = tmp_path / "s.toml"
    cfg.write_text(textwrap.dedent(f"""
        model = "bouncing_sphere"
        [model_options]
        duration = 0.1
        save_every = 20
        [design]
        kind = "grid"
        n = 2
        chunk_size = 4
        [parameters.restitution]
        low = 0.5
        high = 0.995
        transform = "logit"
        [output]
        dir = "{tmp_path / 'out'}"
        name = "g"
        plot = false
    """))
    # high = the model's own (open, logit) bound: a grid runs its end points, as sweep(check=model.check_values)
    # does (the front end used to check the drawn points against the open bounds and refused 0.995)
    assert sweep.main_from_toml(cfg) == 0
    rows = (tmp_path / "out" / "g.csv").read_text().splitlines()
    assert len(rows) == 3 and rows[0] == "restitution,height_final [m],height_max [m],height_mean [m]"
    assert [float(r.split(",")[0]) for r in rows[1:]] == pytest.approx([0.5, 0.995])
    assert all(np.isfinite(float(v)) for r in rows[1:] for v in r.split(","))
    import h5py

    with h5py.File(tmp_path / "out" / "g.h5") as f:  # the model's units, also of its time axis
        assert f["outputs/height"].attrs["unit"] == "m" and f["x"].attrs["unit"] == "s"
    bad = tmp_path / "bad.toml"
    bad.write_text('model = "bouncing_sphere"\n[parameters.viscosity]\nlow = 1\nhigh = 2\n')
    with pytest.raises(ParameterError, match="viscosity"):
        sweep.main_from_toml(bad)
    with pytest.raises(ParameterError, match="does not exist"):
        sweep.main_from_toml(tmp_path / "none.toml")


@pytest.mark.parametrize("parameters, match", [
    ([spaces.Parameter("friction", 0.1, 0.5, "logit")], r"\['friction'\] are not parameters of model 'bouncing_sphere'"),
    ([spaces.Parameter("restitution", 0.5, 1.5, "logit")],
     r"space parameter 'restitution': low = 0.5, high = 1.5 leaves the range of model 'bouncing_sphere': "
     r"restitution must be in \[0.05, 0.995\]; got \[1.5\]"),
    ([spaces.Parameter("normal_stiffness", 5.0, 100.0, "log", "kN/m")],
     r"space parameter 'normal_stiffness': unit = 'kN/m', but model 'bouncing_sphere' takes normal_stiffness in 'N/m'"),
    ([spaces.Parameter("normal_stiffness", 1e4, 1e9, "log", "N/m")],
     r"points of the grid design: bouncing_sphere: 1 of 2 parameter points would run unstable"),
])
def test_sweep_model_checks_the_space_and_points_against_the_scene_before_running(tmp_path, parameters, match):
    # the Python form of the TOML front end: a bare sweep(model.curves, ...) checks none of these
    with pytest.raises(ParameterError, match=match):
        sweep.sweep_model(_model(), spaces.ParameterSpace(parameters), "grid", 2, out_dir=tmp_path / "out", plot=False)
    assert not (tmp_path / "out").exists()


def test_toml_sweeps_the_fluid_channels_and_refuses_their_unrunnable_points(tmp_path):
    from particlejax.calibrate import fluids

    out = tmp_path / "out"
    lbm = {"model": "lbm_channel", "model_options": {"times": [0.025, 0.05]}, "design": {"kind": "grid", "n": 3},
           "parameters": {"viscosity": {"low": 0.7e-6, "high": 1.4e-6, "transform": "log", "unit": "m^2/s"}},
           "output": {"dir": str(out), "plot": False}}
    _, plan = sweep.run_config(lbm, dry_run=True)
    res, files = sweep.run_config(lbm)
    assert set(files) == {"h5", "csv"} and res.units["viscosity"] == "m^2/s" and res.units["u_0.05s"] == "m/s"
    assert plan["would write"] == ", ".join(files.values())  # the dry-run plan names the files the sweep wrote
    assert all(os.path.isfile(f) for f in files.values())
    # a profile u(y) has a peak and a mean, but its last point is only the node next to the top wall
    assert set(res.outputs) == {f"u_{t}s{s}" for t in ("0.025", "0.05") for s in ("", "_max", "_mean")}
    model = fluids.lbm_channel(times=(0.025, 0.05))
    nu = res.params["viscosity"]
    np.testing.assert_allclose(nu, [0.7e-6, 0.98995e-6, 1.4e-6], rtol=1e-5)
    single = jax.jit(model.curves)({"viscosity": nu[1], "pressure_gradient": 8.0})  # the rest at the truth
    np.testing.assert_allclose(res.outputs["u_0.05s"][1], np.asarray(single["u_0.05s"]), rtol=1e-6)
    for i in range(3):
        # the start-up Poiseuille series; measured 0.27-0.34% of the peak at 16 nodes (second order in dx)
        exact = fluids.startup_poiseuille(model.x, model.setup["times"][1], 1e-3, 8.0, nu[i], 1000.0)
        assert np.max(np.abs(res.outputs["u_0.05s"][i] - exact)) < 0.01 * exact.max()
    # a viscosity whose viscous limit would cut the SPH step (profiles at the wrong times) is refused up front
    sph = {"model": "sph_channel", "design": {"kind": "grid", "n": 2},
           "parameters": {"viscosity": {"low": 0.05, "high": 2.0, "transform": "log"}},
           "output": {"dir": str(tmp_path / "sph"), "plot": False}}
    with pytest.raises(ParameterError, match=r"sph_channel: viscosity = 2 m\^2/s would cut the time step.*allowed: viscosity <="):
        sweep.run_config(sph)
    assert not (tmp_path / "sph").exists()


def test_dry_run_checks_the_shipped_configs_and_every_point_but_runs_and_writes_nothing(tmp_path, monkeypatch, capsys):
    from pathlib import Path

    from particlejax import cli

    monkeypatch.chdir(tmp_path)  # the shipped config writes to sweep_output/ under the working directory
    ran = []
    monkeypatch.setattr(sweep, "sweep", lambda *a, **k: ran.append(1))
    shipped = sorted((Path(__file__).resolve().parents[1] / "calibration").glob("sweep_*.toml"))
    assert [p.name for p in shipped] == ["sweep_bounce.toml", "sweep_lbm_channel.toml"]
    for config, points in zip(shipped, (64, 45)):
        assert cli.main(["sweep", str(config), "--dry-run"]) == 0
        out = capsys.readouterr().out
        assert "checked (dry run: nothing computed or written)" in out and f"points: {points}" in out
    assert "pressure_gradient [Pa/m]: 4 .. 16" in out  # a grid reaches both ends of its range
    out = (cli.main(["sweep", str(shipped[0]), "--dry-run"]), capsys.readouterr().out)[1]
    lo, hi = (float(v) for v in out.split("normal_stiffness [N/m]: ")[1].split("\n")[0].split(" .. "))
    assert 5e3 <= lo < hi <= 1e5  # the Sobol points drawn from the config's range
    assert "would write: sweep_output/bounce.h5, sweep_output/bounce.csv, sweep_output/bounce.png" in out
    assert not ran and not list(tmp_path.iterdir())
    # the same refusals as a real run (here: a point the time step cannot run), and no cluster joined
    monkeypatch.setattr(jax.distributed, "initialize", lambda **k: ran.append("joined"))
    cfg = tmp_path / "s.toml"
    cfg.write_text(_GOOD.replace("high = 0.9", "high = 0.9\n[parameters.normal_stiffness]\nlow = 1e4\nhigh = 1e9")
                   .format(out=tmp_path / "out") + '[distributed]\ncoordinator_address = "10.0.0.1:1234"\n'
                   'num_processes = 2\nprocess_id = 0\n')
    with pytest.raises(ParameterError, match=r"points of the grid design: bouncing_sphere: 2 of 4 parameter points would run "
                                             r"unstable"):
        sweep.main_from_toml(cfg, dry_run=True)
    assert not ran and not (tmp_path / "out").exists()


def _sum_fn(calls=None):
    def fn(v):
        if calls is not None:
            calls.append(1)  # runs while JAX traces: the sweep got as far as evaluating
        return {"s": v["a"] + v["b"]}
    return fn


AB = spaces.ParameterSpace([spaces.Parameter("a", 0.0, 1.0, "logit"), spaces.Parameter("b", 1.0, 100.0, "log")])


@pytest.mark.parametrize("kwargs, match", [
    (dict(points={"a": [0.5, 1.5], "b": [2.0, 3.0]}), r"points: a must be in \[0, 1\]; got \[1.5\]"),
    (dict(points={"a": [0.5], "b": [0.5]}), r"points: b must be in \[1, 100\]"),
    (dict(points={"a": [0.5]}), r"exactly the parameters \['a', 'b'\]; missing \['b'\], unknown \[\]"),
    (dict(points={"a": [0.5], "b": [2.0], "c": [1.0]}), r"missing \[\], unknown \['c'\]"),
    (dict(points={"a": [0.5, 0.6], "b": [2.0]}), r"1-D arrays of equal length"),
    (dict(devices=[]), r"devices must be a non-empty list"),
])
def test_sweep_refuses_bad_points_and_devices_before_evaluating(kwargs, match):
    calls = []
    with pytest.raises(ParameterError, match=match):
        sweep.sweep(_sum_fn(calls), AB, "lhs", 2, plot=False, **kwargs)
    assert not calls


def test_sweep_runs_the_closed_range_and_checks_out_dir_first(tmp_path):
    # the bounds themselves (a grid's end points, also of a logit parameter) are part of a sweep's range
    res = sweep.sweep(_sum_fn(), AB, points={"a": [0.0, 1.0], "b": [1.0, 100.0]}, plot=False)
    np.testing.assert_allclose(res.outputs["s"], [1.0, 101.0])
    grid = sweep.sweep(_sum_fn(), AB, "grid", 2, plot=False)
    np.testing.assert_allclose(np.unique(grid.params["a"]), [0.0, 1.0])
    (tmp_path / "file").write_text("x")
    calls = []
    for bad, match in [(tmp_path / "file", "is an existing file"), (tmp_path / "file" / "sub", "is a file, not a directory")]:
        with pytest.raises(ParameterError, match=f"out_dir .*{match}"):
            sweep.sweep(_sum_fn(calls), AB, "lhs", 2, plot=False, out_dir=bad)
    assert not calls


def test_an_output_named_like_a_parameter_is_refused_before_anything_is_written(tmp_path):
    """An output 'k' next to the parameter 'k' gave the CSV header 'k [J],k [J]' (the parameter's unit N/m lost) and
    a file load_curves refused."""
    space = spaces.ParameterSpace([spaces.Parameter("k", 1.0, 10.0, "linear", "N/m")])
    with pytest.raises(ParameterError, match=r"sweep 'c': outputs \['k'\] have the names of parameters"):
        sweep.sweep(lambda v: {"k": 2.0 * v["k"], "e": v["k"]}, space, "grid", 3, out_dir=tmp_path, name="c",
                    plot=False, units={"k": "J"})
    assert not list(tmp_path.iterdir())


def test_a_log_parameter_with_low_zero_cannot_be_sampled():
    space = spaces.ParameterSpace([spaces.Parameter("k", 0.0, 10.0, "log")])  # used to be sampled linearly
    with pytest.raises(ParameterError, match=r"k: sampling a log parameter \(log-uniform\) needs low > 0"):
        sweep.design_points(space, "grid", 3)


_GOOD = """model = "bouncing_sphere"
[model_options]
duration = 0.1
[design]
kind = "grid"
n = 2
[parameters.restitution]
low = 0.5
high = 0.9
[output]
dir = "{out}"
"""


@pytest.mark.parametrize("edit, match", [
    (("low = 0.5", "low = 0.0"), r"\[parameters.restitution\] low = 0, high = 0.9 leaves the range of model 'bouncing_sphere'"
                                 r": restitution must be in \[0.05, 0.995\]; got \[0"),
    (("high = 0.9", "high = 1.5"), r"restitution must be in \[0.05, 0.995\]; got \[1.5"),
    # refused for the range, not for where the drawn points fell (a sobol draw may all land inside)
    (("kind = \"grid\"\nn = 2\n[parameters.restitution]\nlow = 0.5\nhigh = 0.9",
      "kind = \"sobol\"\nn = 2\n[parameters.restitution]\nlow = 0.5\nhigh = 0.999"),
     r"\[parameters.restitution\] low = 0.5, high = 0.999 leaves the range .*got \[0.999\]"),
    (("n = 2", "n = 2\nkinnd = 1"), r"\[design\]: unknown keys \['kinnd'\] \(allowed: \['kind', 'n', 'chunk_size', 'seed'\]\)"),
    (("[output]", "[output]\nplto = false"), r"\[output\]: unknown keys \['plto'\] \(allowed: \['dir', 'name', 'plot'\]\)"),
    (("high = 0.9", "hihg = 0.9"), r"\[parameters.restitution\]: unknown keys \['hihg'\] \(allowed: \['low', 'high', 'transform', 'unit'\]\)"),
    # the range checks name the TOML table as the other config errors do (they began "restitution: ...")
    (("high = 0.9", "high = 0.4"), r"\[parameters.restitution\] bounds must satisfy low < high; got low=0.5, high=0.4"),
    (("high = 0.9", ""), r"\[parameters.restitution\] needs 'low' and 'high' bounds; got keys \['low'\]"),
    (("high = 0.9", "high = 0.9\ntransform = \"logg\""), r"\[parameters.restitution\] transform must be one of"),
    (("[design]", "[desing]"), r"unknown keys or tables \['desing'\] \(allowed: \['model', 'model_options', 'design'"),
    (("n = 2", "n = 2\nchunk_size = 2.5"), r"\[design\] chunk_size must be an integer >= 1; got 2.5"),
    (("n = 2", "n = 2\nseed = 1.9"), r"\[design\] seed must be an integer >= 0; got 1.9"),
    (("duration = 0.1", "durration = 0.1"), r"\[model_options\]: unknown options \['durration'\] of model 'bouncing_sphere' \(allowed: \[.*'duration'"),
    (("[parameters.restitution]\nlow = 0.5\nhigh = 0.9", "[parameters]\nrestitution = 0.5"),
     r"parameters.restitution must be a table with keys \['low', 'high', 'transform', 'unit'\].*got 0.5"),
    (("[design]", "[design"), r"is not valid TOML: .*line 4"),
    (("dir = \"{out}\"", "dir = \"{file}\""), r"\[output\] dir .* is an existing file"),
    # a stiffness the scene's dt cannot run (it gave finite nonsense: a height of 7 m at k_n = 1e9)
    (("high = 0.9", "high = 0.9\n[parameters.normal_stiffness]\nlow = 1e4\nhigh = 1e9\ntransform = \"log\""),
     r"points of the grid design: bouncing_sphere: 2 of 4 parameter points would run unstable, the first "
     r"at restitution = 0.5, normal_stiffness = 1e\+09: the scene's dt = 0.0005 s exceeds 0.5 x its critical time step"),
    (("high = 0.9", "high = 0.9\nunit = \"kN/m\""), r"\[parameters.restitution\] unit = 'kN/m', but model 'bouncing_sphere' "
                                                  r"takes restitution in 'no unit'"),
])
def test_sweep_config_mistakes_are_parameter_errors_naming_the_file_and_key(tmp_path, edit, match):
    (tmp_path / "existing").write_text("x")
    text = _GOOD.replace(*edit).format(out=tmp_path / "out", file=tmp_path / "existing")
    cfg = tmp_path / "s.toml"
    cfg.write_text(text)
    with pytest.raises(ParameterError, match=r"sweep config .*s\.toml.*" + match):
        sweep.main_from_toml(cfg)
    assert not (tmp_path / "out").exists()  # refused before anything ran or was written


def test_an_interrupted_sweep_keeps_the_chunks_it_finished(tmp_path, monkeypatch, capsys):
    import h5py

    points = {"a": np.linspace(0.1, 0.7, 7), "b": np.geomspace(2.0, 50.0, 7)}
    earlier = sweep.sweep(_sum_fn(), AB, points={"a": [0.5], "b": [2.0]}, out_dir=tmp_path, name="cut", plot=False)
    assert set(earlier.files) == {"h5", "csv"}
    real, calls = jax.make_array_from_callback, []

    def interrupted_on_the_third_chunk(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            raise KeyboardInterrupt  # Ctrl-C while the third chunk is being placed on the devices
        return real(*args, **kwargs)

    monkeypatch.setattr(jax, "make_array_from_callback", interrupted_on_the_third_chunk)
    with pytest.raises(KeyboardInterrupt):
        sweep.sweep(_sum_fn(), AB, points=points, chunk_size=2, out_dir=tmp_path, name="cut", plot=False)
    assert "stopped after 4 of 7 points" in capsys.readouterr().err
    # written before this change only at the end: nothing was kept.  Now the finished chunks are in the
    # partial files, and the earlier run's files are untouched
    with h5py.File(tmp_path / "cut.partial.h5") as f:
        assert not f.attrs["complete"] and f.attrs["points_done"] == 4 and f.attrs["points_total"] == 7
        np.testing.assert_allclose(f["parameters/a"][:], points["a"][:4], rtol=1e-6)
        np.testing.assert_allclose(f["outputs/s"][:], points["a"][:4] + points["b"][:4], rtol=1e-6)
    rows = (tmp_path / "cut.partial.csv").read_text().splitlines()
    assert rows[0] == "a,b,s" and len(rows) == 5
    np.testing.assert_allclose([float(r.split(",")[2]) for r in rows[1:]], points["a"][:4] + points["b"][:4], rtol=1e-6)
    np.testing.assert_allclose(sweep.load(tmp_path / "cut.h5").outputs["s"], [2.5], rtol=1e-6)
    monkeypatch.undo()
    full = sweep.sweep(_sum_fn(), AB, points=points, chunk_size=2, out_dir=tmp_path, name="cut", plot=False)
    assert set(full.files) == {"h5", "csv"}
    np.testing.assert_allclose(sweep.load(tmp_path / "cut.h5").outputs["s"], points["a"] + points["b"], rtol=1e-6)
    with h5py.File(tmp_path / "cut.h5") as f:
        assert f.attrs["complete"] and f.attrs["points_done"] == 7
    assert len((tmp_path / "cut.csv").read_text().splitlines()) == 8
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cut.csv", "cut.h5"]  # the partial files are gone


@pytest.mark.parametrize("edit, match", [
    # a name with a directory part passed the dry run, then the real run crashed after the first chunk with
    # h5py's FileNotFoundError (out/sub/bounce.partial.h5), or "../escape" wrote outside dir
    (("[output]\n", '[output]\nname = "sub/bounce"\n'), r"\[output\] name must be a plain file name .*got 'sub/bounce'"),
    (("[output]\n", '[output]\nname = "../escape"\n'), r"\[output\] name must be a plain file name .*got '../escape'"),
    (("[output]\n", '[output]\nname = ".."\n'), r"\[output\] name must be a plain file name .*got '..'"),
    (("[output]\n", '[output]\nname = "a\\\\b"\n'), r"\[output\] name must be a plain file name .*got 'a\\\\b'"),
    (("[output]\n", '[output]\nname = "  "\n'), r"\[output\] name must be a non-empty file name; got '  '"),
    # numpy turned the string into a number for check_positive, then the scene failed with a raw TypeError
    (("duration = 0.1", 'duration = "0.1"'), r"\[model_options\] duration must be a number; got '0.1' \(a string\)"),
    (("duration = 0.1", "duration = true"), r"\[model_options\] duration must be a number; got True \(a boolean\)"),
    (("duration = 0.1", "duration = 0.1\nsave_every = [4]"), r"\[model_options\] save_every must be a number; got \[4\]"),
    (("duration = 0.1", 'duration = 0.1\ntruth = {{restitution = "0.7", normal_stiffness = 2e4}}'),
     r"\[model_options\] truth.restitution must be a number; got '0.7' \(a string\)"),
    # low = true was read as 1.0 (then refused as low > high, naming neither), low = "0.3" as 0.3
    (("low = 0.5", "low = true"), r"\[parameters.restitution\] low must be a number; got True \(a boolean\)"),
    (("low = 0.5", 'low = "0.5"'), r"\[parameters.restitution\] low must be a number; got '0.5' \(a string\)"),
    (("high = 0.9", 'high = [0.9]'), r"\[parameters.restitution\] high must be a number; got \[0.9\]"),
])
@pytest.mark.parametrize("dry_run", [True, False])
def test_output_names_and_option_and_bound_types_are_checked_at_config_load(tmp_path, monkeypatch, edit, match, dry_run):
    ran = []
    monkeypatch.setattr(sweep, "sweep", lambda *a, **k: ran.append(1))
    text = _GOOD.replace(*edit).format(out=tmp_path / "out")
    cfg = tmp_path / "s.toml"
    cfg.write_text(text)
    with pytest.raises(ParameterError, match=r"sweep config .*s\.toml.*" + match):
        sweep.main_from_toml(cfg, dry_run=dry_run)
    assert not ran and not (tmp_path / "out").exists() and sorted(p.name for p in tmp_path.iterdir()) == ["s.toml"]


def test_model_options_of_the_right_types_still_pass():
    # an integer where a float is wanted, a table of numbers, a list of numbers where the default is a tuple
    options = {"duration": 1, "dt": 5e-4, "save_every": 4, "truth": {"restitution": 0.7, "normal_stiffness": 20000}}
    assert sweep._scene_options(scenes.bouncing_sphere, "bouncing_sphere", options) == options
    from particlejax.calibrate import fluids

    assert sweep._scene_options(fluids.lbm_channel, "lbm_channel", {"times": [0.025, 1]}) == {"times": [0.025, 1]}
    with pytest.raises(ParameterError, match=r"\[model_options\] times\[1\] must be a number; got '0.05' \(a string\)"):
        sweep._scene_options(fluids.lbm_channel, "lbm_channel", {"times": [0.025, "0.05"]})


@pytest.mark.parametrize("name", ["sub/s", "../s", "..", "", "a\\b"])
def test_sweep_and_write_refuse_an_output_name_with_a_directory_part_before_evaluating(tmp_path, name):
    calls = []
    with pytest.raises(ParameterError, match=r"name must be a (plain|non-empty) file name"):
        sweep.sweep(_sum_fn(calls), AB, "lhs", 2, plot=False, out_dir=tmp_path / "out", name=name)
    assert not calls and not (tmp_path / "out").exists()
    res = sweep.sweep(_sum_fn(), AB, points={"a": [0.5], "b": [2.0]}, plot=False)  # no out_dir: the name only labels
    with pytest.raises(ParameterError, match=r"name must be a (plain|non-empty) file name"):
        sweep.write(res, tmp_path / "out", name)
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize("extra, match", [
    ('model = ["bouncing_sphere"]\n', r"model must be one of .*; got \['bouncing_sphere'\]"),  # was TypeError: unhashable
    ('[distributed]\ncoordinator_address = 1234\nnum_processes = 2\nprocess_id = 0\n',
     r"\[distributed\] coordinator_address must be a 'host:port' string; got 1234"),
    ('[distributed]\ncoordinator_address = "10.0.0.1:1234"\nnum_processes = 2\nprocess_id = 2\n',
     r"\[distributed\] process_id must be in \[0, num_processes - 1 = 1\]; got 2"),
])
def test_config_model_and_distributed_table_are_checked(tmp_path, monkeypatch, extra, match):
    """A non-string model raised a raw TypeError; a bad coordinator address or process_id >= num_processes passed
    the dry run and would only have failed (or waited) inside jax.distributed.initialize."""
    monkeypatch.setattr(jax.distributed, "initialize", lambda **k: pytest.fail("no cluster may be joined"))
    text = _GOOD.format(out=tmp_path / "out")
    text = text.replace('model = "bouncing_sphere"\n', extra) if extra.startswith("model") else text + extra
    cfg = tmp_path / "s.toml"
    cfg.write_text(text)
    with pytest.raises(ParameterError, match=match):
        sweep.main_from_toml(cfg, dry_run=True)
