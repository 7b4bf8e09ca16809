"""Gradient-based calibration with optax: Adam or L-BFGS (zoom line search), several starts in one program.

``calibrate(loss, space, initial)`` minimises ``loss(values)`` where ``values``
is a dict of physical parameters.  The optimiser works on the unconstrained
vector ``z`` of :class:`particlejax.calibrate.spaces.ParameterSpace` (log /
logistic transforms), so every iterate is a valid parameter set.  Several
starting points are optimised together: one ``jax.vmap``-ed, jitted update
serves them all (one compilation, one program per iteration).

Each iteration is one jitted call, so a tqdm bar can show the loss and the
parameters, and early stopping is decided on the host:

* ``loss <= loss_tol`` (absolute; off by default, ``loss_tol=None``: a loss may be negative), or
* ``|grad_z| <= grad_tol``, or
* no improvement larger than ``rtol * |best loss|`` in ``patience`` iterations.

Converged starts are frozen (their updates masked) while the others continue.
At the end every start's result is checked on the host against the space's
bounds (``log`` and ``linear`` transforms do not keep the optimiser below
``high``) and an optional model ``check`` (e.g. a DEM scene's stable time
step): a result that fails is not ``converged``, its ``reason`` says why, and
the best result is taken among the starts that pass.
The history (loss, parameters, gradient norm, simulations per start) is kept
and can be written to HDF5 (:func:`save_history`) and plotted (:func:`plot_history`).
"""

from __future__ import annotations

import dataclasses
import os
import sys
from collections.abc import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np
import optax

from particlejax.calibrate.spaces import ParameterSpace
from particlejax.core import ParameterError, check_integer, check_range
from particlejax.core.validation import check_output_file  # noqa: F401  (also importable from here, as before)
from particlejax.core.validation import is_real_number

METHODS = ("adam", "lbfgs")
# what a NaN/Inf loss or output means, in the messages of the optimisers and the sweep
NAN_CAUSE = ("the simulation blew up (check dt against the stiffest parameters), a scene's fixed-capacity "
             "neighbour table overflowed (scenes.compression: raise capacity_multiplier), or an SPH scene's step "
             "was shortened by its CFL or viscous limit, which puts the curves at the wrong times "
             "(fluids.sph_channel: a lower dt_fraction)")


@dataclasses.dataclass
class CalibrationResult:
    """Outcome of :func:`calibrate`.

    Attributes:
      values: best parameter set (dict of floats) over all starts.
      loss: its loss.
      start_values: result of every start (dict of (S,) arrays): the lowest-loss point it visited, usually its
        final iterate (Adam's last iterate can be worse); ``start_loss`` (S,).  ``history`` ends with the final
        iterates.
      history: dict of arrays over iterations: ``loss`` (I, S), ``z`` (I, S, P),
        ``params`` (I, S, P) physical, ``grad_norm`` (I, S), ``evaluations`` (I, S) cumulative.
      evaluations: loss+gradient evaluations (simulations) used per start (S,), including line-search trials.
      iterations: iterations run; ``converged`` (S,) bool; ``reason`` per start.
      valid: (S,) bool, the start's result is inside the space's closed bounds and passes the
        model's ``check``; a start that is not valid is not ``converged`` either.
    """

    values: dict[str, float]
    loss: float
    start_values: dict[str, np.ndarray]
    start_loss: np.ndarray
    history: dict[str, np.ndarray]
    evaluations: np.ndarray
    iterations: int
    converged: np.ndarray
    reason: list[str]
    names: list[str]
    method: str
    valid: np.ndarray | None = None

    def table(self, truth: Mapping[str, float] | None = None, initial: Mapping[str, float] | None = None,
              std_errors: Mapping[str, float] | None = None, units: Mapping[str, str] | None = None) -> str:
        return parameter_table(self.names, self.values, truth=truth, initial=initial, std_errors=std_errors, units=units)


def parameter_table(names, calibrated, truth=None, initial=None, std_errors=None, units=None) -> str:
    """Plain-text table: parameter, unit, true, initial, calibrated, +-std error, rel. error vs truth."""
    header = ["parameter", "unit"]
    if truth is not None:
        header.append("true")
    if initial is not None:
        header.append("initial")
    header.append("calibrated")
    if std_errors is not None:
        header.append("std_error")
    if truth is not None:
        header.append("rel_error")
    rows = []
    for n in names:
        row = [n, (units or {}).get(n, "")]
        if truth is not None:
            row.append(f"{float(truth[n]):.6g}")
        if initial is not None:
            row.append(f"{float(initial[n]):.6g}")
        row.append(f"{float(calibrated[n]):.6g}")
        if std_errors is not None:
            row.append(f"{float(std_errors[n]):.3g}")
        if truth is not None:
            row.append(f"{abs(float(calibrated[n]) - float(truth[n])) / abs(float(truth[n])):.2e}")
        rows.append(row)
    widths = [max(len(h), *(len(r[i]) for r in rows)) for i, h in enumerate(header)]
    fmt = lambda cols: "  ".join(c.ljust(w) for c, w in zip(cols, widths))  # noqa: E731
    return "\n".join([fmt(header), fmt(["-" * w for w in widths])] + [fmt(r) for r in rows])


