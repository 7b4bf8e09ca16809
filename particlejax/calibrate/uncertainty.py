"""Uncertainty of calibrated parameters: Gauss-Newton / Laplace approximation at the optimum.

For a least-squares loss ``L = |r(theta)|^2`` with ``m`` residuals and ``p``
parameters, the Laplace approximation of the posterior around the optimum
(flat prior, Gaussian noise of variance ``sigma^2``) has covariance

    Cov = sigma^2 (J^T J)^{-1},   J = dr/dtheta   (Gauss-Newton Hessian / 2),

with ``sigma^2`` estimated as ``|r|^2 / (m - p)`` when not given.  ``J`` is
computed with ``jax.jacfwd`` (forward mode: p JVPs, cheap for a handful of
parameters) on the relative perturbation ``theta = theta* + delta * scale`` with ``scale = theta*``
(``theta* (1 + delta)``), which keeps ``J^T J`` well conditioned when parameters differ by orders of
magnitude; a parameter exactly 0 uses its bound width (or 1 for unbounded) as ``scale`` instead.
``J^T J`` is then Jacobi-equilibrated (unit diagonal) before it is inverted, so that a parameter
fitted near zero (a tiny column) is not cut off as round-off.  An ill-conditioned equilibrated
``J^T J`` (condition number > 1e12: a parameter without effect, or two that only act together) gives
a ``RuntimeWarning``; a parameter with no effect at all gets an infinite standard error.
``method="hessian"`` uses the full Hessian of ``0.5 |r|^2`` (``jax.hessian``) instead.

This is a *local* statement: it is meaningful when the loss is smooth near the
optimum (see docs/calibration.md for when DEM losses are).
"""

from __future__ import annotations

import dataclasses
import math
import warnings
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate.spaces import ParameterSpace
from particlejax.core import ParameterError

ILL_CONDITIONED = 1e12


def _equilibration(diagonal) -> np.ndarray:
    """Column scales sqrt(diag(J^T J)) (1 where a column is zero) that make J^T J unit-diagonal.

    Why: ``theta* (1 + delta)`` scales a Jacobian column by the parameter's own value, so a parameter
    fitted near (not at) zero, e.g. 1e-9, had a column 1e9 times smaller than its neighbours;
    ``pinv`` and ``lstsq`` cut it off as round-off (std error 3.5e-21 against the exact 0.025, a
    correlation of +1) and the condition number called the parameters "not identifiable".  On the
    equilibrated matrix both see only how the parameters are correlated (Jacobi scaling, as in
    MINPACK's lmder)."""
    d = np.sqrt(np.maximum(np.asarray(diagonal, dtype=float), 0.0))
    return np.where(d > 0, d, 1.0)


def perturbation_scale(space: ParameterSpace, theta) -> np.ndarray:
    """Scale of the perturbation ``theta + delta * scale``: ``theta`` itself, or at 0 the bound width (else 1)."""
    theta = np.asarray(theta, dtype=float)
    fallback = np.array([p.high - p.low if math.isfinite(p.high - p.low) else 1.0 for p in space.parameters])
    return np.where(theta != 0, theta, np.broadcast_to(fallback, theta.shape))


@dataclasses.dataclass
class Uncertainty:
    """Standard errors and correlations of the parameters (physical units)."""

    names: list[str]
    values: dict[str, float]
    std_errors: dict[str, float]
    covariance: np.ndarray
    correlation: np.ndarray
    sigma: float
    n_residuals: int
    condition_number: float

    def table(self) -> str:
        lines = [f"{'parameter':<20} {'value':>12} {'std_error':>11} {'rel':>9}"]
        for n in self.names:
            v, s = self.values[n], self.std_errors[n]
            lines.append(f"{n:<20} {v:>12.6g} {s:>11.3g} {s / abs(v) if v else float('nan'):>9.2e}")
        lines.append("correlation:")
        for i, n in enumerate(self.names):
            lines.append(f"  {n:<18} " + " ".join(f"{c:+.3f}" for c in self.correlation[i]))
        return "\n".join(lines)


