"""H5MD trajectory I/O, checkpoints, resume and XDMF sidecars (particlejax.core.io).

A tiny fake method (ballistic particles with quadratic drag and a fake
neighbour buffer that overflows once mid-run) exercises the runner's protocol
without any physics package.
"""

from __future__ import annotations

import dataclasses
import os
import re
import signal
import subprocess
import sys
import textwrap
import xml.etree.ElementTree as ET

import h5py
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.core import ParameterError, SimulationError, pytree_dataclass, static_field
from particlejax.core.io import H5MDWriter, read_checkpoint, read_checkpoint_into, read_trajectory, write_xdmf
from particlejax.core.runner import run

N_PARTICLES = 6
N_STEPS = 60
SAVE_EVERY = 5
FRAMES_PER_CHUNK = 2  # 10 steps per chunk: checkpoints at steps 10, 20, ..., 60
OVERFLOW_STEP = 27  # from here the fake neighbour buffer needs 8 slots: two reallocations in chunk 20-30


@pytree_dataclass
class BallisticParams:
    drag: jax.Array
    gravity: jax.Array
    dt: jax.Array


@pytree_dataclass
class Ballistic:
    """Particles under gravity and quadratic drag; ``slots`` stands in for a neighbour list."""

    position: jax.Array  # (N, 3)
    velocity: jax.Array  # (N, 3)
    radius: jax.Array  # (N,)
    slots: jax.Array  # (N, capacity) int32, grows on reallocation
    key: jax.Array  # typed PRNG key, advanced every step (checkpoints must carry it)
    step_count: jax.Array
    time: jax.Array
    overflow: jax.Array
    capacity: int = static_field(2)

    def frame(self):
        return {
            "position": self.position,
            "velocity": self.velocity,
            "radius": self.radius,
            "observables/kinetic_energy": 0.5 * jnp.sum(self.velocity**2),
        }

    def overflowed(self):
        return self.overflow

    def reallocated(self):
        capacity = 2 * self.capacity
        return Ballistic(
            self.position, self.velocity, self.radius,
            jnp.zeros((self.position.shape[0], capacity), jnp.int32),
            self.key, self.step_count, self.time, jnp.asarray(False), capacity,
        )

    def health(self):
        return {"position": self.position, "velocity": self.velocity}

    def instability_hint(self, params):
        return "fake state: drag too large for dt"


def ballistic_step(state: Ballistic, params: BallisticParams) -> Ballistic:
    key, sub = jax.random.split(state.key)
    kick = 1e-3 * jax.random.normal(sub, state.velocity.shape)
    speed = jnp.linalg.norm(state.velocity, axis=-1, keepdims=True)
    accel = jnp.array([0.0, 0.0, -1.0]) * params.gravity - params.drag * speed * state.velocity
    velocity = state.velocity + params.dt * accel + kick
    position = state.position + params.dt * velocity
    step_count = state.step_count + 1
    need = jnp.where(step_count >= OVERFLOW_STEP, 8, 2)
    overflow = state.overflow | (need > state.capacity)
    return Ballistic(position, velocity, state.radius, state.slots + 1, key, step_count, state.time + params.dt, overflow, state.capacity)


def make_state() -> Ballistic:
    rng = np.random.default_rng(7)
    return Ballistic(
        position=jnp.asarray(rng.uniform(0, 1, (N_PARTICLES, 3)), jnp.float32),
        velocity=jnp.asarray(rng.normal(0, 1, (N_PARTICLES, 3)), jnp.float32),
        radius=jnp.asarray(rng.uniform(0.05, 0.1, N_PARTICLES), jnp.float32),
        slots=jnp.zeros((N_PARTICLES, 2), jnp.int32),
        key=jax.random.key(3),
        step_count=jnp.asarray(0, jnp.int32),
        time=jnp.asarray(0.0),  # weak-typed, as a method would write it
        overflow=jnp.asarray(False),
    )


def make_params() -> BallisticParams:
    return BallisticParams(drag=jnp.asarray(0.3), gravity=jnp.asarray(1.0), dt=jnp.asarray(0.01))


SCENE = {"dt": 0.01, "drag": 0.3, "box": {"edges": [2.0, 2.0, 2.0]}, "walls": [{"normal": [0, 0, 1], "point": [0, 0, 0]}], "name": "fake"}


def writer_kwargs() -> dict:
    return dict(dimension=3, box_edges=[2.0, 2.0, 2.0], periodic=(True, True, False), attrs=SCENE)


def run_to(path, **kwargs):
    with H5MDWriter(path, **writer_kwargs(), **kwargs.pop("writer", {})) as writer:
        return run(ballistic_step, make_state(), make_params(), N_STEPS, save_every=SAVE_EVERY,
                   frames_per_chunk=FRAMES_PER_CHUNK, output=writer, progress=False, **kwargs)


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    """The uninterrupted run: its file, trajectory and result."""
    path = tmp_path_factory.mktemp("ref") / "ref.h5"
    result = run_to(path)
    return path, read_trajectory(path), result