def check_starts(check, starts: list[Mapping[str, float]]) -> None:
    """Refuse starting points that fail ``check``, naming the start (of several) in front of the check's message."""
    for s, values in enumerate(starts):
        try:
            check(values)
        except ParameterError as err:
            raise ParameterError(f"initial{f' (start {s})' if len(starts) > 1 else ''}: {err}") from None


def check_results(space: ParameterSpace, check, params: np.ndarray, converged: np.ndarray, reason: list[str]) -> np.ndarray:
    """Flag the starts whose final values ``params`` (S, P) leave the space's closed bounds or fail ``check``.

    Such a start is marked not converged and its reason says which value failed; returns ``valid`` (S,).
    """
    valid = np.ones(len(reason), bool)
    for s in range(len(reason)):
        values = {n: float(params[s, i]) for i, n in enumerate(space.names)}
        try:
            space.check(values, closed=True)
            if check is not None:
                check(values)
        except ParameterError as err:
            valid[s], converged[s] = False, False
            reason[s] = f"{reason[s]}; but the result is not valid: {err}"
    return valid


def _best_start(final_loss: np.ndarray, valid: np.ndarray) -> int:
    """Index of the lowest finite loss among the valid starts (among all when no valid start has a finite loss:
    :func:`_warn_invalid` then says that the returned one is not valid)."""
    pool = valid if np.any(valid & np.isfinite(final_loss)) else np.ones_like(valid)
    return int(np.nanargmin(np.where(np.isfinite(final_loss) & pool, final_loss, np.inf)))


def _warn_invalid(result: CalibrationResult, best: int = 0) -> None:
    """Warn when the returned start ``best`` is not valid.

    Why not only when no start is valid: a valid start with a NaN loss and an invalid one with a finite loss
    returned the invalid point without a word."""
    import warnings

    if result.valid is None or result.valid[best]:
        return
    valid = [int(s) for s in np.nonzero(result.valid)[0]]
    why = (f"the valid starts {valid} ended with a NaN/Inf loss" if valid else "no start ended at a valid parameter set")
    start = f"start {best} of {len(result.valid)}" if len(result.valid) > 1 else "start 0"
    who = result.method if result.method == "levenberg_marquardt" else f"calibrate ({result.method})"
    warnings.warn(f"{who}: the returned result ({start}) is not a valid parameter set ({why}): "
                  f"{result.reason[best]}; widen the space's bounds only if the values are physical, else start "
                  f"elsewhere", RuntimeWarning, stacklevel=3)


def check_setting(name: str, value, low: float | None = None, *, inclusive: bool = True) -> None:
    """Refuse an optimiser setting that is not a finite real number (``>= low``, or ``> low`` unless
    ``inclusive``): a NaN tolerance or step silently never stopped, or stopped at once."""
    if not is_real_number(value):  # a Python or numpy number, or a 0-d array
        bound = "" if low is None else f" {'>=' if inclusive else '>'} {low:g}"
        raise ParameterError(f"{name} must be a finite number{bound}; got {value!r}")
    check_range(name, float(value), low, None, low_inclusive=inclusive)


def check_initial_keys(space: ParameterSpace, initial, where: str = "initial") -> None:
    """Refuse a dict of starting values that lacks a parameter of ``space`` or holds a key that is none of them
    (naming the missing and unknown keys).  An unknown key was ignored: ``{"a": 4, "b": 4, "c": 123}`` over a space
    of a and b fitted a and b and dropped c without a word (a misspelt name the same)."""
    missing = [k for k in space.names if k not in initial]
    unknown = sorted(set(initial) - set(space.names), key=str)
    if missing:
        raise ParameterError(f"{where} is missing parameters {missing} (space: {space.names}; unknown keys: {unknown})")
    if unknown:
        raise ParameterError(f"{where} has keys {unknown} that are not parameters of the space (allowed: {space.names})")


def _start_list(space: ParameterSpace, initial) -> dict[str, np.ndarray]:
    """A list of dicts, one start each, as a dict of (S,) arrays, every dict checked: the list form skipped the key
    check (an unknown key was dropped, a missing one a message without the start) and a dict of arrays in the list
    was a raw numpy ValueError ("Cannot stack arrays")."""
    starts = [one_start(space, values, f"initial[{s}]", "a list of dicts gives one start per dict; for several "
                        "starts in one dict give (S,) arrays") for s, values in enumerate(initial)]
    return {k: np.array([start[k] for start in starts]) for k in space.names}


def one_start(space: ParameterSpace, values, where: str = "initial", why: str = "one start") -> dict[str, float]:
    """``values`` as one start: a dict of exactly the space's parameters, one number each (``why`` is added to the
    messages; a missing key was a raw KeyError, an array a raw numpy error)."""
    if not isinstance(values, Mapping):
        raise ParameterError(f"{where} must be a dict of parameter values ({why}); got {type(values).__name__}")
    check_initial_keys(space, values, where)
    start = {}
    for k in space.names:
        try:
            v = np.asarray(values[k], dtype=float)
        except (TypeError, ValueError):
            v = None
        if v is None or v.ndim != 0:
            raise ParameterError(f"{where}[{k!r}] must be one number ({why}); got {values[k]!r}")
        start[k] = float(v)
    return start


def _is_start_list(initial) -> bool:
    return isinstance(initial, Sequence) and not isinstance(initial, (str, bytes))


