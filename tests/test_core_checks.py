"""Argument and consistency checks of particlejax.core.io (append_frames) and particlejax.core.neighbors."""

from __future__ import annotations

import dataclasses

import h5py
import ml_dtypes
import numpy as np
import pytest
import jax
import jax.numpy as jnp
from jax_md import partition

from particlejax.core import ParameterError
from particlejax.core import neighbors as nbr
from particlejax.core.io import H5MDWriter, read_trajectory

PEC = partition.PartitionErrorCode


def _snapshot(path):
    """Every dataset of the file, by name (the file is unchanged when this is)."""
    out = {}
    with h5py.File(path, "r") as f:
        f.visititems(lambda name, obj: out.__setitem__(name, obj[()].tolist()) if isinstance(obj, h5py.Dataset) else None)
    return out


# --------------------------------------------------------------------------- io


def test_append_frames_refuses_dropping_box_edges_key(tmp_path):
    # no fixed box_edges: a call without the key after calls with it left the box rows one frame short
    path = tmp_path / "edges.h5"
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        w.append_frames([0], [0.0], {"position": np.zeros((1, 3, 2)), "box/edges": np.array([[1.0, 1.0]])})
        w.flush()
        before = _snapshot(path)
        with pytest.raises(ParameterError, match=r"frames\['box/edges'\]"):
            w.append_frames([1], [0.1], {"position": np.zeros((1, 3, 2))})
        w.flush()
        assert _snapshot(path) == before
        w.append_frames([1], [0.1], {"position": np.zeros((1, 3, 2)), "box/edges": np.array([[2.0, 2.0]])})
    t = read_trajectory(path)
    assert t["step"].tolist() == [0, 1]
    assert t["box"]["edges"].tolist() == [[1.0, 1.0], [2.0, 2.0]]


@pytest.mark.parametrize("dtype", [ml_dtypes.bfloat16, ml_dtypes.float8_e5m2])
def test_append_frames_refuses_dtype_hdf5_cannot_store(tmp_path, dtype):
    path = tmp_path / "dtype.h5"
    good = {"position": np.zeros((1, 3, 2), np.float32), "observables/e": np.ones(1)}
    with H5MDWriter(path, dimension=2, xdmf=False) as w:
        # first frame: bfloat16 was stored as opaque bytes (|V2), not numbers
        with pytest.raises(ParameterError, match=rf"frames\['position'\].*{np.dtype(dtype).name}.*float32"):
            w.append_frames([0], [0.0], {**good, "position": np.zeros((1, 3, 2), dtype)})
        w.append_frames([0], [0.0], good)
        w.flush()
        before = _snapshot(path)
        # later frame: 'observables/e' (sorted first) was written before the position failed in h5py
        with pytest.raises(ParameterError, match=r"frames\['position'\].*float32"):
            w.append_frames([1], [0.1], {**good, "position": np.zeros((1, 3, 2), dtype)})
        w.flush()
        assert _snapshot(path) == before
        w.append_frames([1], [0.1], good)
    t = read_trajectory(path)
    assert t["step"].tolist() == [0, 1] and t["observables"]["e"].shape == (2,)


# --------------------------------------------------------------------------- neighbors


def _positions(n=120, dim=3, side=4.0, seed=0):
    return jnp.asarray(np.random.default_rng(seed).uniform(0, side, (n, dim)), jnp.float32)


def test_allocate_refuses_negative_or_non_integer_extra_capacity():
    pos = _positions()
    fns = nbr.neighbor_list(nbr.FREE_DISPLACEMENT, 4.0, 0.9, 0.2)
    for extra in (-12, -100, 1.5, float("nan")):  # -12: pairs missing with the overflow flag clear
        with pytest.raises(ParameterError, match="extra_capacity"):
            fns.allocate(pos, extra_capacity=extra)
    nb = fns.allocate(pos, extra_capacity=3)
    assert nb.max_occupancy == fns.allocate(pos).max_occupancy + 3 and not bool(nb.did_buffer_overflow)