# --------------------------------------------------------------------------- layout


def test_h5md_layout(reference):
    path, traj, result = reference
    assert result.reallocations == 2  # the fake buffer really was reallocated mid-run
    with h5py.File(path, "r") as f:
        assert list(f["h5md"].attrs["version"]) == [1, 1]
        assert f["h5md/author"].attrs["name"] == b"particlejax"
        assert f["h5md/creator"].attrs["name"] == b"particlejax" and "version" in f["h5md/creator"].attrs
        # H5MD 1.1: fixed-length strings (h5py wrote variable-length ones); the box's step and time hard-linked to
        # position's ("which must be accomplished by hard-linking the respective datasets"; they were copies)
        for group, name in (("author", "name"), ("creator", "name"), ("creator", "version")):
            assert not f[f"h5md/{group}"].attrs.get_id(name).get_type().is_variable_str(), (group, name)
        for name in ("step", "time"):
            assert f[f"particles/all/box/edges/{name}"] == f[f"particles/all/position/{name}"], name
        box = f["particles/all/box"]
        assert int(box.attrs["dimension"]) == 3
        assert [b.decode() for b in box.attrs["boundary"]] == ["periodic", "periodic", "none"]
        n_frames = N_STEPS // SAVE_EVERY + 1
        assert box["edges/value"].shape == (n_frames, 3)
        for key, shape in (("position", (N_PARTICLES, 3)), ("velocity", (N_PARTICLES, 3)), ("radius", (N_PARTICLES,))):
            element = f[f"particles/all/{key}"]
            assert element["value"].shape == (n_frames, *shape)
            assert element["value"].maxshape[0] is None and element["value"].chunks is not None
            np.testing.assert_array_equal(element["step"][:], np.arange(0, N_STEPS + 1, SAVE_EVERY))
            assert element["time"].dtype == np.float64
        assert f["observables/kinetic_energy/value"].shape == (n_frames,)
    np.testing.assert_array_equal(traj["step"], result.steps)
    np.testing.assert_array_equal(traj["time"], result.times)
    np.testing.assert_array_equal(traj["position"], result.frames["position"])
    np.testing.assert_array_equal(traj["observables"]["kinetic_energy"], result.frames["observables/kinetic_energy"])
    assert traj["checkpoint_step"] == N_STEPS
    # the reader's box, not only the file's attributes (the resume test compares two reads, so a reader that dropped
    # the boundary or the edges passed it)
    assert traj["box"]["dimension"] == 3 and traj["box"]["boundary"] == ["periodic", "periodic", "none"]
    np.testing.assert_array_equal(traj["box"]["edges"], np.full((N_STEPS // SAVE_EVERY + 1, 3), 2.0))


def test_parameters_round_trip(tmp_path):
    attrs = {"dt": 1e-3, "contact": {"normal_stiffness": 2000.0, "friction": [0.5, 0.3]}, "name": "drop",
             "walls": [{"normal": np.array([0.0, 0.0, 1.0]), "moving": False}], "count": 7}
    path = tmp_path / "p.h5"
    with H5MDWriter(path, dimension=2, attrs=attrs) as w:
        w.append_frames([0], [0.0], {"position": np.zeros((1, 3, 2), np.float32)})
    params = read_trajectory(path)["parameters"]
    assert params["contact"] == {"normal_stiffness": 2000.0, "friction": [0.5, 0.3]}
    assert params["walls"][0]["normal"] == [0.0, 0.0, 1.0] and params["walls"][0]["moving"] is False
    assert params["dt"] == 1e-3 and params["name"] == "drop" and params["count"] == 7
    with h5py.File(path, "r") as f:  # flat attributes for tools that do not parse JSON
        flat = f["parameters"].attrs
        assert flat["contact.normal_stiffness"] == 2000.0
        np.testing.assert_array_equal(flat["contact.friction"], [0.5, 0.3])
        np.testing.assert_array_equal(flat["walls.0.normal"], [0.0, 0.0, 1.0])


def test_bad_input_names_the_parameter(tmp_path):
    with pytest.raises(ParameterError, match="dimension"):
        H5MDWriter(tmp_path / "a.h5", dimension=4)
    with pytest.raises(ParameterError, match="box_edges"):
        H5MDWriter(tmp_path / "b.h5", dimension=2, periodic=True)
    with pytest.raises(ParameterError, match="box_edges"):
        H5MDWriter(tmp_path / "c.h5", dimension=2, box_edges=[1.0, -1.0])
    with pytest.raises(ParameterError, match="attrs"):
        H5MDWriter(tmp_path / "d.h5", dimension=2, attrs={"f": object()})
    with H5MDWriter(tmp_path / "e.h5", dimension=2, xdmf=False) as w:
        w.append_frames([0], [0.0], {"position": np.zeros((1, 3, 2))})
        with pytest.raises(ParameterError, match="frame keys"):
            w.append_frames([1], [0.1], {"velocity": np.zeros((1, 3, 2))})
        with pytest.raises(ParameterError, match="per-frame shape"):
            w.append_frames([1], [0.1], {"position": np.zeros((1, 4, 2))})
        with pytest.raises(ParameterError, match="increasing step"):
            w.append_frames([0], [0.0], {"position": np.zeros((1, 3, 2))})
    with H5MDWriter(tmp_path / "f.h5", dimension=3, xdmf=False) as w:  # 2D positions in a 3D box were written
        with pytest.raises(ParameterError, match=r"'position'\] has 2 components per particle, but the file's box has dimension 3"):
            w.append_frames([0], [0.0], {"position": np.zeros((1, 3, 2))})


def _frame(step, n_particles=3, **extra):
    return [step], [0.1 * step], {"position": np.zeros((1, n_particles, 2)), "observables/e": np.array([1.0 * step]), **extra}


@pytest.mark.parametrize("bad, match", [
    # 'observables/e' sorts before 'position': it was written, and the file then refused the corrected frame
    # ("observables/e already ends at step 1") and read back one observable frame more than steps
    (_frame(1, n_particles=4), r"per-frame shape \(4, 2\) but the file holds \(3, 2\)"),
    (_frame(1, **{"box/edges": np.ones((1, 3))}), r"frames\['box/edges'\] must have shape \(1, 2\) or \(1, 2, 2\)"),
    (_frame(1, **{"box/edges": np.array([[1.0, np.nan]])}), r"frames\['box/edges'\] must be finite"),
    (([0.4], [0.1], _frame(1)[2]), r"steps must be integers; got \[0.4\]"),  # was stored as step 0
    (([1], [np.nan], _frame(1)[2]), r"times must be finite"),
    (([1], [-0.5], _frame(1)[2]), r"times must not decrease: .* already ends at time 0, got time -0.5"),
    (([1, 2], [0.2, 0.1], {"position": np.zeros((2, 3, 2)), "observables/e": np.zeros(2)}), r"times must not decrease within a call"),
])
def test_a_refused_append_leaves_the_file_as_it_was(tmp_path, bad, match):
    from particlejax.core.io import read_trajectory

    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        w.append_frames(*_frame(0))
        with pytest.raises(ParameterError, match=match):
            w.append_frames(*bad)
        w.append_frames(*_frame(1))  # the corrected frame is taken
    traj = read_trajectory(path)
    assert traj["step"].tolist() == [0, 1] and traj["observables"]["e"].tolist() == [0.0, 1.0]
    with h5py.File(path) as f:
        assert "box/edges" not in f["particles/all/box"]  # the refused edges left no element behind


def test_box_edges_that_would_not_line_up_with_the_frames_are_refused(tmp_path):
    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        w.append_frames(*_frame(0))
        w.append_frames(*_frame(1))
    # edges added on reopening: their rows started at step 2, and readers gave frame 0 the box of step 2
    with pytest.raises(ParameterError, match=r"box_edges given, but .* holds frames of '.*' without box edges"):
        H5MDWriter(path, mode="a", box_edges=[1.0, 1.0])
    with H5MDWriter(path, mode="a", xdmf=False) as w:  # a 'box/edges' frame key arriving late, likewise
        with pytest.raises(ParameterError, match=r"frames\['box/edges'\] is new, but the file already holds 2 frames"):
            w.append_frames(*_frame(2, **{"box/edges": np.ones((1, 2))}))


@pytest.mark.parametrize("key, match", [
    ("box", r"'box' is the H5MD box group"),
    ("position/x", r"frames\['position/x'\] would be stored inside the element 'position'"),  # read_trajectory never saw it
])
def test_frame_keys_that_collide_with_elements_are_refused(tmp_path, key, match):
    with H5MDWriter(tmp_path / "t.h5", dimension=2, xdmf=False) as w:
        with pytest.raises(ParameterError, match=match):
            w.append_frames([0], [0.0], {"position": np.zeros((1, 3, 2)), key: np.zeros((1, 3, 2))})


@pytest.mark.parametrize("kw, match", [
    (dict(author=None), r"author must be a non-empty string; got None"),  # raw TypeError, file emptied
    (dict(attrs={"": 1.0}), r"attrs keys must be non-empty strings; got ''"),  # raw RuntimeError, file emptied
    (dict(attrs={"scene": {"": 1.0}}), r"attrs\['scene'\] keys must be non-empty strings"),
    (dict(units=["nm"]), r"units must map frame keys .* got \['nm'\]"),  # was read as {'n': 'm'}
    (dict(units={"length": 1e-9}), r"units must map frame keys"),
    (dict(box_edges="abc"), r"box_edges must be numbers"),  # raw ValueError
])
def test_bad_writer_arguments_leave_an_existing_file_as_it_was(tmp_path, kw, match):
    from particlejax.core.io import read_trajectory

    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        w.append_frames(*_frame(0))
    with pytest.raises(ParameterError, match=match):
        H5MDWriter(path, dimension=2, xdmf=False, **kw)
    assert read_trajectory(path)["step"].tolist() == [0]


def test_empty_frames_and_a_checkpoint_without_a_step_are_refused(tmp_path):
    from particlejax.core.io import read_trajectory

    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        with pytest.raises(ParameterError, match=r"frames\['position'\] has an empty axis \(shape \(1, 0, 2\)\)"):
            w.append_frames([0], [0.0], {"position": np.zeros((1, 0, 2))})  # h5py's raw chunk-shape ValueError
        w.append_frames(*_frame(0))
        w.append_frames(*_frame(1))
        # stored as step -1, it made the next mode-"a" open drop every frame
        with pytest.raises(ParameterError, match=r"write_checkpoint needs a state with a concrete integer step_count"):
            w.write_checkpoint({"position": np.zeros((3, 2))})
    with H5MDWriter(path, mode="a", xdmf=False):
        pass
    assert read_trajectory(path)["step"].tolist() == [0, 1]


def _blowing_up_step(state, params):
    """The ballistic fake, whose velocity turns NaN from step 27 on, and whose NaN positions set the overflow
    flag, as NaN coordinates do in a cell list."""
    moved = ballistic_step(state, params)
    velocity = jnp.where(moved.step_count >= 27, jnp.nan, moved.velocity)
    position = state.position + params.dt * velocity
    overflow = moved.overflow | ~jnp.all(jnp.isfinite(position))
    return dataclasses.replace(moved, velocity=velocity, position=position, overflow=overflow)


def test_a_blow_up_that_also_overflows_is_reported_as_the_blow_up(tmp_path):
    """It was reallocated until max_reallocations and reported as "overflowed 9 times", without the
    chunk's good frames and without ``.result``; now the chunk is redone once with larger buffers (a missed
    contact can end in NaN), and the NaN it still reaches is reported like any blow-up."""
    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=3, xdmf=False) as writer, pytest.raises(SimulationError) as err:
        run(_blowing_up_step, make_state(), make_params(), 60, save_every=5, frames_per_chunk=2, output=writer)
    assert re.search(r"(position|velocity) became NaN/Inf at step 27", str(err.value)), str(err.value)
    assert err.value.result.frames["position"].shape[0] == 6  # steps 0 .. 25
    assert read_trajectory(path)["step"].tolist() == [0, 5, 10, 15, 20, 25]


def _starved_step(state, params):
    """The ballistic fake whose buffer needs 16 slots from step 23 on and whose missed entries (fewer slots) turn
    the velocity NaN 4 steps later, as a missed DEM contact does; its NaN positions set the overflow flag too."""
    moved = ballistic_step(state, params)
    overflow = moved.overflow | ((moved.step_count >= 23) & (state.capacity < 16))
    velocity = jnp.where((moved.step_count >= 27) & (state.capacity < 16), jnp.nan, moved.velocity)
    position = state.position + params.dt * velocity
    overflow = overflow | ~jnp.all(jnp.isfinite(position))
    return dataclasses.replace(moved, velocity=velocity, position=position, overflow=overflow)


def test_an_overflow_before_the_blow_up_it_causes_is_reallocated_again(tmp_path):
    """The redone chunk (4 slots) overflowed again and went NaN: it was reported as a blow-up at step 27 after one
    reallocation, and kept the frame at step 25, computed with a buffer that had overflowed since step 23.  An
    overflow strictly before the first NaN is a real one: reallocated until it fits (16 slots), the run completes
    and equals one started with 16 slots."""
    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=3, xdmf=False) as writer:
        grown = run(_starved_step, make_state(), make_params(), 60, save_every=5, frames_per_chunk=2, output=writer)
    wide = make_state().reallocated().reallocated().reallocated()
    reference = run(_starved_step, wide, make_params(), 60, save_every=5, frames_per_chunk=2)
    assert grown.reallocations == 3 and grown.state.capacity == 16
    np.testing.assert_array_equal(grown.frames["position"], reference.frames["position"])
    assert read_trajectory(path)["step"].tolist() == list(range(0, 65, 5))


def test_a_file_of_observables_only_reads_back_with_its_steps(tmp_path):
    """Without a per-particle element, step and time came back empty while the observables held 3 frames."""
    with H5MDWriter(tmp_path / "o.h5", dimension=2, xdmf=False) as w:
        w.append_frames([0, 10, 20], [0.0, 0.5, 1.0], {"observables/energy": np.array([1.0, 2.0, 3.0])})
    traj = read_trajectory(tmp_path / "o.h5")
    assert traj["step"].tolist() == [0, 10, 20] and traj["time"].tolist() == [0.0, 0.5, 1.0]
    assert traj["observables"]["energy"].tolist() == [1.0, 2.0, 3.0]


def test_a_1d_file_closes_without_an_xdmf_sidecar(tmp_path):
    """XDMF has no 1-D geometry: closing a 1-D writer raised "XDMF geometry needs 2D or 3D positions"."""
    from particlejax.core.io import read_trajectory

    with H5MDWriter(tmp_path / "line.h5", dimension=1) as w:
        w.append_frames([0, 1], [0.0, 0.1], {"position": np.zeros((2, 5, 1))})
    assert read_trajectory(tmp_path / "line.h5")["position"].shape == (2, 5, 1)
    assert not (tmp_path / "line.xdmf").exists()


# --------------------------------------------------------------------------- incremental writes


def test_flushed_frames_readable_while_open(tmp_path):
    path = tmp_path / "live.h5"
    w = H5MDWriter(path, dimension=3)
    for chunk in range(3):
        w.append_frames([2 * chunk, 2 * chunk + 1], [0.1 * chunk, 0.1 * chunk + 0.05],
                        {"position": np.full((2, 4, 3), chunk, np.float32)})
        w.flush()
        with h5py.File(path, "r") as f:  # a second, independent handle
            assert f["particles/all/position/value"].shape == (2 * chunk + 2, 4, 3)
            assert f["particles/all/position/value"][-1, 0, 0] == chunk
    w.close()


_KILLED_WRITER = textwrap.dedent(
    """
    import os, signal, sys
    import numpy as np
    from particlejax.core.io import H5MDWriter
    w = H5MDWriter(sys.argv[1], dimension=3, box_edges=[1.0, 1.0, 1.0])
    for chunk in range(4):
        w.append_frames(np.arange(3 * chunk, 3 * chunk + 3), 0.5 * np.arange(3 * chunk, 3 * chunk + 3),
                        {"position": np.full((3, 100, 3), chunk, np.float32), "observables/e": np.arange(3.0)})
        w.flush()
    # a fifth chunk, appended but never flushed, then the process dies without closing
    w.append_frames(np.arange(12, 15), 0.5 * np.arange(12, 15),
                    {"position": np.full((3, 100, 3), 4, np.float32), "observables/e": np.arange(3.0)})
    os.kill(os.getpid(), signal.SIGKILL)
    """
)


def test_killed_writer_leaves_readable_file(tmp_path):
    path = tmp_path / "killed.h5"
    proc = subprocess.run([sys.executable, "-c", _KILLED_WRITER, str(path)], capture_output=True, timeout=120)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()
    traj = read_trajectory(path)
    n = traj["step"].shape[0]
    assert n >= 12  # every flushed frame is there (the unflushed chunk may or may not be)
    np.testing.assert_array_equal(traj["step"][:12], np.arange(12))
    np.testing.assert_array_equal(traj["position"][:12, 0, 0], np.repeat(np.arange(4), 3))
    # and a real H5MD client opens it too
    import MDAnalysis as mda  # a test dependency: missing means the install is broken, not a skip
    u = mda.Universe.empty(100, trajectory=False)
    u.load_new(str(path), format="H5MD", convert_units=False)
    assert len(u.trajectory) == n


# --------------------------------------------------------------------------- real H5MD client


def test_mdanalysis_reads_same_positions_and_times(reference):
    import MDAnalysis as mda  # a test dependency: missing means the install is broken, not a skip
    path, traj, _ = reference
    u = mda.Universe.empty(N_PARTICLES, trajectory=False)
    u.load_new(str(path), format="H5MD", convert_units=False)
    assert len(u.trajectory) == traj["step"].shape[0]
    for i, ts in enumerate(u.trajectory):
        np.testing.assert_array_equal(ts.positions, traj["position"][i])
        np.testing.assert_array_equal(ts.velocities, traj["velocity"][i])
        assert ts.time == traj["time"][i]
        assert ts.data["step"] == traj["step"][i]
        np.testing.assert_array_equal(ts.dimensions, [2.0, 2.0, 2.0, 90.0, 90.0, 90.0])


def test_mdanalysis_converts_declared_units(tmp_path):
    import MDAnalysis as mda  # a test dependency: missing means the install is broken, not a skip
    path = tmp_path / "units.h5"
    position = np.random.default_rng(1).uniform(0, 1, (2, 5, 3)).astype(np.float32)
    with H5MDWriter(path, dimension=3, box_edges=[1.0, 1.0, 1.0], units={"length": "nm", "time": "ps", "velocity": "nm ps-1"}) as w:
        w.append_frames([0, 10], [0.0, 2.0], {"position": position, "velocity": position})
    u = mda.Universe.empty(5, trajectory=False)
    u.load_new(str(path), format="H5MD")  # convert_units=True: nm -> Angstrom needs the unit attributes
    u.trajectory[1]
    np.testing.assert_allclose(u.trajectory.ts.positions, 10 * position[1], rtol=1e-6)
    assert u.trajectory.ts.time == 2.0  # ps is MDAnalysis's native time unit


# --------------------------------------------------------------------------- checkpoints and resume


def _leaves_equal(a, b):
    la, lb = jax.tree_util.tree_leaves(a), jax.tree_util.tree_leaves(b)
    assert jax.tree_util.tree_structure(a) == jax.tree_util.tree_structure(b)
    for x, y in zip(la, lb):
        if jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key):
            x, y = jax.random.key_data(x), jax.random.key_data(y)
        assert x.dtype == y.dtype and x.shape == y.shape
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_checkpoint_round_trip(tmp_path):
    state = make_state()
    state = ballistic_step(state, make_params()).reallocated()  # capacity 4, grown buffer
    path = tmp_path / "ck.h5"
    with H5MDWriter(path, dimension=3) as w:
        w.write_checkpoint(state)
        w.write_checkpoint(state)  # second write goes to the other slot
        assert w.checkpoint_step == 1
    restored = read_checkpoint_into(path, make_state())  # template has capacity 2: one reallocation
    assert restored.capacity == 4
    _leaves_equal(restored, state)
    assert restored.time.weak_type == state.time.weak_type
    raw = read_checkpoint(path)
    assert raw["step"] == 1 and raw["paths"][0] == ".position"


