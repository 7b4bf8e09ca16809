"""Energies, forces, virial, state and integrators for molecular dynamics.

Forces come from automatic differentiation of the pair energy (seed eq. 52):
``dU/d(r^2)`` of every listed pair by reverse mode (elementwise), then
``F_i = -sum_j 2 dU/d(r_ij^2) (R_i - R_j)``.  That is exactly ``-grad_R E`` of
``E = 1/2 sum_i sum_j U(r_ij)`` over the full (both-ways) Dense list, without
the scatter-add that ``jax.grad`` of the total energy would need;
:func:`energy` + ``jax.grad`` gives the same forces (tested) and the closed
form eq. 53 for 12-6 is checked in the tests.

Integrators (``MDParams.integrator``, static):
  * ``"nve"``: velocity Verlet in LAMMPS's order (kick, drift, neighbour check, force, kick),
  * ``"langevin"``: BAOAB (Leimkuhler & Matthews 2013), friction ``gamma``,
  * ``"nose_hoover"``: Nose-Hoover chain around velocity Verlet, using
    ``jax_md.simulate.nose_hoover_chain`` (Martyna et al. 1992; Suzuki-Yoshida).
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition
from jax_md import simulate as jmd_simulate

from particlejax.core import ParameterError, check_integer, check_positive, check_range, pytree_dataclass, replace, static_field
from particlejax.core import clock
from particlejax.core import neighbors as _neighbors
from particlejax.core.pytree import fit_buffer_widths
from particlejax.core.precision import require_scope
from particlejax.core.validation import is_real_number
from particlejax.md import potentials as pot
from particlejax.md.potentials import Cutoff, Pairs, cutoff_energy, tail_corrections

INTEGRATORS = ("nve", "langevin", "nose_hoover")


# init's defaults, named: its refusals compare an argument with them (a value given for nothing to read)
DEFAULT_CAPACITY_MULTIPLIER = 1.25
DEFAULT_MAX_ENERGY_DRIFT = 0.05


@pytree_dataclass
class MDParams:
    """Everything a step needs besides the state.  ``terms`` are potentials (pytrees with leaves)."""

    terms: tuple
    dt: jax.Array
    kT: jax.Array  # target temperature of the thermostats (k_B = 1)
    gamma: jax.Array  # Langevin friction (1/time)
    tau: jax.Array  # Nose-Hoover chain period (time)
    cutoff: Cutoff = static_field(Cutoff())
    integrator: str = static_field("nve")
    chain_length: int = static_field(3)

    @staticmethod
    def create(terms, dt=0.005, *, cutoff=None, integrator="nve", kT=1.0, gamma=None, tau=None, chain_length=None) -> "MDParams":
        """``gamma`` (default 1) is Langevin's, ``tau`` (0.5) and ``chain_length`` (3) the Nose-Hoover chain's: given
        with another integrator they would be ignored (gamma=50 with nose_hoover ran as the default), so refused."""
        if integrator not in INTEGRATORS:
            raise ParameterError(f"integrator must be one of {INTEGRATORS}; got {integrator!r}")
        for name, value, reader in (("gamma", gamma, "langevin"), ("tau", tau, "nose_hoover"),
                                    ("chain_length", chain_length, "nose_hoover")):
            if value is not None and integrator != reader:
                raise ParameterError(f"{name} is read by integrator={reader!r} only, not {integrator!r}, so it would be "
                                     f"ignored; leave it out (got {name}={value!r})")
        gamma = 1.0 if gamma is None else gamma
        tau = 0.5 if tau is None else tau
        chain_length = 3 if chain_length is None else chain_length
        for name, value in (("dt", dt), ("kT", kT), ("gamma", gamma), ("tau", tau)):
            _check_positive_scalar(name, value)
        check_integer("chain_length", chain_length, 1)  # the shared rule: True is not a chain of 1
        _check_chain_length(chain_length)
        chain_length = int(chain_length)
        if not isinstance(terms, (tuple, list)):
            terms = (terms,)
        # () ran an ideal gas silently, 3.0 failed later with a raw AttributeError
        if not terms or not all(hasattr(t, "pair_energy") for t in terms):
            raise ParameterError(f"terms must be one or more pair potentials (md.LennardJones, md.Mie, md.Morse, "
                                 f"md.Coulomb, md.Gravity); got {terms!r}")
        cutoff = Cutoff() if cutoff is None else cutoff  # (`cutoff or Cutoff()` turned cutoff=0.0 into the default)
        _check_cutoff(tuple(terms), cutoff)
        f = jnp.zeros(()).dtype
        return MDParams(tuple(terms), jnp.asarray(dt, f), jnp.asarray(kT, f), jnp.asarray(gamma, f), jnp.asarray(tau, f), cutoff, integrator, chain_length)


def _check_chain_length(chain_length) -> None:
    """jax-md's ``nose_hoover_chain`` needs >= 2 links: its substep reads ``p_xi[M - 1]`` and ``p_xi[1]`` (M = length - 1),
    which for one link are the thermostat itself, so it got a spurious push of ~ -kT dt/4 per half step even at the
    target temperature (velocities rescaled where they should not be; the invariant's drift did not shrink with dt)."""
    if chain_length < 2:
        raise ParameterError(f"chain_length must be an integer >= 2; got {chain_length!r}: jax-md's Nose-Hoover chain needs "
                             "at least 2 links (a chain of 1 pushes its thermostat even at the target temperature); "
                             "LAMMPS's default tchain is 3, as is chain_length's")


def _check_positive_scalar(name: str, value) -> None:
    """``value`` > 0 and a scalar (an array dt gave each axis its own time step, an (N,) kT each particle its
    own temperature): batches of parameters go through ``jax.vmap``."""
    if isinstance(value, Cutoff):  # MDParams.create(lj, md.Cutoff(3.0)): the second positional argument is dt
        raise ParameterError(f"{name} must be a number in (0, inf); got the cut-off {value!r}: pass it by keyword, "
                             "MDParams.create(terms, cutoff=md.Cutoff(...))")
    # an object raised a raw TypeError (jnp.asarray), a string was parsed, a bool taken as 1
    if not is_real_number(value, scalar=False):
        raise ParameterError(f"{name} must be a number in (0, inf); got {value!r} of type {type(value).__name__}")
    check_positive(name, value)
    if not isinstance(value, jax.core.Tracer) and np.ndim(value) != 0:
        raise ParameterError(f"{name} must be a scalar; got shape {np.shape(value)} (sweep several values with jax.vmap)")


def _check_cutoff(terms: tuple, cutoff) -> None:
    """``cutoff`` an :class:`~particlejax.md.potentials.Cutoff`, whose ``r_cut`` reaches the potential minimum
    of every Lennard-Jones and Mie term.  ``r_cut`` is a distance (the default 2.5 is 2.5 sigma only for
    sigma = 1; jax-md scales its cut-offs by sigma, LAMMPS's lj/cut takes a distance): argon's sigma = 3.4 A
    with the default cut every pair at 2.5 A, inside the repulsive core, and ran an ideal gas without a word.
    The WCA cut at the minimum itself is allowed."""
    if not isinstance(cutoff, Cutoff):
        raise ParameterError(f"cutoff must be an md.Cutoff (e.g. md.Cutoff(3.0) or md.Cutoff(2.5, 'shift')); got {cutoff!r}")
    pot.check_tail_terms(terms, cutoff)
    if cutoff.mode == "none":
        for term in terms:  # the shifted-force and reaction-field forms are defined by r_cut: without one, bare 1/r
            if isinstance(term, pot.Coulomb) and term.method != "cut":
                raise ParameterError(f"Coulomb method {term.method!r} needs a cut-off, but the cut-off mode is 'none' "
                                     "(every pair by bare 1/r); use md.Coulomb.create(..., method='cut') for that, or "
                                     "a cut-off mode other than 'none'")
        return
    for term in terms:
        if not isinstance(term, (pot.LennardJones, pot.Mie)):
            continue
        try:
            sigma = np.asarray(term.sigma, float)
            n, m = (12.0, 6.0) if isinstance(term, pot.LennardJones) else (np.asarray(term.n, float), np.asarray(term.m, float))
        except Exception:  # traced (jax.grad over sigma): checked where concrete values enter
            continue
        r_min = float(np.max(pot.mie_minimum(n, m, sigma)))
        if cutoff.r_cut < r_min * (1.0 - 1e-6):
            largest = float(np.max(sigma))
            raise ParameterError(
                f"cutoff.r_cut = {cutoff.r_cut:g} is below the potential minimum r_min = {r_min:g} of the "
                f"{type(term).__name__} term (sigma up to {largest:g}): r_cut is a distance, not a multiple of "
                f"sigma; LAMMPS's usual 2.5 sigma is md.Cutoff({2.5 * largest:g}), the WCA cut md.Cutoff({r_min:.9g}, 'shift')")


def _pairs_dense(idx, species, n_species):
    N = idx.shape[0]
    safe_j = jnp.minimum(idx, N - 1)
    si = species[:, None]
    sj = species[safe_j]
    return Pairs(jnp.arange(N)[:, None], safe_j, si, sj, n_species), idx < N


def _pair_r2(R, idx, box):
    """Per-coordinate minimum-image separations (3 arrays (N, K)) and r^2.

    Gathering each coordinate separately (structure of arrays) is about twice
    as fast on CPU as gathering (N, K, 3) rows.
    """
    N = R.shape[0]
    safe_j = jnp.minimum(idx, N - 1)
    parts = []
    for d in range(3):
        x = R[:, d]
        dx = x[:, None] - x[safe_j]
        parts.append(dx - box[d] * jnp.round(dx / box[d]))
    return parts, parts[0] * parts[0] + parts[1] * parts[1] + parts[2] * parts[2]


def _energy_of_r2(r2, pairs, mask, params: MDParams):
    # Masked slots get a harmless distance so that no branch produces NaN (and no NaN gradient).
    r2 = jnp.where(mask, r2, 4.0 * params.cutoff.r_cut**2 + 1.0)
    u = sum(cutoff_energy(t, r2, pairs, params.cutoff) for t in params.terms)
    return 0.5 * jnp.sum(jnp.where(mask, u, 0.0))


def brute_force_idx(N: int) -> jax.Array:
    """A Dense "neighbour list" holding every other particle (for small systems and checks)."""
    j = np.arange(N)[None, :].repeat(N, 0)
    keep = ~np.eye(N, dtype=bool)
    return jnp.asarray(j[keep].reshape(N, N - 1), jnp.int32)


def _checked_inputs(R, box, species, params: MDParams, n_species: int | None):
    """The box as (3,) edges (concrete ones finite and > 0, as init), the species (integer-valued floats as int32),
    and ``n_species`` (from concrete ``species`` when None: the default of 1 read every pair's parameters from the
    (0, 0) entry of the species matrices); the terms' shapes checked as :func:`init` does (JAX clamps an
    out-of-range gather: 2 charges for 3 particles gave a number)."""
    if np.ndim(R) != 2 or np.shape(R)[1] != 3:  # (N, 2) read y as z (a clamped gather), (N, 4) dropped a column
        raise ParameterError(f"positions must have shape (N, 3); got {tuple(np.shape(R))}")
    if not isinstance(R, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(R, dtype=float))):
        # a NaN position made every pair of that particle "beyond the cut-off": a finite energy without it
        raise ParameterError("positions must be finite (NaN or Inf found)")
    box = jnp.broadcast_to(jnp.asarray(box, jnp.result_type(R)), (3,))
    check_positive("box", box)  # as init (a concrete box only): inf gave NaN or E = 0, 0 NaN, -20 the free-space sum
    try:
        concrete = np.asarray(species)
    except Exception:  # traced species: the caller (md.step) passes n_species
        concrete = None
    if concrete is not None:
        _check_integer_species(concrete, n_species)
        if concrete.dtype.kind == "f":  # integer-valued floats, as init takes them (a float gather is a TypeError)
            species = jnp.asarray(concrete, jnp.int32)
    if n_species is None:
        if concrete is None:
            raise ParameterError("n_species must be given when species is traced (md.step passes state.n_species)")
        n_species = int(np.max(concrete)) + 1 if concrete.size else 1
    check_integer("n_species", n_species, 1)
    if concrete is not None and concrete.size and (np.min(concrete) < 0 or np.max(concrete) >= n_species):
        raise ParameterError(f"species must be in [0, {n_species - 1}] (n_species = {n_species}); "
                             f"got values in [{int(np.min(concrete))}, {int(np.max(concrete))}]")
    _check_term_shapes(params.terms, R.shape[0], n_species)
    edges = _concrete(box)
    if params.cutoff.mode != "none" and edges is not None and np.any(edges < 2.0 * params.cutoff.r_cut):
        # minimum image, as init checks: a pair within r_cut through two images counted only the nearest one
        r_cut = float(params.cutoff.r_cut)
        raise ParameterError(
            f"every box edge must be >= 2 r_cut = {2.0 * r_cut:g} (cutoff.r_cut = {r_cut:g}) for the minimum-image "
            f"convention; got box edges {np.asarray(edges, float).tolist()} (a larger box, or md.Cutoff with "
            f"r_cut <= {0.5 * float(np.min(edges)):g})")
    return box, species, n_species


