"""Checks from the scene/H5MD audit: H5MD 1.1 details (box step/time hard-linked to position's, fixed-length
author/creator strings, the units module), frame names read_trajectory reserves, resume truncation with shared
datasets, numeric tables in /parameters, and DEM scene files (friction without a shear spring, int32 step counts,
non-UTF-8 files, the default save_every)."""

from typing import NamedTuple

import h5py
import numpy as np
import pytest

from particlejax.core import ParameterError
from particlejax.core.io import H5MDWriter, read_trajectory
from particlejax.dem.scene import SceneError, load_scene, load_scene_text


class _Checkpoint(NamedTuple):
    step_count: np.ndarray
    time: np.ndarray


def _frames(k0, n, rng):
    steps = np.arange(k0, k0 + n) * 10
    return steps, 0.1 * steps, {"position": rng.random((n, 3, 2)), "box/edges": np.full((n, 2), 2.0)}


def test_box_step_and_time_are_position_s_and_resume_truncates_both(tmp_path):
    rng = np.random.default_rng(0)
    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=2, periodic=[True, True], box_edges=[2.0, 2.0], xdmf=False) as w:
        w.append_frames(*_frames(0, 3, rng))
        w.write_checkpoint(_Checkpoint(np.int32(20), np.float64(2.0)))
        w.append_frames(*_frames(3, 2, rng))  # steps 30, 40: dropped on resume
    with h5py.File(path, "r") as f:
        for name in ("step", "time"):
            assert f[f"particles/all/box/edges/{name}"] == f[f"particles/all/position/{name}"]  # one dataset
    with H5MDWriter(path, dimension=2, periodic=[True, True], box_edges=[2.0, 2.0], mode="a", xdmf=False) as w:
        w.append_frames(*_frames(3, 1, rng))
    out = read_trajectory(path)
    # the shared step was shortened once; position's and the box's values both lost the two frames after step 20
    np.testing.assert_array_equal(out["step"], [0, 10, 20, 30])
    assert out["position"].shape[0] == 4 and out["box"]["edges"].shape == (4, 2)


def test_reopening_in_mode_a_keeps_frames_that_no_resumed_run_replaces(tmp_path):
    """Mode "a" dropped every frame past the checkpoint on opening: a file only reopened (or appended to past its
    last frame, e.g. frames added by hand after a run) lost them."""
    rng = np.random.default_rng(1)
    path = tmp_path / "t.h5"
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        w.append_frames(*_frames(0, 3, rng))
        w.write_checkpoint(_Checkpoint(np.int32(20), np.float64(2.0)))
        w.append_frames(*_frames(3, 2, rng))  # steps 30, 40
    with H5MDWriter(path, mode="a", xdmf=False) as w:
        assert w.n_frames == 5
    np.testing.assert_array_equal(read_trajectory(path)["step"], [0, 10, 20, 30, 40])
    with H5MDWriter(path, mode="a", xdmf=False) as w:
        w.append_frames(*_frames(5, 1, rng))  # step 50, after the last frame: nothing is replaced
    np.testing.assert_array_equal(read_trajectory(path)["step"], [0, 10, 20, 30, 40, 50])


def test_h5md_strings_and_the_units_module(tmp_path):
    path = tmp_path / "u.h5"
    with H5MDWriter(path, dimension=2, box_edges=[1.0, 1.0], units={"length": "nm", "time": "ps"}, author="A. User",
                    xdmf=False) as w:
        w.append_frames([0], [0.0], {"position": np.zeros((1, 2, 2))})
    with h5py.File(path, "r") as f:
        # the box edges are lengths too (MDAnalysis converts the box with their unit): "length" labels them
        assert f["particles/all/box/edges/value"].attrs["unit"] == "nm"
        assert f["particles/all/position/time"].attrs["unit"] == "ps"
        assert f["h5md/author"].attrs["name"] == b"A. User"
        assert not f["h5md/author"].attrs.get_id("name").get_type().is_variable_str()
        assert list(f["h5md/modules/units"].attrs["version"]) == [1, 0]
        unit = f["particles/all/position/value"].attrs.get_id("unit").get_type()
        assert unit.is_variable_str() and unit.get_cset() == h5py.h5t.CSET_ASCII
        assert f["particles/all/position/value"].attrs["unit"] == "nm"
    with pytest.raises(ParameterError, match=r"units must be ASCII strings"):
        H5MDWriter(path, dimension=2, units={"length": "µm"})
    assert h5py.is_hdf5(path)  # refused before the existing file was truncated


@pytest.mark.parametrize("key", ["time", "step", "observables", "parameters", "checkpoint_step"])
def test_frame_names_read_trajectory_uses_are_refused(tmp_path, key):
    """A frame named 'time' was written, and read_trajectory's time axis became that (F, N) array."""
    with H5MDWriter(tmp_path / "r.h5", dimension=2, xdmf=False) as w:
        with pytest.raises(ParameterError, match=rf"frames\['{key}'\].*read_trajectory"):
            w.append_frames([0], [0.0], {"position": np.zeros((1, 2, 2)), key: np.ones((1, 2))})
        w.append_frames([0], [0.0], {"position": np.zeros((1, 2, 2))})  # nothing was written by the refused call


