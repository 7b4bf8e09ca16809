"""Lennard-Jones epsilon and sigma from ensemble averages (energy and pressure), with fluctuation gradients.

Observables are canonical (NVT) averages at a fixed *physical* temperature ``T``
and number density ``rho``; the parameters are ``epsilon`` (well depth, in
kelvin: energies are in units of k_B) and ``sigma`` (in angstrom).  For a
configuration ``R`` of N particles in the box of volume V:

    u(R)  = (U(R) + U_tail) / N                         potential energy per particle
    p(R)  = rho T + W(R) / (3 V) + p_tail               virial pressure (kinetic part exact: rho k_B T)

with ``U`` the pair sum truncated at a cut-off ``r_c`` that is fixed in *physical*
units and the analytic long-range corrections (Allen & Tildesley eq. 2.144-2.145,
:func:`particlejax.md.tail_corrections`).  Fixing ``r_c`` physically (instead of
``r_c = 3 sigma``) keeps ``U(R; theta)`` smooth in ``theta``: a cut-off that moves
with sigma would put a delta function (the energy jump at r_c) into dU/dsigma.
At the true sigma, ``r_c = 3 sigma`` reproduces NIST's *potential* (truncated at
3 sigma plus long-range corrections) but not NIST's *ensemble*: the averages here are
plain MD means, and MD with truncated forces samples ``exp(-U_shift / T)`` (see
:func:`observables`), while NIST's Monte Carlo samples ``exp(-U_trunc / T)``.  No
reweighting is done (docs/md.md reweights each sample by ``exp(-U(r_c) N_within / T)``
to compare with NIST in its verification), so a fit to NIST data carries that
systematic offset (measured at N = 108, r_c = 2.5 sigma, rho* = 0.86, T* = 0.85:
<u>_NIST - <u>_MD = -0.37 +- 0.10 K, <p>_NIST - <p>_MD = -0.062 +- 0.016 K/A^3, i.e.
1.9% of p, each ~4 of its standard errors from zero; docs/calibration.md, "MD").

Gradients: ensemble averages over long chaotic trajectories cannot be
differentiated through the trajectory (the adjoint grows exponentially with
the Lyapunov time; short fixed-seed rollouts give a biased, noisy estimate).
The canonical average ``<A> = int A e^{-U/T} / Z`` has the exact derivative

    d<A>/dtheta = <dA/dtheta> - (1/T) (<A dU/dtheta> - <A><dU/dtheta>)

(fluctuation / reweighting formula), a *static* average over configurations
sampled at the current parameters.  ``dA/dtheta`` and ``dU/dtheta`` at fixed
``R`` come from ``jax.jacfwd`` of the energy and virial.  It is the derivative of
the reweighted estimate ``sum_k A_k w_k / sum_k w_k``,
``w_k = exp(-(U_k(theta) - U_k(theta_0)) / T)``, at ``theta_0`` (tested against
central differences of that estimate in float64).

Sampling: BAOAB Langevin (``particlejax.md``) at ``kT = T``, with the time step and friction
scaled by the LJ time ``sigma sqrt(m/epsilon)`` of the current parameters (0.31 code units for
argon's 3.405 A and 119.8 K at m = 1); all pairs (no neighbour
list: no capacity overflow whatever the parameters, and one compiled sampler for
every density because the box is a state leaf).  Calibration: Gauss-Newton on the
residuals ``(<A>(theta) - A_target) / s_A`` with the fluctuation Jacobian, in
``z = log theta``, with a trust region (:func:`gauss_newton_ensemble`).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_integer, check_positive, check_range

K_B = 1.380649e-23  # J/K
AVOGADRO = 6.02214076e23
# 1 K/A^3 (energy in units of k_B per cubic angstrom) in MPa
PRESSURE_MPA_PER_K_A3 = K_B * 1e30 / 1e6
# 1 K per particle in kJ/mol
ENERGY_KJMOL_PER_K = K_B * AVOGADRO / 1e3
ARGON = {"epsilon": 119.8, "sigma": 3.405}  # K, angstrom (Michels et al.; the textbook argon LJ parameters)
NAMES = ("epsilon", "sigma")


@dataclasses.dataclass(frozen=True)
class StatePoint:
    """A physical state point: temperature [K] and number density [1/A^3]."""

    temperature: float
    density: float

    def __post_init__(self):
        check_positive("temperature", self.temperature)
        check_positive("density", self.density)


@dataclasses.dataclass(frozen=True)
class LJSystem:
    """N particles, a physical cut-off ``r_cut`` [A] (truncated, with long-range corrections) and the sampler settings.

    ``dt_reduced``: Langevin time step in LJ time units ``sigma sqrt(m / epsilon)`` of the current parameters;
    ``gamma_reduced``: Langevin friction in the same units.  Every sampling call first runs ``melt_steps`` at
    ``kT = melt_temperature * epsilon`` (at least T) and then equilibrates at T (see :class:`Sampler`).
    """

    n_particles: int = 108
    r_cut: float = 2.5 * ARGON["sigma"]
    dt_reduced: float = 0.005
    gamma_reduced: float = 1.0
    mass: float = 1.0
    melt_temperature: float = 2.0
    melt_steps: int = 200

    def __post_init__(self):
        check_integer("n_particles", self.n_particles, 4)
        check_integer("melt_steps", self.melt_steps, 0)
        for name in ("r_cut", "dt_reduced", "gamma_reduced", "mass", "melt_temperature"):
            check_positive(name, getattr(self, name))

    def box(self, point: StatePoint) -> float:
        edge = (self.n_particles / point.density) ** (1.0 / 3.0)
        if edge < 2.0 * self.r_cut:
            raise ParameterError(
                f"box edge (N / rho)^(1/3) = {edge:.4g} A must be >= 2 r_cut = {2 * self.r_cut:.4g} A (minimum image) for "
                f"N = {self.n_particles} at density {point.density:.4g} /A^3: use more particles or a shorter cut-off")
        return edge


def _md_params(system: LJSystem, epsilon, sigma, temperature, dt, gamma):
    from particlejax import md

    lj = md.LennardJones(jnp.reshape(jnp.asarray(epsilon), (1, 1)), jnp.reshape(jnp.asarray(sigma), (1, 1)))
    cutoff = md.Cutoff(float(system.r_cut), "truncate", tail_correction=True)
    f = jnp.result_type(epsilon, sigma, jnp.zeros(()).dtype)
    return md.MDParams((lj,), jnp.asarray(dt, f), jnp.asarray(temperature, f), jnp.asarray(gamma, f), jnp.asarray(0.5, f),
                       cutoff, "langevin", 3)


def observables(R, box, log_theta, system: LJSystem, temperature: float):
    """(U_sampled, u, p) of one configuration at parameters ``exp(log_theta) = (epsilon, sigma)``; traceable.

    ``U_sampled`` is the potential whose Boltzmann weight MD samples: the truncated-and-*shifted* pair
    sum.  MD with truncated forces never feels the energy jump at r_c (it would be an impulsive force), so
    it conserves, and a thermostat samples, exp(-U_shift / T), not exp(-U_trunc / T); the two differ by
    n_pairs(R) phi(r_c), whose theta-derivative correlates with the observables (measured: using U_trunc
    biased d<p>/dlog sigma by +85% against secants of independent runs).  ``u`` is the truncated energy plus
    the long-range correction (NIST's definition).
    """
    from particlejax import md

    eps, sig = jnp.exp(log_theta[0]), jnp.exp(log_theta[1])
    params = _md_params(system, eps, sig, temperature, 1.0, 1.0)
    n = R.shape[0]
    idx = md.brute_force_idx(n)
    species = jnp.zeros(n, jnp.int32)
    box = jnp.broadcast_to(jnp.asarray(box, R.dtype), (3,))
    _, energy, virial = md.forces_energy_virial(R, idx, box, species, params, 1)
    shifted = dataclasses.replace(params, cutoff=md.Cutoff(float(system.r_cut), "shift"))
    u_sampled = md.energy(R, idx, box, species, shifted, 1)
    volume = jnp.prod(box)
    e_tail, p_tail = md.tail_corrections(params.terms, params.cutoff, jnp.asarray([float(n)], R.dtype), volume)
    u = (energy + e_tail) / n
    p = n * temperature / volume + virial / (3.0 * volume) + p_tail
    return u_sampled, u, p


def _per_sample(system: LJSystem, temperature: float):
    def with_jac(R, box, z):
        vals = observables(R, box, z, system, temperature)
        jac = jax.jacfwd(lambda zz: jnp.stack(observables(R, box, zz, system, temperature)))(z)
        return jnp.stack(vals), jac  # (3,), (3, 2): rows U, u, p; columns d/dlog eps, d/dlog sigma

    return with_jac


@functools.partial(jax.jit, static_argnums=(3, 4))
def fluctuation_average(samples, box, z, system: LJSystem, temperature: float):
    """Ensemble averages of (u, p) over ``samples`` (K, N, 3) and their derivatives d/d(log eps, log sigma).

    Returns ``(mean (2,), jacobian (2, 2), per_sample (K, 2))``: the fluctuation formula
    ``d<A>/dz = <dA/dz> - (<A dU/dz> - <A><dU/dz>) / T``.
    """
    mean, contributions, A = _fluctuation_terms(samples, box, z, system, temperature)
    return mean, jnp.mean(contributions, 0), A


def _fluctuation_terms(samples, box, z, system: LJSystem, temperature: float):
    """(mean (2,), per-sample Jacobian contributions (K, 2, 2), per-sample (u, p) (K, 2)).

    The contributions ``dA_k - (A_k - <A>)(dU_k - <dU>) / T`` average to the fluctuation Jacobian.  The
    covariance is formed from centred values (two passes): ``<A dU> - <A><dU>`` in float32 cancels
    (|<A dU>| is ~10^3 times the covariance for u and the extensive dU/dlog sigma).
    """
    vals, jac = jax.vmap(_per_sample(system, temperature), in_axes=(0, None, None))(samples, box, z)
    A = vals[:, 1:]  # (K, 2): u, p
    dA = jac[:, 1:, :]  # (K, 2, 2)
    dU = jac[:, 0, :]  # (K, 2)
    mean = jnp.mean(A, 0)
    centred = (A - mean)[:, :, None] * (dU - jnp.mean(dU, 0))[:, None, :]
    return mean, dA - centred / temperature, A


def fluctuation_jacobian_error(samples, box, z, system: LJSystem, temperature: float, blocks: int = 10) -> np.ndarray:
    """Standard error (2, 2) of :func:`fluctuation_average`'s Jacobian from ``blocks`` block averages of its
    per-sample contributions (consecutive samples are correlated; blocks of ~1 LJ time or longer).

    The sigma column is the noisy one: dU/dlog sigma = -W (the virial), and the covariance of u or p with
    W is a small difference of extensive fluctuations (measured: the scatter of six independent 400-sample
    estimates, N = 108, rho* = 0.86, T* = 0.85, is 25% of d<u>/dlog sigma and 57% of d<p>/dlog sigma,
    against 3% and 25% for the epsilon column).
    """
    _, contributions, _ = jax.jit(_fluctuation_terms, static_argnums=(3, 4))(samples, box, z, system, temperature)
    c = np.asarray(contributions, float)
    return block_error(c.reshape(c.shape[0], -1), blocks).reshape(2, 2)


def reweighted_average(samples, box, z, z0, system: LJSystem, temperature: float):
    """``sum_k A_k(z) w_k / sum_k w_k`` with ``w_k = exp(-(U_k(z) - U_k(z0)) / T)``: (u, p) at ``z`` from samples at ``z0``.

    Its derivative at ``z = z0`` is :func:`fluctuation_average`'s Jacobian (the test of the estimator).
    """
    def one(R):
        U, u, p = observables(R, box, z, system, temperature)
        U0, _, _ = observables(R, box, z0, system, temperature)
        return jnp.stack([u, p]), -(U - U0) / temperature

    A, logw = jax.vmap(one)(samples)
    w = jax.nn.softmax(logw)
    return jnp.sum(w[:, None] * A, 0)


BLOCKS = 10  # block averages behind the MD standard errors of gauss_newton_ensemble (so n_samples >= BLOCKS)


def block_error(series, blocks: int = BLOCKS) -> np.ndarray:
    """Standard error of the mean of each column of ``series`` (K, C) from ``blocks`` block averages.

    ``blocks`` must be an integer in [2, K] (one block has no scatter; more blocks than samples leave
    empty blocks: NaN).  The blocks have ``K // blocks`` samples each; the last ``K % blocks`` are unused.
    """
    series = np.asarray(series, float)
    check_integer("blocks", blocks, 2)
    if blocks > series.shape[0]:
        raise ParameterError(f"blocks must be in [2, number of samples = {series.shape[0]}]; got {blocks}")
    k = (series.shape[0] // blocks) * blocks
    b = series[:k].reshape(blocks, -1, series.shape[1]).mean(1)
    return b.std(0, ddof=1) / math.sqrt(blocks)


class Sampler:
    """NVT configurations of the LJ system at one state point, warm-started from the previous call.

    One compiled scan serves every state point and parameter set (all pairs, box and parameters are leaves).
    """

    def __init__(self, system: LJSystem, point: StatePoint, seed: int = 0):
        from particlejax import md

        self.system, self.point = system, point
        self.edge = system.box(point)
        cells = math.ceil((system.n_particles / 4) ** (1.0 / 3.0) - 1e-9)
        if 4 * cells**3 != system.n_particles:
            raise ParameterError(f"n_particles must be 4 k^3 (an fcc start: 32, 108, 256, 500, ...); got {system.n_particles}")
        pos, box = md.fcc_lattice(cells, point.density)
        self.position = np.asarray(pos, float)
        self.edge = float(np.ravel(np.asarray(box))[0])
        self.start = self.position.copy()
        self.velocity = None
        self.seed = seed
        self.dt_factor = 1.0
        self.lattice_energy, self.lattice_sigma = None, None

    def sample(self, values: Mapping[str, float], n_equilibrate: int, n_samples: int, every: int):
        """(K, N, 3) configurations after ``n_equilibrate`` steps, one every ``every`` steps."""
        from particlejax import md

        eps, sig = float(values["epsilon"]), float(values["sigma"])
        check_positive("epsilon", eps)
        check_positive("sigma", sig)
        _check_run_lengths(n_equilibrate, n_samples, every, 1)
        s = self.system
        t_lj = sig * math.sqrt(s.mass / eps)
        # A trial far from the optimum can be a very dense solid (sigma too large at fixed density) whose stiff
        # repulsion needs a smaller step: halve dt (a leaf: no recompilation) until the run stays finite,
        # and let it grow back on later calls.
        tries = 6
        first_factor = self.dt_factor
        for attempt in range(tries):
            params = _md_params(s, eps, sig, self.point.temperature, s.dt_reduced * self.dt_factor * t_lj, s.gamma_reduced / t_lj)
            self.seed += 1
            kw = dict(kT=self.point.temperature) if self.velocity is None else dict(velocity=self.velocity)
            state = md.init(self.position, self.edge, params, mass=s.mass, skin=None, seed=self.seed, min_separation=None,
                            max_energy_drift=None, **kw)
            if self.lattice_energy is None or self.lattice_sigma != (eps, sig):
                # energy per particle of the perfect fcc start at these parameters (a scale for the blow-up test)
                self.lattice_energy = abs(float(md.init(self.start, self.edge, params, kT=self.point.temperature, mass=s.mass,
                                                        skin=None, min_separation=None, max_energy_drift=None).potential_energy))
                self.lattice_sigma = (eps, sig)
            # melt first (kT = melt_temperature x epsilon, at least T): a start (or a previous configuration) that is
            # a crystal survives superheated for many LJ times near the freezing line (measured: an fcc start at
            # rho* = 0.9, T* = 0.85 was still a crystal after 500 steps, u 4% low, p 4x low), so every call
            # re-melts and quenches; where the equilibrium state is a solid it re-forms one
            melt = dataclasses.replace(params, kT=jnp.asarray(max(s.melt_temperature * eps, self.point.temperature), params.kT.dtype))
            state, (samples, energies) = _sample_scan(state, params, melt, s.melt_steps, n_equilibrate, n_samples, every)
            samples, energies = np.asarray(samples), np.asarray(energies)
            # a run that diverged without overflowing (particles driven into each other: U ~ 1e19 K) is caught by
            # its energy: a thermal system stays within a few times the lattice energy plus kT per particle
            bound = 10.0 * (self.lattice_energy + s.n_particles * (eps + self.point.temperature))
            if (np.all(np.isfinite(samples)) and np.all(np.isfinite(np.asarray(state.velocity)))
                    and np.all(np.isfinite(energies)) and np.max(np.abs(energies)) < bound):
                self.position = np.asarray(state.position)
                self.velocity = np.asarray(state.velocity)
                self.dt_factor = min(1.0, 2.0 * self.dt_factor)
                return samples
            self.velocity = None  # restart from the last good configuration with fresh thermal velocities
            if not np.all(np.isfinite(self.position)):
                self.position = self.start.copy()
            if attempt + 1 < tries:  # halve only when another try follows: dt_factor stays the last one tried
                self.dt_factor *= 0.5
        raise ParameterError(f"MD sampling blew up at epsilon={eps:g}, sigma={sig:g} in {tries} tries with dt x{first_factor:g} "
                             f"down to x{self.dt_factor:g}: lower dt_reduced ({s.dt_reduced})")


def _check_run_lengths(n_equilibrate, n_samples, every, min_samples: int) -> None:
    check_integer("n_equilibrate", n_equilibrate, 0)
    check_integer("n_samples", n_samples, min_samples)
    check_integer("every", every, 1)


def _scan_impl(state, params, params_melt, n_melt, n_equilibrate, n_samples, every):
    from particlejax import md

    advance = lambda s, n, p=params: jax.lax.fori_loop(0, n, lambda _, x: md.step(x, p), s)  # noqa: E731
    state = advance(state, n_melt, params_melt)
    state = advance(state, n_equilibrate)

    def body(s, _):
        s = advance(s, every)
        return s, (s.position, s.potential_energy)

    return jax.lax.scan(body, state, None, length=n_samples)


_sample_scan = jax.jit(_scan_impl, static_argnums=(3, 4, 5, 6))


@dataclasses.dataclass
class EnsembleResult:
    """Outcome of :func:`gauss_newton_ensemble` (history: one row per iteration)."""

    values: dict[str, float]
    history: dict[str, np.ndarray]
    means: np.ndarray  # (points, 2): u, p at the last sampled parameters (history["params"][-1])
    errors: np.ndarray  # (points, 2): their standard errors (block averages)
    jacobian: np.ndarray  # (residuals, 2): d residual / d log theta there (the Laplace Jacobian)
    residual: np.ndarray  # scaled residuals there (``values`` is one Gauss-Newton step further)
    samples_drawn: int


def gauss_newton_ensemble(
    system: LJSystem,
    points: Sequence[StatePoint],
    target: np.ndarray,
    initial: Mapping[str, float],
    *,
    target_std: np.ndarray | None = None,
    scale: np.ndarray | None = None,
    iterations: int = 8,
    n_equilibrate: int = 500,
    n_samples: int = 100,
    every: int = 10,
    final_repeats: int = 1,
    final_steps: int = 1,
    max_step: float = 0.3,
    tol: float = 0.0,
    seed: int = 0,
    use: str = "both",
    progress=print,
) -> EnsembleResult:
    """Fit (epsilon, sigma) so that <u>, <p> at ``points`` match ``target`` (points, 2).

    ``target`` and ``target_std`` have shape ``(len(points), 2)``: one row per state point, columns u, p
    (NaN in ``target_std``: no stated uncertainty, taken as 0); a transposed ``(2, points)`` table is refused.
    ``scale`` (positive) is a scalar, one value per observable ``(2,)`` or ``(len(points), 2)``.
    ``n_samples`` must be at least :data:`BLOCKS` (the block averages of the MD standard errors).
    Residuals are ``(<A> - A_target) / s`` with ``s = scale`` when given, else
    ``s = sqrt(target_std^2 + e^2)`` (``e``: the block-average standard error of the MD mean at the
    current parameters), i.e. z-scores, so that the Laplace covariance ``(J^T J)^-1`` (sigma = 1) is the
    parameter covariance.  Each iteration samples every state point at the current parameters, forms the
    residuals and the fluctuation Jacobian, and takes a Gauss-Newton step in ``log theta`` capped at
    ``max_step`` per parameter; it stops early after two consecutive steps with max |d log theta| < ``tol``
    (choose ``tol`` near the statistical noise of a step).  ``use``: "both", "energy" or "pressure".
    Then ``final_steps`` Gauss-Newton steps are taken from evaluations with ``final_repeats`` times more
    samples (same compiled sampler): the reported means, errors and Jacobian are those of the last one.
    Why: along the weakly determined direction (the eps--sigma valley) a noisy fluctuation Jacobian
    amplifies the noise of a short evaluation into a random walk of the iterates (measured: +-3% in eps
    for 256 particles and 100 samples per point); precise final steps remove it.
    """
    if len(points) == 0:  # np.stack raised a raw "need at least one array"
        raise ParameterError("points must hold at least one state point")
    shape = (len(points), 2)
    target = _table("target", target, shape)
    check_range("target", target)
    if target_std is None:
        tstd = np.zeros_like(target)
    else:
        tstd = np.nan_to_num(_table("target_std", target_std, shape), nan=0.0)
        check_range("target_std", tstd, 0.0)
    if scale is not None:
        scale = np.asarray(scale, float)
        if scale.shape not in ((), (2,), shape):
            raise ParameterError(f"scale must be a scalar or have shape (2,) (u, p) or (len(points), 2) = {shape}; "
                                 f"got shape {scale.shape}")
        check_positive("scale", scale)
        scale = np.broadcast_to(scale, shape)
    check_integer("iterations", iterations, 0)
    _check_run_lengths(n_equilibrate, n_samples, every, BLOCKS)
    for name in NAMES:
        check_positive(f"initial {name}", float(initial[name]))
    cols = {"both": [0, 1], "energy": [0], "pressure": [1]}
    if use not in cols:
        raise ParameterError(f"use must be one of {sorted(cols)}; got {use!r}")
    check_integer("final_repeats", final_repeats, 1)  # 1.5 raised a raw TypeError in range()
    check_integer("final_steps", final_steps, 1)
    # a negative cap reversed every step (loss 8649 -> 9487 where the step gave 414), 0 returned the start, NaN a NaN fit
    check_range("max_step", max_step, 0.0, low_inclusive=False)
    check_range("tol", tol, 0.0)
    check_integer("seed", seed, 0)
    keep = cols[use]
    samplers = [Sampler(system, p, seed=seed + 1000 * i) for i, p in enumerate(points)]
    z = np.log([float(initial["epsilon"]), float(initial["sigma"])])
    hist = {"params": [], "loss": [], "step": []}
    drawn = 0

    def evaluate(z, repeats):
        nonlocal drawn
        means, jacs, errs = [], [], []
        for smp in samplers:
            samples = np.concatenate([smp.sample({"epsilon": math.exp(z[0]), "sigma": math.exp(z[1])}, n_equilibrate,
                                                 n_samples, every) for k in range(repeats)])
            drawn += samples.shape[0]
            mean, jac, per = fluctuation_average(jnp.asarray(samples), smp.edge, jnp.asarray(z, samples.dtype), system,
                                                 smp.point.temperature)
            means.append(np.asarray(mean, float))
            jacs.append(np.asarray(jac, float))
            errs.append(block_error(np.asarray(per)))
        means, jacs, errs = np.stack(means), np.stack(jacs), np.stack(errs)
        s = scale if scale is not None else np.sqrt(tstd**2 + errs**2)
        r = ((means - target) / s)[:, keep].ravel()
        jac = (jacs / s[:, :, None])[:, keep, :].reshape(-1, 2)
        return means, errs, r, jac

    for it in range(iterations):
        _, _, r, jac = evaluate(z, 1)
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        big = np.max(np.abs(step))
        if big > max_step:
            step *= max_step / big
        hist["params"].append(np.exp(z))
        hist["loss"].append(float(r @ r))
        hist["step"].append(step.copy())
        if progress:
            progress(f"iteration {it}: epsilon={math.exp(z[0]):.5g}, sigma={math.exp(z[1]):.5g}, loss={r @ r:.4g}, "
                     f"step(log)={np.round(step, 4).tolist()}")
        z = z + step
        small = np.max(np.abs(step)) < tol
        if small and hist.get("_small"):
            break
        hist["_small"] = small
    hist.pop("_small", None)
    # one last Gauss-Newton step from a ``final_repeats`` times longer evaluation: the iterates jitter by
    # the noise of one short evaluation; the final step from a precise one removes most of it
    for k in range(final_steps):
        means, errs, r, jac = evaluate(z, final_repeats)
        step = np.linalg.lstsq(jac, -r, rcond=None)[0]
        step = np.clip(step, -max_step, max_step)
        hist["params"].append(np.exp(z))
        hist["loss"].append(float(r @ r))
        hist["step"].append(step.copy())
        z = z + step
        if progress:
            progress(f"precise step {k}: epsilon={math.exp(z[0]):.5g}, sigma={math.exp(z[1]):.5g} (step from {final_repeats}x samples, "
                     f"loss there {r @ r:.4g})")
    return EnsembleResult({"epsilon": float(math.exp(z[0])), "sigma": float(math.exp(z[1]))},
                          {k: np.asarray(v) for k, v in hist.items()}, means, errs, jac, r, drawn)


def _table(name: str, value, shape: tuple[int, int]) -> np.ndarray:
    """``value`` as a float array of exactly ``shape`` (points, 2): no reshape, which would re-pair a transposed table."""
    arr = np.asarray(value, float)
    if arr.shape != shape:
        raise ParameterError(f"{name} must have shape (len(points), 2) = {shape} (one row per state point, columns u, p); "
                             f"got shape {arr.shape}")
    return arr