def test_checkpoint_float64_scope(tmp_path):
    from particlejax.core import precision

    path = tmp_path / "ck64.h5"
    with precision("float64"):
        state = make_state()
        state = Ballistic(state.position.astype(jnp.float64), state.velocity.astype(jnp.float64), state.radius.astype(jnp.float64),
                          state.slots, state.key, state.step_count, jnp.asarray(0.1), state.overflow)
        assert state.position.dtype == jnp.float64
        with H5MDWriter(path, dimension=3) as w:
            w.write_checkpoint(state)
        restored = read_checkpoint_into(path, state)
        _leaves_equal(restored, state)
    with pytest.raises(ParameterError, match="precision scope"):
        read_checkpoint_into(path, make_state())  # a float32 template cannot hold float64 leaves


def test_not_an_hdf5_file(tmp_path):
    bad = tmp_path / "bad.h5"
    bad.write_text("not hdf5")
    with pytest.raises(ParameterError, match="path"):
        H5MDWriter(bad, mode="a", dimension=3)
    with pytest.raises(ParameterError, match="not a readable HDF5 file"):
        read_trajectory(bad)


def test_checkpoint_rejects_other_state(tmp_path):
    path = tmp_path / "ck.h5"
    with H5MDWriter(path, dimension=3) as w:
        w.write_checkpoint(make_state())
    with pytest.raises(ParameterError, match=r"different kind of state: leaves only in the checkpoint \[.*\.position.*\]; "
                                             r"leaves only in the template \[\"\['x'\]\"\]\. Resume with a state of the same scene"):
        read_checkpoint_into(path, {"x": jnp.zeros(3)})
    other = make_state()
    other = Ballistic(jnp.zeros((4, 3)), jnp.zeros((4, 3)), jnp.zeros(4), jnp.zeros((4, 2), jnp.int32),
                      other.key, other.step_count, other.time, other.overflow)
    with pytest.raises(ParameterError, match="does not fit"):
        read_checkpoint_into(path, other)
    with H5MDWriter(tmp_path / "empty.h5", dimension=3) as w:
        pass
    with pytest.raises(ParameterError, match="no checkpoint"):
        read_checkpoint_into(tmp_path / "empty.h5", make_state())


