"""CLI and TOML scenes: a scene runs to H5MD + PNG; malformed scenes give named errors, never a traceback."""

import dataclasses
import math
import re
import tomllib

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from particlejax import cli
from particlejax.core import ParameterError
from particlejax.core.io import read_trajectory
from particlejax.dem.scene import DEFAULT_SCENE, SceneError, load_scene_text, run_scene, scene_from_dict

SMALL = """
[scene]
dimension = 2
dt_fraction = 0.2
steps = 400
save_every = 100
gravity = [0.0, -9.81]
[domain]
lower = [0.0, 0.0]
upper = [1.0, 1.0]
open_top = true
[particles]
generator = "lattice"
counts = [4, 4]
spacing = 0.2
radius = 0.08
density = 1000.0
[contact]
model = "linear"
normal_stiffness = 1e4
shear_stiffness = 3e3
normal_damping = 0.3
friction = 0.4
"""


def test_run_scene_writes_h5md_and_png(tmp_path, capsys):
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL)
    assert cli.main(["run", str(scene), "--out", str(tmp_path), "--no-progress"]) == 0
    traj = read_trajectory(tmp_path / "scene.h5")
    assert traj["position"].shape == (5, 16, 2)
    assert list(traj["step"]) == [0, 100, 200, 300, 400]
    assert traj["position"][-1, :, 1].mean() < traj["position"][0, :, 1].mean()  # it fell
    assert (tmp_path / "scene.png").stat().st_size > 1000
    assert "trajectory (H5MD)" in capsys.readouterr().out


def test_default_demo_scene_is_valid():
    scene = load_scene_text(DEFAULT_SCENE)
    assert scene.state.n_particles == 350 and scene.steps % scene.save_every == 0


