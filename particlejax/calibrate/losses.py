"""Losses between simulated and target curves (all differentiable, all jit/vmap-safe).

* :func:`mse` -- mean squared error, optionally weighted per point;
* :func:`relative_mse` -- MSE divided by the target's mean square, so curves in
  different units (a height in m, a stress in kPa) can be added;
* :func:`curve_loss` -- interpolate a simulated curve onto a :class:`TargetCurve`'s x and compare;
* :func:`multi_curve_loss` -- weighted sum of several curve losses.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

import jax.numpy as jnp
import numpy as np

from particlejax.calibrate.targets import TargetCurve, interpolate
from particlejax.core import ParameterError


def mse(prediction, target, weight=None):
    """``sum w (p - t)^2 / sum w`` (``w = 1`` by default)."""
    r = jnp.asarray(prediction) - jnp.asarray(target)
    if weight is None:
        return jnp.mean(r * r)
    w = jnp.asarray(weight)
    return jnp.sum(w * r * r) / jnp.sum(w)


def relative_mse(prediction, target, weight=None):
    """MSE normalised by the target's (weighted) mean square: dimensionless, 1 for a zero prediction."""
    t = jnp.asarray(target)
    scale = mse(jnp.zeros_like(t), t, weight)
    return mse(prediction, t, weight) / jnp.where(scale > 0, scale, 1.0)


LOSSES = {"mse": mse, "relative": relative_mse}


def residuals(prediction, target, weight=None, *, relative: bool = False):
    """Residual vector ``sqrt(w) (p - t)`` (divided by the target's rms when ``relative``); for Gauss-Newton."""
    t = jnp.asarray(target)
    r = jnp.asarray(prediction) - t
    if weight is not None:
        r = r * jnp.sqrt(jnp.asarray(weight))
    if relative:
        r = r / jnp.sqrt(jnp.maximum(jnp.mean(t * t), 1e-300))
    return r


def curve_loss(x_sim, y_sim, target: TargetCurve, kind: str = "mse"):
    """Loss of the simulated curve ``(x_sim, y_sim)`` against ``target`` at the target's abscissae."""
    if kind not in LOSSES:
        raise ParameterError(f"loss kind must be one of {sorted(LOSSES)}; got {kind!r}")
    prediction = interpolate(x_sim, y_sim, target.x)
    return LOSSES[kind](prediction, target.y, target.weight)


def check_weights(weights: Mapping[str, float] | None, targets: Mapping) -> None:
    """Refuse curve weights that name no target curve (a misspelt name would silently weigh nothing)."""
    unknown = sorted(set(weights or {}) - set(targets))
    if unknown:
        raise ParameterError(f"weights {unknown} name no target curve (allowed: {sorted(targets)})")


def multi_curve_loss(predictions: Mapping[str, jnp.ndarray], targets: Mapping[str, TargetCurve],
                     weights: Mapping[str, float] | None = None, kind: str = "relative"):
    """``sum_c w_c loss(pred_c, target_c)`` over curves given *at the targets' x* (default: relative MSE)."""
    if kind not in LOSSES:
        raise ParameterError(f"loss kind must be one of {sorted(LOSSES)}; got {kind!r}")
    missing = [k for k in targets if k not in predictions]
    if missing:
        raise ParameterError(f"predictions missing for target curves {missing}")
    check_weights(weights, targets)
    total = 0.0
    for name, tgt in targets.items():
        w = 1.0 if weights is None else float(weights.get(name, 1.0))
        total = total + w * LOSSES[kind](predictions[name], tgt.y, tgt.weight)
    return total


def parameter_error(estimate: Mapping[str, float], truth: Mapping[str, float]) -> float:
    """Largest relative error over the parameters (the recovery tests' metric)."""
    return max(abs(float(np.asarray(estimate[k])) - float(truth[k])) / abs(float(truth[k])) for k in truth)


def stack_residuals(parts: Sequence[jnp.ndarray]) -> jnp.ndarray:
    return jnp.concatenate([jnp.ravel(p) for p in parts])