_KILLED_RUN = textwrap.dedent(
    """
    import os, signal, sys
    sys.path.insert(0, sys.argv[3])
    import particlejax.core.io as io
    from test_io import run_to

    where, path = sys.argv[1], sys.argv[2]
    if where == "after_frames":
        # chunk 40-50: frames appended and on disk, killed before its checkpoint (the worst case:
        # the resumed writer must drop frames 45 and 50 and the run must write them again)
        class Killing(io.H5MDWriter):
            calls = 0
            def append_frames(self, *args):
                super().append_frames(*args)
                Killing.calls += 1
                if Killing.calls == 6:  # 1 initial frame + 5 chunks
                    self.flush()
                    os.kill(os.getpid(), signal.SIGKILL)
        io.H5MDWriter = Killing
        import test_io
        test_io.H5MDWriter = Killing
    else:
        # killed half-way through writing the checkpoint of step 50: the one of step 40 must survive
        original, count = io._leaf_to_numpy, [0]
        def leaf(x):
            count[0] += 1
            if count[0] == 5 * 8 + 3:  # 8 leaves per checkpoint; 5 complete ones (initial state, steps 10-40)
                os.kill(os.getpid(), signal.SIGKILL)
            return original(x)
        io._leaf_to_numpy = leaf
    run_to(path)
    """
)