def _start_dict(space: ParameterSpace, initial) -> Mapping:
    """``initial`` in its dict form: a non-empty list of dicts (one start each) as a dict of (S,) arrays, a dict as
    it is; anything else refused."""
    if _is_start_list(initial) and len(initial) > 0:
        return _start_list(space, initial)
    if isinstance(initial, Mapping):
        return initial
    raise ParameterError(f"initial must be a dict of parameter values (scalars or arrays over starts) or a non-empty "
                         f"list of dicts; got {type(initial).__name__}{' (empty)' if _is_start_list(initial) else ''}")


def _initial_matrix(space: ParameterSpace, initial) -> jax.Array:
    """Starting points as an unconstrained (S, P) matrix from a dict (scalars or (S,) arrays) or a list of dicts."""
    initial = _start_dict(space, initial)
    check_initial_keys(space, initial)
    try:
        given = {k: np.asarray(initial[k], dtype=float) for k in space.names}
    except (TypeError, ValueError):
        raise ParameterError(f"initial values must be numbers or 1-D arrays over starts; got {dict(initial)!r}") from None
    shapes = {k: v.shape for k, v in given.items()}
    lengths = {v.shape[0] for v in given.values() if v.ndim == 1}
    if any(v.ndim > 1 for v in given.values()) or len(lengths) > 1 or 0 in lengths:
        raise ParameterError(f"initial values must be scalars or 1-D arrays of one length S >= 1 (the starts); got "
                             f"shapes {shapes}")
    if lengths:  # a scalar is the same value for every start
        n_starts = lengths.pop()
        given = {k: np.broadcast_to(v, (n_starts,)) for k, v in given.items()}
    z = space.inverse(given)
    return jnp.atleast_2d(z)


def _make_optimizer(method: str, learning_rate: float | None, max_linesearch_steps: int | None):
    if method == "adam":
        return optax.adam(learning_rate)
    return optax.lbfgs(memory_size=10, linesearch=optax.scale_by_zoom_linesearch(max_linesearch_steps=max_linesearch_steps,
                                                                                   initial_guess_strategy="one"))


# Compiled programs of :func:`calibrate`, reused by later calls with the same loss, space and optimiser
# (the stages of :func:`calibrate_curves` call it once per horizon with the window as a traced
# ``loss_args``: without the cache every stage recompiled the vmapped optimiser step, the start
# value-and-gradient and the final loss -- for a DEM scene tens of seconds each).
_PROGRAMS: dict = {}
_PROGRAMS_KEPT = 4


def _programs(loss, batch_loss, space, method, learning_rate, max_linesearch_steps, one_start=False):
    """(step, init, value_and_grad, value): jitted, vmapped over starts; cached by the identity of loss/space.

    ``one_start``: the step runs one start un-vmapped (arrays keep their leading axis of 1).  Under ``jax.vmap``
    the zoom line search's ``lax.cond`` (search the interval / zoom into it) becomes a ``select`` that evaluates
    the loss in both branches, and its ``while_loop`` runs until every start is done: a vmapped start pays
    2 x the most trials of any start per iteration, a single start un-vmapped pays its own trials."""
    # only the setting the method reads is part of the key (Adam: the step; L-BFGS: the line search's cap)
    key = (id(loss), id(batch_loss), id(space), method, float(learning_rate) if method == "adam" else None,
           int(max_linesearch_steps) if method == "lbfgs" else None, bool(one_start))
    hit = _PROGRAMS.get(key)
    if hit is not None and hit[0][0] is loss and hit[0][1] is batch_loss and hit[0][2] is space:
        return hit[1]
    opt = _make_optimizer(method, learning_rate, max_linesearch_steps)

    def single_objective(z, args):
        return loss(space.forward(z)) if args is None else loss(space.forward(z), args)

    # The batched loss also serves L-BFGS: its zoom line search evaluates the loss in a lax.cond on a per-start
    # predicate inside a while_loop, which batch_aware handles (see its docstring).
    if batch_loss is None:
        objective = single_objective
    else:
        from particlejax.calibrate.batching import batch_aware

        def batched_objective(z, args):
            return batch_loss(space.forward(z)) if args is None else batch_loss(space.forward(z), args)

        objective = batch_aware(single_objective, batched_objective)

    def init_one(z):
        # Strongly typed leaves: optax's init makes some counters weakly typed, the step returns them strong,
        # and that difference alone made the first step() call compile a second program (~9 s for a DEM loss).
        return jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype=a.dtype), opt.init(z))

    if method == "adam":
        def step_one(z, state, done, args):
            value, grad = jax.value_and_grad(objective)(z, args)
            updates, new_state = opt.update(grad, state, z)
            new_z = optax.apply_updates(z, updates)
            keep = lambda a, b: jnp.where(done, a, b)  # noqa: E731
            return keep(z, new_z), jax.tree_util.tree_map(keep, state, new_state), value, grad, jnp.ones((), jnp.int32)
    else:
        # The value and gradient at z are carried from the previous line search (optax stores them in the
        # state); optax.value_and_grad_from_state would pick them with a lax.cond, which under jax.vmap
        # becomes a select that recomputes them every iteration.
        def step_one(z, state, done, args, value, grad):
            fn = lambda zz: objective(zz, args)  # noqa: E731
            updates, new_state = opt.update(grad, state, z, value=value, grad=grad, value_fn=fn)
            new_z = optax.apply_updates(z, updates)
            trials = optax.tree_utils.tree_get(new_state, "num_linesearch_steps")
            keep = lambda a, b: jnp.where(done, a, b)  # noqa: E731
            ok = jnp.all(jnp.isfinite(new_z))
            new_z = jnp.where(ok, new_z, z)
            new_value = optax.tree_utils.tree_get(new_state, "value")
            new_grad = optax.tree_utils.tree_get(new_state, "grad")
            return (keep(z, new_z), jax.tree_util.tree_map(keep, state, new_state), value, grad,
                    jnp.where(done, 0, trials).astype(jnp.int32), keep(value, new_value), keep(grad, new_grad))

    if one_start:
        def step_single(z, state, done, args, *carried):
            first = lambda tree: jax.tree_util.tree_map(lambda a: a[0], tree)  # noqa: E731
            out = step_one(first(z), first(state), done[0], args, *first(carried))
            return jax.tree_util.tree_map(lambda a: a[None], out)

        step = jax.jit(step_single)
    else:
        step = jax.jit(jax.vmap(step_one, in_axes=(0, 0, 0, None) + ((0, 0) if method == "lbfgs" else ())))
    programs = (step, jax.jit(jax.vmap(init_one)), jax.jit(jax.vmap(jax.value_and_grad(objective), in_axes=(0, None))),
                jax.jit(jax.vmap(objective, in_axes=(0, None))))
    _PROGRAMS[key] = ((loss, batch_loss, space), programs)  # the objects themselves: their ids stay valid
    while len(_PROGRAMS) > _PROGRAMS_KEPT:
        _PROGRAMS.pop(next(iter(_PROGRAMS)))
    return programs