def energy(R, idx, box, species, params: MDParams, n_species: int | None = None):
    """Total potential energy ``1/2 sum_i sum_{j in idx[i]} U(r_ij)`` (no tail correction).

    ``box``: a scalar or (3,) edges; a concrete box must have every edge >= 2 ``params.cutoff.r_cut`` (minimum
    image, as :func:`init` checks; not checked for cut-off mode ``"none"`` or a traced box).  ``n_species``
    defaults to ``max(species) + 1`` (concrete species)."""
    box, species, n_species = _checked_inputs(R, box, species, params, n_species)
    pairs, mask = _pairs_dense(idx, species, n_species)
    _, r2 = _pair_r2(R, idx, box)
    return _energy_of_r2(r2, pairs, mask, params)


def forces_energy_virial(R, idx, box, species, params: MDParams, n_species: int | None = None):
    """(forces (N,3), potential energy, virial W = sum_{i<j} r_ij . f_ij), forces by autodiff in r^2.

    ``box`` and ``n_species`` as in :func:`energy`."""
    box, species, n_species = _checked_inputs(R, box, species, params, n_species)
    pairs, mask = _pairs_dense(idx, species, n_species)
    dR, r2 = _pair_r2(R, idx, box)
    e, g = jax.value_and_grad(_energy_of_r2)(r2, pairs, mask, params)  # g = 1/2 dU/d(r^2) per listed pair
    forces = jnp.stack([-4.0 * jnp.sum(g * dx, axis=1) for dx in dR], -1)
    virial = -2.0 * jnp.sum(g * r2)
    return forces, e, virial