@pytest.mark.parametrize("where", ["after_frames", "mid_checkpoint"])
def test_resume_after_kill_is_bit_identical(tmp_path, reference, where):
    ref_path, ref_traj, ref_result = reference
    path = tmp_path / "killed.h5"
    tests_dir = os.path.dirname(os.path.abspath(__file__))
    proc = subprocess.run([sys.executable, "-c", _KILLED_RUN, where, str(path), tests_dir], capture_output=True, timeout=300)
    assert proc.returncode == -signal.SIGKILL, proc.stderr.decode()[-3000:]
    assert read_checkpoint(path)["step"] == 40
    killed = read_trajectory(path)
    assert killed["step"][-1] == 50  # the file opens, frames 45 and 50 reached it after the last checkpoint

    # resume from a fresh template (capacity 2): the checkpoint has capacity 8 and forces reallocations
    result = run_to(path, resume=str(path), writer={"mode": "a"})
    assert result.steps[0] == 45 and result.state.capacity == 8
    _leaves_equal(result.state, ref_result.state)
    traj = read_trajectory(path)
    for key in ("step", "time", "position", "velocity", "radius"):
        np.testing.assert_array_equal(traj[key], ref_traj[key], err_msg=key)
    np.testing.assert_array_equal(traj["observables"]["kinetic_energy"], ref_traj["observables"]["kinetic_energy"])
    np.testing.assert_array_equal(traj["box"]["edges"], ref_traj["box"]["edges"])
    assert traj["parameters"] == ref_traj["parameters"]


