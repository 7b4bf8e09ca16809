"""Levenberg-Marquardt (damped Gauss-Newton) on a residual vector, one compiled program.

For curve fits with a handful of parameters the loss is a sum of squares,
``L = |r(theta)|^2``, and Gauss-Newton uses its structure: one forward-mode
Jacobian (``jax.jacfwd``: P tangents, cheap for P <= ~5) per iteration gives
both the residual and ``J``, and the step solves ``(J^T J + lambda D) dz = -J^T r``.
On smooth 1-3 parameter problems it converges in a few iterations (quadratically
near a zero-residual optimum) where L-BFGS needs tens of line-search trials.

The iteration runs in the unconstrained ``z`` of the :class:`ParameterSpace`
(log / logistic transforms), so every iterate is valid.  The Jacobian it returns is
converted from ``z`` to the perturbation ``theta* + delta * scale`` (``scale`` =
:func:`~particlejax.calibrate.uncertainty.perturbation_scale`: theta* itself unless 0)
that :func:`particlejax.calibrate.uncertainty.laplace_from_jacobian` takes, column
``p`` times ``scale_p / (dtheta_p/dz_p)`` (1 for ``log`` parameters), so the Laplace
errors at the optimum come without another compilation, for every transform (the
raw ``dr/dz`` gave wrong errors for ``linear``, ``logit`` and ``log_logit`` ones).

Only *one* function is compiled (``r`` and ``J`` together, via
``jax.jacfwd(..., has_aux=True)``); trial points are evaluated with it too.
That matters in the test suite, where compilation dominates.
"""

from __future__ import annotations

from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate.optimize import (NAN_CAUSE, CalibrationResult, _warn_invalid, check_results, check_setting,
                                           check_starts, one_start)
from particlejax.calibrate.spaces import ParameterSpace
from particlejax.core import ParameterError, check_integer


def residual_and_jacobian(residual_fn: Callable[[Mapping[str, jax.Array]], jax.Array], space: ParameterSpace):
    """Jitted ``z -> (r(z), J(z) = dr/dz)`` for the unconstrained vector ``z`` of ``space``."""

    def r_of_z(z):
        r = jnp.ravel(residual_fn(space.forward(z)))
        return r, r

    jac = jax.jacfwd(r_of_z, has_aux=True)

    @jax.jit
    def both(z):
        j, r = jac(z)
        return r, j

    return both


