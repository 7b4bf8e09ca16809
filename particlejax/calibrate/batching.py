"""Batched DEM stepping with one neighbour-list decision for the whole batch.

Why: ``particlejax.dem.step`` decides per run whether to rebuild its neighbour
list (``lax.cond(rebuilt, rebuild, keep)`` inside the step).  Under
``jax.vmap`` that predicate is batched, and a batched ``cond`` becomes a
``select``: *both* branches run, so every member rebuilds its list (cell sort,
candidate distances, table, history remap) on every step.  For small scenes the
rebuild is most of the step, and a vmapped sweep ran slower than a loop.

:func:`batched_step` steps a stacked batch of states (leading axis = member):

1. ``need = any(vmap(needs_rebuild)(...))`` -- one scalar for the whole batch,
   computed *outside* the vmap, so the ``cond`` below stays a real branch;
2. under that ``cond``: ``vmap`` of the rebuild and of the shear / rolling
   history remap (:func:`particlejax.dem.step.rebuild_with_history`, the one the plain step uses) for the members
   (``policy="any"``: all of them; ``policy="exact"``: only those that need it);
3. ``vmap`` of ``dem.step`` on states whose neighbour list carries a
   :class:`FrozenUpdater` (never rebuilds), so nothing is rebuilt inside.

``policy="exact"`` reproduces the unbatched runs' rebuild schedule member by
member (results equal to unbatched runs up to the reassociation XLA may do in
batched kernels); ``policy="any"`` (default) rebuilds every member whenever one
needs it: the lists stay valid (a rebuild is never wrong, only extra work) and
the members stay in step, so rebuilds happen about as often as in the fastest
member; the neighbour slot order may then differ from the unbatched run, which
changes force sums at float rounding level.

:func:`batched_rollout` is the differentiable scan over it (``jax.checkpoint``
per saved segment), and :func:`batch_aware` turns a pair (single-run loss,
batched loss) into one function that JAX differentiates as the single one and
that ``jax.vmap`` evaluates with the batched one (``custom_vmap`` + ``custom_vjp``),
which is how the vmapped multi-start optimiser uses the batched path.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Callable

import jax
import jax.numpy as jnp

from particlejax.core import ParameterError, check_integer
from particlejax.dem.step import rebuild_with_history

POLICIES = ("any", "exact")


@dataclasses.dataclass(frozen=True)
class FrozenUpdater:
    """Neighbour update that never rebuilds (the batch has already decided); hashable by value.

    Same interface as :class:`particlejax.core.neighbors.Updater`; ``inner`` is the real updater.
    """

    inner: object

    def needs_rebuild(self, position, neighbors):
        return jnp.zeros((), bool)

    def rebuild(self, position, neighbors):
        return neighbors

    def with_flag(self, position, neighbors):
        return neighbors, jnp.zeros((), bool)

    def __call__(self, position, neighbors, **kwargs):
        return neighbors


def _real_updater(neighbors):
    updater = neighbors.update_fn
    return updater.inner if isinstance(updater, FrozenUpdater) else updater


def _with_updater(state, updater):
    return dataclasses.replace(state, neighbors=dataclasses.replace(state.neighbors, update_fn=updater))


def sync_neighbors(states, policy: str = "any"):
    """Rebuild the neighbour lists of a stacked batch of DEM states where needed (one ``cond`` for the batch)."""
    if policy not in POLICIES:
        raise ParameterError(f"policy must be one of {POLICIES}; got {policy!r}")
    if states.position.shape[1] == 1:  # one particle per member: no list to keep (dem.step skips it too)
        return states
    updater = _real_updater(states.neighbors)
    need = jax.vmap(updater.needs_rebuild)(states.position, states.neighbors)  # (B,)

    def rebuild(s):
        new_nb, shear, rolling = jax.vmap(functools.partial(rebuild_with_history, updater))(
            s.position, s.neighbors, s.shear, s.rolling)
        new = dataclasses.replace(s, neighbors=new_nb, shear=shear, rolling=rolling)
        if policy == "exact":
            pick = lambda a, b: jnp.where(need.reshape((-1,) + (1,) * (a.ndim - 1)), a, b)  # noqa: E731
            new = jax.tree_util.tree_map(pick, new, s)
        return new

    return jax.lax.cond(jnp.any(need), rebuild, lambda s: s, states)


def batched_step(step: Callable, states, params, *, policy: str = "any"):
    """One step of every member of a stacked batch (``params`` stacked too); see the module docstring."""
    updater = _real_updater(states.neighbors)
    states = sync_neighbors(_with_updater(states, updater), policy)
    new = jax.vmap(step)(_with_updater(states, FrozenUpdater(updater)), params)
    return _with_updater(new, updater)


def stack(state, n: int):
    """``n`` copies of a state stacked along a new leading axis."""
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + jnp.shape(a)), state)


def batched_rollout(step: Callable, states, params, n_steps: int, save_every: int, observe: Callable, *,
                    policy: str = "any", checkpoint: bool = True, drive: Callable | None = None, drive_values=None):
    """Scan :func:`batched_step`; records ``observe(state, params)`` of every member every ``save_every`` steps.

    Returns ``(final_states, observed)`` with ``observed`` of shape (B, frames, ...).
    ``drive(states, value)`` with ``drive_values`` (one row per segment) sets up each segment
    before it runs, as in :func:`particlejax.calibrate.scenes.observed_rollout`.
    """
    def segment(s, p):
        s = jax.lax.scan(lambda c, _: (batched_step(step, c, p, policy=policy), None), s, None, length=save_every)[0]
        return s, jax.vmap(observe)(s, p)

    if checkpoint:
        segment = jax.checkpoint(segment)
    final, observed = _scan_segments(segment, states, params, n_steps, save_every, drive, drive_values)
    return final, jax.tree_util.tree_map(lambda a: jnp.swapaxes(a, 0, 1), observed)


def _scan_segments(segment, state, params, n_steps: int, save_every: int, drive, drive_values):
    """``lax.scan`` of ``segment(state, params) -> (state, observed)`` over the ``n_steps // save_every``
    segments of ``batched_rollout`` and ``scenes.observed_rollout``, each set up first by
    ``drive(state, value)`` with its row of ``drive_values`` (when given); checks the arguments."""
    check_integer("save_every", save_every, 1)
    if n_steps % save_every:
        raise ParameterError(f"n_steps ({n_steps}) must be a multiple of save_every ({save_every})")
    n_segments = n_steps // save_every
    if (drive is None) != (drive_values is None):
        raise ParameterError("drive and drive_values go together: give both or neither")
    for leaf in jax.tree_util.tree_leaves(drive_values):
        if jnp.ndim(leaf) == 0 or jnp.shape(leaf)[0] != n_segments:
            raise ParameterError(f"drive_values must have one row per segment (n_steps // save_every = {n_segments}); "
                                 f"got shape {jnp.shape(leaf)}")

    def run(s, value):
        return segment(s if drive is None else drive(s, value), params)

    return jax.lax.scan(run, state, drive_values, length=n_segments)


def batch_aware(single: Callable, batched: Callable) -> Callable:
    """``f(z, args) -> scalar`` computed by ``single``; under ``jax.vmap`` over ``z`` by ``batched(Z, args) -> (B,)``.

    Gradients (also inside ``vmap``) come from ``jax.value_and_grad`` of ``single``
    unbatched and of ``sum(batched)`` batched (the members are independent, so row b of
    that gradient is member b's).  ``args`` (any pytree, not differentiated) must not
    be batched; if it is, the batch falls back to a plain ``vmap`` of ``single``.

    Works inside batched control flow (optax's zoom line search evaluates the loss in a
    ``lax.cond`` on a per-start predicate inside a ``while_loop``): such a ``cond`` becomes a
    ``select`` that broadcasts *every* operand of its branches to the batch, including the
    arrays ``single`` closes over (a DEM scene's state, the target curves), and
    ``jax.custom_batching.custom_vmap`` asserts that the closed-over values of its function
    are unbatched.  So ``single`` is closure-converted here (its closed-over arrays become
    explicit operands of the ``custom_vmap``): a closed-over value that was concrete (not a
    tracer) when traced is the same for every member, so the rule ignores its broadcast and
    ``batched`` uses it as is; a closed-over *tracer* that arrives batched sends the batch
    to the plain ``vmap`` of ``single``.
    """

    def value(z, args):
        pure, consts, concrete = _closure_convert(single, z, args)
        return _value_cv(pure, concrete)(consts, z, args)

    def value_and_grad(z, args):
        pure, consts, concrete = _closure_convert(single, z, args)
        return _value_and_grad_cv(pure, concrete)(consts, z, args)

    def _value_cv(pure, concrete):
        @jax.custom_batching.custom_vmap
        def cv(consts, z, args):
            return pure(consts, z, args)

        @cv.def_vmap
        def _rule(axis_size, in_batched, consts, z, args):
            if _needs_plain_vmap(in_batched, concrete):
                return jax.vmap(pure, in_axes=_in_axes(in_batched))(consts, z, args), True
            return batched(_broadcast(z, in_batched[1], axis_size), args), True

        return cv

    def _value_and_grad_cv(pure, concrete):
        @jax.custom_batching.custom_vmap
        def cv(consts, z, args):
            return jax.value_and_grad(pure, argnums=1)(consts, z, args)

        @cv.def_vmap
        def _rule(axis_size, in_batched, consts, z, args):
            if _needs_plain_vmap(in_batched, concrete):
                out = jax.vmap(jax.value_and_grad(pure, argnums=1), in_axes=_in_axes(in_batched))(consts, z, args)
                return out, (True, True)
            zz = _broadcast(z, in_batched[1], axis_size)
            (_, values), grad = jax.value_and_grad(lambda x: _sum_and_values(batched(x, args)), has_aux=True)(zz)
            return (values, grad), (True, True)

        return cv

    @jax.custom_vjp
    def f(z, args):
        return value(z, args)

    def fwd(z, args):
        v, g = value_and_grad(z, args)
        return v, (g, args)

    def bwd(res, ct):
        g, args = res
        return ct * g, jax.tree_util.tree_map(jnp.zeros_like, args)

    f.defvjp(fwd, bwd)
    return f


def _closure_convert(fn: Callable, z, args):
    """``(pure, consts, concrete)``: ``pure(consts, z, args) == fn(z, args)`` closes over no arrays;
    ``concrete[i]``: ``consts[i]`` was a concrete value (not a tracer), hence the same for every batch member."""
    closed, out_shape = jax.make_jaxpr(fn, return_shape=True)(z, args)
    out_tree = jax.tree_util.tree_structure(out_shape)
    jaxpr, consts = closed.jaxpr, list(closed.consts)
    concrete = tuple(not isinstance(c, jax.core.Tracer) for c in consts)

    def pure(consts, z, args):
        out = jax.core.eval_jaxpr(jaxpr, consts, *jax.tree_util.tree_leaves((z, args)))
        return jax.tree_util.tree_unflatten(out_tree, out)

    return pure, consts, concrete


def _needs_plain_vmap(in_batched, concrete) -> bool:
    consts_batched, _, args_batched = in_batched
    traced_batched = any(b and not c for b, c in zip(consts_batched, concrete))
    return traced_batched or any(jax.tree_util.tree_leaves(args_batched))


def _in_axes(in_batched):
    return tuple(_axes(b) for b in in_batched)


def _broadcast(z, z_batched, axis_size):
    return z if z_batched else jnp.broadcast_to(z, (axis_size,) + jnp.shape(z))


def _sum_and_values(values):
    return jnp.sum(values), values


def _axes(batched_flags):
    return jax.tree_util.tree_map(lambda b: 0 if b else None, batched_flags)