def test_a_checkpoint_of_a_state_with_python_number_leaves_resumes(tmp_path):
    """The frame-0 checkpoint (what a run killed in its first chunk leaves) of a state whose step_count and time are
    Python numbers was saved as int64/float64 (numpy's dtypes) while the resume check compares JAX's (int32,
    float32): its own run refused it ("leaf .step_count has dtype int64 but the template's is int32")."""
    def python_leaves():
        return dataclasses.replace(make_state(), step_count=0, time=0.0)

    path = tmp_path / "first_chunk.h5"
    with H5MDWriter(path, **writer_kwargs()) as writer:
        run(ballistic_step, python_leaves(), make_params(), 0, save_every=SAVE_EVERY, output=writer, progress=False)
    assert read_checkpoint(path)["step"] == 0
    with H5MDWriter(path, **writer_kwargs(), mode="a") as writer:
        result = run(ballistic_step, python_leaves(), make_params(), 20, save_every=SAVE_EVERY, output=writer,
                     progress=False, resume=str(path))
    assert result.steps.tolist() == [5, 10, 15, 20] and int(result.state.step_count) == 20


def test_resume_refuses_other_scene(tmp_path, reference):
    ref_path, _, _ = reference
    path = tmp_path / "copy.h5"
    path.write_bytes(ref_path.read_bytes())
    with pytest.raises(ParameterError, match="attrs differ"):
        H5MDWriter(path, mode="a", dimension=3, attrs={**SCENE, "drag": 0.4})
    with pytest.raises(ParameterError, match="dimension"):
        H5MDWriter(path, mode="a", dimension=2)