def calibrate(
    loss: Callable[[Mapping[str, jax.Array]], jax.Array],
    space: ParameterSpace,
    initial,
    *,
    method: str = "lbfgs",
    max_iterations: int = 100,
    learning_rate: float | None = None,
    loss_tol: float | None = None,
    grad_tol: float = 1e-7,
    rtol: float = 1e-6,
    patience: int | None = None,
    max_linesearch_steps: int | None = None,
    progress: bool | None = None,
    history_path: str | os.PathLike | None = None,
    callback: Callable[[int, dict], None] | None = None,
    loss_args=None,
    batch_loss: Callable | None = None,
    check: Callable[[Mapping[str, float]], None] | None = None,
) -> CalibrationResult:
    """Minimise ``loss(values)`` over ``space`` from one or several starting points.

    Args:
      loss: pure jittable function of a dict ``{name: scalar}`` of physical values.
      space: the parameters, their bounds and transforms.
      initial: dict of starting values (scalars: one start; (S,) arrays: S starts,
        optimised together under ``jax.vmap``) or a list of dicts.
      method: "lbfgs" (optax L-BFGS with zoom line search; converges in few
        simulations on smooth losses) or "adam" (robust on noisy losses).
      learning_rate: Adam's step in the unconstrained z (~relative for log parameters), finite and > 0; default
        0.05.  Refused with ``method="lbfgs"``, whose line search picks the step.
      max_linesearch_steps: L-BFGS's cap on the zoom line search's trials per iteration, an integer >= 1;
        default 15.  Refused with ``method="adam"``, which has no line search.
      max_iterations: iteration cap.
      loss_tol, grad_tol, rtol, patience: early-stopping criteria (see module docstring); ``loss_tol=None``
        (default) never stops on the loss value.  ``patience`` defaults to 5 iterations for L-BFGS and 50 for
        Adam, whose momentum overshoots and raises the loss for ~20 iterations on a plain quadratic (with 5 it
        stopped "converged" 10 % from the optimum).
      progress: tqdm bar with loss and parameters: True, False or None (default: when stderr is a TTY).
      history_path: write the history to this HDF5 file at the end (its directory is checked up front).
      callback: called as ``callback(iteration, info)`` after each iteration on the host.
      loss_args: optional pytree of arrays passed as ``loss(values, loss_args)`` (traced, so
        changing it -- e.g. the weights of a horizon stage -- does not recompile).
      batch_loss: optional batched form of ``loss``: dict of (S,) values (and ``loss_args``) -> (S,)
        losses.  The vmapped starts (and line-search trials) then evaluate it instead of
        ``jax.vmap(loss)`` (:func:`particlejax.calibrate.batching.batch_aware`); for DEM scenes
        it keeps one neighbour-list decision per step for all starts (Adam and L-BFGS, line-search
        trials included).
      check: optional host-side check of one concrete parameter set (a dict of floats) that raises
        :class:`ParameterError` when the model cannot run it (``CurveModel.check_values``: a DEM
        scene's stable time step).  The starting points must pass it; a final result that fails it
        (or leaves the space's bounds) is flagged (see ``CalibrationResult.valid``).
    """
    if method not in METHODS:
        raise ParameterError(f"method must be one of {METHODS}; got {method!r}")
    check_integer("max_iterations", max_iterations, 1)
    # Each method's own setting; the other method never read it (L-BFGS ran the same with learning_rate 1e-9 or
    # 1e9, Adam with max_linesearch_steps=-7), so a value given for it is refused rather than ignored.
    if method == "adam":
        if max_linesearch_steps is not None:
            raise ParameterError(f"max_linesearch_steps is a setting of method='lbfgs' (its zoom line search); "
                                 f"method='adam' has no line search: leave it out (None); got {max_linesearch_steps!r}")
        learning_rate = 0.05 if learning_rate is None else learning_rate
        check_setting("learning_rate", learning_rate, 0.0, inclusive=False)
    else:
        if learning_rate is not None:
            raise ParameterError(f"learning_rate is a setting of method='adam'; method='lbfgs' never reads it (its "
                                 f"line search picks the step): leave it out (None); got {learning_rate!r}")
        max_linesearch_steps = 15 if max_linesearch_steps is None else max_linesearch_steps
        # unchecked, 0 and -3 ran as 1 trial and 2.7 as 3
        check_integer("max_linesearch_steps", max_linesearch_steps, 1)
    if progress is not None and not isinstance(progress, (bool, np.bool_)):  # "no" was truthy: it drew a bar
        raise ParameterError(f"progress must be a bool or None (True, False, or None: a bar when stderr is a TTY); "
                             f"got {progress!r}")
    # 0 is allowed: that criterion is then (practically) off; NaN never compares true, so it was off silently
    check_setting("grad_tol", grad_tol, 0.0)
    check_setting("rtol", rtol, 0.0)
    if loss_tol is not None:  # any sign: a loss may be negative
        check_setting("loss_tol", loss_tol)
    if patience is None:
        patience = 50 if method == "adam" else 5
    check_integer("patience", patience, 1)
    if history_path is not None:
        check_output_file("history_path", history_path)
    z0 = _initial_matrix(space, initial)
    space.check_movable(z0)
    n_starts = z0.shape[0]
    if check is not None:
        check_starts(check, [{p.name: float(p.forward(z_start[i])) for i, p in enumerate(space.parameters)}
                             for z_start in np.asarray(z0)])

    args = None if loss_args is None else jax.tree_util.tree_map(jnp.asarray, loss_args)

    step, init, value_and_grad0, final_value = _programs(loss, batch_loss, space, method, learning_rate, max_linesearch_steps,
                                                         one_start=n_starts == 1)
    state = init(z0)
    carried = ()
    if method == "lbfgs":
        carried = value_and_grad0(z0, args)
    z = z0
    done = np.zeros(n_starts, bool)
    reason = [""] * n_starts
    best = np.full(n_starts, np.inf)
    stall = np.zeros(n_starts, int)
    # the lowest loss each start visited and where: Adam's patience rule stops only after `patience` iterations
    # without improvement, so its last iterate is never its best (|a - 1| from 0.93: returned 0.85, loss 0.15 > 0.07)
    best_seen = np.full(n_starts, np.inf)
    best_z = np.array(z0, dtype=float, copy=True)
    evaluations = np.zeros(n_starts, int)
    hist = {"loss": [], "z": [], "params": [], "grad_norm": [], "evaluations": []}
    bar = _bar(progress, max_iterations)
    it = 0
    for it in range(1, max_iterations + 1):
        z_before = np.asarray(z)
        z, state, value, grad, trials, *carried = step(z, state, jnp.asarray(done), args, *carried)
        value = np.asarray(value)
        gnorm = np.linalg.norm(np.asarray(grad), axis=-1)
        active = ~done
        # L-BFGS: the value at z comes from the previous line search (cached), its trials are counted there;
        # the very first iteration evaluates the start point.  Vmapped starts (S > 1) evaluate every trial in both
        # branches of the line search's cond, for as many trials as the slowest start needs (_programs): counted
        # so (the count was half the simulations run)
        trials = np.asarray(trials)
        if method == "lbfgs" and n_starts > 1:
            trials = np.full_like(trials, 2 * int(np.max(np.where(active, trials, 0))))
        evaluations += np.where(active, trials + (1 if (method == "lbfgs" and it == 1) else 0), 0)
        hist["loss"].append(value)
        hist["z"].append(z_before)
        hist["params"].append(np.stack([np.asarray(p.forward(z_before[:, i])) for i, p in enumerate(space.parameters)], -1))
        hist["grad_norm"].append(gnorm)
        hist["evaluations"].append(evaluations.copy())
        improved = active & np.isfinite(value) & (value < best_seen)
        best_seen = np.where(improved, value, best_seen)
        best_z[improved] = z_before[improved]
        for s in np.nonzero(active)[0]:
            if not np.isfinite(value[s]):
                done[s], reason[s] = True, f"loss is NaN/Inf: {NAN_CAUSE}"
                continue
            if loss_tol is not None and value[s] <= loss_tol:
                done[s], reason[s] = True, f"loss <= loss_tol ({loss_tol:g})"
            elif gnorm[s] <= grad_tol:
                done[s], reason[s] = True, f"|grad| <= grad_tol ({grad_tol:g})"
            else:
                # best * (1 -/+ rtol): a relative improvement also when the best loss is negative
                if value[s] < best[s] * (1 - rtol if best[s] >= 0 else 1 + rtol) or not np.isfinite(best[s]):
                    stall[s] = 0
                else:
                    stall[s] += 1
                    if stall[s] >= patience:
                        done[s], reason[s] = True, f"no relative improvement > {rtol:g} in {patience} iterations"
            best[s] = min(best[s], value[s])
        info = {"loss": value, "params": hist["params"][-1], "done": done.copy()}
        if callback is not None:
            callback(it, info)
        if bar is not None:
            b = int(np.nanargmin(np.where(np.isfinite(value), value, np.inf))) if np.any(np.isfinite(value)) else 0
            post = {"loss": f"{value[b]:.3e}"}
            post.update({n: f"{hist['params'][-1][b, i]:.4g}" for i, n in enumerate(space.names)})
            bar.set_postfix(post, refresh=False)
            bar.update(1)
        if np.all(done):
            break
    if bar is not None:
        bar.close()
    for s in range(n_starts):
        if not done[s]:
            reason[s] = f"max_iterations ({max_iterations}) reached"
    z_final = np.asarray(z)
    # loss of the final iterates (the last recorded loss belongs to the point before the last update)
    final_loss = np.asarray(final_value(jnp.asarray(z_final), args))
    evaluations += 1
    final_params = np.stack([np.asarray(p.forward(z_final[:, i])) for i, p in enumerate(space.parameters)], -1)
    hist["loss"].append(final_loss)
    hist["z"].append(z_final)
    hist["params"].append(final_params)
    hist["grad_norm"].append(np.full(n_starts, np.nan))
    hist["evaluations"].append(evaluations.copy())
    history = {k: np.stack(v) for k, v in hist.items()}
    # each start's result is the best point it visited (the final iterate unless an earlier one was lower)
    earlier = np.isfinite(best_seen) & ~(final_loss <= best_seen)
    if np.any(earlier):
        z_final = np.where(earlier[:, None], best_z, z_final)
        final_loss = np.where(earlier, best_seen, final_loss)
        final_params = np.stack([np.asarray(p.forward(z_final[:, i])) for i, p in enumerate(space.parameters)], -1)
    converged = np.array([r.startswith(("loss <=", "|grad|", "no relative")) for r in reason])  # not "loss is NaN"
    valid = check_results(space, check, final_params, converged, reason)
    b = _best_start(final_loss, valid)
    result = CalibrationResult(
        values={n: float(final_params[b, i]) for i, n in enumerate(space.names)},
        loss=float(final_loss[b]),
        start_values={n: final_params[:, i] for i, n in enumerate(space.names)},
        start_loss=final_loss,
        history=history,
        evaluations=evaluations,
        iterations=it,
        converged=converged,
        reason=reason,
        names=space.names,
        method=method,
        valid=valid,
    )
    _warn_invalid(result, b)
    if history_path is not None:
        save_history(history_path, result)
    return result


