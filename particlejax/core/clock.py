"""The simulated clock: ``time + dt`` per step as a compensated (Kahan) sum.

Why: every method advances its clock one step at a time.  A plain float32 ``time + dt``
rounds at each add, and the rounding errors pile up: 2e6 steps of dt = 5e-7 (one second
of a typical DEM run) ended at t = 0.98136, 1.9 % early, and 1e6 steps of 0.01 at 9865.2
instead of 1e4.  The saved frame times and every curve drawn against them were that far
off.  Kahan's compensated sum (Kahan 1965; Higham, *Accuracy and Stability of Numerical
Algorithms*, section 4.3) carries the lost low-order part in a second number
(``time_error``), so the clock stays within about one rounding of ``sum(dt)`` however long
the run is.  XLA does not reassociate floating-point adds, so the compensation is kept as
written (checked by tests/test_clock.py on the compiled step).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp


def advance(time: jax.Array, time_error: jax.Array | None, dt) -> tuple[jax.Array, jax.Array | None]:
    """``(time + dt, new error)`` by Kahan's compensated sum; ``time_error=None`` (a state built by hand
    without the compensation leaf) falls back to the plain add."""
    if time_error is None:
        return time + dt, None
    y = jnp.asarray(dt, time.dtype) - time_error
    new_time = time + y
    return new_time, (new_time - time) - y


def advance_repeated(time: jax.Array, time_error: jax.Array | None, dt, steps: int):
    """:func:`advance` applied ``steps`` times, rounding as ``steps`` single steps do (a kernel that runs
    several steps in one call must land on the clock the stepped reference reaches)."""
    if steps <= 32:  # unrolled: XLA fuses the chain into one loop
        for _ in range(steps):
            time, time_error = advance(time, time_error, dt)
        return time, time_error
    return jax.lax.fori_loop(0, steps, lambda _, c: advance(c[0], c[1], dt), (time, time_error))