def test_a_numeric_table_in_attrs_is_one_parameter(tmp_path):
    """(N, 3) positions became N attributes (quadratic in N: 17 s before frame 0 at 20000)."""
    positions = np.random.default_rng(1).random((500, 3)).tolist()
    with H5MDWriter(tmp_path / "p.h5", dimension=3, attrs={"particles": {"positions": positions, "names": ["a", "b"]}},
                    xdmf=False) as w:
        w.append_frames([0], [0.0], {"position": np.zeros((1, 2, 3))})
    with h5py.File(tmp_path / "p.h5", "r") as f:
        params = f["parameters"]
        np.testing.assert_array_equal(params.attrs["particles.positions"], positions)
        assert "particles.positions.0" not in params.attrs and params.attrs["particles.names.1"] == "b"
    assert read_trajectory(tmp_path / "p.h5")["parameters"]["particles"]["positions"] == positions


_SCENE = """
[scene]
dimension = 2
dt = 1e-4
steps = {steps}
{extra}
[domain]
lower = [0.0, 0.0]
upper = [1.0, 1.0]
[particles]
generator = "lattice"
counts = [2, 2]
radius = 0.1
spacing = 0.3
[contact]
model = "linear"
normal_stiffness = 1e4
{contact}
"""


def test_scene_friction_needs_a_shear_spring():
    """k_s defaulted to 0: a scene with friction = 0.5 and no shear_stiffness ran frictionless."""
    with pytest.raises(SceneError, match=r"contact.friction = 0.5 needs contact.shear_stiffness > 0"):
        load_scene_text(_SCENE.format(steps=40, extra="", contact="friction = 0.5"))
    load_scene_text(_SCENE.format(steps=40, extra="", contact="friction = 0.5\nshear_stiffness = 3e3"))


def test_scene_steps_fit_the_int32_counter_and_the_default_save_every_divides_them():
    """2^31 steps passed every check and crashed with a raw OverflowError after the output file was opened;
    45 steps took the default save_every 45 // 20 = 2, which does not divide them, and blamed scene.save_every."""
    with pytest.raises(SceneError, match=r"scene.steps must be in \[1, 2147483647\]"):
        load_scene_text(_SCENE.format(steps=2**31, extra="", contact=""))
    assert load_scene_text(_SCENE.format(steps=45, extra="", contact="")).save_every == 1  # 45 = 3^2 5: <= 2 -> 1
    assert load_scene_text(_SCENE.format(steps=400, extra="", contact="")).save_every == 20
    assert load_scene_text(_SCENE.format(steps=420, extra="", contact="")).save_every == 21


def test_a_scene_file_that_is_not_utf8_is_named(tmp_path):
    """An .h5 passed as the scene raised a raw UnicodeDecodeError traceback."""
    path = tmp_path / "not_a_scene.h5"
    path.write_bytes(b"\x89HDF\r\n\x1a\n" + bytes(range(256)))
    with pytest.raises(SceneError, match=r"is not UTF-8 text \(a TOML scene file\)"):
        load_scene(path)


def test_run_refuses_a_step_count_past_the_int32_counter():
    from particlejax.core.runner import check_run

    with pytest.raises(ParameterError, match=r"n_steps must be at most 2\^31 - 1 = 2147483647 .*got 2147483648"):
        check_run(_Checkpoint(np.int32(10), np.float64(0.0)), None, 2**31, save_every=1)
    # n_steps is the step the run ends at: continuing from step 2^30 to 2^30 + 10 runs 10 steps (it was refused,
    # as if the 2^30 done were to be run again)
    check_run(_Checkpoint(np.int32(2**30), np.float64(0.0)), None, 2**30 + 10, save_every=1, fresh=False)


def test_units_that_label_nothing_are_refused(tmp_path):
    """A unit for no element (a typo) was dropped silently; mode "a" ignored units altogether."""
    path = tmp_path / "units.h5"
    frame = {"position": np.zeros((1, 2, 2)), "velocity": np.zeros((1, 2, 2))}
    w = H5MDWriter(path, dimension=2, units={"length": "nm", "velocty": "nm ps-1"}, xdmf=False)
    with pytest.raises(ParameterError, match=r"units has keys \['velocty'\] that are not 'time', 'length' or a frame key"):
        w.append_frames([0], [0.0], frame)
    w.close()
    units = {"length": "nm", "time": "ps", "velocity": "nm ps-1"}
    with H5MDWriter(path, dimension=2, units=units, xdmf=False) as w:
        w.append_frames([0], [0.0], frame)
    with H5MDWriter(path, mode="a", units=units, xdmf=False) as w:  # the same units: fine
        w.append_frames([1], [0.1], frame)
    with H5MDWriter(path, mode="a", xdmf=False) as w:  # none given: the file's stay
        w.append_frames([2], [0.2], frame)
    with pytest.raises(ParameterError, match=r"units differ from those stored in .*length: 'um' \(file: 'nm'\)"):
        H5MDWriter(path, mode="a", units={"length": "um"})
    with pytest.raises(ParameterError, match=r"force: 'N' \(file: None\)"):
        H5MDWriter(path, mode="a", units={"force": "N"})
    with h5py.File(path, "r") as f:
        assert f["particles/all/velocity/value"].attrs["unit"] == "nm ps-1"
        assert f["particles/all/position/value"].shape[0] == 3


def test_xdmf_leaves_out_dtypes_it_cannot_describe(tmp_path):
    """Complex frames are stored, but close() raised writing the sidecar (no XDMF number type) and wrote none."""
    path = tmp_path / "c.h5"
    with H5MDWriter(path, dimension=2) as w:
        w.append_frames([0, 1], [0.0, 1.0], {"position": np.zeros((2, 4, 2)), "phase": np.ones((2, 4), np.complex64),
                                             "half": np.ones((2, 4), np.float16), "mass": np.ones((2, 4))})
    text = (tmp_path / "c.xdmf").read_text()
    assert 'Name="mass"' in text and 'Name="phase"' not in text and 'Name="half"' not in text
    assert read_trajectory(path)["phase"].dtype == np.complex64