def test_grow_refuses_factor_below_one():
    pos = _positions()
    nb = nbr.neighbor_list(nbr.FREE_DISPLACEMENT, 4.0, 0.9, 0.2).allocate(pos)
    for factor in (0.5, float("nan"), float("inf")):  # 0.5 halved the cell slots: pairs missing, no flag
        with pytest.raises(ParameterError, match="factor"):
            nbr.grow(nb, pos, factor=factor)
    same = nbr.grow(nb, pos, factor=1.0)
    assert same.update_fn.grid.cell_capacity == nb.update_fn.grid.cell_capacity
    assert np.array_equal(np.asarray(same.idx), np.asarray(nb.idx)) and not bool(same.did_buffer_overflow)


def test_build_at_needed_capacity_flags_an_incomplete_table():
    pos = _positions()
    nb = nbr.neighbor_list(nbr.FREE_DISPLACEMENT, 4.0, 0.9, 0.2).allocate(pos)
    template = dataclasses.replace(nb, idx=None, max_occupancy=0)
    # a table narrower than the most neighbours found
    cut = nbr._build_at_needed_capacity(pos, template, lambda n_found: n_found - 3)
    assert int(cut.error.code) == PEC.NEIGHBOR_LIST_OVERFLOW
    # cells too small for the particles they hold (particles dropped from the candidate rows)
    grid = dataclasses.replace(nb.update_fn.grid, cell_capacity=1)
    small = dataclasses.replace(template, update_fn=dataclasses.replace(nb.update_fn, grid=grid))
    dropped = nbr._build_at_needed_capacity(pos, small, lambda n_found: n_found + 2)
    assert int(dropped.error.code) & PEC.CELL_LIST_OVERFLOW
    # a valid build keeps the flags clear and the table of allocate()
    full = nbr._build_at_needed_capacity(pos, template, lambda n_found: nb.max_occupancy)
    assert int(full.error.code) == 0 and np.array_equal(np.asarray(full.idx), np.asarray(nb.idx))


def test_neighbor_list_checks_box_origin_and_capacities():
    pos = _positions(20, 2)
    for kwargs, name in [
        (dict(box=[4.0, 4.0, 4.0]), "box"),  # wrong lengths: raw numpy broadcast errors
        (dict(box=4.0, origin=[0.0, 0.0, 0.0]), "origin"),
        (dict(box=4.0, origin=[np.nan, 0.0]), "origin"),  # was accepted
        (dict(box=4.0, min_capacity=float("nan")), "min_capacity"),  # raw ValueError from int(nan)
        (dict(box=4.0, min_capacity=-3), "min_capacity"),
        (dict(box=4.0, min_cell_capacity=2.5), "min_cell_capacity"),
    ]:
        with pytest.raises(ParameterError, match=name):
            nbr.neighbor_list(nbr.FREE_DISPLACEMENT, r_cutoff=0.5, dr_threshold=0.1, **kwargs).allocate(pos)
    # one value or one per axis, plain or numpy integers: all still accepted, and the same grid
    a = nbr.neighbor_list(nbr.FREE_DISPLACEMENT, 4.0, 0.5, 0.1, origin=0.0).allocate(pos)
    b = nbr.neighbor_list(nbr.FREE_DISPLACEMENT, [4.0, 4.0], 0.5, 0.1, origin=[0.0, 0.0], min_capacity=np.int64(0)).allocate(pos)
    assert a.update_fn.grid == b.update_fn.grid and np.array_equal(np.asarray(a.idx), np.asarray(b.idx))


def test_is_real_number_is_the_one_number_check():
    """The number check that md.Cutoff, md's dt/kT/gamma/tau and the optimiser settings share."""
    from particlejax.core.validation import is_real_number

    for good in (1, 2.5, np.float32(1.0), np.int64(3), np.array(0.5), jnp.asarray(2.0)):
        assert is_real_number(good), good
    for bad in (True, np.bool_(False), "1.0", b"1", 1 + 2j, None, object(), np.array([1.0])):
        assert not is_real_number(bad), bad
    assert is_real_number(np.array([1.0, 2.0]), scalar=False) and not is_real_number([True], scalar=False)
    assert jax.jit(lambda x: jnp.asarray(is_real_number(x)))(1.0)  # a tracer cannot be inspected: passes


