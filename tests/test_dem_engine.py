"""DEM engine behaviour: history across rebuilds, overflow redo, blow-up messages, input validation."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, SimulationError
from particlejax.core.runner import rollout, run


def _sliding_trio(skin):
    params = dem.LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, normal_damping=0.1, friction=0.5)
    # 0 and 1 touch and slide past each other; 2 flies in and enters particle 0's list,
    # reshuffling its neighbour slots on the next rebuild.
    position = [[0.0, 0.0, 0.0], [0.99, 0.0, 0.0], [-1.6, 0.3, 0.0]]
    velocity = [[0.0, -0.2, 0.0], [0.0, 0.2, 0.0], [1.0, 0.0, 0.0]]
    return params, dem.init(position, 0.5, params, dt=2e-4, velocity=velocity, skin=skin, box=[8, 8, 8],
                            origin=[-4, -4, -4])


def test_shear_history_survives_neighbour_rebuilds():
    params, rare = _sliding_trio(skin=0.8)  # few rebuilds
    _, every = _sliding_trio(skin=0.0)  # rebuilt at every step
    a = run(dem.step, rare, params, 1000, save_every=100)
    b = run(dem.step, every, params, 1000, save_every=100)
    spin = np.asarray(a.state.angular_velocity)
    assert np.abs(spin).max() > 1e-3, "no tangential force: the test would prove nothing"
    np.testing.assert_allclose(a.frames["velocity"], b.frames["velocity"], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(a.state.angular_velocity, b.state.angular_velocity, rtol=1e-5, atol=1e-6)


def test_remap_history_follows_neighbour_ids():
    old_idx = jnp.array([[1, 2, 3], [0, 3, 3]])
    history = jnp.arange(2 * 2 * 3, dtype=float).reshape(2, 2, 3)  # (dim, N, M)
    new_idx = jnp.array([[2, 1, 3, 3], [3, 0, 3, 3]])  # N = 3 is the empty marker... here N = 2
    out = dem.remap_history(history, old_idx, new_idx)
    n = 2
    for i in range(2):
        for slot, j in enumerate(np.asarray(new_idx[i])):
            old_slot = list(np.asarray(old_idx[i])).index(j) if j in np.asarray(old_idx[i]) and j < n else None
            expected = 0.0 if old_slot is None else history[:, i, old_slot]
            np.testing.assert_array_equal(out[:, i, slot], expected)


def _pour(capacity_multiplier, skin, min_neighbours=0):
    params = dem.LinearContact.create(normal_stiffness=5e3, normal_damping=0.3, gravity=(0.0, 0.0, -9.81))
    g = np.stack(np.meshgrid(np.arange(4), np.arange(4), np.arange(4), indexing="ij"), -1).reshape(-1, 3)
    position = 0.5 + 2.0 * g + np.random.default_rng(0).uniform(-0.05, 0.05, g.shape)
    walls = dem.box_walls([-0.2, -0.2, 0.0], [7.7, 7.7, 20.0], open_top=True)
    return params, dem.init(position, 0.5, params, dt=1e-3, walls=walls, capacity_multiplier=capacity_multiplier, skin=skin,
                            min_neighbours=min_neighbours)


# The pour runs of this file share one chunk shape (and so their compiled programs, one per capacity).
POUR_RUN = dict(save_every=100, frames_per_chunk=2)


@pytest.fixture(scope="module")
def pour_run():
    """The uninterrupted 1200-step pour from capacity 2 (overflows on the way), shared by two tests."""
    params, tight = _pour(capacity_multiplier=1.0, skin=0.1)  # sparse start, no minimum: capacity 2
    return params, tight, run(dem.step, tight, params, 1200, **POUR_RUN)


def test_overflow_reallocates_and_redoes_the_chunk(pour_run):
    params, tight, result = pour_run
    assert tight.neighbors.idx.shape[1] == 2
    assert result.reallocations >= 1
    assert not bool(result.state.overflowed())
    # A table 16 wide from the start (init's 3D default; a monodisperse packing has <= 12 contacts): never
    # overflows.  (Growing the capacity-2 state by reallocated() four times, as before, also grew its cell
    # slots 1.5^4 = 5x -- nbr.grow grows both buffers when not told which overflowed -- and the cell-list
    # build cost grows with the square of the cell capacity: that run took longer than the tight one.)
    params, roomy = _pour(capacity_multiplier=1.0, skin=0.1, min_neighbours=16)
    assert roomy.neighbors.idx.shape[1] == 16
    reference = run(dem.step, roomy, params, 1200, **POUR_RUN)
    assert reference.reallocations == 0
    np.testing.assert_allclose(result.frames["position"], reference.frames["position"], rtol=0, atol=1e-5)


def test_blow_up_is_caught_with_quantity_step_and_cause():
    params = dem.LinearContact.create(normal_stiffness=1e4)
    crit = float(dem.critical_time_step(dem.init([[0, 0, 0], [1.05, 0, 0]], 0.5, params, dt=1e-4), params))
    with pytest.raises(ParameterError, match="critical time step"):
        dem.init([[0, 0, 0], [1.05, 0, 0]], 0.5, params, dt=1.5 * crit)
    # A compressed periodic chain: nowhere to escape, so the unstable mode grows until Inf/NaN.
    chain = [[0.0, 1.0, 1.0], [0.96, 1.0, 1.0], [1.92, 1.0, 1.0]]
    state = dem.init(chain, 0.5, params, dt=3 * crit, allow_unstable_dt=True, periodic=True, box=[2.88, 3.0, 3.0],
                     velocity=[[0.1, 0, 0], [0, 0, 0], [-0.1, 0, 0]])
    with pytest.raises(SimulationError, match=r"velocity.*NaN/Inf at step \d+.*above the critical time step"):
        run(dem.step, state, params, 2000, save_every=100)


def test_frictionless_scene_traces_no_history_or_rotation():
    params = dem.LinearContact.create(normal_stiffness=1e4)
    state = dem.init([[0, 0, 0], [1.0, 0, 0]], 0.5, params, dt=1e-4)
    assert state.shear is None and state.angular_velocity is None and state.walls is None
    stepped = jax.eval_shape(dem.step, state, params)  # the traced step's output structure, no op-by-op execution
    assert stepped.shear is None and stepped.angular_velocity is None


@pytest.mark.parametrize(
    "kwargs, match",
    [
        (dict(radius=-1.0), "radius must be in"),
        (dict(radius=0.0), "radius must be in"),
        (dict(density=0.0), "density must be in"),
        (dict(dt=0.0), "dt must be in"),
        (dict(dt=-1e-3), "dt must be in"),
        (dict(position=[[0, 0, 0], [0.5, 0, 0]]), "overlap by .* allowed up to max_initial_overlap"),
        (dict(position=[[0, 0, 0], [5.0, 0, 0]], box=[2, 2, 2]), "outside the domain"),
        (dict(position=[[0, 0], [1.0, 0, 0]]), r"position must be an \(N, 2\) or \(N, 3\) array"),
        (dict(position=[[0, 0, 0, 0]]), r"position must have shape \(N, 2\) or \(N, 3\)"),
        (dict(position=[[0, 0, np.nan], [1.0, 0, 0]]), "position must be finite"),
    ],
)
def test_bad_particles_are_refused(kwargs, match):
    params = dem.LinearContact.create(normal_stiffness=1e4)
    args = dict(position=[[0, 0, 0], [1.0, 0, 0]], radius=0.5, dt=1e-4)
    args.update(kwargs)
    with pytest.raises(ParameterError, match=match):
        dem.init(args.pop("position"), args.pop("radius"), params, **args)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: dem.LinearContact.create(normal_stiffness=-1.0), r"normal_stiffness must be in \(0"),
        (lambda: dem.LinearContact.create(normal_stiffness=1.0, friction=-0.1), r"friction must be in \[0"),
        (lambda: dem.LinearContact.create(normal_stiffness=1.0, normal_damping=1.5), r"beta_n\) must be in \[0, 1\]"),
        (lambda: dem.LinearContact.create(normal_stiffness=1.0, shear_damping=-0.5), r"beta_s\) must be in \[0, 1\]"),
        (lambda: dem.HertzMindlin.create(shear_modulus=1e9, poisson_ratio=0.5), r"poisson_ratio must be in \(-1, 0.5\)"),
        (lambda: dem.HertzMindlin.create(shear_modulus=1e9, poisson_ratio=-1.0), r"poisson_ratio must be in \(-1, 0.5\)"),
        (lambda: dem.HertzMindlin.create(shear_modulus=0.0, poisson_ratio=0.3), r"shear_modulus must be in \(0"),
        (lambda: dem.LinearContact.create(normal_stiffness=1.0, damping="viscous"), "damping must be 'ratio' or 'per_unit_mass'"),
    ],
)
def test_bad_parameters_are_refused(make, match):
    with pytest.raises(ParameterError, match=match):
        make()


def test_wall_overlap_and_gravity_shape_are_checked():
    params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, -9.81))
    with pytest.raises(ParameterError, match=r"gravity must have shape \(3,\)"):
        dem.init([[0, 0, 0]], 0.5, params, dt=1e-4)
    params = dem.LinearContact.create(normal_stiffness=1e4)
    walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    with pytest.raises(ParameterError, match="overlaps wall 0"):
        dem.init([[0, 0, 0.1]], 0.5, params, dt=1e-4, walls=walls)


@pytest.mark.parametrize("call, match", [
    (lambda st, p: run(dem.step, st, p, 100, save_every=10, frames_per_chunk=2.5), r"frames_per_chunk must be an integer >= 1; got 2.5"),
    (lambda st, p: run(dem.step, st, p, 100, save_every=10, frames_per_chunk=0), r"frames_per_chunk must be an integer >= 1; got 0"),
    (lambda st, p: run(dem.step, st, p, 100, save_every=10, max_reallocations=-1), r"max_reallocations must be an integer >= 0"),
    (lambda st, p: rollout(dem.step, st, p, 100.0, save_every=10), r"n_steps must be an integer >= 0; got 100.0"),
    (lambda st, p: rollout(dem.step, st, p, 100, save_every=0), r"save_every must be an integer >= 1; got 0"),
    (lambda st, p: rollout(dem.step, st, p, 100, save_every=30), r"n_steps \(100\) must be a multiple of save_every \(30\)"),
])
def test_bad_run_arguments_are_refused_before_anything_runs(call, match):
    params = dem.LinearContact.create(normal_stiffness=1e4)
    state = dem.init([[0.0, 0.0, 0.0]], 0.5, params, dt=1e-3)
    with pytest.raises(ParameterError, match=match):
        call(state, params)


def test_single_particle_and_all_fixed_scenes_run():
    params = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, -1.0))
    single = dem.init([[0.0, 0.0, 0.0]], 0.5, params, dt=1e-3)
    out = run(dem.step, single, params, 100, save_every=100)
    np.testing.assert_allclose(float(out.state.velocity[0, 2]), -0.1, rtol=1e-5)  # free fall, no contacts
    fixed = dem.init([[0.0, 0.0, 0.0], [1.0, 0.0, 0.0]], 0.5, params, dt=1e-3, fixed=[True, True])
    out = run(dem.step, fixed, params, 100, save_every=100)
    np.testing.assert_array_equal(out.state.position, fixed.position)


# killed at step 600, before the run's table reallocations (they replay), and at step 1000, after them: the
# table was grown to what the positions of step ~900 needed (64 x 4), which replaying reallocated() from the
# template's positions skipped (2 -> 3 -> 5 -> 8: "checkpoint (64, 4), template (64, 5)")
@pytest.mark.parametrize("chunks_done", [3, 5])
def test_interrupted_dem_run_resumes_bit_for_bit(tmp_path, pour_run, chunks_done):
    from particlejax.core.io import H5MDWriter, read_checkpoint, read_trajectory

    params, state, whole = pour_run  # reallocates on the way: resume must cope
    path = tmp_path / "pour.h5"

    class Interrupt(Exception):
        pass

    class Dying(H5MDWriter):
        chunks = 0

        def write_checkpoint(self, s):
            super().write_checkpoint(s)
            Dying.chunks += 1
            if Dying.chunks == 1 + chunks_done:  # the initial state + the chunks
                raise Interrupt

    with pytest.raises(Interrupt):
        with Dying(path, dimension=3) as writer:
            run(dem.step, state, params, 1200, **POUR_RUN, output=writer)
    saved = read_checkpoint(path)
    width = np.shape(saved["leaves"][saved["paths"].index(".neighbors.idx")])[1]
    assert (width > state.neighbors.idx.shape[1]) == (chunks_done == 5)  # the case it names
    with H5MDWriter(path, mode="a") as writer:
        resumed = run(dem.step, state, params, 1200, **POUR_RUN, output=writer, resume=str(path))
    np.testing.assert_array_equal(np.asarray(resumed.state.position), np.asarray(whole.state.position))
    np.testing.assert_array_equal(np.asarray(resumed.state.velocity), np.asarray(whole.state.velocity))
    traj = read_trajectory(path)
    assert list(traj["step"]) == list(range(0, 1300, 100))
    np.testing.assert_array_equal(traj["position"][-1], np.asarray(whole.state.position))