def laplace(residual_fn: Callable[[Mapping[str, jax.Array]], jax.Array], space: ParameterSpace, values: Mapping[str, float],
            *, sigma: float | None = None, method: str = "gauss_newton") -> Uncertainty:
    """Standard errors and correlation matrix of ``values`` (the optimum of ``|residual_fn|^2``).

    Args:
      residual_fn: dict of physical values -> residual vector (pred - target), jittable.
      space: defines the parameter order.
      values: the calibrated parameters.
      sigma: noise standard deviation of one residual; default: estimated from the residuals.
      method: "gauss_newton" (J^T J via jax.jacfwd) or "hessian" (full Hessian via jax.hessian).
    """
    if method not in ("gauss_newton", "hessian"):
        raise ParameterError(f"method must be 'gauss_newton' or 'hessian'; got {method!r}")
    theta = jnp.asarray(space.to_vector(values), dtype=jnp.result_type(float))
    names = space.names
    scale_np = perturbation_scale(space, np.asarray(theta))
    scale = jnp.asarray(scale_np, dtype=theta.dtype)

    def r_of_delta(delta):
        return jnp.ravel(residual_fn(space.to_dict(theta + delta * scale)))

    delta0 = jnp.zeros_like(theta)
    r = np.asarray(jax.jit(r_of_delta)(delta0))
    if method == "gauss_newton":
        jac = np.asarray(jax.jit(jax.jacfwd(r_of_delta))(delta0), dtype=float)
        return laplace_from_jacobian(names, np.asarray(theta, dtype=float), r, jac, sigma=sigma, scale=scale_np)
    h = np.asarray(jax.jit(jax.hessian(lambda d: 0.5 * jnp.sum(r_of_delta(d) ** 2)))(delta0), dtype=float)
    return laplace_from_jacobian(names, np.asarray(theta, dtype=float), r, None, sigma=sigma, hessian=h, scale=scale_np)


def laplace_from_jacobian(names, theta, residual, jacobian_rel, *, sigma: float | None = None, hessian=None,
                          scale=None) -> Uncertainty:
    """:func:`laplace` from a residual vector and its Jacobian already computed at the optimum.

    ``jacobian_rel[m, p] = d r_m / d delta_p`` for ``theta = theta* (1 + delta)``, i.e. the
    Jacobian in ``z = log theta`` for log parameters (what
    :func:`particlejax.calibrate.least_squares.levenberg_marquardt` returns for log-transformed
    parameters).  ``hessian`` (of ``0.5 |r|^2`` in delta) replaces ``J^T J`` when given.
    ``scale`` (default ``theta``): the Jacobian is for ``theta* + delta * scale`` instead.
    """
    names = list(names)
    theta = np.asarray(theta, dtype=float)
    r = np.ravel(np.asarray(residual, dtype=float))
    m, p = r.size, theta.size
    if sigma is None:
        if m <= p:
            raise ParameterError(f"need more residuals than parameters to estimate the noise; got m={m}, p={p}")
        sigma2 = float(np.sum(r**2) / (m - p))
    else:
        if sigma <= 0:
            raise ParameterError(f"sigma must be > 0; got {sigma}")
        sigma2 = float(sigma) ** 2
    if hessian is None:
        jac = np.asarray(jacobian_rel, dtype=float).reshape(m, p)
        h = jac.T @ jac
    else:
        h = np.asarray(hessian, dtype=float)
    d = _equilibration(np.diag(h)) if np.all(np.isfinite(h)) else np.ones(p)
    h = h / np.outer(d, d)
    cond = float(np.linalg.cond(h)) if np.all(np.isfinite(h)) else float("inf")
    if not cond <= ILL_CONDITIONED:
        warnings.warn(f"Laplace uncertainty: J^T J is singular or ill-conditioned (condition number {cond:.3g} > "
                      f"{ILL_CONDITIONED:g}): some parameters {names} are not identifiable from these residuals; "
                      f"their standard errors and correlations are unreliable", RuntimeWarning, stacklevel=2)
    cov_rel = sigma2 * np.linalg.pinv(h) / np.outer(d, d)
    s = theta if scale is None else np.asarray(scale, dtype=float)
    cov = cov_rel * np.outer(s, s)
    std = np.sqrt(np.maximum(np.diag(cov), 0.0))
    std = np.where(np.diag(h) == 0, np.inf, std)  # no effect at all: unbounded, not "exact"
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    return Uncertainty(
        names=names,
        values={n: float(theta[i]) for i, n in enumerate(names)},
        std_errors={n: float(std[i]) for i, n in enumerate(names)},
        covariance=cov,
        correlation=corr,
        sigma=float(np.sqrt(sigma2)),
        n_residuals=m,
        condition_number=cond,
    )


