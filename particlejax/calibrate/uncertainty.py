"""Uncertainty of calibrated parameters: Gauss-Newton / Laplace approximation at the optimum.

For a least-squares loss ``L = |r(theta)|^2`` with ``m`` residuals and ``p``
parameters, the Laplace approximation of the posterior around the optimum
(flat prior, Gaussian noise of variance ``sigma^2``) has covariance

    Cov = sigma^2 (J^T J)^{-1},   J = dr/dtheta   (Gauss-Newton Hessian / 2),

with ``sigma^2`` estimated as ``|r|^2 / (m_eff - p)`` when not given, ``m_eff`` the residuals that carry
information: a residual that is exactly 0 with an all-zero Jacobian row (a point of weight 0, a masked point
or one outside a stage window) adds nothing to ``|r|^2`` or ``J^T J`` and is not counted.  ``J`` is
computed with ``jax.jacfwd`` (forward mode: p JVPs, cheap for a handful of
parameters) on the relative perturbation ``theta = theta* + delta * scale`` with ``scale = theta*``
(``theta* (1 + delta)``), which keeps ``J^T J`` well conditioned when parameters differ by orders of
magnitude; a parameter exactly 0 uses its bound width (or 1 for unbounded) as ``scale`` instead.
``J^T J`` is then Jacobi-equilibrated (unit diagonal) before it is inverted, so that a parameter
fitted near zero (a tiny column) is not cut off as round-off.  An ill-conditioned equilibrated
``J^T J`` (condition number > 1e12: a parameter without effect, or two that only act together) gives
a ``RuntimeWarning``; a parameter with no effect at all gets an infinite standard error (and NaN correlations).
The correlation matrix is symmetric with a diagonal of exactly 1 (NaN for a parameter without a finite error).
``method="hessian"`` uses the full Hessian of ``0.5 |r|^2`` (``jax.hessian``) instead; where it has a negative
eigenvalue the point is not a minimum: a ``RuntimeWarning``, and a parameter whose variance comes out negative
gets a NaN standard error (and NaN correlations), not the 0 a clipped variance gave.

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
from particlejax.core import ParameterError, check_positive

ILL_CONDITIONED = 1e12
# an eigenvalue of the equilibrated (unit-diagonal) Hessian below -NEGATIVE_CURVATURE: not a minimum (round-off
# of a positive semi-definite J^T J stays ~1e-16)
NEGATIVE_CURVATURE = 1e-10


def informative_rows(residual, jacobian) -> np.ndarray:
    """(m,) bool: the residual rows that carry information, i.e. all but those with a residual of exactly 0 *and*
    an all-zero Jacobian row (weight 0, a masked point): those add nothing to ``|r|^2`` or ``J^T J``, so counting
    them in ``m - p`` made sigma, and every standard error, too small (by sqrt((m_eff - p) / (m - p)))."""
    r = np.ravel(np.asarray(residual, dtype=float))
    jac = np.asarray(jacobian, dtype=float).reshape(r.size, -1)
    return (r != 0) | np.any(jac != 0, axis=1)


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
      method: "gauss_newton" (J^T J via jax.jacfwd) or "hessian" (full Hessian via jax.hessian; see the module
        docstring for a point that is not a minimum).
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
    # which residuals carry information needs J; compiled only when some residual is exactly 0 (else all do)
    jac = np.asarray(jax.jit(jax.jacfwd(r_of_delta))(delta0), dtype=float) if np.any(r == 0) else None
    return laplace_from_jacobian(names, np.asarray(theta, dtype=float), r, jac, sigma=sigma, hessian=h, scale=scale_np)


def laplace_from_jacobian(names, theta, residual, jacobian_rel, *, sigma: float | None = None, hessian=None,
                          scale=None) -> Uncertainty:
    """:func:`laplace` from a residual vector and its Jacobian already computed at the optimum.

    ``jacobian_rel[m, p] = d r_m / d delta_p`` for ``theta = theta* (1 + delta)``, i.e. the
    Jacobian in ``z = log theta`` for log parameters (what
    :func:`particlejax.calibrate.least_squares.levenberg_marquardt` returns for log-transformed
    parameters).  Its last axis must be the ``p`` parameters; the leading ones are those of ``residual``
    (flattened together: residuals (k, l) go with a (k, l, p) Jacobian), refused otherwise (a transposed
    (p, m) Jacobian was reshaped into scrambled numbers).  ``hessian`` ((p, p), of ``0.5 |r|^2`` in delta)
    replaces ``J^T J`` when given; ``jacobian_rel`` may then be None, or given to tell which residuals carry
    information (without it all ``m`` count).  ``sigma`` (finite, > 0) or, by default, ``|r|^2 / (m_eff - p)``
    over the ``m_eff`` informative residuals (:func:`informative_rows`; ``n_residuals`` is ``m_eff``).
    ``scale`` (default ``theta``): the Jacobian is for ``theta* + delta * scale`` instead.
    A Hessian with a negative eigenvalue (not a minimum) gives a ``RuntimeWarning`` and NaN standard errors
    and correlations for the parameters whose variance comes out negative.
    """
    names = list(names)
    theta = np.asarray(theta, dtype=float)
    r = np.ravel(np.asarray(residual, dtype=float))
    m, p = r.size, theta.size
    jac = None
    if jacobian_rel is not None:
        jac = np.asarray(jacobian_rel, dtype=float)
        if p == 1 and jac.size == m:  # one parameter: an (m,) Jacobian is its column
            jac = jac.reshape(m, 1)
        if jac.ndim < 1 or jac.shape[-1] != p or jac.size != m * p:
            raise ParameterError(f"jacobian_rel must have shape (m, p) = ({m}, {p}) (m residuals, the last axis the p "
                                 f"parameters {names}; leading axes are flattened as the residuals are); got shape "
                                 f"{jac.shape}")
        jac = jac.reshape(m, p)
    elif hessian is None:
        raise ParameterError("laplace_from_jacobian needs jacobian_rel (m, p) or hessian (p, p); got neither")
    m_eff = int(np.sum(informative_rows(r, jac))) if jac is not None else m
    if sigma is None:
        if m_eff <= p:
            raise ParameterError(f"need more informative residuals than parameters to estimate the noise; got m={m} "
                                 f"residuals, m_eff={m_eff} of them informative (the others are 0 with a zero Jacobian "
                                 f"row: weight 0), p={p}; give sigma")
        sigma2 = float(np.sum(r**2) / (m_eff - p))
    else:
        check_positive("sigma", sigma)
        sigma2 = float(sigma) ** 2
    if hessian is None:
        h = jac.T @ jac
    else:
        h = np.asarray(hessian, dtype=float)
        if h.shape != (p, p):
            raise ParameterError(f"hessian must have shape (p, p) = ({p}, {p}); got shape {h.shape}")
    d = _equilibration(np.diag(h)) if np.all(np.isfinite(h)) else np.ones(p)
    h = h / np.outer(d, d)
    cond = float(np.linalg.cond(h)) if np.all(np.isfinite(h)) else float("inf")
    if not cond <= ILL_CONDITIONED:
        warnings.warn(f"Laplace uncertainty: J^T J is singular or ill-conditioned (condition number {cond:.3g} > "
                      f"{ILL_CONDITIONED:g}): some parameters {names} are not identifiable from these residuals; "
                      f"their standard errors and correlations are unreliable", RuntimeWarning, stacklevel=2)
    lowest = float(np.min(np.linalg.eigvalsh(0.5 * (h + h.T)))) if np.all(np.isfinite(h)) else 0.0
    if lowest < -NEGATIVE_CURVATURE:
        warnings.warn(f"Laplace uncertainty: not a minimum: the Hessian has negative curvature (lowest eigenvalue "
                      f"{lowest:.3g} of the equilibrated Hessian); the standard errors of parameters with a negative "
                      f"variance are NaN, the others are unreliable; minimise further first", RuntimeWarning,
                      stacklevel=2)
    cov_rel = sigma2 * np.linalg.pinv(h) / np.outer(d, d)
    s = theta if scale is None else np.asarray(scale, dtype=float)
    cov = cov_rel * np.outer(s, s)
    cov = 0.5 * (cov + cov.T)  # pinv of the (round-off) non-symmetric matrix: corr - corr.T was up to 9e-11
    var = np.diag(cov)
    # a negative variance (negative curvature) has no standard error: NaN, not the 0 of a clipped variance;
    # round-off below 0 of a variance ~0 is not that
    negative = (var < 0) & (lowest < -NEGATIVE_CURVATURE)
    std = np.where(negative, np.nan, np.sqrt(np.maximum(var, 0.0)))
    std = np.where(np.diag(h) == 0, np.inf, std)  # no effect at all: unbounded, not "exact"
    with np.errstate(invalid="ignore", divide="ignore"):
        corr = cov / np.outer(std, std)
    # exactly 1 on the diagonal (cov / std^2 was 1 +- 2e-16); a parameter without an error (no effect at all, std
    # inf: its diagonal was 0 and its row 0, "uncorrelated"; or a negative variance, std NaN) has NaN correlations
    undefined = ~np.isfinite(std)
    diagonal = np.diag_indices(p)
    corr[diagonal] = np.where(std > 0, 1.0, corr[diagonal])
    corr[undefined, :] = np.nan
    corr[:, undefined] = np.nan
    return Uncertainty(
        names=names,
        values={n: float(theta[i]) for i, n in enumerate(names)},
        std_errors={n: float(std[i]) for i, n in enumerate(names)},
        covariance=cov,
        correlation=corr,
        sigma=float(np.sqrt(sigma2)),
        n_residuals=m_eff,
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
        p = jac.shape[1]
        d = _equilibration(np.sum(jac**2, axis=0))  # as in laplace_from_jacobian: a near-zero theta* is no round-off
        step = np.linalg.lstsq(jac / d, -r, rcond=None)[0] / d
        m_eff = int(np.sum(informative_rows(r, jac)))  # as in laplace_from_jacobian: weight-0 rows do not count
        sigma2 = float(np.sum(r**2) / max(m_eff - p, 1))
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