@pytree_dataclass
class MDState:
    """MD state; implements the runner protocol of ``particlejax.core.runner``."""

    position: jax.Array  # (N, 3) in [0, box)
    velocity: jax.Array
    force: jax.Array
    mass: jax.Array  # (N,)
    species: jax.Array  # (N,) int
    box: jax.Array  # (3,)
    neighbors: partition.NeighborList
    potential_energy: jax.Array
    virial: jax.Array
    chain: jmd_simulate.NoseHooverChain | None
    key: jax.Array
    step_count: jax.Array
    time: jax.Array
    time_error: jax.Array  # Kahan compensation of `time` (particlejax.core.clock): float32 time + dt drifts
    rebuilds: jax.Array
    overflow: jax.Array
    reference_energy: jax.Array  # total energy at init (NaN when a thermostat is used): the NVE health check
    energy_scale: jax.Array  # KE0 + |PE0|: drifts are measured in this unit
    tail_energy: jax.Array  # long-range corrections of the params (0 without tail_correction), set by init and step
    tail_pressure: jax.Array
    n_species: int = static_field(1)
    skin: float = static_field(0.3)
    capacity_multiplier: float = static_field(1.25)
    builder: str = static_field("particlejax")
    r_cut: float = static_field(2.5)
    max_energy_drift: float | None = static_field(0.05)
    tail_correction: bool = static_field(False)  # the init params' cutoff.tail_correction

    # -- runner protocol ------------------------------------------------------
    def frame(self):
        pe, p = self.potential_energy, pressure(self)
        if self.tail_correction:  # saved values = md.potential_energy / md.pressure(state, params)
            pe, p = pe + self.tail_energy, p + self.tail_pressure
        return {
            "position": self.position,
            "velocity": self.velocity,
            "observables/kinetic_energy": kinetic_energy(self),
            "observables/potential_energy": pe,
            "observables/temperature": temperature(self),
            "observables/pressure": p,
        }

    def check_params(self, params):
        """Refuse params this state was not initialised for (called by ``run`` on concrete params)."""
        remedy = "pass these params to md.init (md.init(position, box, params, ...)) to build a state for them"
        if params.integrator == "nose_hoover":
            length = None if self.chain is None else int(self.chain.position.shape[0])
            if length != params.chain_length:
                has = "without a Nose-Hoover chain" if length is None else f"with a Nose-Hoover chain of length {length}"
                raise ParameterError(
                    f"integrator='nose_hoover' (chain_length={params.chain_length}) needs a thermostat chain, but this "
                    f"state was initialised {has}; {remedy}")
        if params.cutoff.tail_correction and not self.tail_correction:
            raise ParameterError(f"cutoff.tail_correction=True, but this state was initialised without tail corrections; {remedy}")
        if self.neighbors.update_fn is not _brute_update:
            # the list holds the pairs within the init cut-off + skin: a longer one would miss pairs silently
            if params.cutoff.mode == "none":
                raise ParameterError(f"cut-off mode 'none' (every pair interacts), but this state keeps a neighbour list "
                                     f"for r_cut = {self.r_cut:g}; {remedy} (it then uses all pairs)")
            if params.cutoff.r_cut > self.r_cut:
                raise ParameterError(
                    f"cutoff.r_cut = {params.cutoff.r_cut:g} exceeds the r_cut = {self.r_cut:g} this state's neighbour "
                    f"list was built for (pairs beyond it would be missing; allowed: r_cut <= {self.r_cut:g}); {remedy}")
        if self.neighbors.update_fn is _brute_update and params.cutoff.mode != "none":
            # all pairs through one periodic image: init checks its own r_cut, a longer one must fit too
            edges = np.broadcast_to(np.asarray(self.box, float), (3,))
            if np.any(edges < 2.0 * params.cutoff.r_cut):
                raise ParameterError(
                    f"cutoff.r_cut = {params.cutoff.r_cut:g} needs every box edge >= 2 r_cut = {2.0 * params.cutoff.r_cut:g} "
                    f"for the minimum-image convention; got box edges {edges.tolist()}")
        for name in ("dt", "kT", "gamma", "tau"):  # as MDParams.create, for params changed by dataclasses.replace
            _check_positive_scalar(name, getattr(params, name))
        _check_cutoff(params.terms, params.cutoff)
        _check_term_shapes(params.terms, self.position.shape[0], self.n_species)

    def with_params(self, params):
        """This state with the forces, potential energy, virial and tails of ``params`` at its positions (the runner's
        hook, called by ``run`` and ``rollout`` first).  The first half-kick of a step uses the stored force: from
        ``init``'s parameters, a run with a changed epsilon started with the old forces and energy (d KE/d epsilon
        0.8 % off, and an NVE drift blamed on dt).  The NVE reference moves with the potential energy, so the
        drift measured so far is kept."""
        return _with_params_jit(self, params)

    def overflowed(self):
        return self.overflow

    fit_checkpoint = fit_buffer_widths  # resume: its neighbour buffers at a checkpoint's widths

    def reallocated(self):
        return reallocate(self, capacity_multiplier=self.capacity_multiplier * 1.5)

    health_checks = frozenset({"energy_conservation"})  # a pass/fail flag, not a quantity (see core.runner)

    def health(self):
        h = {"position": self.position, "velocity": self.velocity, "force": self.force}
        if self.max_energy_drift is not None:
            # NVE: a blow-up from a too-large dt shows as a jump of the total energy long before NaN.
            # The flag is NaN once |E - E0| > max_energy_drift (KE0 + |PE0|), so the runner stops there
            # and names the step (locate_nonfinite explains, instability_hint suggests a dt).
            drift = energy_drift(self)
            ok = jnp.isnan(self.reference_energy) | (drift <= self.max_energy_drift)
            h["energy_conservation"] = jnp.where(ok, 0.0, jnp.nan)
        return h

    def locate_nonfinite(self, quantity: str) -> str:
        if quantity == "energy_conservation":
            drift = float(energy_drift(self))
            return (
                f"(NVE total energy moved by {drift:.3g} x (KE0 + |PE0|) = {drift * float(self.energy_scale):.4g} from its initial "
                f"{float(self.reference_energy):.6g}; limit max_energy_drift = {self.max_energy_drift:g}; "
                "if you changed positions or velocities on purpose, call md.reset_energy_reference(state))"
            )
        arr = np.asarray(getattr(self, quantity, self.force))
        bad = np.nonzero(~np.all(np.isfinite(arr.reshape(arr.shape[0], -1)), axis=1))[0]
        if len(bad) == 0:
            return ""
        i = int(bad[0])
        return f"(first at particle {i} of {len(bad)} bad; {_nearest_text(self, i)})"

    def instability_hint(self, params) -> str:
        kT = max(float(temperature(self)) if np.isfinite(float(temperature(self))) else 0.0, float(params.kT))
        dt_safe = suggested_dt(params, kT=kT, mass=float(np.min(np.asarray(self.mass))))
        return (
            f"dt={float(params.dt):g} is probably too large: suggested dt <= {dt_safe:.3g} for these potentials at kT ~ {kT:.3g} "
            "(0.005 sqrt(m sigma^2/eps) for Lennard-Jones at kT <= eps, shrinking as kT^-7/12 above: see md.suggested_dt); "
            "overlapping particles (r << sigma) also blow up -- start from a lattice or minimise first."
        )