def calibrate_curves(model, targets: Mapping[str, np.ndarray], initial=None, *, stages: Sequence[float] = (1.0,),
                     method: str = "lbfgs", kind: str = "relative", weights: Mapping[str, float] | None = None,
                     max_iterations: int = 100, loss_tol: float = 1e-11, progress: bool | None = None, **kwargs):
    """Calibrate a :class:`particlejax.calibrate.scenes.CurveModel` against target curves on ``model.x``.

    ``stages`` is a *horizon continuation*: fractions of the x range fitted in
    turn (e.g. ``(0.35, 1.0)``: first the early part of the curve, where the
    loss is close to convex, then the whole curve from that result).  Long
    bouncing / contact-rich histories have many local minima in which a later
    event is matched with the wrong one (see docs/calibration.md); the early
    window removes them.  Returns ``(result, stage_results)``: ``result`` is the last stage's result with
    ``evaluations`` the total over the stages (a new object: ``stage_results[-1]`` keeps its own count).
    ``initial``: as in :func:`calibrate` (a dict of scalars or (S,) arrays, or a list of dicts), default
    ``model.initial``.  ``history_path`` (in ``kwargs``) receives the history of all stages joined
    (:func:`merge_stages`: ``history/stage`` per row, cumulative ``evaluations``, totals in ``result``), written
    once at the end.

    ``targets`` maps curve names of the model to finite arrays of exactly the shape of ``model.x`` (for a
    :class:`~particlejax.calibrate.targets.TargetCurve` pass ``curve.resample(model.x)``); ``weights``
    (default 1 per curve) must be finite numbers >= 0, not all zero.  Both are checked before anything
    is simulated.
    """
    from particlejax.calibrate.losses import LOSSES, check_weights, curve_weight

    if kind not in LOSSES:
        raise ParameterError(f"kind must be one of {sorted(LOSSES)}; got {kind!r}")
    stages = tuple(float(s) for s in stages)
    if not stages or any(not 0 < s <= 1 for s in stages):
        raise ParameterError(f"stages must be fractions in (0, 1]; got {stages}")
    loss_fn = LOSSES[kind]
    curve_names = sorted(model.units)
    unknown = sorted(set(targets) - set(model.units))
    if unknown:
        raise ParameterError(f"targets {unknown} are not curves of model {model.name!r} (allowed: {curve_names})")
    if not targets:
        raise ParameterError(f"targets must give at least one curve of model {model.name!r} (allowed: {curve_names})")
    check_weights(weights, targets)
    tgt = {k: _checked_target(k, v, model) for k, v in targets.items()}
    curve_w = {k: curve_weight(weights, k) for k in tgt}
    x = np.asarray(model.x, dtype=float)

    def loss(values, window):
        c = model.curves(values)
        return sum(curve_w[k] * loss_fn(c[k], tgt[k], window) for k in tgt)

    def batch_loss(values, window):  # (S,) starts in one program (one neighbour decision per step)
        c = model.curves_batched(values)
        return sum(curve_w[k] * jax.vmap(loss_fn, in_axes=(0, None, None))(c[k], tgt[k], window) for k in tgt)

    if getattr(model, "batch_curves", None) is not None:
        kwargs.setdefault("batch_loss", batch_loss)
    if getattr(model, "check", None) is not None:
        kwargs.setdefault("check", model.check_values)

    # Written once, from all stages: passed on, every stage wrote the same file and only the last one survived
    # (its history and count: stages of 16 + 17 evaluations left a file of 2 rows saying 17).
    history_path = kwargs.pop("history_path", None)
    if history_path is not None:
        check_output_file("history_path", history_path)
    # one start per dict of a list, as calibrate takes it (dict(list) made keys of the first two dicts' items)
    start = dict(_start_dict(model.space, model.initial if initial is None else initial))
    results = []
    for fraction in stages:
        window = jnp.asarray((x <= x[0] + fraction * (x[-1] - x[0]) + 1e-12).astype(float))
        res = calibrate(loss, model.space, start, method=method, max_iterations=max_iterations, loss_tol=loss_tol,
                        progress=progress, loss_args=window, **kwargs)
        results.append(res)
        # the next stage starts from this one's results; a start whose result is not valid (see
        # CalibrationResult.valid) starts again from where it started, which its check passed
        if len(res.start_loss) > 1:
            start = {k: np.where(res.valid, res.start_values[k], np.broadcast_to(np.asarray(start[k], float), res.valid.shape))
                     for k in model.space.names}
        elif res.valid[0]:
            start = res.values
    # a new object: the total was written into the last stage's result, so stage_results[-1].evaluations was the
    # total too (17 read 33)
    final = dataclasses.replace(results[-1], evaluations=np.sum([r.evaluations for r in results], axis=0))
    if history_path is not None:
        save_history(history_path, merge_stages(results))
    return final, results


