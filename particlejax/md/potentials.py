"""Pair potentials of seed section 5.2 as pure functions of the squared distance.

Every potential is a :func:`pytree_dataclass` whose leaves are its
(differentiable) parameters.  Species-pair parameters are ``(S, S)`` matrices
(build them from per-species values with :func:`lorentz_berthelot`);
per-particle parameters (charges, masses for gravity) are ``(N,)`` vectors.

``term.pair_energy(r2, pair, r_cut)`` returns the *untruncated* pair energy
for squared distances ``r2`` (any shape) of the pairs described by ``pair``
(a :class:`Pairs`); the cut-off is applied by :func:`cutoff_energy`.  Writing
the potentials in ``r2`` lets the 12-6 Lennard-Jones run without a square
root.  Forces are obtained by automatic differentiation of these energies
(seed eq. 52); the closed form eq. 53 is only used in the tests.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_positive, check_range, pytree_dataclass, static_field
from particlejax.core.validation import is_real_number

CUTOFF_MODES = ("truncate", "shift", "switch", "none")
COULOMB_METHODS = ("cut", "shifted_force", "reaction_field")


class Pairs(NamedTuple):
    """Who the pairs are: broadcastable index arrays (same shape as ``r2``)."""

    i: jax.Array  # particle index of the first partner
    j: jax.Array  # particle index of the second partner
    species_i: jax.Array
    species_j: jax.Array
    n_species: int  # static: with one species the matrices are read without gathers


def _pair_value(matrix: jax.Array, pair: Pairs) -> jax.Array:
    """``matrix[species_i, species_j]`` (a scalar read when there is one species)."""
    matrix = jnp.asarray(matrix)
    if matrix.ndim == 0:
        return matrix
    if pair.n_species == 1:
        return matrix.reshape(-1)[0]
    return matrix[pair.species_i, pair.species_j]


def _as_matrix(name: str, value, n_species: int | None = None) -> jax.Array:
    arr = jnp.asarray(value, dtype=jnp.zeros(()).dtype)
    if arr.ndim == 0:
        arr = arr.reshape(1, 1) if n_species is None else jnp.full((n_species, n_species), arr)
    if arr.ndim != 2 or arr.shape[0] != arr.shape[1]:
        raise ParameterError(f"{name} must be a scalar or a square (species x species) matrix; got shape {arr.shape}")
    if not isinstance(arr, jax.core.Tracer) and not np.allclose(np.asarray(arr), np.asarray(arr).T):
        # (a traced matrix, built inside jax.grad or jax.vmap, cannot be inspected: checked where values are concrete)
        raise ParameterError(f"{name} must be a symmetric species matrix ({name}[a, b] == {name}[b, a])")
    return arr


def mie_prefactor(n, m):
    """alpha of seed eq. 49: ``(n/(n-m)) (n/m)^(m/(n-m))`` = ``1/(n-m) (n^n/m^m)^(1/(n-m))``; 4 for 12-6."""
    _check_exponents(n, m)
    n = jnp.asarray(n)
    m = jnp.asarray(m)
    return jnp.exp((n * jnp.log(n) - m * jnp.log(m)) / (n - m) - jnp.log(n - m))


def _check_exponents(n, m) -> None:
    """Concrete exponents need n > m > 0 (n = m gave NaN, or a ZeroDivisionError in mie_minimum)."""
    if isinstance(n, jax.core.Tracer) or isinstance(m, jax.core.Tracer):
        return
    n_arr, m_arr = np.asarray(n, float), np.asarray(m, float)
    if not np.all(np.isfinite(n_arr) & np.isfinite(m_arr) & (m_arr > 0) & (n_arr > m_arr)):
        raise ParameterError(f"the Mie exponents need n > m > 0 (n repulsive, m attractive); got n={n!r}, m={m!r}")


def lorentz_berthelot(sigma, epsilon):
    """Per-species ``sigma`` and ``epsilon`` (length S) -> (S, S) matrices by the Lorentz-Berthelot rules.

    ``sigma_ab = (sigma_a + sigma_b) / 2`` (arithmetic) and ``epsilon_ab = sqrt(epsilon_a epsilon_b)`` (geometric).
    """
    sigma = jnp.atleast_1d(jnp.asarray(sigma))
    epsilon = jnp.atleast_1d(jnp.asarray(epsilon))
    check_positive("sigma", sigma)
    check_positive("epsilon", epsilon)
    if sigma.shape != epsilon.shape or sigma.ndim != 1:  # (2, 2) and (3, 3) matrices came back, one value unused
        raise ParameterError(f"sigma and epsilon must have one value per species each, of one length; got "
                             f"shapes {sigma.shape} and {epsilon.shape}")
    return 0.5 * (sigma[:, None] + sigma[None, :]), jnp.sqrt(epsilon[:, None] * epsilon[None, :])


@pytree_dataclass
class LennardJones:
    """12-6 Lennard-Jones, seed eq. 51: ``4 eps [(sigma/r)^12 - (sigma/r)^6]`` (eq. 49 with n=12, m=6, alpha=4)."""

    species_matrices = ("epsilon", "sigma")  # (S, S) leaves: md.init checks S against n_species

    epsilon: jax.Array
    sigma: jax.Array

    @staticmethod
    def create(epsilon=1.0, sigma=1.0) -> "LennardJones":
        check_positive("epsilon", epsilon)
        check_positive("sigma", sigma)
        return LennardJones(_as_matrix("epsilon", epsilon), _as_matrix("sigma", sigma))

    def pair_energy(self, r2, pair: Pairs, r_cut=None):
        eps = _pair_value(self.epsilon, pair)
        sig = _pair_value(self.sigma, pair)
        s6 = (sig * sig / r2) ** 3
        return 4.0 * eps * (s6 * s6 - s6)

    def tail_integrals(self, r_cut):
        """(int_rc^inf r^2 U dr, int_rc^inf r^3 U' dr) as (S, S) matrices, for the long-range corrections."""
        return Mie(self.epsilon, self.sigma, jnp.full_like(self.sigma, 12.0), jnp.full_like(self.sigma, 6.0)).tail_integrals(r_cut)


@pytree_dataclass
class Mie:
    """Generalised n-m Lennard-Jones (Mie) potential, seed eq. 49: ``alpha eps [(sigma/r)^n - (sigma/r)^m]``.

    ``alpha = 1/(n-m) (n^n / m^m)^(1/(n-m))`` puts the minimum at
    ``r = (n/m)^(1/(n-m)) sigma`` with depth ``-eps``.  ``n`` and ``m`` are
    leaves (differentiable); evaluating ``x^n`` for traced ``n`` costs a log
    and two exps per pair, so use :class:`LennardJones` for fixed 12-6.
    """

    species_matrices = ("epsilon", "sigma", "n", "m")

    epsilon: jax.Array
    sigma: jax.Array
    n: jax.Array
    m: jax.Array

    @staticmethod
    def create(epsilon=1.0, sigma=1.0, n=12.0, m=6.0) -> "Mie":
        check_positive("epsilon", epsilon)
        check_positive("sigma", sigma)
        # The tail integral and the prefactor need m > 3 (finite long-range correction) and n > m.
        check_range("m (attractive exponent)", m, 3.0, None, low_inclusive=False)
        check_range("n (repulsive exponent)", n, 3.0, None, low_inclusive=False)
        if isinstance(n, jax.core.Tracer) or isinstance(m, jax.core.Tracer):
            return Mie(_as_matrix("epsilon", epsilon), _as_matrix("sigma", sigma), _as_matrix("n", n), _as_matrix("m", m))
        n_arr, m_arr = np.asarray(n, float), np.asarray(m, float)
        if np.any(n_arr <= m_arr):
            raise ParameterError(f"n (repulsive exponent) must be > m (attractive exponent); got n={n!r}, m={m!r}")
        return Mie(_as_matrix("epsilon", epsilon), _as_matrix("sigma", sigma), _as_matrix("n", n), _as_matrix("m", m))

    def pair_energy(self, r2, pair: Pairs, r_cut=None):
        eps = _pair_value(self.epsilon, pair)
        sig = _pair_value(self.sigma, pair)
        n = _pair_value(self.n, pair)
        m = _pair_value(self.m, pair)
        log_s = 0.5 * jnp.log(sig * sig / r2)  # log(sigma / r)
        return mie_prefactor(n, m) * eps * (jnp.exp(n * log_s) - jnp.exp(m * log_s))

    def tail_integrals(self, r_cut):
        x = self.sigma / r_cut
        a = mie_prefactor(self.n, self.m) * self.epsilon * self.sigma**3
        n, m = self.n, self.m
        energy = a * (x ** (n - 3) / (n - 3) - x ** (m - 3) / (m - 3))
        virial = a * (-n * x ** (n - 3) / (n - 3) + m * x ** (m - 3) / (m - 3))
        return energy, virial


@pytree_dataclass
class Morse:
    """Morse potential ``D [(1 - exp(-a (r - r0)))^2 - 1]``: minimum -D at r0, zero at infinity."""

    species_matrices = ("well_depth", "width", "r_min")

    well_depth: jax.Array
    width: jax.Array  # a, inverse length
    r_min: jax.Array

    @staticmethod
    def create(well_depth=1.0, width=1.0, r_min=1.0) -> "Morse":
        check_positive("well_depth", well_depth)
        check_positive("width", width)
        check_positive("r_min", r_min)
        return Morse(_as_matrix("well_depth", well_depth), _as_matrix("width", width), _as_matrix("r_min", r_min))

    def pair_energy(self, r2, pair: Pairs, r_cut=None):
        d = _pair_value(self.well_depth, pair)
        a = _pair_value(self.width, pair)
        r0 = _pair_value(self.r_min, pair)
        e = jnp.exp(-a * (jnp.sqrt(r2) - r0))
        return d * ((1.0 - e) ** 2 - 1.0)


@pytree_dataclass
class Coulomb:
    """Point charges ``k q_i q_j / r`` with a cut-off treatment (no Ewald).

    ``method``:
      * ``"cut"``: plain ``k q_i q_j / r`` (then truncated/shifted/switched by the global cut-off mode),
      * ``"shifted_force"`` (default): ``k q_i q_j [1/r - 1/rc + (r - rc)/rc^2]`` -- energy and force
        both vanish at rc (Levitt et al. 1995; Fennell & Gezelter 2006 without damping),
      * ``"reaction_field"``: ``k q_i q_j [1/r + k_rf r^2 - c_rf]`` with
        ``k_rf = (eps_rf - 1) / ((2 eps_rf + 1) rc^3)``, ``c_rf = 1/rc + k_rf rc^2`` (Tironi et al. 1995).
    """

    per_particle = ("charge",)  # (N,) leaves: md.init checks them against N

    charge: jax.Array  # (N,)
    coulomb_constant: jax.Array
    dielectric_rf: jax.Array
    method: str = static_field("shifted_force")

    @staticmethod
    def create(charge, coulomb_constant=1.0, method="shifted_force", dielectric_rf=None) -> "Coulomb":
        if method not in COULOMB_METHODS:
            raise ParameterError(f"Coulomb method must be one of {COULOMB_METHODS}; got {method!r}")
        check_positive("coulomb_constant", coulomb_constant)
        if dielectric_rf is None:
            dielectric_rf = 78.5
        elif method != "reaction_field":  # read by the reaction field only (1e6 with shifted_force changed nothing)
            raise ParameterError(f"dielectric_rf is read by method='reaction_field' only, not {method!r}, so it would be "
                                 f"ignored; leave it out (got dielectric_rf={dielectric_rf!r})")
        check_range("dielectric_rf", dielectric_rf, 1.0, None)
        check_range("charge", charge)
        return Coulomb(jnp.asarray(charge, dtype=jnp.zeros(()).dtype), jnp.asarray(coulomb_constant, dtype=jnp.zeros(()).dtype), jnp.asarray(dielectric_rf, dtype=jnp.zeros(()).dtype), method)

    def pair_energy(self, r2, pair: Pairs, r_cut=None):
        qq = self.coulomb_constant * self.charge[pair.i] * self.charge[pair.j]
        r = jnp.sqrt(r2)
        if self.method == "cut" or r_cut is None:
            return qq / r
        if self.method == "shifted_force":
            return qq * (1.0 / r - 1.0 / r_cut + (r - r_cut) / r_cut**2)
        k_rf = (self.dielectric_rf - 1.0) / ((2.0 * self.dielectric_rf + 1.0) * r_cut**3)
        c_rf = 1.0 / r_cut + k_rf * r_cut**2
        return qq * (1.0 / r + k_rf * r2 - c_rf)


@pytree_dataclass
class SoftenedGravity:
    """Plummer-softened gravity ``-G m_i m_j / sqrt(r^2 + s^2)`` (use cut-off mode ``"none"`` for true long range)."""

    per_particle = ("mass",)

    mass: jax.Array  # (N,)
    gravitational_constant: jax.Array
    softening: jax.Array

    @staticmethod
    def create(mass, gravitational_constant=1.0, softening=0.1) -> "SoftenedGravity":
        check_positive("mass", mass)
        check_positive("gravitational_constant", gravitational_constant)
        check_positive("softening", softening)
        f = jnp.zeros(()).dtype
        return SoftenedGravity(jnp.asarray(mass, f), jnp.asarray(gravitational_constant, f), jnp.asarray(softening, f))

    def pair_energy(self, r2, pair: Pairs, r_cut=None):
        return -self.gravitational_constant * self.mass[pair.i] * self.mass[pair.j] / jnp.sqrt(r2 + self.softening**2)


@pytree_dataclass
class Cutoff:
    """How pair energies end at ``r_cut`` (all static: changing it recompiles).

    * ``"truncate"``: ``U(r)`` for ``r < rc``, 0 beyond -- LAMMPS ``pair_style lj/cut`` (energy jumps at rc),
    * ``"shift"``: ``U(r) - U(rc)`` for ``r < rc`` -- LAMMPS ``pair_modify shift yes``; same forces as truncate,
    * ``"switch"``: ``U(r) S(r)`` with jax-md's ``multiplicative_isotropic_cutoff`` polynomial
      ``S = (rc^2 - r^2)^2 (rc^2 + 2 r^2 - 3 ro^2) / (rc^2 - ro^2)^3`` on ``ro <= r < rc`` -- jax-md's default
      ``lennard_jones_pair`` (``ro = 2.0 sigma``, ``rc = 2.5 sigma``),
    * ``"none"``: no cut-off (brute-force pairs only; gravity, small systems).
    """

    r_cut: float = static_field(2.5)
    mode: str = static_field("truncate")
    r_onset: float | None = static_field(None)  # mode "switch" only (default 2.0 there)
    tail_correction: bool = static_field(False)

    def __post_init__(self):
        if self.r_onset is not None and self.mode != "switch":  # Cutoff(2.5, "truncate", r_onset=1.0) ignored it
            raise ParameterError(f"r_onset is read by cut-off mode 'switch' only, not {self.mode!r}, so it would be "
                                 f"ignored; leave it out (got r_onset={self.r_onset!r})")
        if self.mode == "switch" and self.r_onset is None:
            object.__setattr__(self, "r_onset", 2.0)
        for name in ("r_cut",) + (("r_onset",) if self.mode == "switch" else ()):  # Cutoff("2.5"): a raw TypeError below
            value = getattr(self, name)
            if not is_real_number(value):
                raise ParameterError(f"{name} must be a number in (0, inf); got {value!r} of type {type(value).__name__}")
        if self.mode not in CUTOFF_MODES:
            raise ParameterError(f"cut-off mode must be one of {CUTOFF_MODES}; got {self.mode!r}")
        if not isinstance(self.tail_correction, (bool, np.bool_)):  # "no" is truthy: the tail was applied
            raise ParameterError(f"tail_correction must be True or False; got {self.tail_correction!r}")
        if not (self.r_cut > 0 and math.isfinite(self.r_cut)):
            raise ParameterError(f"r_cut must be in (0, inf); got {self.r_cut!r}")
        if self.mode == "switch" and not (0 < self.r_onset < self.r_cut):
            raise ParameterError(f"r_onset must be in (0, r_cut={self.r_cut}); got {self.r_onset!r}")
        if self.tail_correction and self.mode in ("switch", "none"):
            raise ParameterError("tail_correction needs cut-off mode 'truncate' or 'shift' (the tail is the integral of U beyond rc)")


# Terms without tail_integrals, with tail_correction=True (they were silently left out: tail energy 0).  A long-range
# 1/r term has no finite tail; as LAMMPS's ``pair_modify tail yes`` with lj/cut/coul/cut, the LJ/Mie terms beside it
# are corrected and it is not.  Morse's tail is finite but not implemented: refused.
_DIVERGENT_TAIL = {
    "Coulomb": "the integral of r^2/r beyond r_cut diverges (a long-range 1/r interaction has no g(r) = 1 tail)",
    "SoftenedGravity": "the integral of r^2/r beyond r_cut diverges (use cut-off mode 'none' for all pairs instead)",
}


def check_tail_terms(terms, cutoff: Cutoff) -> None:
    """With ``cutoff.tail_correction``: refuse a Morse (or other) term without ``tail_integrals`` (its finite tail
    would be missing), and a set of terms none of which has one (nothing would be corrected); a Coulomb or gravity
    term beside an LJ/Mie term is left uncorrected, as LAMMPS does (its 1/r tail diverges)."""
    if not cutoff.tail_correction:
        return
    terms = tuple(terms)
    for term in terms:
        name = type(term).__name__
        if not hasattr(term, "tail_integrals") and name not in _DIVERGENT_TAIL:
            raise ParameterError(
                f"cutoff.tail_correction=True, but the {name} term has no tail correction (not implemented; its tail "
                "is finite, so leaving it out would be wrong); tail corrections are available for LennardJones and "
                "Mie terms only (allowed: tail_correction=False with this term)")
    if not any(hasattr(term, "tail_integrals") for term in terms):
        names = ", ".join(type(term).__name__ for term in terms)
        why = "; ".join(_DIVERGENT_TAIL[type(term).__name__] for term in terms)
        raise ParameterError(
            f"cutoff.tail_correction=True, but no term ({names}) has a tail correction: {why}; tail corrections are "
            "available for LennardJones and Mie terms only (allowed: tail_correction=False with these terms)")


def cutoff_energy(term, r2, pair: Pairs, cutoff: Cutoff):
    """The pair energy of ``term`` with the cut-off of ``cutoff`` applied (zero at and beyond rc)."""
    if cutoff.mode == "none":
        return term.pair_energy(r2, pair, None)
    rc = cutoff.r_cut
    rc2 = rc * rc
    inside = r2 < rc2
    safe = jnp.where(inside, r2, rc2)  # keep the untaken branch finite so gradients stay clean
    u = term.pair_energy(safe, pair, rc)
    if cutoff.mode == "shift":
        u = u - term.pair_energy(jnp.full_like(safe, rc2), pair, rc)
    elif cutoff.mode == "switch":
        ro2 = cutoff.r_onset**2
        s = (rc2 - safe) ** 2 * (rc2 + 2.0 * safe - 3.0 * ro2) / (rc2 - ro2) ** 3
        u = u * jnp.where(safe < ro2, 1.0, s)
    return jnp.where(inside, u, 0.0)


def tail_corrections(terms, cutoff: Cutoff, species_counts, volume):
    """Long-range corrections (energy, pressure) for the Mie/LJ terms, uniform g(r) = 1 beyond rc (a 1/r term beside them is
    not corrected; see :func:`check_tail_terms`).

    ``U_tail = (2 pi / V) sum_ab N_a N_b int_rc^inf r^2 U_ab dr`` and
    ``P_tail = -(2 pi / (3 V^2)) sum_ab N_a N_b int_rc^inf r^3 U'_ab dr`` (Allen & Tildesley eq. 2.144-2.145);
    for 12-6: ``U_tail/N = (8/3) pi rho eps sigma^3 [(sigma/rc)^9/3 - (sigma/rc)^3]``.
    """
    zero = jnp.zeros((), dtype=jnp.asarray(volume).dtype)
    if not cutoff.tail_correction:
        return zero, zero
    check_tail_terms(terms, cutoff)
    counts = jnp.asarray(species_counts, dtype=zero.dtype)
    n = counts.shape[0]
    nn = counts[:, None] * counts[None, :]
    energy, pressure = zero, zero
    for term in terms:
        if not hasattr(term, "tail_integrals"):  # a 1/r term beside LJ/Mie (check_tail_terms): not corrected
            continue
        e_int, v_int = term.tail_integrals(cutoff.r_cut)
        # An (S, S) species matrix may be larger than n_species (md.init allows S >= n_species): species
        # beyond the counts have no particles, so only the leading (n, n) block contributes.
        e_int = jnp.broadcast_to(_leading_block(e_int, n), nn.shape)
        v_int = jnp.broadcast_to(_leading_block(v_int, n), nn.shape)
        energy = energy + 2.0 * jnp.pi / volume * jnp.sum(nn * e_int)
        pressure = pressure - 2.0 * jnp.pi / (3.0 * volume**2) * jnp.sum(nn * v_int)
    return energy, pressure


def _leading_block(a, n: int):
    """The leading (n, n) block of a 2-D (S, S) matrix with S >= n ((1, 1) and scalars pass unchanged and broadcast)."""
    a = jnp.asarray(a)
    return a[:n, :n] if a.ndim == 2 else a


def mie_minimum(n, m, sigma=1.0):
    """Position of the minimum of eq. 49: ``(n/m)^(1/(n-m)) sigma``."""
    _check_exponents(n, m)
    return (n / m) ** (1.0 / (n - m)) * sigma