def _nearest_text(state, i: int) -> str:
    R = np.asarray(state.position, float)
    box = np.asarray(state.box, float)
    d = R - R[i]
    d -= box * np.round(d / box)
    r = np.sqrt(np.sum(d * d, 1))
    r[i] = np.inf
    j = int(np.argmin(r))
    return f"its nearest particle is {j} at distance {r[j]:.4g}"


def energy_drift(state):
    """``|E - E0| / (KE0 + |PE0|)`` since :func:`init` (or :func:`reset_energy_reference`); NaN with a thermostat."""
    return jnp.abs(kinetic_energy(state) + state.potential_energy - state.reference_energy) / state.energy_scale


def reset_energy_reference(state):
    """Restart the NVE energy-conservation check from the current state (after editing positions or velocities)."""
    ke = kinetic_energy(state)
    ref = jnp.where(jnp.isnan(state.reference_energy), jnp.nan, ke + state.potential_energy)
    scale = ke + jnp.abs(state.potential_energy)
    return replace(state, reference_energy=ref, energy_scale=jnp.where(scale > 0, scale, 1.0))


def suggested_dt(params, kT: float | None = None, mass: float = 1.0) -> float:
    """A safe velocity-Verlet step for ``params``' potentials at temperature ``kT`` (k_B = 1).

    For Lennard-Jones/Mie terms: ``0.005 sigma sqrt(m / eps)`` (LAMMPS's reduced-unit step, energy drift
    ~1e-4 per 1000 steps in a liquid) at ``kT <= eps``; hotter atoms reach the steep r^-n wall, where the
    collision frequency grows like ``E^((n+2)/(2n))`` (= kT^(7/12) for n = 12), so the step shrinks by
    that factor.  Without such terms (Coulomb, gravity, Morse only) it returns ``params.dt / 4``.
    """
    if kT is not None:
        check_positive("kT", kT)
    check_positive("mass", mass)  # (NaN gave a NaN step, 0 a step of 0, -1 a raw math domain error)
    kT = float(params.kT) if kT is None else float(kT)
    best = None
    for t in params.terms:
        sig = getattr(t, "sigma", None)
        eps = getattr(t, "epsilon", None)
        if sig is None or eps is None:
            continue
        sig = float(np.min(np.asarray(sig)))
        eps = float(np.max(np.asarray(eps)))
        n = float(np.max(np.asarray(getattr(t, "n", 12.0))))
        hot = max(kT / eps, 1.0) ** (-(n + 2.0) / (2.0 * n))
        dt = 0.005 * sig * math.sqrt(mass / eps) * hot
        best = dt if best is None else min(best, dt)
    return float(params.dt) / 4.0 if best is None else best


def dof(state) -> int:
    """Degrees of freedom of :func:`temperature`: 3N - 3 (the internal motion; the centre of mass is left out)."""
    return 3 * state.position.shape[0] - 3


def kinetic_energy(state):
    """Total kinetic energy ``1/2 sum_i m_i v_i^2``, centre-of-mass motion included (the energy that NVE conserves,
    :func:`total_energy`, :func:`nose_hoover_invariant` and the ``observables/kinetic_energy`` frames use)."""
    return 0.5 * jnp.sum(state.mass[:, None] * state.velocity**2)


def _peculiar_kinetic_energy(state):
    """``1/2 sum_i m_i (v_i - v_cm)^2``, ``v_cm = sum m v / sum m``: the kinetic energy less that of the centre of mass."""
    m = state.mass[:, None]
    v_cm = jnp.sum(m * state.velocity, 0) / jnp.sum(state.mass)
    return 0.5 * jnp.sum(m * (state.velocity - v_cm) ** 2)


def temperature(state):
    """Kinetic temperature ``2 KE_peculiar / (3N - 3)`` (k_B = 1), ``KE_peculiar`` from the velocities relative to
    the mass-weighted mean velocity.

    The same number as ``2 KE / (3N - 3)`` (LAMMPS's ``compute temp``) at zero total momentum (NVE from
    thermal velocities, Nose-Hoover, whose init refuses a drift), and unbiased under Langevin, which
    thermalises the centre of mass too: there ``2 KE / (3N - 3)`` averaged ``3N / (3N - 3)`` kT (3 % high for
    32 atoms).  A drift of the whole system (NVE from drifting velocities) is not counted as heat."""
    return 2.0 * _peculiar_kinetic_energy(state) / dof(state)


def _volume(state):
    return jnp.prod(state.box)


def _species_counts(state):
    return _counts(state.species, state.n_species, state.position.dtype)


def _counts(species, n_species: int, dtype):
    return jnp.zeros(n_species, dtype).at[species].add(1.0)


def pressure(state, params: MDParams | None = None):
    """Virial pressure ``(2 KE / 3 + W / 3) / V`` (plus the tail pressure when ``params`` has tail corrections).

    ``KE`` is the total :func:`kinetic_energy`, as LAMMPS's ``compute pressure`` (``dof T`` with ``compute temp``),
    GROMACS and HOOMD-blue take it: equal to ``(3N - 3) T / 3`` at zero total momentum (NVE from thermal velocities,
    Nose-Hoover), and with mean ``N kT`` (the canonical ideal-gas term, unbiased) under Langevin, where the centre
    of mass is thermalised as well; ``(3N - 3) T / 3`` would read ``kT / V`` low there."""
    V = _volume(state)
    p = (2.0 * kinetic_energy(state) / 3.0 + state.virial / 3.0) / V
    if params is not None:
        p = p + tail_corrections(params.terms, params.cutoff, _species_counts(state), V)[1]
    return p


def potential_energy(state, params: MDParams | None = None):
    """Potential energy (plus the tail energy when ``params`` has tail corrections)."""
    e = state.potential_energy
    if params is not None:
        e = e + tail_corrections(params.terms, params.cutoff, _species_counts(state), _volume(state))[0]
    return e