def merge_stages(results: Sequence[CalibrationResult]) -> CalibrationResult:
    """One result for stages run one after the other (each a :func:`calibrate` of the same S starts).

    The last stage's result (values, loss, start values, converged, reason, valid) with the histories joined:
    ``history["stage"]`` (I,) the stage of each row, ``history["evaluations"]`` cumulative over the stages (a
    stage's rows add the evaluations of the stages before it), ``evaluations`` (S,) and ``iterations`` the totals.
    What :func:`calibrate_curves` and the demo write to their history file; the results are not changed."""
    results = list(results)
    if not results:
        raise ParameterError("merge_stages needs at least one stage result; got none")
    shapes = [r.history["loss"].shape[1] for r in results]
    if len(set(shapes)) != 1:
        raise ParameterError(f"merge_stages: the stages must have the same number of starts; got {shapes}")
    offsets = np.cumsum([np.zeros_like(results[0].evaluations)] + [r.evaluations for r in results[:-1]], axis=0)
    history = {}
    for key in results[0].history:
        parts = [r.history[key] for r in results]
        if key == "evaluations":
            parts = [p + off for p, off in zip(parts, offsets)]
        history[key] = np.concatenate(parts)
    history["stage"] = np.concatenate([np.full(r.history["loss"].shape[0], i) for i, r in enumerate(results)])
    return dataclasses.replace(results[-1], history=history, evaluations=np.sum([r.evaluations for r in results], axis=0),
                               iterations=int(sum(r.iterations for r in results)))