def gauss_newton_refine(residual_fn: Callable[[Mapping[str, jax.Array]], jax.Array], space: ParameterSpace,
                        values: Mapping[str, float], *, iterations: int = 5, tol: float = 0.1) -> tuple[dict[str, float], list[float]]:
    """Polish a calibrated point with Gauss-Newton steps on ``|residual_fn|^2`` until the step is small.

    Why: the Laplace standard errors describe the spread *around the optimum*; an optimiser that
    stopped early (patience / relative-improvement criteria in a long, tilted valley, e.g. the
    strongly correlated e--k_n of the bouncing sphere) leaves the point off the optimum by more
    than those errors.  Each step solves ``J delta = -r`` (least squares, relative coordinates
    theta* (1 + delta), ``jax.jacfwd``: one forward pass with P tangents) with step halving if the
    loss does not drop; it stops when every |step| <= ``tol`` standard errors.  Returns
    ``(values, step_over_std)``: the refined values and max |step| / std error before each step.
    """
    values, _, history = gauss_newton(residual_fn, space, values, iterations=iterations, tol=tol)
    return values, history


def gauss_newton(residual, space, values, *, iterations: int = 6, tol: float = 0.1):
    """Gauss-Newton polish + Laplace errors at the polished point, from *one* compiled program.

    The steps of :func:`gauss_newton_refine` (relative coordinates theta* (1 + delta), step halving
    when the loss does not drop, stop when every |step| <= ``tol`` standard errors); one
    ``jax.jacfwd(..., has_aux=True)`` program returns residual and Jacobian together, so a
    polish followed by the Laplace errors compiles one forward-mode rollout, not four (what
    dominates a short calibration such as the demo).  Returns ``(values, uncertainty,
    step_over_std)``.
    """
    if iterations < 0:
        raise ParameterError(f"iterations must be >= 0; got {iterations}")
    def r_and_j(theta, scale):
        def r_of(delta):
            r = jnp.ravel(residual(space.to_dict(theta + delta * scale)))
            return r, r

        return jax.jacfwd(r_of, has_aux=True)(jnp.zeros_like(theta))

    program = jax.jit(r_and_j)
    theta = np.asarray(space.to_vector(values), dtype=float)

    def evaluate(t):
        s = perturbation_scale(space, t)
        jac, r = program(jnp.asarray(t, jnp.result_type(float)), jnp.asarray(s, jnp.result_type(float)))
        return np.asarray(r, float), np.asarray(jac, float), s

    r, jac, scale = evaluate(theta)
    history = []
    for _ in range(iterations):
        m, p = jac.shape
        d = _equilibration(np.sum(jac**2, axis=0))  # as in laplace_from_jacobian: a near-zero theta* is no round-off
        step = np.linalg.lstsq(jac / d, -r, rcond=None)[0] / d
        sigma2 = float(np.sum(r**2) / max(m - p, 1))
        jtj = (jac / d).T @ (jac / d)
        std = np.sqrt(np.maximum(np.diag(sigma2 * np.linalg.pinv(jtj)) / d**2, 1e-300))
        ratio = float(np.max(np.abs(step) / std))
        history.append(ratio)
        if ratio <= tol:
            break
        base = float(np.sum(r**2))
        for _ in range(6):
            trial = np.where(theta != 0, theta * (1.0 + step), theta + step * scale)
            try:
                space.check(space.to_dict(trial))
                r_t, jac_t, scale_t = evaluate(trial)
                ok = float(np.sum(r_t**2)) < base
            except ParameterError:
                ok = False
            if ok:
                theta, r, jac, scale = trial, r_t, jac_t, scale_t
                break
            step = 0.5 * step
        else:
            break
    unc = laplace_from_jacobian(space.names, theta, r, jac, scale=scale)
    return {n: float(v) for n, v in zip(space.names, theta)}, unc, history