def total_energy(state, params: MDParams | None = None):
    return kinetic_energy(state) + potential_energy(state, params)


@dataclasses.dataclass(frozen=True)
class PeriodicDisplacement:
    """Minimum-image displacement ``R_a - R_b`` in an orthorhombic periodic box.

    A frozen dataclass (equal and hashable by its box) instead of jax-md's
    closure: the neighbour-list updater that holds it is a static field of the
    state, so two states built by separate :func:`init` calls with the same box
    share one jit compilation without any module-level cache.
    """

    box: tuple

    def __call__(self, Ra, Rb, **kwargs):
        box = jnp.asarray(self.box, Ra.dtype)
        d = Ra - Rb
        return d - box * jnp.round(d / box)


def make_neighbor_fns(box, r_list_cutoff, skin, capacity_multiplier=1.25, builder="particlejax", min_capacity=0, min_cell_capacity=0):
    """Neighbour-list functions: ``"particlejax"`` (the shared cell-list builder of
    :mod:`particlejax.core.neighbors`) or ``"jax_md"`` (jax-md's Dense builder, for comparison;
    its update function is a closure, so states from separate ``init`` calls compile separately)."""
    box = np.broadcast_to(np.asarray(box, float), (3,))
    if builder == "jax_md":
        from jax_md import space

        disp, _ = space.periodic(jnp.asarray(box))
        return partition.neighbor_list(disp, jnp.asarray(box), r_list_cutoff, dr_threshold=skin, capacity_multiplier=capacity_multiplier, format=partition.NeighborListFormat.Dense)
    if builder != "particlejax":
        raise ParameterError(f"builder must be 'particlejax' or 'jax_md'; got {builder!r}")
    disp = PeriodicDisplacement(tuple(float(b) for b in box))
    return _neighbors.neighbor_list(disp, box, r_list_cutoff, skin, capacity_multiplier=capacity_multiplier, periodic=True,
                                    min_capacity=min_capacity, min_cell_capacity=min_cell_capacity)


def _allocate(position, box, params_cutoff: Cutoff, skin, capacity_multiplier, builder, min_capacity=0, min_cell_capacity=0):
    if params_cutoff.mode == "none" or skin is None:
        return _brute_neighbor_list(position)
    extra = {} if builder == "jax_md" else {"min_capacity": min_capacity, "min_cell_capacity": min_cell_capacity}
    return make_neighbor_fns(box, params_cutoff.r_cut, skin, capacity_multiplier, builder, **extra).allocate(position)


def _brute_neighbor_list(position):
    N = position.shape[0]
    idx = brute_force_idx(N)
    return partition.NeighborList(idx, position, partition.PartitionError(jnp.zeros((), jnp.uint8)), None, N - 1, partition.NeighborListFormat.Dense, None, None, _brute_update)


def _brute_update(R, nbrs, **kwargs):
    return nbrs


def _check_term_shapes(terms, N: int, n_species: int):
    """Per-particle leaves must be (N,), species matrices (S, S) with S >= n_species (or scalar): JAX would clamp the gathers."""
    for t in terms:
        name = type(t).__name__
        for field in getattr(t, "per_particle", ()):
            shape = tuple(jnp.shape(getattr(t, field)))
            if shape != (N,):
                raise ParameterError(f"{name} {field} must have one value per particle, shape (N,) = ({N},); got shape {shape}")
        for field in getattr(t, "species_matrices", ()):
            shape = tuple(jnp.shape(getattr(t, field)))
            if shape not in ((), (1, 1)) and not (len(shape) == 2 and shape[0] >= n_species):
                raise ParameterError(
                    f"{name} {field} must be a scalar or an (S, S) species matrix with S >= n_species = {n_species} "
                    f"(species in [0, {n_species - 1}]); got shape {shape} (md.lorentz_berthelot builds it from one value per species)")