def _checked_target(name: str, values, model) -> jax.Array:
    """A target of :func:`calibrate_curves`: finite numbers of exactly the shape of the model's curves (those
    of ``model.x``), before anything is simulated.  A target one point short was a raw JAX shape error, a
    (N, 1) column broadcast into a wrong loss, a NaN a NaN loss blamed on the simulation."""
    from particlejax.calibrate.targets import TargetCurve

    where, expected = f"targets[{name!r}]", tuple(np.shape(model.x))
    x = np.asarray(model.x, dtype=float)
    on_x = f"model.x ({x.size} points, {x.min():g} .. {x.max():g})" if x.size else "model.x"
    if isinstance(values, TargetCurve):
        raise ParameterError(f"{where} is a TargetCurve; pass its values on model.x: curve.resample(model.x) "
                             f"(linear interpolation; the curve's x must cover {on_x})")
    try:
        arr = np.asarray(values, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{where} must be an array of numbers of shape {expected}, one per point of {on_x}; "
                             f"got {type(values).__name__}") from None
    if arr.shape != expected:
        raise ParameterError(f"{where} has shape {arr.shape}; expected {expected}: one value per point of {on_x}")
    bad = ~np.isfinite(arr)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ParameterError(f"{where} must be finite; got {arr[i]} at index {i} ({int(bad.sum())} non-finite values)")
    return jnp.asarray(values)


def _bar(progress: bool | None, total: int):
    if progress is None:
        progress = sys.stderr.isatty()
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, unit="it", desc="calibrate", dynamic_ncols=True, leave=True)


