"""One runner for every method.

A method provides a pure ``step(state, params) -> state`` and a state pytree that
implements the small :class:`RunnableState` protocol below (and, optionally,
``step.advance(state, params, n)``, a fused path for ``n`` steps that the runner
and :func:`rollout` use for each segment: :func:`advance`).  The runner

* advances in chunks of ``lax.scan`` (one compiled program per chunk length),
* saves a frame every ``save_every`` steps (``state.frame()``),
* on neighbour/cell-list overflow (``state.overflowed()``) throws the chunk
  away, reallocates with more capacity (``state.reallocated()``) and **redoes
  the chunk** from its start, so no step ever runs with a list that missed
  contacts,
* checks every ``state.health()`` quantity for NaN/Inf after each chunk and,
  on failure, replays the chunk step by step to name the first bad step,
* writes frames incrementally (H5MD) and a resumable checkpoint each chunk,
* shows a tqdm progress bar on long runs.

:func:`rollout` is the differentiable counterpart: fixed capacity, no host
callbacks, ``jax.checkpoint`` around each saved segment so that reverse-mode
memory grows like the number of frames, not the number of steps.
"""

from __future__ import annotations

import dataclasses
import inspect
import sys
import time as _time
from collections.abc import Callable
from typing import Any, Protocol

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core.precision import require_scope
from particlejax.core.validation import ParameterError, SimulationError, check_integer

Step = Callable[[Any, Any], Any]


class RunnableState(Protocol):
    """What the runner needs from a method's state (all methods pure and jittable except ``reallocated``)."""

    step_count: jax.Array  # int scalar, steps taken since the start of the run
    time: jax.Array  # float scalar, simulated time

    def frame(self) -> dict[str, jax.Array]:
        """Quantities saved every ``save_every`` steps (per-particle arrays, or ``observables/<name>``)."""

    def overflowed(self) -> jax.Array:
        """Sticky bool scalar: a fixed-capacity buffer (neighbour list, cell list) was too small."""

    def reallocated(self, overflowed: "RunnableState | None" = None) -> "RunnableState":
        """Host side: the same physical state with larger buffers, lists rebuilt.

        ``overflowed`` (optional parameter) is the state at the end of the chunk
        that overflowed, so a method can tell which buffer was too small."""

    def health(self) -> dict[str, jax.Array]:
        """Named arrays that must stay finite."""

    def instability_hint(self, params: Any) -> str:
        """A sentence on the likely cause of a blow-up (e.g. dt against the critical step)."""

    # Optional: ``locate_nonfinite(self, quantity) -> str`` names where (node, particle)
    # the first non-finite value of ``quantity`` sits; called on the first bad state.
    # Optional: ``check_params(self, params)`` raises ParameterError for parameters this state cannot run
    # with (a physics term set in ``params`` that the state was built without, a dt above the critical
    # step of these params); :func:`run` calls it before the first step when ``params`` are concrete.
    # Optional: ``with_params(self, params)`` returns this state with what it stores from the parameters it was built
    # or last stepped with (MD: forces, potential energy) recomputed for ``params``; :func:`run` (not on resume) and
    # :func:`rollout` call it first, so a run with other parameters does not start from the old forces.
    # Optional: ``fit_checkpoint(self, shapes)`` returns this state with its grown buffers at the shapes of a
    # checkpoint's leaves (``run(resume=...)``: :func:`particlejax.core.io.read_checkpoint_into`); without it
    # ``reallocated()`` is replayed until the shapes match.
    # Optional: ``health_checks``, a class attribute naming the health entries that are
    # pass/fail flags (finite = pass) rather than physical quantities, so the error
    # says "check failed" instead of "became NaN/Inf".
    # Optional: ``step_checks``, a class attribute naming cheap health entries that :func:`run` evaluates after
    # every step (a pass/fail entry can clear again: checked only at frames, a transient breach passed); every
    # entry is checked at every frame.  A state whose ``fused_steps`` is true (``step.advance`` runs a native
    # kernel, not a scan of ``step``) is checked at frames only.