def init(
    position,
    box,
    params: MDParams,
    *,
    velocity=None,
    kT=None,
    mass=1.0,
    species=None,
    n_species: int | None = None,
    skin: float | None = 0.3,
    capacity_multiplier: float = DEFAULT_CAPACITY_MULTIPLIER,
    builder: str = "particlejax",
    seed: int = 0,
    min_separation: float | None = 0.5,
    max_energy_drift: float | None = DEFAULT_MAX_ENERGY_DRIFT,
    min_capacity: int = 0,
    min_cell_capacity: int = 0,
) -> MDState:
    """Initial state.  ``velocity`` or ``kT``, not both (Gaussian velocities, zero momentum, scaled to exactly kT).

    ``skin=None`` (or cut-off mode ``"none"``) uses all pairs instead of a neighbour list.
    With ``integrator="nose_hoover"`` a given ``velocity`` must have zero total momentum (a centre-of-mass
    kinetic energy up to 1e-6 of the total passes, for round-off): the chain would count a drift as heat.
    ``min_capacity`` / ``min_cell_capacity``: smallest neighbour-table width and cell size to allocate
    (a dilute start that will cluster, e.g. a vapour from a lattice, avoids repeated reallocations).

    Health checks (issue 8, "stability at the extremes"):

    * ``min_separation``: refuse (``ParameterError`` naming the pair) any two particles closer than
      ``min_separation * sigma_ab`` of a Lennard-Jones/Mie term (0.5 sigma: U ~ 1.6e4 eps, no usable dt
      integrates that), and any configuration whose initial energy or forces are not finite (coinciding
      particles); ``None`` skips the sigma test.
    * ``max_energy_drift``: with the NVE integrator, :func:`particlejax.core.runner.run` stops with a
      ``SimulationError`` naming the step, dt and a suggested dt once ``|E - E0| > max_energy_drift (KE0 + |PE0|)``
      (a blow-up; a healthy LJ run drifts ~1e-4); ``None`` disables it.
    """
    if velocity is not None and kT is not None:
        raise ParameterError("give velocity or kT, not both: kT draws thermal velocities, and would be ignored with velocity given")
    f = jnp.zeros(()).dtype
    if np.shape(box) not in ((), (1,), (3,)):
        raise ParameterError(f"box must be a scalar or have shape (3,); got shape {np.shape(box)}")
    box = jnp.broadcast_to(jnp.asarray(box, f), (3,))
    check_positive("box", box)
    position = jnp.asarray(position, f)
    if position.ndim != 2 or position.shape[1] != 3:
        raise ParameterError(f"position must have shape (N, 3); got {position.shape}")
    N = position.shape[0]
    if N < 2:
        raise ParameterError(f"number of particles must be >= 2; got {N}")
    check_range("position", position)
    position = jnp.mod(position, box)
    mass = jnp.asarray(mass, f)
    if mass.shape not in ((), (1,), (N,)):
        raise ParameterError(f"mass must be a scalar or have shape (N,) = ({N},); got shape {mass.shape}")
    mass = jnp.broadcast_to(mass, (N,))
    check_positive("mass", mass)
    if species is not None and _concrete(species) is not None:
        _check_integer_species(_concrete(species), n_species)
    species = jnp.zeros(N, jnp.int32) if species is None else jnp.asarray(species, jnp.int32)
    if species.shape != (N,):
        raise ParameterError(f"species must have shape (N,) = ({N},); got {species.shape}")
    if np.min(np.asarray(species)) < 0:
        raise ParameterError(f"species must be integers >= 0; got {int(np.min(np.asarray(species)))}")
    if n_species is not None:  # int() made 2.9 a 2 and True a 1
        check_integer("n_species", n_species, 1)
    n_species = int(np.max(np.asarray(species))) + 1 if n_species is None else int(n_species)
    if np.min(np.asarray(species)) < 0 or np.max(np.asarray(species)) >= n_species:
        raise ParameterError(f"species must be in [0, {n_species - 1}]")
    _check_term_shapes(params.terms, N, n_species)
    if skin is not None:  # NaN would build an empty list: no pair would ever interact
        check_range("skin", skin, 0.0)
    if builder not in ("particlejax", "jax_md"):  # checked with skin=None too (it was stored unchecked)
        raise ParameterError(f"builder must be 'particlejax' or 'jax_md'; got {builder!r}")
    if builder == "jax_md" and (min_capacity or min_cell_capacity):  # jax-md's builder has no such settings
        raise ParameterError("min_capacity and min_cell_capacity apply to builder='particlejax' only (jax-md's "
                             "Dense builder sizes its table by capacity_multiplier); they would be ignored")
    sized = min_capacity or min_cell_capacity or capacity_multiplier != DEFAULT_CAPACITY_MULTIPLIER
    if (skin is None or params.cutoff.mode == "none") and sized:
        # all pairs: there is no table to size (capacity_multiplier=7, min_capacity=500 were stored and unused)
        raise ParameterError("capacity_multiplier, min_capacity and min_cell_capacity size a neighbour list, but this "
                             f"state uses all pairs ({'skin=None' if skin is None else 'cut-off mode none'}): they would "
                             "be ignored; leave them out, or give a skin for a neighbour list")
    if params.integrator != "nve" and max_energy_drift is not None and max_energy_drift != DEFAULT_MAX_ENERGY_DRIFT:
        # the energy check is NVE's (a thermostat does not conserve it): the value was stored and never read
        raise ParameterError(f"max_energy_drift is the NVE energy check; integrator={params.integrator!r} does not "
                             f"conserve energy, so it would be ignored; leave it out (got {max_energy_drift!r})")
    check_integer("seed", seed, 0)  # 1.5 raised a raw TypeError from PRNGKey
    key = jax.random.PRNGKey(seed)
    key, sub = jax.random.split(key)
    given_velocity = velocity is not None
    if velocity is None:
        if kT is None:
            kT = params.kT
        check_positive("kT", kT)
        velocity = _thermal_velocity(sub, mass, jnp.asarray(kT, f))
    velocity = jnp.asarray(velocity, f)
    if velocity.shape != (N, 3):
        raise ParameterError(f"velocity must have shape (N, 3) = ({N}, 3); got {velocity.shape}")
    check_range("velocity", velocity)  # finite (a NaN gave T = NaN until the runner's first check)
    if params.cutoff.mode != "none":
        # minimum image: a pair may interact through one periodic image only
        reach = float(params.cutoff.r_cut) + (0.0 if skin is None else float(skin))
        edges = np.broadcast_to(np.asarray(box, float), (3,))
        if np.any(edges < 2.0 * reach):
            raise ParameterError(
                f"every box edge must be >= 2 (r_cut + skin) = {2.0 * reach:g} for the minimum-image convention; "
                f"got box edges {edges.tolist()}"
            )
    nbrs = _allocate(position, np.asarray(box), params.cutoff, skin, capacity_multiplier, builder, int(min_capacity), int(min_cell_capacity))
    force, pe, virial = _forces_energy_virial_jit(position, nbrs.idx, box, species, params, n_species)
    _check_initial_configuration(position, nbrs.idx, box, species, params, force, pe, min_separation)
    if max_energy_drift is not None:
        check_positive("max_energy_drift", max_energy_drift)
    chain = None
    if params.integrator == "nose_hoover":
        _check_no_drift(velocity, mass, given=given_velocity)
        chain = _thermostat(params).initialize(3 * N - 3, 0.5 * jnp.sum(mass[:, None] * velocity**2), params.kT)
    zero_i = jnp.zeros((), jnp.int32)
    ke = 0.5 * jnp.sum(mass[:, None] * velocity**2)
    reference = ke + pe if params.integrator == "nve" else jnp.asarray(jnp.nan, f)
    scale = ke + jnp.abs(pe)
    tail_e = tail_p = jnp.zeros((), f)
    if params.cutoff.tail_correction:
        tail_e, tail_p = _tail_jit(params.terms, params.cutoff, species, n_species, box)
    state = MDState(
        position, velocity, force, mass, species, box, nbrs, pe, virial, chain, key, zero_i, jnp.zeros((), f),
        jnp.zeros((), f), zero_i,
        jnp.asarray(nbrs.did_buffer_overflow, bool), jnp.asarray(reference, f), jnp.where(scale > 0, scale, 1.0).astype(f),
        jnp.asarray(tail_e, f), jnp.asarray(tail_p, f),
        n_species, 0.0 if skin is None else float(skin), float(capacity_multiplier), builder,
        float(params.cutoff.r_cut), None if max_energy_drift is None else float(max_energy_drift),
        bool(params.cutoff.tail_correction),
    )
    return state


MAX_DRIFT_FRACTION = 1e-6  # centre-of-mass KE / total KE that a Nose-Hoover start accepts (round-off passes)


def _check_no_drift(velocity, mass, *, given: bool) -> None:
    """Nose-Hoover: refuse a given ``velocity`` whose centre of mass moves.  The chain thermostats the total
    kinetic energy as 3N - 3 degrees of freedom, which assumes zero momentum (the chain conserves it): a drift
    counted as heat, and the internal motion was cooled to make room for it (a drift of 1 per particle on 32
    atoms at kT = 1 ran at an internal temperature of 0.59)."""
    v, m = _concrete(velocity), _concrete(mass)
    if not given or v is None or m is None:
        return
    v, m = v.astype(float), m.astype(float)
    ke = 0.5 * np.sum(m[:, None] * v**2)
    v_cm = np.sum(m[:, None] * v, 0) / np.sum(m)
    ke_cm = 0.5 * np.sum(m) * np.sum(v_cm**2)
    if ke_cm > MAX_DRIFT_FRACTION * ke:
        raise ParameterError(
            f"velocity: the centre of mass moves (v_cm = {v_cm.tolist()}, its kinetic energy {ke_cm:.4g} is "
            f"{ke_cm / ke:.3g} of the total {ke:.4g}; allowed with integrator='nose_hoover': <= {MAX_DRIFT_FRACTION:g} "
            f"of it): the chain thermostats 3N - 3 degrees of freedom and would count the drift as heat. Subtract the "
            f"centre-of-mass velocity first: velocity - sum(mass[:, None] * velocity, 0) / sum(mass)")


