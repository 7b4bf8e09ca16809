"""The cell-list builder against brute force: periodic and free, 2D and 3D, tiny and clustered boxes."""

import numpy as np
import pytest
import jax.numpy as jnp
from jax_md import partition, space

from particlejax.core import neighbors as nbr


def _pairs(idx, n):
    idx = np.asarray(idx)
    return {(i, int(j)) for i in range(n) for j in idx[i] if j < n}


def _brute(pos, cutoff, box, periodic):
    d = pos[:, None, :] - pos[None]
    if periodic:
        d -= box * np.round(d / box)
    r = np.linalg.norm(d, axis=-1)
    n = len(pos)
    return {(i, j) for i in range(n) for j in range(n) if i != j and r[i, j] < cutoff}


@pytest.mark.parametrize(
    "dim, periodic, box_side",
    # 1, 2 and several cells per axis; periodic and free; discs and spheres
    [(3, True, 2.0), (3, True, 3.1), (3, False, 7.3), (2, True, 7.3), (2, False, 3.1)],
)
def test_pairs_equal_brute_force(dim, periodic, box_side):
    rng = np.random.default_rng(dim * 10 + int(periodic))
    n = 80
    box = np.full(dim, box_side)
    pos = rng.uniform(0, box_side, (n, dim))
    if not periodic:
        pos[:5] += 3.0  # a few particles outside the grid: clamped into the boundary cells
    disp = space.periodic(jnp.asarray(box))[0] if periodic else space.free()[0]
    fns = nbr.neighbor_list(disp, box, 0.8, 0.2, periodic=periodic)
    nbrs = fns.allocate(jnp.asarray(pos))
    assert not nbrs.did_buffer_overflow
    assert _pairs(nbrs.idx, n) == _brute(pos, 1.0, box, periodic)


@pytest.mark.parametrize("dim, periodic, box_side", [(3, False, 1e9), (2, False, 1e12), (3, True, 400.0)])
def test_a_box_far_larger_than_the_particles_gets_a_coarser_grid_and_the_same_pairs(dim, periodic, box_side):
    """A free-space box 1e9 across with cutoff 1 asked numpy for 1e27 cell counts (an exabyte MemoryError); the grid
    is capped at nbr.max_cells(N) cells, each larger than the cutoff, and finds the same pairs."""
    rng = np.random.default_rng(dim)
    n = 60
    box = np.full(dim, box_side)
    pos = rng.uniform(0.0, 4.0, (n, dim))  # near the origin: float32 positions at 5e8 would be 32 apart
    disp = space.periodic(jnp.asarray(box))[0] if periodic else space.free()[0]
    nbrs = nbr.neighbor_list(disp, box, 0.8, 0.2, periodic=periodic).allocate(jnp.asarray(pos))
    grid = nbrs.update_fn.grid
    assert grid.n_cells <= nbr.max_cells(n) and min(grid.cell_size) >= 1.0
    assert not nbrs.did_buffer_overflow
    assert _pairs(nbrs.idx, n) == _brute(pos, 1.0, box, periodic)


@pytest.mark.parametrize("side", [float("nan"), float("inf"), 0.0])
def test_a_box_side_that_is_not_finite_and_positive_is_refused(side):
    with pytest.raises(nbr.ParameterError, match=r"box side lengths must be finite and > 0"):
        nbr.neighbor_list(space.free()[0], np.array([side, 1.0]), 0.2, 0.05).allocate(jnp.zeros((3, 2)))


def test_matches_jax_md_and_flags_overflow():
    rng = np.random.default_rng(0)
    box = 6.0
    pos = jnp.asarray(rng.uniform(0, box, (300, 3)))
    disp, _ = space.periodic(box)
    ours = nbr.neighbor_list(disp, box, 1.0, 0.3).allocate(pos)
    ref = partition.neighbor_list(disp, box, 1.0, 0.3, format=partition.Dense).allocate(pos)
    assert _pairs(ours.idx, 300) == _pairs(ref.idx, 300)
    # crowd every particle into one corner: both buffers overflow and say so
    # (rebuilds through the jitted rebuild: op by op each new table width compiled ~100 tiny programs)
    crowded = nbr._rebuild_jit(ours.update_fn, pos * 0.3, ours)
    assert crowded.did_buffer_overflow
    grown = crowded
    for _ in range(8):
        grown = nbr.grow(grown, pos * 0.3)
        grown = nbr._rebuild_jit(grown.update_fn, pos * 0.3, grown)
        if not grown.did_buffer_overflow:
            break
    assert not grown.did_buffer_overflow
    assert _pairs(grown.idx, 300) == _brute(np.asarray(pos) * 0.3, 1.3, np.full(3, box), True)