def advance(step: Step, state, params, n: int):
    """``n`` steps of ``step``: its fused path ``step.advance(state, params, n)`` where it has one
    (``dem.step`` on the native backend runs them in one kernel call), else a ``lax.scan``.

    A method may give its step function an ``advance`` attribute; it must return the state that
    ``n`` calls of the step return."""
    fused = getattr(step, "advance", None)
    if fused is not None:
        return fused(state, params, n)
    return scan_steps(step, state, params, n)


def scan_steps(step: Step, state, params, n: int):
    """``n`` calls of ``step`` in a ``lax.scan`` (the fallback of :func:`advance`, and the plain
    loop of a method's own ``advance``)."""
    return jax.lax.scan(lambda s, _: (step(s, params), None), state, None, length=n)[0]


def _segment(step: Step, state, params, save_every: int):
    state = advance(step, state, params, save_every)
    return state, (state.step_count, state.time, state.frame())


@jax.jit(static_argnums=(0, 3, 4))
def _chunk(step: Step, state, params, n_frames: int, save_every: int):
    """``n_frames`` segments of ``save_every`` steps; the frames are stacked on axis 0, with a per-frame flag:
    a health entry was non-finite at the frame, or one of the state's ``step_checks`` failed at any step of the
    segment (pass/fail checks can clear again: seen only at the chunk's end, a particle that moved more than
    half its radius in one step mid-chunk passed unreported)."""

    def body(s, _):
        return _checked_segment(step, s, params, save_every)

    return jax.lax.scan(body, state, None, length=n_frames)


def _any_bad(health: dict, names=None) -> jax.Array:
    """True where an entry of ``health`` (those in ``names``, default all) holds a non-finite value (traced)."""
    flags = [~jnp.all(jnp.isfinite(v)) for k, v in health.items() if names is None or k in names]
    return jnp.any(jnp.stack(flags)) if flags else jnp.zeros((), bool)


def _checked_segment(step: Step, state, params, save_every: int):
    """:func:`_segment` for :func:`run`: also whether the segment went bad (see :func:`_chunk`).  The state's
    optional ``step_checks`` (cheap pass/fail health entries) are evaluated after every step of a plain scan of
    ``step``; a state whose ``fused_steps`` is true (a native kernel runs the segment) is checked at the
    segment's end only."""
    names = getattr(state, "step_checks", ())
    if names and not getattr(state, "fused_steps", False):
        def body(carry, _):
            s, failed = carry
            s = step(s, params)
            return (s, failed | _any_bad(s.health(), names)), None

        (state, failed), _ = jax.lax.scan(body, (state, jnp.zeros((), bool)), None, length=save_every)
    else:
        state, failed = advance(step, state, params, save_every), jnp.zeros((), bool)
    failed = failed | _any_bad(state.health())
    return state, (state.step_count, state.time, state.frame(), failed)


@jax.jit(static_argnums=(0,))
def _single(step: Step, state, params):
    return step(state, params)


@dataclasses.dataclass
class RunResult:
    """Outcome of :func:`run`: the final state, the frames (host numpy arrays) and counters."""

    state: Any
    frames: dict[str, np.ndarray]
    steps: np.ndarray
    times: np.ndarray
    reallocations: int
    wall_time: float
    compile_time: float


def _first_bad(health: dict[str, jax.Array]) -> str | None:
    for name, value in health.items():
        arr = np.asarray(value)
        if not np.all(np.isfinite(arr)):
            return name
    return None


def _health_ok(state) -> bool:
    return _first_bad(state.health()) is None


def _locate_blowup(step: Step, start, params, n_steps: int) -> tuple[int, str, str, int | None, Any]:
    """Replay a chunk one step at a time: (step, quantity, where) of the first non-finite value, and the step
    and state at which the state first overflowed (None, None if it did not before that).

    ``where`` comes from the bad state's optional ``locate_nonfinite(quantity)``
    (e.g. the lattice node or the particle index), else it is empty."""
    state = start
    overflow_at, overflow_state = None, None
    for _ in range(n_steps):
        state = _single(step, state, params)
        if overflow_at is None and bool(state.overflowed()):
            overflow_at, overflow_state = int(state.step_count), state
        bad = _first_bad(state.health())
        if bad is not None:
            return int(state.step_count), bad, _where(state, bad), overflow_at, overflow_state
    return int(state.step_count), "unknown", "", overflow_at, overflow_state