def test_cli_reports_bad_scene_without_traceback(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text(SMALL.replace("friction = 0.4", "friction = -0.4"))
    assert cli.main(["run", str(bad), "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "friction must be in [0" in err and "Traceback" not in err
    assert cli.main(["run", str(tmp_path / "missing.toml")]) == 2


@pytest.mark.parametrize(
    "edit, match",
    [
        (("friction = 0.4", "fricton = 0.4"), r"unknown key contact.fricton"),
        (("dimension = 2", "dimension = 4"), r"scene.dimension must be 2 or 3"),
        (("steps = 400", "steps = 401"), r"scene.save_every must be >= 1 and divide"),
        (("radius = 0.08", "radius = -0.08"), r"particles.radius must be in \(0, inf\)"),
        (("radius = 0.08", 'radius = "big"'), r"particles.radius must be a number or dict"),
        (("normal_stiffness = 1e4", "normal_stiffness = 0"), r"normal_stiffness must be in \(0"),
        (("spacing = 0.2", "spacing = 0.15"), r"particles \d+ and \d+ overlap by"),
        (("upper = [1.0, 1.0]", "upper = [0.5, 1.0]"), r"outside the domain"),
        (("dt_fraction = 0.2", "dt_fraction = 2.0"), r"scene.dt_fraction must be in \(0, 0.5\]"),
        (("density = 1000.0", "density = 3.5e38"), r"density \* volume must give finite, positive masses"),
        (("dt_fraction = 0.2", "dt = 1.0"), r"dt = 1 is at or above the critical time step"),
        (('model = "linear"', 'model = "hertz"'), r"missing required key contact.shear_modulus"),
        (("[contact]", "[contacts]"), r"unknown table \[contacts\]"),
        (("gravity = [0.0, -9.81]", "gravity = [0.0, -9.81, 0.0]"), r"scene.gravity must be a list of 2 numbers"),
        (("counts = [4, 4]", "counts = [4, 4.5]"), r"particles.counts must be whole numbers"),
        (("steps = 400", "steps = 400\nsteps = 500"), r"not valid TOML"),
    ],
)
def test_malformed_scenes_name_the_key(edit, match):
    with pytest.raises(SceneError, match=match):
        load_scene_text(SMALL.replace(*edit, 1))


_VALUES = st.one_of(
    st.none(), st.booleans(), st.integers(-10**6, 10**6), st.floats(allow_nan=True, allow_infinity=True),
    st.text(max_size=8), st.lists(st.floats(-10, 10), max_size=4),
)


# derandomize: the same 120 examples on every CI run (a random seed found the float32 mass overflow once)
@settings(max_examples=120, deadline=None, derandomize=True, suppress_health_check=[HealthCheck.too_slow])
@given(table=st.sampled_from(["scene", "particles", "contact", "domain", "output"]),
       key=st.sampled_from(["dimension", "dt", "steps", "radius", "density", "friction", "normal_stiffness",
                            "counts", "spacing", "lower", "upper", "model", "generator", "gravity", "bogus", "h5md"]),
       value=_VALUES)
def test_random_edits_give_parameter_errors_or_valid_scenes(table, key, value):
    data = tomllib.loads(SMALL)
    if value is None:
        data.get(table, {}).pop(key, None)
    else:
        data.setdefault(table, {})[key] = value
    try:
        scene = scene_from_dict(data)
    except ParameterError as exc:
        assert str(exc)  # a message, never a bare error
        return
    # whatever was accepted is a runnable, finite scene
    assert np.all(np.isfinite(np.asarray(scene.state.position)))
    assert math.isfinite(float(scene.state.dt)) and float(scene.state.dt) > 0


def test_verify_command_prints_the_table_and_writes_json(tmp_path, capsys):
    import json

    out = tmp_path / "rows.json"
    assert cli.main(["verify", "dem", "--size", "small", "--case", "oblique", "--json", str(out)]) == 0
    text = capsys.readouterr().out
    assert "tangential rebound velocity" in text and "3 passed, 0 failed" in text
    rows = json.loads(out.read_text())
    assert {tuple(sorted(r)) for r in rows} == {tuple(sorted(["method", "case", "quantity", "reference", "value",
                                                             "rel_error", "tolerance", "passed", "source"]))}
    assert all(r["passed"] and r["method"] == "dem" for r in rows)
    assert cli.main(["verify", "dem", "--case", "no such case"]) == 1
    assert cli.main(["verify", "fluids"]) == 2


def test_output_paths_that_are_not_usable_are_refused_before_anything_runs(tmp_path, capsys, monkeypatch):
    """--out naming a file (or a path under one), and verify --json naming a directory, raised FileExistsError /
    NotADirectoryError / IsADirectoryError tracebacks; the --json one only after every case had run."""
    import particlejax.core.verify as verify_module

    def no_cases(*args, **kwargs):
        raise AssertionError("the cases must not run")

    monkeypatch.setattr(verify_module, "run_cases", no_cases)
    scene = tmp_path / "small.toml"
    scene.write_text(SMALL)
    a_file = tmp_path / "afile"
    a_file.write_text("keep me")
    commands = [(["run", str(scene), "--out", str(a_file)], r"--out .* is an existing file, not a directory"),
                (["run", str(scene), "--out", str(a_file / "sub")], r"--out .* cannot be created: .* is a file"),
                (["demo", "--quick", "--out", str(a_file)], r"--out .* is an existing file, not a directory"),
                (["demo", "--settle", "--out", str(a_file)], r"--out .* is an existing file, not a directory"),
                (["verify", "dem", "--size", "small", "--json", str(tmp_path)], r"--json .* is a directory; expected a file path")]
    for argv, match in commands:
        assert cli.main(argv) == 2, argv
        err = capsys.readouterr().err
        assert re.search(match, err) and "Traceback" not in err, (argv, err)
    assert a_file.read_text() == "keep me"
    with pytest.raises(ParameterError, match=r"out_dir .* is an existing file"):
        run_scene(load_scene_text(SMALL), a_file)


def test_bench_command_names_the_available_benchmarks(capsys):
    assert cli.main(["bench", "no_such_benchmark"]) == 2
    err = capsys.readouterr().err
    assert "unknown benchmark 'no_such_benchmark'" in err and "available:" in err


def test_dt_fraction_range_is_the_time_step_bound():
    """(0, 1) was stated, then 0.7 was refused as a dt with advice to set the dt_fraction it came from."""
    text = DEFAULT_SCENE.replace("dt_fraction = 0.1", "dt_fraction = 0.7")
    with pytest.raises(SceneError, match=r"scene.dt_fraction must be in \(0, 0.5\] \(a fraction of the critical time "
                                         r"step\); got 0.7"):
        scene_from_dict(tomllib.loads(text))


def test_commands_name_a_directory_or_a_binary_file_given_as_their_input(tmp_path, capsys, monkeypatch):
    """`run` of a non-UTF-8 file, `sweep` of a directory or a non-UTF-8 file, `bench tradeoff --json DIR` (after the
    whole sweep) ended in raw tracebacks (UnicodeDecodeError, IsADirectoryError)."""
    from particlejax.bench import tradeoff

    binary = tmp_path / "scene.h5"
    binary.write_bytes(b"\xff\xfe\x00binary")
    ran = []
    monkeypatch.setattr(tradeoff, "run_method", lambda *a, **k: ran.append(a))
    for argv, message in (
            (["run", str(binary)], "is not UTF-8 text"),
            (["sweep", str(tmp_path)], "cannot read sweep config"),
            (["sweep", str(binary)], "is not UTF-8 text"),
            (["bench", "tradeoff", "--method", "dem", "--json", str(tmp_path), "--no-plots"], "is a directory")):
        assert cli.main(argv) == 2, argv
        assert message in capsys.readouterr().err, argv
    assert ran == []  # refused before any sweep ran


def test_run_reads_the_scene_as_utf8_whatever_the_locale(tmp_path):
    """`run` read the scene in the locale's encoding: under LC_ALL=C a UTF-8 title ("ρ = 2650 kg/m³") was refused as
    not UTF-8 (and would be misread under cp1252); TOML is UTF-8."""
    import os
    import subprocess
    import sys

    scene = tmp_path / "utf8.toml"
    scene.write_bytes(SMALL.replace("[scene]", '[scene]\ntitle = "sand – ρ = 2650 kg/m³"').encode("utf-8"))
    probe = ("import sys, particlejax.cli as c; c._run_scene_text = lambda text, out, p: "
             "print(ascii(text.splitlines()[2])) or 0; sys.exit(c.main(['run', sys.argv[1], '--out', sys.argv[2]]))")
    env = dict(os.environ, LC_ALL="C", LANG="C", PYTHONUTF8="0", PYTHONCOERCECLOCALE="0")
    out = subprocess.run([sys.executable, "-c", probe, str(scene), str(tmp_path / "o")], env=env, capture_output=True,
                         text=True, encoding="ascii", errors="replace", timeout=120)
    assert out.returncode == 0, out.stderr
    assert ascii('title = "sand – ρ = 2650 kg/m³"') in out.stdout


def test_refusals_from_the_library_name_scene_keys():
    """A scene's time-step refusal offered dem.init's allow_unstable_dt=True, which a scene file has no key for, and a
    generator's refusal named its argument (jitter) without the [particles] table it belongs to."""
    with pytest.raises(SceneError, match=r"reduce scene\.dt, or give scene\.dt_fraction") as info:
        load_scene_text(SMALL.replace("dt_fraction = 0.2", "dt = 1.0"))
    assert "allow_unstable_dt" not in str(info.value)
    with pytest.raises(SceneError, match=r"^particles: jitter must be in \[0, 0\.1\)"):
        load_scene_text(SMALL.replace("spacing = 0.2", "spacing = 0.2\njitter = 0.5"))


def test_a_refused_run_keeps_the_trajectory_already_in_the_output_directory(tmp_path):
    """`particlejax run` of a scene whose parameters the runner refused truncated the trajectory already in --out
    (the writer was opened first); every check now comes before the writer, and the loader refuses a local damping
    coefficient the scene does not enable, naming both keys (it pointed at dem.init(...))."""
    old = tmp_path / "scene.h5"
    old.write_bytes(b"an earlier run")
    damped = SMALL.replace("friction = 0.4", "friction = 0.4\nlocal_damping = 0.5")
    with pytest.raises(SceneError, match=r"contact.local_damping = 0.5 .*needs scene.local_damping = true"):
        load_scene_text(damped)
    scene_file = tmp_path / "damped.toml"
    scene_file.write_text(damped)
    assert cli.main(["run", str(scene_file), "--out", str(tmp_path), "--no-progress"]) == 2
    # a Scene built or edited in Python: run_scene checks its parameters before opening the file
    scene = load_scene_text(SMALL)
    edited = dataclasses.replace(scene, params=dataclasses.replace(scene.params, local_damping=jnp.asarray(0.5)))
    with pytest.raises(ParameterError, match=r"local_damping = 0.5 in the parameters"):
        run_scene(edited, tmp_path, progress=False)
    assert old.read_bytes() == b"an earlier run"
    assert load_scene_text(damped.replace("dt_fraction = 0.2", "dt_fraction = 0.2\nlocal_damping = true")).state.config.local_damping


@pytest.mark.parametrize(
    "output, match",
    [
        ('h5md = "a.png"\npng = "a.png"', r"output.h5md must be a file name ending in .h5, .h5md or .hdf5; got 'a.png'"),
        ('h5md = "a.h5"\npng = "a.h5"', r"output.png must be a file name ending in an image format matplotlib writes \(.*\.png.*; got .a\.h5."),
        ('h5md = ""', r"output.h5md must be a file name .*got ''"),
        ('png = "picture"', r"output.png must be a file name ending in an image format"),
        ('h5md = "../up.h5"', r"output.h5md must be a file name .*\(no directories\)"),
    ],
)
def test_output_names_that_would_clash_or_fail_after_the_run_are_refused(output, match):
    """h5md = png overwrote the trajectory with the picture, png = "a.h5" failed after the whole run with a raw
    matplotlib error, h5md = "" with a late h5py one."""
    with pytest.raises(SceneError, match=match):
        load_scene_text(SMALL + "[output]\n" + output + "\n")
    assert load_scene_text(SMALL + '[output]\nh5md = "run.hdf5"\npng = "run.pdf"\n').png == "run.pdf"


@pytest.mark.parametrize(
    "edit, match",
    [
        (("counts = [4, 4]", "counts = [4, 4]\nseed = -1"), r"particles.seed must be an integer >= 0; got -1"),
        (('generator = "lattice"', 'generator = "list"\npositions = [[0.5, 0.5]]'),
         r"particles.counts belongs to generator = 'lattice', not 'list'"),
        (('generator = "lattice"', 'generator = "random"\nn = 3'), r"particles.counts belongs to generator = 'lattice', not 'random'"),
        (("counts = [4, 4]", "counts = [4, 4]\nn = 50"), r"particles.n belongs to generator = 'random', not 'lattice'"),
        (("open_top = true", "open_top = true\nwalls = false"), r"domain.open_top needs domain.walls = true"),
        (("radius = 0.08", "radius = { distribution = 'uniform', r_min = 0.05, r_max = 0.08, median = 0.06 }"),
         r"particles.radius.median belongs to distribution = 'lognormal', not 'uniform'"),
        (("radius = 0.08", "radius = { distribution = 'lognormal', median = 0.06, sigma = 0.1, r_min = -1.0 }"),
         r"particles.radius.r_min must be in \(0, inf\); got -1"),
        # strings and booleans were converted: "-9.81" read as -9.81, true as 1.0
        (("gravity = [0.0, -9.81]", 'gravity = [0.0, "-9.81"]'), r"scene.gravity must be a list of numbers"),
        (("density = 1000.0", "density = 1000.0\nvelocity = [true, false]"), r"particles.velocity must be a list of numbers"),
        (('generator = "lattice"\ncounts = [4, 4]\nspacing = 0.2', 'generator = "list"\npositions = [[0.5, "0.5"]]'),
         r"particles.positions must be a list of \[x, y\(, z\)\] number lists"),
        (("friction = 0.4", 'friction = 0.4\n[[meshes]]\nfile = "box.stl"'), r"\[\[meshes\]\] needs scene.dimension = 3"),
    ],
)
def test_keys_the_scene_would_ignore_or_misread_are_refused(edit, match):
    """The docstring promises that typos are not swallowed: a key of another generator or distribution (or
    open_top without walls) was silently ignored, seed = -1 raised a raw numpy error."""
    with pytest.raises(SceneError, match=match):
        load_scene_text(SMALL.replace(*edit, 1))


def test_lattice_jitter_and_radii_are_independent_draws():
    """One seed drove both: in 2D every disc's x-jitter was a linear function of its radius (correlation 1.0)."""
    scene = load_scene_text(SMALL.replace("spacing = 0.2", "spacing = 0.2\njitter = 0.015").replace(
        "radius = 0.08", "radius = { distribution = 'uniform', r_min = 0.05, r_max = 0.08 }"))
    position, radius = np.asarray(scene.state.position, float), np.asarray(scene.state.radius, float)
    site = 0.1 + 0.2 * np.arange(4)
    jitter_x = position[:, 0] - np.repeat(site, 4)
    assert np.abs(jitter_x).max() > 0.005 and np.ptp(radius) > 0.01
    assert abs(np.corrcoef(jitter_x, radius)[0, 1]) < 0.5  # 16 independent pairs; was 1.0
    np.testing.assert_allclose(position[:, 1], np.tile(site, 4), atol=1e-6)  # lateral jitter: x only in 2D


def test_demo_settle_refuses_quick_which_it_ignored(tmp_path, capsys, monkeypatch):
    """`demo --settle --quick` ran the full settling scene: --quick was never read on that path."""
    monkeypatch.setattr(cli, "_run_scene_text", lambda *a, **k: (_ for _ in ()).throw(AssertionError("must not run")))
    assert cli.main(["demo", "--settle", "--quick", "--out", str(tmp_path / "d")]) == 2
    err = capsys.readouterr().err
    assert "--quick shortens the calibration demo; it does not apply to --settle" in err and "Traceback" not in err