def test_resume_into_a_writer_of_mode_w_says_it_truncated_the_file(tmp_path, reference):
    # mode "w" empties the file before run() reads its checkpoint; the message used to blame an interrupted first chunk
    ref_path, _, _ = reference
    path = tmp_path / "copy.h5"
    path.write_bytes(ref_path.read_bytes())
    with pytest.raises(ParameterError, match=r"opened in mode 'w'.*truncated.*mode='a'"):
        run_to(path, resume=str(path))


# --------------------------------------------------------------------------- XDMF


def _check_xdmf(xdmf_path, h5_path, traj, n_frames, dim):
    root = ET.parse(xdmf_path).getroot()  # well-formed XML
    assert root.tag == "Xdmf"
    series = root.find("Domain/Grid")
    assert series.get("GridType") == "Collection" and series.get("CollectionType") == "Temporal"
    grids = series.findall("Grid")
    assert len(grids) == n_frames
    with h5py.File(h5_path, "r") as f:
        for i, grid in enumerate(grids):
            assert float(grid.find("Time").get("Value")) == traj["time"][i]
            topology = grid.find("Topology")
            assert topology.get("TopologyType") == "Polyvertex"
            n = int(topology.get("NumberOfElements"))
            assert grid.find("Geometry").get("GeometryType") == ("XYZ" if dim == 3 else "XY")
            for slab in grid.iter("DataItem"):
                if slab.get("ItemType") != "HyperSlab":
                    continue
                select, data = slab.findall("DataItem")
                file_name, dataset = data.text.strip().split(":", 1)
                assert os.path.join(os.path.dirname(xdmf_path), file_name) == str(h5_path)
                shape = tuple(int(d) for d in data.get("Dimensions").split())
                assert f[dataset].shape == shape  # references an existing dataset with its real dimensions
                rank = len(shape)
                start, stride, count = np.array(select.text.split(), int).reshape(3, rank)
                assert start[0] == i and np.all(start + count <= shape)
                assert np.prod(count) == np.prod([int(d) for d in slab.get("Dimensions").split()])
                assert int(data.get("Precision")) == f[dataset].dtype.itemsize
            names = {a.get("Name") for a in grid.findall("Attribute")}
            assert {"radius", "kinetic_energy"} <= names
            assert n == N_PARTICLES
    return names