def save_history(path: str | os.PathLike, result: CalibrationResult, extra: Mapping[str, np.ndarray] | None = None) -> None:
    """Write the optimisation history (and the result) to an HDF5 file.

    Layout: ``history/<loss, z, params, grad_norm, evaluations>`` (attribute ``parameter_names``; a
    :func:`merge_stages` result adds ``history/stage``, each row's stage);
    ``result`` with attributes ``loss``, ``method``, ``iterations``, datasets ``evaluations``, ``start_loss``,
    ``converged``, ``valid``, and the parameters in their own groups: ``result/values`` (one attribute per
    parameter: a parameter named ``loss`` no longer overwrites the loss) and ``result/start_values`` (one (S,)
    dataset per parameter).  ``extra`` arrays go to the file's root."""
    import h5py

    with h5py.File(os.fspath(path), "w") as f:
        g = f.create_group("history")
        for k, v in result.history.items():
            g.create_dataset(k, data=v)
        g.attrs["parameter_names"] = np.array(result.names, dtype="S")
        r = f.create_group("result")
        values = r.create_group("values")
        for n, v in result.values.items():
            values.attrs[n] = v
        starts = r.create_group("start_values")
        for n, v in result.start_values.items():
            starts.create_dataset(n, data=np.asarray(v))
        r.attrs["loss"] = result.loss
        r.attrs["method"] = result.method
        r.attrs["iterations"] = result.iterations
        r.create_dataset("evaluations", data=result.evaluations)
        r.create_dataset("start_loss", data=result.start_loss)
        r.create_dataset("converged", data=np.asarray(result.converged, bool))
        if result.valid is not None:
            r.create_dataset("valid", data=np.asarray(result.valid, bool))
        for k, v in (extra or {}).items():
            f.create_dataset(k, data=np.asarray(v))


def load_history(path: str | os.PathLike) -> dict:
    """Read a :func:`save_history` file: the history arrays, ``names``, and ``result``, a dict with ``values`` and
    ``start_values`` (dicts by parameter), ``loss``, ``method``, ``iterations``, ``evaluations``, ``start_loss``,
    ``converged`` and (when saved) ``valid``.  A file written before the parameters had their own group (values
    as ``result`` attributes next to ``loss``) reads its values from those attributes."""
    import h5py

    with h5py.File(os.fspath(path), "r") as f:
        out = {k: np.asarray(v) for k, v in f["history"].items()}
        out["names"] = [n.decode() for n in f["history"].attrs["parameter_names"]]
        r = f["result"]
        attrs = dict(r.attrs)
        result = {k: attrs[k] for k in ("loss", "method", "iterations") if k in attrs}
        if "values" in r:
            result["values"] = {n: float(v) for n, v in r["values"].attrs.items()}
            result["start_values"] = {n: np.asarray(v) for n, v in r["start_values"].items()}
        else:
            result["values"] = {n: float(attrs[n]) for n in out["names"] if n in attrs}
        for k in ("evaluations", "start_loss", "converged", "valid"):
            if k in r:
                result[k] = np.asarray(r[k])
        out["result"] = result
    return out


def plot_history(result: CalibrationResult, path: str | os.PathLike, truth: Mapping[str, float] | None = None) -> None:
    """Loss vs iteration (log scale; linear when a loss is <= 0) and each parameter's trajectory (every start) as a
    PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    h = result.history
    n_par = len(result.names)
    fig, axes = plt.subplots(1, 1 + n_par, figsize=(4 * (1 + n_par), 3.2))
    it = np.arange(h["loss"].shape[0])
    loss = np.asarray(h["loss"], dtype=np.float64)
    if np.any(loss <= 0):
        # a loss may be <= 0 (loss_tol may be negative): on the log axis such a loss plotted nothing, and the old
        # clamp np.maximum(float32 loss, 1e-300) was itself 0 in float32
        axes[0].plot(it, loss)
    else:
        axes[0].semilogy(it, np.maximum(loss, 1e-300))  # float64: a float64 denormal below 1e-300 stays drawable
    axes[0].set_xlabel("iteration")
    axes[0].set_ylabel("loss")
    axes[0].set_title(f"{result.method}: loss")
    for i, name in enumerate(result.names):
        ax = axes[1 + i]
        ax.plot(it, h["params"][:, :, i])
        if truth is not None and name in truth:
            ax.axhline(float(truth[name]), color="k", ls="--", lw=1, label="true")
            ax.legend()
        ax.set_xlabel("iteration")
        ax.set_title(name)
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=110)
    plt.close(fig)


def plot_fit(x, target_curves: Mapping[str, np.ndarray], fitted: Mapping[str, np.ndarray], path: str | os.PathLike,
             *, initial: Mapping[str, np.ndarray] | None = None, x_label: str = "x", y_labels: Mapping[str, str] | None = None,
             target_x=None) -> None:
    """Fitted curve(s) over the target(s) (and the initial guess) as a PNG, one panel per curve."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    names = list(fitted)
    fig, axes = plt.subplots(1, len(names), figsize=(5 * len(names), 3.5), squeeze=False)
    tx = x if target_x is None else target_x
    for ax, name in zip(axes[0], names):
        ax.plot(tx, target_curves[name], "o", ms=3, color="k", label="target")
        if initial is not None:
            ax.plot(x, initial[name], "--", color="tab:gray", label="initial")
        ax.plot(x, fitted[name], "-", color="tab:red", label="calibrated")
        ax.set_xlabel(x_label)
        ax.set_ylabel((y_labels or {}).get(name, name))
        ax.legend()
    fig.tight_layout()
    fig.savefig(os.fspath(path), dpi=110)
    plt.close(fig)