def _check_integer_species(species: np.ndarray, n_species) -> None:
    """Refuse species that are not integer-valued: the int32 cast truncated them (0.999999, read back from a float
    column, became species 0 and the mixture ran as one species).  Integer-valued floats (1.0) pass."""
    if species.dtype.kind in "iub":
        return
    allowed = f"[0, {int(n_species) - 1}]" if isinstance(n_species, (int, np.integer)) else "[0, n_species - 1]"
    if species.dtype.kind != "f":
        raise ParameterError(f"species must be integers in {allowed}; got an array of dtype {species.dtype}")
    flat = np.ravel(species).astype(float)
    bad = ~(np.isfinite(flat) & (flat == np.round(flat)))
    if np.any(bad):
        i = int(np.flatnonzero(bad)[0])
        raise ParameterError(f"species must be integers in {allowed}; got {float(flat[i])!r} at particle {i} "
                             "(a float species is not rounded: the int32 cast would truncate it)")


def _concrete(x):
    try:
        return np.asarray(x)
    except Exception:  # a tracer (init under jit/vmap): checks are skipped, as check_range does
        return None


@jax.jit  # one program (run eagerly, the force computation is ~90 tiny ones)
def _with_params_jit(state: "MDState", params: "MDParams") -> "MDState":
    old_pe = state.potential_energy
    out = _update_forces(state, params)  # the list updated as a step does (and an overflow flagged for the runner)
    return _with_tails(replace(out, reference_energy=state.reference_energy + (out.potential_energy - old_pe)), params)


def _with_tails(state: "MDState", params: "MDParams") -> "MDState":
    """``state`` with the tail energy and pressure of ``params`` (a state without tail corrections as it is)."""
    if not state.tail_correction:
        return state
    tail_e, tail_p = tail_corrections(params.terms, params.cutoff, _species_counts(state), _volume(state))
    return replace(state, tail_energy=tail_e, tail_pressure=tail_p)


# One compiled program each (cached by shape) for the numeric parts of init: run eagerly they were ~90 tiny
# programs per call, ~10 s of compilation for each new system size on a 2-core CPU.
_forces_energy_virial_jit = jax.jit(forces_energy_virial, static_argnums=5)


@jax.jit(static_argnums=(1, 3))
def _tail_jit(terms, cutoff, species, n_species, box):
    return tail_corrections(terms, cutoff, _counts(species, n_species, box.dtype), jnp.prod(box))


@jax.jit
def _thermal_velocity(key, mass, kT):
    """Gaussian velocities with zero total momentum, scaled to exactly kT per degree of freedom (3N - 3)."""
    N = mass.shape[0]
    velocity = jax.random.normal(key, (N, 3), mass.dtype) / jnp.sqrt(mass)[:, None]
    velocity = velocity - jnp.sum(mass[:, None] * velocity, 0) / jnp.sum(mass)
    ke = 0.5 * jnp.sum(mass[:, None] * velocity**2)
    return velocity * jnp.sqrt(kT * (3 * N - 3) / (2.0 * ke))


def _finite_at_contact(term) -> bool:
    """Plummer softening s > 0 keeps U and F finite at r = 0 (every other term diverges there)."""
    if not isinstance(term, pot.SoftenedGravity):
        return False
    s = _concrete(term.softening)
    return s is not None and bool(np.all(s > 0))


def _check_initial_configuration(position, idx, box, species, params, force, pe, min_separation):
    """Refuse overlapping or coinciding particles with a message naming the pair and the remedy."""
    R, nb, sp = _concrete(position), _concrete(idx), _concrete(species)
    if R is None or nb is None or sp is None:
        return
    R = R.astype(float)
    N = R.shape[0]
    boxn = np.asarray(box, float)
    mask = nb < N
    j = np.minimum(nb, N - 1)
    d = R[:, None, :] - R[j]
    d -= boxn * np.round(d / boxn)
    r = np.where(mask, np.sqrt(np.sum(d * d, -1)), np.inf)
    remedy = (
        "Remedy: move them apart (start from md.fcc_lattice or a random placement that rejects overlaps), "
        "lower the density, or minimise the energy first"
    )
    if np.any(r == 0.0) and not all(_finite_at_contact(t) for t in params.terms):
        i, k = np.argwhere(r == 0.0)[0]
        raise ParameterError(f"position: particles {i} and {int(j[i, k])} coincide (distance 0); pair forces are infinite there. {remedy}.")
    if min_separation is not None:
        check_positive("min_separation", min_separation)
        for t in params.terms:
            sig = getattr(t, "sigma", None)
            if sig is None:
                continue
            sig = np.asarray(sig, float)
            sig_pair = sig.reshape(-1)[0] if sig.size == 1 else sig[sp[:, None], sp[j]]
            ratio = r / sig_pair
            if np.min(ratio) < min_separation:
                i, k = np.unravel_index(np.argmin(ratio), ratio.shape)
                jj = int(j[i, k])
                sab = float(np.broadcast_to(sig_pair, r.shape)[i, k])
                raise ParameterError(
                    f"position: particles {int(i)} and {jj} are {float(r[i, k]):.4g} apart = {float(ratio[i, k]):.3g} sigma "
                    f"(sigma_ab = {sab:g}); min_separation is {min_separation:g} sigma (allowed: r >= min_separation * sigma). "
                    f"The r^-n wall there would blow up the first steps. {remedy}; or pass min_separation=None to skip this check."
                )
    f_host, pe_host = _concrete(force), _concrete(pe)
    if f_host is not None and not (np.all(np.isfinite(f_host)) and np.isfinite(pe_host)):
        bad = np.nonzero(~np.all(np.isfinite(f_host), axis=1))[0]
        i = int(bad[0]) if len(bad) else int(np.argmin(np.min(r, 1)))
        k = int(np.argmin(r[i]))
        raise ParameterError(
            f"position: the initial energy/forces are not finite; particle {i} has its nearest neighbour {int(j[i, k])} at "
            f"{float(r[i, k]):.4g} (pair potentials overflow at small r in {position.dtype}). {remedy}."
        )


def reallocate(state: MDState, capacity_multiplier: float | None = None) -> MDState:
    """Host side: rebuild the neighbour list with more capacity (after an overflow)."""
    cm = state.capacity_multiplier if capacity_multiplier is None else capacity_multiplier
    if state.neighbors.update_fn is _brute_update:
        return replace(state, overflow=jnp.zeros((), bool))
    if isinstance(state.neighbors.update_fn, _neighbors.Updater):
        # grow from the current capacity: re-allocating at the start positions of a run that
        # later clusters (a vapour nucleating) would size the list for the dilute start again
        factor = cm / state.capacity_multiplier if cm > state.capacity_multiplier else 1.5
        nbrs = _neighbors.grow(state.neighbors, state.position, factor=factor)
    else:
        box = np.asarray(state.box)
        nbrs = make_neighbor_fns(box, state.r_cut, state.skin, cm, state.builder).allocate(state.position)
    return replace(state, neighbors=nbrs, overflow=jnp.asarray(nbrs.did_buffer_overflow, bool), capacity_multiplier=float(cm))