def levenberg_marquardt(
    residual_fn: Callable[[Mapping[str, jax.Array]], jax.Array],
    space: ParameterSpace,
    initial: Mapping[str, float],
    *,
    max_iterations: int = 30,
    xtol: float = 1e-7,
    ftol: float = 1e-12,
    max_step: float = 1.0,
    damping: float = 1e-3,
    callback: Callable[[int, dict], None] | None = None,
    check: Callable[[Mapping[str, float]], None] | None = None,
):
    """Minimise ``|residual_fn(values)|^2`` from ``initial``; returns ``(CalibrationResult, r, J)`` at the optimum,
    ``J[m, p] = dr_m / d delta_p`` for ``theta = theta* + delta * perturbation_scale(space, theta*)`` (the
    Jacobian :func:`~particlejax.calibrate.uncertainty.laplace_from_jacobian` takes; module doc).

    Args:
      residual_fn: jittable dict of physical values -> residual vector (e.g. ``(pred - target) / scale``).
      initial: one starting point, a dict with a number for every parameter of ``space``.
      max_iterations: cap on the trial steps (accepted + rejected), each one evaluation.
      xtol: stop when the largest |dz| of an accepted step is below it (relative change for log parameters);
        finite, >= 0 (0: off).
      ftol: stop when the loss drops below it (absolute) or changes by less than ``ftol`` relative; finite, >= 0.
      max_step: largest |dz| per step (trust region in z: 1 = a factor e for a log parameter).
      damping: initial Marquardt lambda (scaled by diag J^T J), finite and > 0; x10 on a rejected step, /10 on an
        accepted one.
    Each evaluation of the residual and its Jacobian is one forward simulation with P tangents; ``evaluations``
    is 1 (the start) + the trial steps evaluated, accepted or rejected, and ``iterations`` the trial steps.  The
    history holds one row per point the iteration stood at (the start and each accepted step); its
    ``evaluations`` column is cumulative as in :func:`particlejax.calibrate.optimize.calibrate`: a row counts
    the evaluations up to leaving its point (the point's own, the trials rejected there and the accepted one),
    so the last row holds the total.  ``check``: as in :func:`particlejax.calibrate.optimize.calibrate` (the
    start must pass it; a result that fails it, or leaves the space's bounds, is flagged in ``valid``).
    """
    check_integer("max_iterations", max_iterations, 1)
    if not max_step > 0:
        raise ParameterError(f"max_step must be > 0; got {max_step}")
    # damping 0 never grows on a rejected step (0 * 10), so it looped to max_iterations; < 0 made the matrix singular
    check_setting("damping", damping, 0.0, inclusive=False)
    check_setting("xtol", xtol, 0.0)
    check_setting("ftol", ftol, 0.0)
    start = one_start(space, initial, "initial", "levenberg_marquardt runs one start")
    if check is not None:
        check_starts(check, [start])
    both = residual_and_jacobian(residual_fn, space)
    z = np.asarray(space.inverse(start), dtype=float)
    space.check_movable(z)
    dtype = jnp.result_type(float)

    def evaluate(zz):
        r, j = both(jnp.asarray(zz, dtype))
        return np.asarray(r, float), np.asarray(j, float)

    r, j = evaluate(z)
    if r.size == 0:  # an empty residual "converged" at the start (loss 0)
        raise ParameterError("residual_fn must return at least one residual; got an empty vector")
    loss = float(r @ r)
    lam = damping
    hist = {"loss": [loss], "z": [z.copy()], "grad_norm": [float(np.linalg.norm(2 * j.T @ r))], "evaluations": [None]}
    reason, trials = f"max_iterations ({max_iterations}) reached", 0
    for it in range(1, max_iterations + 1):
        if not np.isfinite(loss):
            reason = f"residual is NaN/Inf at the start point: {NAN_CAUSE} (or the target it is measured against holds NaN)"
            break
        if loss <= ftol:
            reason = f"loss <= ftol ({ftol:g})"
            break
        jtj = j.T @ j
        g = j.T @ r
        d = np.diag(np.maximum(np.diag(jtj), 1e-300))
        step = -np.linalg.solve(jtj + lam * d, g)
        big = np.max(np.abs(step))
        if big > max_step:
            step *= max_step / big
        r_new, j_new = evaluate(z + step)
        trials += 1
        loss_new = float(r_new @ r_new) if np.all(np.isfinite(r_new)) else np.inf
        if loss_new < loss:
            z, r, j = z + step, r_new, j_new
            improvement = (loss - loss_new) / max(loss, 1e-300)
            loss = loss_new
            lam = max(lam / 10.0, 1e-12)
            hist["evaluations"][-1] = 1 + trials  # the point left: the start's evaluation and every trial so far
            hist["loss"].append(loss)
            hist["z"].append(z.copy())
            hist["grad_norm"].append(float(np.linalg.norm(2 * j.T @ r)))
            hist["evaluations"].append(None)
            if callback is not None:
                callback(it, {"loss": loss, "params": {k: float(v) for k, v in space.forward(jnp.asarray(z)).items()}})
            if np.max(np.abs(step)) < xtol:
                reason = f"step < xtol ({xtol:g})"
                break
            if improvement < ftol or loss <= ftol:
                reason = f"loss converged (ftol {ftol:g})"
                break
        else:
            lam *= 10.0
            if lam > 1e12:
                # every direction tried raises the loss: at the optimum to the precision of the residuals
                # (float32: ~1e-7 relative), or at a kink of a non-smooth loss
                reason = "no downhill step (lambda > 1e12): optimum to the residuals' precision, or a kink"
                break
    zs = np.stack(hist["z"])
    params = np.stack([np.asarray(p.forward(zs[:, i])) for i, p in enumerate(space.parameters)], -1)
    # the start point plus one evaluation per trial actually evaluated (accepted or rejected); a stop before the
    # first trial (NaN or converged start) evaluated the start only
    evaluations = 1 + trials
    hist["evaluations"][-1] = evaluations
    history = {"loss": np.asarray(hist["loss"])[:, None], "z": zs[:, None, :], "params": params[:, None, :],
               "grad_norm": np.asarray(hist["grad_norm"])[:, None],
               "evaluations": np.asarray(hist["evaluations"], int)[:, None]}
    values = {k: float(v) for k, v in zip(space.names, params[-1])}
    converged, reasons = np.array([not reason.startswith(("max_iter", "residual is NaN"))]), [reason]
    valid = check_results(space, check, params[-1:], converged, reasons)
    result = CalibrationResult(
        values=values, loss=loss, start_values={k: np.array([v]) for k, v in values.items()}, start_loss=np.array([loss]),
        history=history, evaluations=np.array([evaluations]), iterations=trials,
        converged=converged, reason=reasons, names=space.names, method="levenberg_marquardt", valid=valid,
    )
    _warn_invalid(result, 0)
    return result, r, _jacobian_for_laplace(space, zs[-1], params[-1], j)


def _jacobian_for_laplace(space: ParameterSpace, z, theta, jac_z):
    """``dr/dz`` -> ``dr/d delta`` for ``theta* + delta * scale``: column p times ``scale_p / (dtheta_p/dz_p)``
    (a parameter pinned at a logistic bound, dtheta/dz = 0, gets a NaN column: no local information)."""
    from particlejax.calibrate.uncertainty import perturbation_scale  # noqa: PLC0415 - uncertainty imports optimize

    slope = np.array([float(jax.grad(lambda zz, p=p: p.forward(zz))(jnp.asarray(z[i], float)))
                      for i, p in enumerate(space.parameters)])
    scale = perturbation_scale(space, theta)
    factor = np.where(slope != 0, scale / np.where(slope != 0, slope, 1.0), np.nan)
    return jac_z * factor