def test_check_range_refuses_what_is_no_real_number():
    """check_range skipped anything numpy could not make a float array of, as if it were traced: "abc" later raised a
    raw error, True was read as 1.0, a complex was cut to its real part (sph.make_params, md.LennardJones.create)."""
    from particlejax import md, sph
    from particlejax.core import check_range

    for bad in ("abc", True, np.array([True]), 0.5 + 3j, [[0.1, 0.2], [5.0]], object()):
        with pytest.raises(ParameterError, match=r"x must be a real number \(or an array of them\) in \[0, 1\]"):
            check_range("x", bad, 0.0, 1.0)
    with pytest.raises(ParameterError, match=r"x must be finite"):
        check_range("x", None, 0.0, 1.0)
    check_range("x", [0, 0.5, np.float32(1.0)], 0.0, 1.0)
    jax.jit(lambda v: check_range("x", (v, 0.5), 0.0, 1.0) or v)(0.3)  # a tuple holding a tracer is skipped
    for kwargs in (dict(viscosity="abc"), dict(sound_speed=True), dict(viscosity=np.array(0.1 + 5j))):
        with pytest.raises(ParameterError, match=r"must be a real number"):
            sph.make_params(2, **kwargs)
    with pytest.raises(ParameterError, match=r"epsilon must be a real number"):
        md.LennardJones.create(epsilon=True)


def test_a_check_that_fails_and_clears_within_a_chunk_stops_the_run():
    """Health was read at the chunk's end only: a sphere thrown onto a damped floor moved more than half its radius
    per step from step 21 to 40 and then came to rest, and run() completed.  DEM's step_checks are evaluated
    after every step: the error names step 21 (250.5 m/s x 1e-3 s / 0.5 m = 0.501 > 0.5)."""
    from particlejax import dem
    from particlejax.core import SimulationError
    from particlejax.core.runner import run

    params = dem.LinearContact.create(normal_stiffness=2e4, normal_damping=0.9, gravity=(0.0, 0.0, -500.0))
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    state = dem.init([[0.0, 0.0, 10.5]], 0.5, params, dt=1e-3, velocity=[[0.0, 0.0, -240.0]], walls=floor)
    with pytest.raises(SimulationError, match=r"moved more than half its radius in one step\) became NaN/Inf at step 21"):
        run(dem.step, state, params, 200, save_every=100, frames_per_chunk=2, progress=False)


def test_run_refuses_a_progress_that_is_not_a_bool():
    """progress="no" is truthy: it drew a bar."""
    from particlejax import dem
    from particlejax.core.runner import run

    params = dem.LinearContact.create(normal_stiffness=2e4)
    state = dem.init([[0.0, 0.0, 0.0]], 0.5, params, dt=1e-3)
    with pytest.raises(ParameterError, match=r"progress must be True, False or None .*got 'no'"):
        run(dem.step, state, params, 10, save_every=10, progress="no")


def test_a_float64_state_outside_its_scope_is_refused_before_anything_is_written():
    """The methods refuse it while tracing the step, which came after run() had written frame 0 and a checkpoint."""
    from particlejax import dem
    from particlejax.core.precision import precision
    from particlejax.core.runner import run

    from unittest import mock

    with precision("float64"):
        params = dem.LinearContact.create(normal_stiffness=1e4)
        state = dem.init([[0.0, 0.0, 0.0], [0.98, 0.0, 0.0]], 0.5, params, dt=1e-4, box=(4.0, 4.0, 4.0),
                         origin=(-2.0, -2.0, -2.0))
    out = mock.Mock(spec=["append_frames", "write_checkpoint", "flush"])
    with pytest.raises(ParameterError, match=r"precision must be 'float64' while a float64 state is used"):
        run(dem.step, state, params, 10, save_every=5, output=out, progress=False)
    assert out.method_calls == []


def test_subpackages_resolve_after_a_plain_import():
    """The docs write particlejax.core.precision("float64"); after only `import particlejax` that raised
    AttributeError (no subpackage was loaded)."""
    import subprocess
    import sys

    probe = "import particlejax; print(particlejax.core.precision.__name__, particlejax.dem.__name__)"
    out = subprocess.run([sys.executable, "-c", probe], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert out.stdout.split() == ["precision", "particlejax.dem"]


def test_particles_png_has_no_walls_argument_it_would_ignore(tmp_path):
    from particlejax.core.plotting import particles_png

    with pytest.raises(TypeError, match="walls"):  # it was accepted and never drawn
        particles_png(tmp_path / "p.png", np.zeros((1, 2)), 0.5, walls=object())