def test_rebuild_only_after_half_the_skin():
    pos = jnp.asarray(np.random.default_rng(1).uniform(0, 5, (50, 3)))
    nbrs = nbr.neighbor_list(space.free()[0], 5.0, 1.0, 0.4).allocate(pos)
    same, rebuilt = nbrs.update_fn.with_flag(pos + 0.19, nbrs)  # |shift| = 0.33 > 0.2
    assert bool(rebuilt)
    same, rebuilt = nbrs.update_fn.with_flag(pos + 0.1, nbrs)  # 0.17 < 0.2
    assert not bool(rebuilt)


def test_allocation_on_the_host_equals_counting_then_rebuilding_on_the_device(monkeypatch):
    # allocate builds small systems' full-width table (a column per candidate) in numpy and cuts it at
    # the capacity; that is exact only if the host repeats the device's slots, candidate order and float
    # ops, and the table at a smaller width is a prefix of the full one. Compare with the device path
    # (count, then rebuild at the capacity) that large systems still take; a min_capacity beyond the
    # full width exercises the padding.
    rng = np.random.default_rng(5)
    side, n = 6.0, 300
    pos = jnp.asarray(rng.uniform(0.0, side, (n, 3)), jnp.float32)
    for min_capacity in (0, 1000):
        fns = nbr.neighbor_list(space.periodic(side)[0], side, 1.0, 0.2, min_capacity=min_capacity)
        one = fns.allocate(pos)
        monkeypatch.setattr(nbr, "_HOST_TABLE_ELEMENTS", 0)
        two = fns.allocate(pos)
        monkeypatch.undo()
        assert one.max_occupancy == two.max_occupancy == one.idx.shape[1]
        np.testing.assert_array_equal(np.asarray(one.idx), np.asarray(two.idx))
        assert int(one.error.code) == int(two.error.code) == 0
        assert _pairs(one.idx, n) == _brute(np.asarray(pos), 1.2, side, True)
    full_width = 32 * -(-len(one.update_fn.grid.offsets()) * one.update_fn.grid.cell_capacity // 32)
    assert one.max_occupancy == 1000 > full_width  # the padded case
    grown = nbr.grow(one, pos, factor=1.5)
    assert grown.max_occupancy == 1500 and not bool(grown.did_buffer_overflow)
    np.testing.assert_array_equal(np.asarray(grown.idx)[:, :1000], np.asarray(one.idx))


@pytest.mark.parametrize("roomy", ["cells", "table"])
def test_a_rebuild_sets_the_overflow_bit_of_the_buffer_that_is_too_small(roomy):
    # The crowding above overflows both buffers at once, so either flag alone passed it.  Here one buffer has
    # room for everything (cell slots for all N particles, or a table N wide) and the other one does not:
    # the rebuild must set exactly the bit of the small one (grow() and reallocated() grow only that buffer).
    pec = partition.PartitionErrorCode
    n, box = 60, 6.0
    pos = jnp.asarray(np.random.default_rng(2).uniform(0, box, (n, 3)), jnp.float32)
    room = dict(min_cell_capacity=n) if roomy == "cells" else dict(min_capacity=n)
    sparse = nbr.neighbor_list(space.periodic(box)[0], box, 1.0, 0.3, **room).allocate(pos)
    assert not sparse.did_buffer_overflow
    crowded = nbr._rebuild_jit(sparse.update_fn, pos * 0.3, sparse)  # all 60 within 1.8: ~every pair within 1.3
    code = int(crowded.error.code)
    small, big = ((pec.NEIGHBOR_LIST_OVERFLOW, pec.CELL_LIST_OVERFLOW) if roomy == "cells"
                  else (pec.CELL_LIST_OVERFLOW, pec.NEIGHBOR_LIST_OVERFLOW))
    assert code & small and not code & big, code
    assert crowded.did_buffer_overflow