def _where(state, quantity: str) -> str:
    """" (particle 5 ...)" from the state's optional ``locate_nonfinite``, else ""."""
    locate = getattr(state, "locate_nonfinite", None)
    return f" {locate(quantity)}" if locate is not None else ""


def run(
    step: Step,
    state,
    params,
    n_steps: int,
    *,
    save_every: int = 100,
    frames_per_chunk: int = 10,
    output: Any = None,
    resume: str | None = None,
    progress: bool | None = None,
    max_reallocations: int = 8,
    keep_frames: bool = True,
) -> RunResult:
    """Advance ``state`` by ``n_steps`` steps of ``step`` with ``params``.

    Args:
      step: pure function ``step(state, params) -> state``; must be a stable
        (module-level) function so that compiled chunks are reused.
      state: a :class:`RunnableState` pytree.
      params: pytree of parameters (leaves may be traced by the caller).
      n_steps: total number of steps (a multiple of ``save_every``).
      save_every: steps between saved frames (frame 0 is the initial state).
      frames_per_chunk: frames per compiled chunk (at most); NaN and overflow checks,
        file flushes and checkpoints happen once per chunk.  When the run's frame
        count (``n_steps // save_every``, from step 0) is not a multiple of it, the
        largest divisor of that count down to half of it is used instead (see
        :func:`chunk_length`), so that one compiled program runs the whole run.
      output: an :class:`particlejax.core.io.H5MDWriter` (or anything with
        ``append_frames(steps, times, frames)``, ``write_checkpoint(state)``
        and ``flush()``), or ``None``.
      resume: path of an H5MD file written by an interrupted run with the same
        scene; the run continues from its last checkpoint to ``n_steps`` total.
        Pass ``output=H5MDWriter(path, mode="a")`` to keep appending to it
        (mode "w" would truncate the file before the checkpoint is read).
      progress: show a progress bar; default: only on a TTY for runs longer
        than a few seconds.
      max_reallocations: give up after this many capacity increases.
      keep_frames: keep all frames in memory in the result (turn off for long
        runs that only write to ``output``).

    Raises:
      SimulationError: a ``health()`` quantity became non-finite (or a check failed); the message
        names it and the first bad step.  Every frame before that step is written to ``output``
        (flushed; the checkpoint stays at the start of the failing chunk) and the error's
        ``result`` attribute is the :class:`RunResult` up to there, its ``state`` that checkpoint.
    """
    if progress is not None and not isinstance(progress, (bool, np.bool_)):  # "no" was truthy: a bar
        raise ParameterError(f"progress must be True, False or None (a bar on long interactive runs); got {progress!r}")
    check_run(state, params, n_steps, save_every=save_every, frames_per_chunk=frames_per_chunk,
              max_reallocations=max_reallocations, fresh=resume is None)
    if resume is not None:
        from particlejax.core.io import read_checkpoint_into

        state = read_checkpoint_into(resume, state)
    else:
        state = _with_params(state, params)
    done = int(state.step_count)
    if done > n_steps:
        raise ParameterError(f"the state is already at step {done}, beyond n_steps={n_steps}")
    if (n_steps - done) % save_every:
        raise ParameterError(
            f"the state is at step {done}: the remaining {n_steps - done} steps must be a multiple of "
            f"save_every={save_every} (n_steps counts from step 0 of the run)"
        )

    frames: dict[str, list[np.ndarray]] = {}
    steps_list: list[np.ndarray] = []
    times_list: list[np.ndarray] = []

    def store(steps_arr, times_arr, data, checkpoint=None):
        """A chunk's frames to ``output`` (with ``checkpoint`` as the resume point, if given; flushed) and,
        with ``keep_frames``, to the result."""
        if output is not None:
            output.append_frames(steps_arr, times_arr, data)
            if checkpoint is not None:
                output.write_checkpoint(checkpoint)
            output.flush()
        if keep_frames:
            _collect(frames, data)
            steps_list.append(steps_arr)
            times_list.append(times_arr)

    if resume is None:  # frame 0, after every check: a refused run leaves ``output`` as it was
        # with its checkpoint, so that a run killed in its first chunk can still resume
        store(np.array([done]), np.array([float(state.time)]), _stack_one(state.frame()), checkpoint=state)

    # from the whole run's frame count (n_steps counts from step 0), not the remaining one: a resumed run
    # then continues the uninterrupted run's chunk boundaries (bit-for-bit resume, docs/io.md)
    per_chunk = chunk_length(n_steps // save_every, frames_per_chunk)
    bar = _progress_bar(progress, n_steps, done)
    reallocations = 0
    compile_time = 0.0
    t_start = _time.perf_counter()
    bad_redo = False  # this chunk overflowed with a non-finite health entry and is being redone
    while done < n_steps:
        n_frames = min(per_chunk, (n_steps - done) // save_every)
        start = state
        t0 = _time.perf_counter()
        state, chunk_frames = _chunk(step, start, params, n_frames, save_every)
        jax.block_until_ready(state)
        elapsed = _time.perf_counter() - t0
        overflowed = bool(state.overflowed())
        non_finite = overflowed and _first_bad(state.health()) is not None
        blowup = None  # the replay of a redone chunk that overflowed and went non-finite again
        grow_from = state
        if overflowed and bad_redo and non_finite:
            # NaN coordinates trip the overflow flags too, so a chunk redone with larger buffers that still
            # overflows and is non-finite is replayed step by step: an overflow strictly before the first bad step
            # is a real one (its missed contacts can be what blew up) and is reallocated again, from the state at
            # that overflow; otherwise the chunk blew up and goes on to the report below (with the good frames and
            # .result) rather than being reallocated until max_reallocations and called an overflow.
            blowup = _locate_blowup(step, start, params, n_frames * save_every)
            at, quantity, _, overflow_at, overflow_state = blowup
            if overflow_at is not None and (quantity == "unknown" or overflow_at < at):
                blowup, grow_from = None, overflow_state
            else:
                overflowed = False
        if overflowed:
            # A buffer missed entries somewhere in this chunk: everything after is suspect (a missed contact
            # can itself end in NaN, so a first NaN with an overflow is redone with larger buffers).
            bad_redo = non_finite
            reallocations += 1
            if reallocations > max_reallocations:
                raise SimulationError(
                    f"neighbour/cell list overflowed {reallocations} times around step {done}; "
                    "particles are probably clustering far beyond the initial density (check for a blow-up or a too-large dt)"
                )
            # what the state stored from the overflowed list (MD: the forces of the chunk's first half-kick) is
            # recomputed from the new one (an MD table cut short started the redo with forces missing pairs)
            state = _with_params(_reallocate(start, grow_from), params)
            continue
        frame_steps, frame_times, frame_data, frame_failed = chunk_frames
        host = {k: np.asarray(v) for k, v in frame_data.items()}
        steps_arr = np.asarray(frame_steps).astype(np.int64)
        times_arr = np.asarray(frame_times).astype(np.float64)
        bad = _first_bad(state.health())
        if bad is None and bool(np.any(np.asarray(frame_failed))):
            bad = "a check that failed within the chunk"  # the replay below names it and its step
        if bad is not None:
            at, quantity, where = (blowup or _locate_blowup(step, start, params, n_frames * save_every))[:3]
            what = "check failed" if quantity in getattr(start, "health_checks", ()) else "became NaN/Inf"
            # the chunk's frames before the failing step are sound: keep them (on disk and in the error), so a
            # blow-up late in a chunk does not lose up to frames_per_chunk - 1 good frames; a replay that did not
            # find the bad step ("unknown") keeps none
            good = steps_arr < at if quantity != "unknown" else np.zeros(len(steps_arr), bool)
            if good.any():  # no checkpoint: the last one (the chunk's start) stays the resume point
                store(steps_arr[good], times_arr[good], {k: v[good] for k, v in host.items()})
            error = SimulationError(
                f"{quantity} {what} at step {at}{where} (the chunk started at time {float(start.time):.6g}). "
                f"{start.instability_hint(params)}"
            )
            error.result = _result(start, frames, steps_list, times_list, reallocations, t_start, compile_time)
            raise error
        if compile_time == 0.0:
            compile_time = elapsed
        store(steps_arr, times_arr, host, checkpoint=state)
        bad_redo = False
        done += n_frames * save_every
        if bar is not None:
            bar.update(n_frames * save_every)
    if bar is not None:
        bar.close()
    return _result(state, frames, steps_list, times_list, reallocations, t_start, compile_time)


MAX_STEPS = 2**31 - 1  # the states' step counters are int32


def check_run(state, params, n_steps: int, *, save_every: int = 100, frames_per_chunk: int = 10,
              max_reallocations: int = 8, fresh: bool = True) -> None:
    """The checks :func:`run` makes before it writes anything: the step counts, the state's ``check_params`` on
    concrete ``params``, and (``fresh``: not resumed) a finite initial state.  A caller that opens its output
    itself (``H5MDWriter`` mode "w" truncates an existing file) calls this first."""
    check_integer("n_steps", n_steps, 0)
    check_integer("save_every", save_every, 1)
    # n_steps is the step the run ends at (it counts from step 0, whatever the state's step_count): the int32
    # counter bounds it, not step_count + n_steps (2^31 steps raised a raw OverflowError mid-setup)
    if n_steps > MAX_STEPS:
        raise ParameterError(f"n_steps must be at most 2^31 - 1 = {MAX_STEPS} (the step the run ends at; the step "
                             f"counter is int32); got {n_steps}")
    if n_steps % save_every:
        raise ParameterError(f"n_steps ({n_steps}) must be a multiple of save_every ({save_every})")
    check_integer("frames_per_chunk", frames_per_chunk, 1)
    check_integer("max_reallocations", max_reallocations, 0)
    # a float64 state outside precision("float64"): the methods refuse it while tracing the step, i.e. after run
    # had written frame 0 and a checkpoint (with three truncation warnings); refused here, before anything is written
    if any(isinstance(leaf, jax.Array) and leaf.dtype == jnp.float64 for leaf in jax.tree.leaves(state)):
        require_scope(jnp.float64, "a float64 state",
                      "create the state and run it inside `with particlejax.core.precision('float64'):`")
    check_params = getattr(state, "check_params", None)
    if check_params is not None and not any(isinstance(leaf, jax.core.Tracer) for leaf in jax.tree.leaves(params)):
        check_params(params)  # before anything is written: a refused run leaves ``output`` as it was
    if fresh and not _health_ok(state):
        bad = _first_bad(state.health())
        if bad in getattr(state, "health_checks", ()):  # a pass/fail flag: say where, as a blow-up does
            raise SimulationError(f"initial state fails the {bad} check{_where(state, bad)}")
        raise SimulationError(f"initial state is not finite: {bad} contains NaN or Inf")


def _result(state, frames, steps_list, times_list, reallocations, t_start, compile_time) -> RunResult:
    return RunResult(
        state=state,
        frames={k: np.concatenate(v) for k, v in frames.items()},
        steps=np.concatenate(steps_list) if steps_list else np.zeros(0, int),
        times=np.concatenate(times_list) if times_list else np.zeros(0),
        reallocations=reallocations,
        wall_time=_time.perf_counter() - t_start,
        compile_time=compile_time,
    )


def chunk_length(total_frames: int, frames_per_chunk: int) -> int:
    """Frames per chunk for a run of ``total_frames`` frames: ``frames_per_chunk``, or the largest
    divisor of ``total_frames`` between ``frames_per_chunk / 2`` and it.

    A last, shorter chunk is a second compiled program of the whole chunk (seconds for a DEM or SPH
    step); at most twice as many chunks cost one more host check each (milliseconds).  Without such
    a divisor (e.g. a prime frame count) the run keeps ``frames_per_chunk`` and its remainder chunk."""
    if total_frames <= frames_per_chunk:
        return max(int(total_frames), 1)
    for k in range(int(frames_per_chunk), (int(frames_per_chunk) + 1) // 2 - 1, -1):
        if total_frames % k == 0:
            return k
    return int(frames_per_chunk)


def _reallocate(start, overflowed):
    """``start.reallocated(overflowed=...)`` when the method can use the overflowed state
    (to grow only the buffer that overflowed), else ``start.reallocated()``."""
    if "overflowed" in inspect.signature(start.reallocated).parameters:
        return start.reallocated(overflowed=overflowed)
    return start.reallocated()


def _stack_one(frame: dict[str, jax.Array]) -> dict[str, np.ndarray]:
    return {k: np.asarray(v)[None] for k, v in frame.items()}


def _collect(store: dict[str, list[np.ndarray]], frames: dict[str, np.ndarray]) -> None:
    for k, v in frames.items():
        store.setdefault(k, []).append(v)


def _progress_bar(progress: bool | None, total: int, initial: int):
    if progress is None:
        progress = sys.stderr.isatty() and total - initial >= 20_000
    if not progress:
        return None
    from tqdm.auto import tqdm

    return tqdm(total=total, initial=initial, unit="step", dynamic_ncols=True)


@jax.tree_util.register_dataclass
@dataclasses.dataclass(frozen=True)
class Rollout:
    """Result of :func:`rollout`: final state, stacked frames, and the overflow flag (check it)."""

    state: Any
    frames: Any
    overflowed: jax.Array


def _with_params(state, params):
    """The state's optional ``with_params`` hook: what it stores from its own parameters (MD: the forces its first
    half-kick uses) recomputed for the run's ``params`` (in-graph under grad, so the gradient is that of a
    consistent trajectory)."""
    hook = getattr(state, "with_params", None)
    return state if hook is None else hook(params)


def rollout(step: Step, state, params, n_steps: int, save_every: int = 1, *, checkpoint: bool = True) -> Rollout:
    """Differentiable run of ``n_steps`` steps, usable under ``jax.grad``, ``jax.vmap`` and ``jax.jit``.

    Capacity is fixed (allocate generously before calling); ``result.overflowed``
    is True when any list overflowed, in which case the result is invalid -- call
    :func:`check_rollout` outside the transformation, or mask the loss with it.
    With ``checkpoint=True`` each segment of ``save_every`` steps is rematerialised
    in the backward pass, so memory scales with the number of frames
    (``n_steps / save_every``) rather than the number of steps; choose
    ``save_every ~ sqrt(n_steps)`` for the classic sqrt-N trade.
    """
    check_integer("n_steps", n_steps, 0)
    check_integer("save_every", save_every, 1)
    if n_steps % save_every:
        raise ParameterError(f"n_steps ({n_steps}) must be a multiple of save_every ({save_every})")
    segment = lambda s, p: _segment(step, s, p, save_every)  # noqa: E731
    if checkpoint:
        segment = jax.checkpoint(segment)
    state = _with_params(state, params)

    def body(s, _):
        return segment(s, params)

    final, (_, _, frames) = jax.lax.scan(body, state, None, length=n_steps // save_every)
    return Rollout(final, frames, final.overflowed())


def check_rollout(result: Rollout) -> Rollout:
    """Raise :class:`SimulationError` if a (concrete) rollout overflowed or went non-finite."""
    flags = np.asarray(result.overflowed)
    if np.any(flags):
        raise SimulationError(
            f"rollout overflowed its neighbour capacity in {int(flags.sum())} of {flags.size} runs; "
            "allocate more capacity (e.g. state.reallocated()) before differentiating"
        )
    bad = _first_bad(result.state.health())
    if bad is not None:
        raise SimulationError(f"rollout produced NaN/Inf in {bad}")
    return result