def test_xdmf_sidecar_3d(reference):
    path, traj, _ = reference
    xdmf = os.path.splitext(path)[0] + ".xdmf"  # written by close()
    names = _check_xdmf(xdmf, path, traj, traj["step"].shape[0], 3)
    assert "velocity" in names


def test_xdmf_sidecar_2d(tmp_path):
    path = tmp_path / "flat.h5"
    rng = np.random.default_rng(0)
    with H5MDWriter(path, dimension=2, box_edges=[1.0, 1.0], xdmf=False) as w:
        w.append_frames([0, 1, 2], [0.0, 0.5, 1.0], {
            "position": rng.uniform(size=(3, N_PARTICLES, 2)), "velocity": rng.uniform(size=(3, N_PARTICLES, 2)),
            "radius": np.ones((3, N_PARTICLES), np.float32), "fixed": np.zeros((3, N_PARTICLES), bool),
            "observables/kinetic_energy": np.zeros(3)})
    out = write_xdmf(path, tmp_path / "sub.xdmf")
    names = _check_xdmf(out, path, read_trajectory(path), 3, 2)
    assert {"velocity_x", "velocity_y", "fixed"} <= names


# --------------------------------------------------------------------------- chunking


def test_a_frame_count_off_the_chunk_size_runs_on_one_compiled_chunk():
    # 24 steps, a frame every 2 (12 frames) with frames_per_chunk=10 used to run 10 frames + a 2-frame
    # remainder: two compilations of the chunk.  The runner now takes 6 (the largest divisor of 12 down
    # to 5): one program, the same frames.  Below OVERFLOW_STEP, so no reallocation adds programs.
    from particlejax.core import runner

    assert runner.chunk_length(12, 10) == 6 and runner.chunk_length(13, 10) == 10  # 13 is prime: 10 + 3
    assert runner.chunk_length(7, 10) == 7 and runner.chunk_length(5, 1) == 1
    before = runner._chunk._cache_size()
    result = run(ballistic_step, make_state(), make_params(), 24, save_every=2, frames_per_chunk=10, progress=False)
    assert runner._chunk._cache_size() - before == 1
    np.testing.assert_array_equal(result.steps, np.arange(0, 25, 2))
    assert result.reallocations == 0


def test_a_continued_run_keeps_the_chunks_of_the_whole_run():
    # 18 frames at frames_per_chunk=5: chunks of 3 (18 has no divisor in 3..5 but 3).  Continued from step 3,
    # the 15 frames left would take 5 on their own; the runner keeps 3 (chunk boundaries of the whole run, as
    # resume needs for bit-identical results), so no second program is compiled and the results agree bit for bit.
    from particlejax.core import runner

    kw = dict(save_every=1, frames_per_chunk=5, progress=False)
    before = runner._chunk._cache_size()
    whole = run(ballistic_step, make_state(), make_params(), 18, **kw)
    first = run(ballistic_step, make_state(), make_params(), 3, **kw)
    rest = run(ballistic_step, first.state, make_params(), 18, **kw)
    assert runner._chunk._cache_size() - before == 1
    np.testing.assert_array_equal(np.asarray(rest.state.position), np.asarray(whole.state.position))
    np.testing.assert_array_equal(rest.steps, np.arange(3, 19))


@pytest.mark.parametrize("at, n_steps, message", [(15, 10, r"already at step 15, beyond n_steps=10"),
                                                  (13, 20, r"remaining 7 steps must be a multiple of save_every=5")])
def test_a_refused_continuation_writes_nothing(at, n_steps, message):
    # A state continued to an n_steps it cannot reach (before it, or off the save grid) used to append its initial frame and a
    # checkpoint to ``output`` before the step count was checked: the refused run left a stray frame behind.
    class Recorder:
        def __init__(self):
            self.calls = []

        def append_frames(self, *args):
            self.calls.append("append_frames")

        def write_checkpoint(self, state):
            self.calls.append("write_checkpoint")

        def flush(self):
            self.calls.append("flush")

    state = dataclasses.replace(make_state(), step_count=jnp.asarray(at, jnp.int32))
    recorder = Recorder()
    with pytest.raises(ParameterError, match=message):
        run(ballistic_step, state, make_params(), n_steps, save_every=SAVE_EVERY, output=recorder, progress=False)
    assert recorder.calls == []