def _thermostat(params: MDParams):
    _check_chain_length(params.chain_length)  # params built by dataclasses.replace skip MDParams.create
    return jmd_simulate.nose_hoover_chain(params.dt, params.chain_length, 2, 3, params.tau)


def _update_forces(state: MDState, params: MDParams) -> MDState:
    nbrs = state.neighbors.update(state.position)
    rebuilt = jnp.any(nbrs.reference_position != state.neighbors.reference_position)
    force, pe, virial = forces_energy_virial(state.position, nbrs.idx, state.box, state.species, params, state.n_species)
    return replace(
        state, neighbors=nbrs, force=force, potential_energy=pe, virial=virial,
        rebuilds=state.rebuilds + rebuilt.astype(jnp.int32),
        overflow=state.overflow | jnp.asarray(nbrs.did_buffer_overflow, bool),
    )


def _kick(state, dt):
    return replace(state, velocity=state.velocity + dt * state.force / state.mass[:, None])


def _drift(state, dt):
    return replace(state, position=jnp.mod(state.position + dt * state.velocity, state.box))


def step(state: MDState, params: MDParams) -> MDState:
    """One time step with ``params.integrator``; pure, jittable, differentiable."""
    require_scope(state.position.dtype, "a float64 MD state",
                  "create the state and run it inside `with particlejax.core.precision('float64'):`")
    dt = params.dt
    if params.integrator == "nve":
        state = _kick(state, 0.5 * dt)
        state = _drift(state, dt)
        state = _update_forces(state, params)
        state = _kick(state, 0.5 * dt)
    elif params.integrator == "langevin":
        # BAOAB: B(dt/2) A(dt/2) O(dt) A(dt/2) [forces] B(dt/2)
        state = _kick(state, 0.5 * dt)
        state = _drift(state, 0.5 * dt)
        key, sub = jax.random.split(state.key)
        c1 = jnp.exp(-params.gamma * dt)
        noise = jax.random.normal(sub, state.velocity.shape, state.velocity.dtype)
        v = c1 * state.velocity + jnp.sqrt((1.0 - c1**2) * params.kT / state.mass)[:, None] * noise
        state = replace(state, velocity=v, key=key)
        state = _drift(state, 0.5 * dt)
        state = _update_forces(state, params)
        state = _kick(state, 0.5 * dt)
    else:  # nose_hoover
        thermostat = _thermostat(params)
        # jax-md rebuilds the chain masses Q = kT tau^2 from the chain's own tau: give it the params' (the tau
        # frozen at init made a changed params.tau a no-op, with a zero gradient). Strongly typed: jax-md
        # squares it with a float32 2, which turns a weakly typed tau (jnp.asarray(0.1)) into float32.
        tau = jnp.asarray(params.tau, state.velocity.dtype)
        chain = thermostat.update_mass(state.chain.set(tau=tau), jnp.asarray(params.kT, state.velocity.dtype))
        p, chain = thermostat.half_step(state.velocity * state.mass[:, None], chain, params.kT)
        state = replace(state, velocity=p / state.mass[:, None])
        state = _kick(state, 0.5 * dt)
        state = _drift(state, dt)
        state = _update_forces(state, params)
        state = _kick(state, 0.5 * dt)
        chain = chain.set(kinetic_energy=kinetic_energy(state))
        p, chain = thermostat.half_step(state.velocity * state.mass[:, None], chain, params.kT)
        state = replace(state, velocity=p / state.mass[:, None], chain=chain)
    if params.integrator != "nve":  # the total energy is not conserved: no NVE health check
        state = replace(state, reference_energy=jnp.full_like(state.reference_energy, jnp.nan))
    state = _with_tails(state, params)  # the tail of these params, for frame()
    time, time_error = clock.advance(state.time, state.time_error, dt)
    return replace(state, step_count=state.step_count + 1, time=time, time_error=time_error)


def nose_hoover_invariant(state: MDState, params: MDParams):
    """Conserved quantity of the Nose-Hoover chain (total energy + chain energy)."""
    c = state.chain
    e = total_energy(state) + c.momentum[0] ** 2 / (2 * c.mass[0]) + c.degrees_of_freedom * params.kT * c.position[0]
    for r, p, m in zip(c.position[1:], c.momentum[1:], c.mass[1:]):
        e = e + p**2 / (2 * m) + params.kT * r
    return e


def radial_distribution(positions, box, r_max: float, n_bins: int = 100):
    """g(r) averaged over frames ``positions`` (F, N, 3) in a periodic box: (bin centres, g).

    Normalised by the ideal-gas pair count ``N (N-1)/(2 V) 4 pi r^2 dr`` (exact shell volumes).
    """
    positions = np.asarray(positions, float)
    if positions.ndim not in (2, 3) or positions.shape[-1] != 3:  # (N, 2) raised a raw numpy broadcast error
        raise ParameterError(f"positions must have shape (F, N, 3) or (N, 3); got {positions.shape}")
    if positions.ndim == 2:
        positions = positions[None]
    box = np.broadcast_to(np.asarray(box, float), (3,))
    if not 0 < r_max <= 0.5 * np.min(box):
        raise ParameterError(f"r_max must be in (0, box/2 = {0.5 * np.min(box):g}]; got {r_max}")
    check_integer("n_bins", n_bins, 1)
    F, N, _ = positions.shape
    edges = np.linspace(0.0, r_max, n_bins + 1)
    hist = np.zeros(n_bins)
    iu = np.triu_indices(N, 1)
    for R in positions:
        d = R[:, None, :] - R[None, :, :]
        d -= box * np.round(d / box)
        r = np.sqrt(np.sum(d * d, -1))[iu]
        hist += np.histogram(r, bins=edges)[0]
    V = np.prod(box)
    shell = 4.0 / 3.0 * math.pi * (edges[1:] ** 3 - edges[:-1] ** 3)
    ideal = 0.5 * N * (N - 1) / V * shell * F
    return 0.5 * (edges[1:] + edges[:-1]), hist / ideal


def fcc_lattice(cells, density: float):
    """fcc positions (4 cells^3, 3) and box edge for a reduced number density (LAMMPS ``lattice fcc rho``)."""
    counts = list(np.broadcast_to(np.asarray(cells, dtype=object), (3,)))
    for count in counts:  # (2.7 became 2 cells, 0 an empty lattice)
        check_integer("cells", count.item() if isinstance(count, np.generic) else count, 1)
    cells = np.asarray(counts, int)
    check_positive("density", density)
    a = (4.0 / density) ** (1.0 / 3.0)
    basis = np.array([[0, 0, 0], [0.5, 0.5, 0], [0.5, 0, 0.5], [0, 0.5, 0.5]])
    grid = np.stack(np.meshgrid(*[np.arange(c) for c in cells], indexing="ij"), -1).reshape(-1, 1, 3)
    pos = ((grid + basis[None]) * a).reshape(-1, 3)
    return pos, cells * a
