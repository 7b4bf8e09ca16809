"""Batched DEM stepping: one neighbour-list decision per step for the batch, results equal to unbatched runs."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import dem
from particlejax.calibrate import batching, scenes
from particlejax.core import ParameterError
from particlejax.core import neighbors as nbr


@pytest.fixture(scope="module")
def compression():
    return scenes.compression(n_side=3, load_time=0.1, n_points=12)


def _values(model, factors=(1.0, 1.3, 0.7)):
    return {k: jnp.asarray([v * f for f in factors], jnp.float32) for k, v in model.truth.items()}


def test_bouncing_sphere_batch_equals_single_runs():
    model = scenes.bouncing_sphere(duration=0.3, dt=1e-3, save_every=5)
    vals = {"restitution": jnp.asarray([0.5, 0.7, 0.9], jnp.float32), "normal_stiffness": jnp.asarray([1e4, 2e4, 4e4], jnp.float32)}
    batch = jax.jit(model.batch_curves)(vals)["height"]
    single = jax.jit(model.curves)
    for i in range(3):
        ref = single({k: v[i] for k, v in vals.items()})["height"]
        # one sphere: no neighbour pairs, so extra rebuilds change nothing -> equal to float32 rounding
        np.testing.assert_allclose(batch[i], ref, rtol=0, atol=2e-6)
    assert float(jnp.min(batch)) < model.setup["radius"]  # it bounced (contact exercised)
    # batched_rollout on one-particle members (no neighbour list to share: sync_neighbors passes them through)
    state, template = model.setup["state"], model.setup["template"]
    params = jax.vmap(lambda k, b: dataclasses.replace(template, normal_stiffness=k, normal_damping=b))(
        vals["normal_stiffness"], scenes.restitution_to_damping_ratio(vals["restitution"]))
    states = batching.stack(state, 3)
    assert batching.sync_neighbors(states) is states
    _, z = jax.jit(lambda s, p: batching.batched_rollout(dem.step, s, p, model.setup["n_steps"], model.setup["save_every"],
                                                         lambda m, q: m.position[0, 2]))(states, params)
    np.testing.assert_allclose(z, batch[:, 1:], rtol=0, atol=2e-6)


def test_compression_batch_equals_single_runs_and_rebuilds(compression):
    model = compression
    vals = _values(model)
    batch = jax.jit(model.batch_curves)(vals)
    single = jax.jit(model.curves)
    for i in range(3):
        ref = single({k: v[i] for k, v in vals.items()})
        for k in ref:
            scale = float(jnp.max(jnp.abs(ref[k])))
            # neighbour slots may be reordered by the shared rebuilds: float32 summation-order differences
            # (measured ~1e-6 relative); 1e-4 is far below the 1e-2 effect of a 30% parameter change
            np.testing.assert_allclose(batch[k][i], ref[k], rtol=0, atol=1e-4 * scale)
        assert not np.allclose(batch["axial_stress"][0], batch["axial_stress"][1], rtol=1e-2)


@pytest.mark.parametrize("policy", ["any", "exact"])
def test_sync_rebuild_policies_count_and_match(compression, policy):
    model = compression
    state = model.setup["state"]
    # shift member 1 by more than half the skin: it (alone) needs a rebuild; member 0 moves a little
    states = batching.stack(state, 2)
    states = dataclasses.replace(states, position=states.position.at[1].add(0.3).at[0].add(1e-4))
    # a distinct tangential history in every slot: a rebuild must carry it with its partner (the slot order changes)
    states = dataclasses.replace(states, shear=jnp.arange(states.shear.size, dtype=states.shear.dtype).reshape(states.shear.shape) + 1.0)
    updater = state.neighbors.update_fn
    need = jax.vmap(updater.needs_rebuild)(states.position, states.neighbors)
    assert need.tolist() == [False, True]
    synced = jax.jit(lambda s: batching.sync_neighbors(s, policy))(states)
    moved = ~np.all(np.asarray(synced.neighbors.reference_position) == np.asarray(states.neighbors.reference_position), axis=(1, 2))
    assert moved.tolist() == ([True, True] if policy == "any" else [False, True])
    # member 1's rebuilt list equals the unbatched rebuild
    ref = nbr._rebuild_jit(updater, states.position[1], jax.tree_util.tree_map(lambda a: a[1], states.neighbors))  # jitted: op by op ~100 programs
    np.testing.assert_array_equal(synced.neighbors.idx[1], ref.idx)
    # each member's history followed its pairs (a rebuilt member's new pairs start at 0; a kept one is untouched)
    n = state.position.shape[0]
    for b in range(2):
        old_idx, new_idx = np.asarray(states.neighbors.idx[b]), np.asarray(synced.neighbors.idx[b])
        old_h, new_h = np.asarray(states.shear[b]), np.asarray(synced.shear[b])
        if not moved[b]:
            np.testing.assert_array_equal(new_h, old_h)
            continue
        for i in range(n):
            for slot, j in enumerate(new_idx[i]):
                was = np.nonzero(old_idx[i] == j)[0] if j < n else []
                np.testing.assert_array_equal(new_h[:, i, slot], old_h[:, i, was[0]] if len(was) else 0.0)
    assert not np.array_equal(synced.neighbors.idx[1], states.neighbors.idx[1])  # the slots did move
    with pytest.raises(ParameterError, match="policy"):
        batching.sync_neighbors(states, "sometimes")


def test_batched_step_never_rebuilds_inside_the_vmap(compression):
    frozen = batching.FrozenUpdater(compression.setup["state"].neighbors.update_fn)
    assert hash(frozen) == hash(batching.FrozenUpdater(compression.setup["state"].neighbors.update_fn))
    nb = compression.setup["state"].neighbors
    out, flag = frozen.with_flag(nb.reference_position + 10.0, nb)
    assert out is nb and not bool(flag)
    # the jaxpr of a batched step has exactly one rebuild sort (the batch's), not one per select branch
    states = batching.stack(compression.setup["state"], 4)
    params = batching.stack(compression.setup["template"], 4)
    jaxpr = jax.make_jaxpr(lambda s, p: batching.batched_step(dem.step, s, p))(states, params)
    assert str(jaxpr).count("sort[") == 1


def test_batch_aware_uses_the_batched_form_under_vmap_with_gradients():
    calls = {"single": 0, "batched": 0}

    def single(z, a):
        calls["single"] += 1
        return jnp.sum(jnp.sin(z) * a)

    def batched(z, a):
        calls["batched"] += 1
        return jnp.sum(jnp.sin(z) * a, axis=-1)

    f = batching.batch_aware(single, batched)
    z = jnp.asarray([[0.1, 0.2], [0.3, -0.4], [1.0, 2.0]])
    a = jnp.asarray([2.0, 3.0])
    v, g = jax.vmap(jax.value_and_grad(f), in_axes=(0, None))(z, a)
    np.testing.assert_allclose(v, np.sum(np.sin(z) * a, -1), rtol=1e-6)
    np.testing.assert_allclose(g, np.cos(z) * a, rtol=1e-6)
    assert calls["batched"] >= 1
    n_batched = calls["batched"]
    np.testing.assert_allclose(jax.grad(f)(z[0], a), np.cos(z[0]) * a, rtol=1e-6)  # unbatched: the single form
    assert calls["single"] >= 1 and calls["batched"] == n_batched  # (its trace may be cached: count the batched one)


def test_batch_curves_gradient_matches_finite_differences_float64():
    from particlejax.core import precision

    with precision("float64"):
        model = scenes.bouncing_sphere(duration=0.2, dt=1e-3, save_every=5)
        vals = {"restitution": jnp.asarray([0.6, 0.8]), "normal_stiffness": jnp.asarray([1.5e4, 3e4])}

        def loss(v):
            return jnp.sum(model.batch_curves(v)["height"] ** 2)

        g = jax.jit(jax.grad(loss))(vals)
        f = jax.jit(loss)
        for name in vals:
            h = 1e-6 * vals[name][1]
            fd = (f(dict(vals, **{name: vals[name].at[1].add(h)})) - f(dict(vals, **{name: vals[name].at[1].add(-h)}))) / (2 * h)
            np.testing.assert_allclose(g[name][1], fd, rtol=1e-5)


def test_batched_rollout_gradient_matches_finite_differences_float64():
    """Gradients through batched_rollout itself: the batch's neighbour sync (its cond), the checkpointed segments and
    the pair kernel.  Two spheres that hit each other; the bouncing sphere's batch_curves is a plain vmap (a lone
    particle keeps no list), so this is the test that differentiates the batched stepper."""
    from particlejax.core import precision

    with precision("float64"):
        template = dem.LinearContact.create(normal_stiffness=2e4, normal_damping=0.2, gravity=(0.0, 0.0, -9.81))
        state = dem.init([[0.0, 0.0, 0.3], [0.21, 0.0, 0.3]], 0.1, template, dt=1e-3, density=1000.0,
                         box=[1.0, 1.0, 1.0], origin=[-0.4, -0.5, 0.0], velocity=[[0.5, 0.0, 0.0], [-0.5, 0.0, 0.0]])
        k = jnp.asarray([1.5e4, 3e4])
        states = batching.stack(state, 2)

        def loss(k):
            params = jax.vmap(lambda kk: dataclasses.replace(template, normal_stiffness=kk))(k)
            _, x = batching.batched_rollout(dem.step, states, params, 60, 10, lambda s, p: s.position[:, 0])
            return jnp.sum(x**2)

        g = jax.jit(jax.grad(loss))(k)
        f = jax.jit(loss)
        for b in range(2):
            h = 1e-6 * k[b]
            fd = (f(k.at[b].add(h)) - f(k.at[b].add(-h))) / (2 * h)
            assert abs(float(g[b])) > 1e-8  # the spheres collided: the stiffness moves the trajectories
            np.testing.assert_allclose(g[b], fd, rtol=1e-5)


def test_a_driven_scan_equals_its_stages_run_one_after_the_other():
    """``drive``: one scan whose segments each start by setting the floor's speed equals a rollout per stage
    (the compression test's loading and unloading in one compiled step), single and batched, bit for bit."""
    template = dem.LinearContact.create(normal_stiffness=2e4, normal_damping=0.2, gravity=(0.0, 0.0, -9.81))
    floor = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    state = dem.init([[0.0, 0.0, 0.099], [0.3, 0.0, 0.099]], 0.1, template, dt=1e-3, density=1000.0, walls=floor,
                     box=[1.0, 1.0, 1.0], origin=[-0.4, -0.5, -0.2])

    def with_floor_speed(s, v):
        return dataclasses.replace(s, walls=dataclasses.replace(s.walls, velocity=jnp.zeros_like(s.walls.velocity).at[..., 0, 2].set(v)))

    def height(s, p):
        return s.position[..., 2]

    speeds = np.array([0.2, 0.2, -0.1, -0.1, -0.1])  # up for 2 segments, then down for 3
    driven = jax.jit(lambda s, p: scenes.observed_rollout(dem.step, s, p, 50, 10, height, drive=with_floor_speed,
                                                          drive_values=speeds))(state, template)
    up = scenes.observed_rollout(dem.step, with_floor_speed(state, 0.2), template, 20, 10, height)
    down = scenes.observed_rollout(dem.step, with_floor_speed(up[0], -0.1), template, 30, 10, height)
    np.testing.assert_array_equal(driven[1], np.concatenate([up[1], down[1]]))
    np.testing.assert_array_equal(driven[0].position, down[0].position)
    assert float(driven[1][1, 0]) > float(driven[1][0, 0]) > 0.099  # the rising floor lifted the spheres
    # batched: member 0 has the single run's parameters (two spheres far apart: no pair, so no rebuild order to differ)
    params = jax.vmap(lambda k: dataclasses.replace(template, normal_stiffness=k))(jnp.asarray([2e4, 3e4]))
    states = batching.stack(state, 2)
    batched = jax.jit(lambda s, p: batching.batched_rollout(dem.step, s, p, 50, 10, height, drive=with_floor_speed,
                                                            drive_values=speeds))(states, params)
    np.testing.assert_array_equal(batched[1][0], driven[1])
    assert not np.array_equal(batched[1][1], driven[1])  # the stiffer member's own run
    with pytest.raises(ParameterError, match="drive and drive_values go together"):
        scenes.observed_rollout(dem.step, state, template, 50, 10, height, drive=with_floor_speed)
    with pytest.raises(ParameterError, match=r"one row per segment \(n_steps // save_every = 5\); got shape \(4,\)"):
        batching.batched_rollout(dem.step, states, params, 50, 10, height, drive=with_floor_speed, drive_values=speeds[:4])
