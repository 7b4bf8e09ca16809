"""DEM contact-law parameters: explicit pytrees, every leaf differentiable.

Two contact laws (seed §2.2):

* :class:`LinearContact` -- constant normal and shear stiffness (seed eq. 1, 2);
* :class:`HertzMindlin` -- Hertz normal and Mindlin (no-slip) shear stiffness
  from the shear modulus G and Poisson's ratio nu (seed eq. 3, 4).  The seed's
  eq. 3 drops the factor 2/3 of PFC's manual; we implement Hertz theory,
  ``F_n = (4/3) E* sqrt(R*) u_n^{3/2}`` with ``E* = G / (1 - nu)`` for two
  spheres of the same material, which equals PFC's
  ``2 G sqrt(2 R~) / (3 (1 - nu)) u_n^{3/2}``, ``R~ = 2 R1 R2 / (R1 + R2)``.
  Mindlin's tangential stiffness ``k_s = 4 G sqrt(R* u_n) / (2 - nu)`` equals
  seed eq. 4 once eq. 3's F_n is inserted.

Damping (seed eq. 5-7) is given either as damping *ratios* beta in [0, 1]
(``damping="ratio"``: c = 2 beta sqrt(m* k), k the tangent stiffness dF/du),
or as LAMMPS's damping *per unit effective mass* gamma >= 0
(``damping="per_unit_mass"``: c = m* gamma, as in ``gran/hooke/history``).
The choice is static and lives in :class:`particlejax.dem.state.DEMConfig`; a mode given to
``create`` is kept in the parameters (a static field) so that :func:`particlejax.dem.init` takes it,
and a step with parameters of the other mode is refused.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_positive, check_range, pytree_dataclass, static_field
from particlejax.core.validation import is_real_number


def _as_float(x: Any) -> jax.Array:
    return jnp.asarray(x, dtype=jnp.result_type(float))


@pytree_dataclass
class LinearContact:
    """Linear spring-dashpot with Coulomb slider (PFC ``linear``, LAMMPS ``gran/hooke/history``).

    Attributes:
      normal_stiffness: k_n [N/m] (> 0).
      shear_stiffness: k_s [N/m] (>= 0).
      normal_damping: beta_n in [0, 1] (ratio) or gamma_n >= 0 [1/s] (per unit mass).
      shear_damping: beta_s in [0, 1] (ratio) or gamma_s >= 0 [1/s] (per unit mass).
      friction: Coulomb coefficient mu >= 0 (seed eq. 8).
      gravity: acceleration vector [m/s^2], shape (dim,).
      local_damping: PFC local damping coefficient alpha in [0, 1) (used only when the config enables it).
      damping: static, "ratio" or "per_unit_mass" as given to ``create``; None: not said (ratio unless
        ``dem.init`` is told otherwise).
    """

    normal_stiffness: jax.Array
    shear_stiffness: jax.Array
    normal_damping: jax.Array
    shear_damping: jax.Array
    friction: jax.Array
    gravity: jax.Array
    local_damping: jax.Array
    damping: str | None = static_field(default=None)

    @staticmethod
    def create(
        normal_stiffness,
        shear_stiffness=0.0,
        normal_damping=0.0,
        shear_damping=0.0,
        friction=0.0,
        gravity=(0.0, 0.0, 0.0),
        local_damping=0.0,
        damping: str | None = None,
    ) -> "LinearContact":
        """Validated constructor (``damping`` says how to read the damping values: "ratio", the default, or
        "per_unit_mass"; kept for :func:`particlejax.dem.init`)."""
        _check_scalars(normal_stiffness=normal_stiffness, shear_stiffness=shear_stiffness)
        check_positive("normal_stiffness", normal_stiffness)
        check_range("shear_stiffness", shear_stiffness, 0.0)
        _check_gravity(gravity)
        _check_common(normal_damping, shear_damping, friction, local_damping, damping)
        values = map(_as_float, (normal_stiffness, shear_stiffness, normal_damping, shear_damping, friction, gravity, local_damping))
        return LinearContact(*values, damping=damping)


@pytree_dataclass
class HertzMindlin:
    """Hertz (normal) - Mindlin (shear) contact with viscous damping and a Coulomb slider.

    The laws are the spheres'; in 2D they act on discs whose masses are per unit thickness, so a
    disc is a slab one length unit thick and the results depend on the length unit (docs/dem.md).

    Attributes:
      shear_modulus: G [Pa] (> 0).
      poisson_ratio: nu in (-1, 0.5).
      normal_damping, shear_damping, friction, gravity, local_damping, damping: as in :class:`LinearContact`.
    """

    shear_modulus: jax.Array
    poisson_ratio: jax.Array
    normal_damping: jax.Array
    shear_damping: jax.Array
    friction: jax.Array
    gravity: jax.Array
    local_damping: jax.Array
    damping: str | None = static_field(default=None)

    @staticmethod
    def create(
        shear_modulus,
        poisson_ratio,
        normal_damping=0.0,
        shear_damping=0.0,
        friction=0.0,
        gravity=(0.0, 0.0, 0.0),
        local_damping=0.0,
        damping: str | None = None,
    ) -> "HertzMindlin":
        _check_scalars(shear_modulus=shear_modulus, poisson_ratio=poisson_ratio)
        check_positive("shear_modulus", shear_modulus)
        check_range("poisson_ratio", poisson_ratio, -1.0, 0.5, low_inclusive=False, high_inclusive=False)
        _check_gravity(gravity)
        _check_common(normal_damping, shear_damping, friction, local_damping, damping)
        values = map(_as_float, (shear_modulus, poisson_ratio, normal_damping, shear_damping, friction, gravity, local_damping))
        return HertzMindlin(*values, damping=damping)


ContactParams = LinearContact | HertzMindlin


def _check_common(normal_damping, shear_damping, friction, local_damping, damping: str) -> None:
    """Checks shared by both contact laws: damping values, friction, local damping."""
    _check_scalars(normal_damping=normal_damping, shear_damping=shear_damping, friction=friction, local_damping=local_damping)
    _check_damping(normal_damping, shear_damping, damping)
    check_range("friction", friction, 0.0)
    check_range("local_damping", local_damping, 0.0, 1.0, high_inclusive=False)


def check_scalar(name: str, value, why: str = "") -> None:
    """One real number (a string was converted silently, an array broadcast or failed later with a raw
    TypeError); ``why`` is added to the shape message.  Tracers pass."""
    if isinstance(value, jax.core.Tracer):
        return
    # a bool is not a number here: LinearContact.create(True) made k_n = 1, friction=True mu = 1
    if not is_real_number(value, scalar=False):
        raise ParameterError(f"{name} must be a number; got {value!r}")
    shape = np.shape(value)
    if shape != ():
        raise ParameterError(f"{name} must be a scalar{why}; got shape {shape}")


def _check_scalars(**values) -> None:
    """Every contact value is one number for every contact: an array was broadcast over the neighbour slots
    (meaningless) or failed deep in init.  Tracers pass: a vmapped sweep's leaves are per-member scalars there,
    and a concrete stacked batch goes to the batched step, not through here."""
    for name, value in values.items():
        check_scalar(name, value, " (one value for every contact)")


def _check_gravity(gravity) -> None:
    if isinstance(gravity, jax.core.Tracer):
        return
    if not is_real_number(gravity, scalar=False):  # (True, False, False) was read as (1, 0, 0)
        raise ParameterError(f"gravity must be a vector of 2 or 3 numbers; got {gravity!r}")
    shape = np.shape(gravity)
    if shape not in ((2,), (3,)):
        raise ParameterError(f"gravity must be a vector of 2 or 3 components; got shape {shape}")
    check_range("gravity", gravity)  # finite


def _check_damping(normal, shear, damping: str | None) -> None:
    if damping is None or damping == "ratio":
        check_range("normal_damping (ratio beta_n)", normal, 0.0, 1.0)
        check_range("shear_damping (ratio beta_s)", shear, 0.0, 1.0)
    elif damping == "per_unit_mass":
        check_range("normal_damping (gamma_n per unit mass)", normal, 0.0)
        check_range("shear_damping (gamma_s per unit mass)", shear, 0.0)
    else:
        raise ParameterError(f"damping must be 'ratio' or 'per_unit_mass'; got {damping!r}")


def validate(params, damping: str, dim: int) -> None:
    """Check concrete parameter values (no-op on tracers)."""
    if isinstance(params, DEMParams):
        if params.rolling is not None:
            RollingResistance.create(params.rolling.rolling_friction, params.rolling.rolling_stiffness_factor)
        if params.bond is not None:
            b = params.bond
            ParallelBond.create(b.normal_stiffness, b.shear_stiffness, b.tensile_strength, b.shear_strength, b.radius_multiplier)
        params = params.contact
    if isinstance(params, LinearContact):
        LinearContact.create(params.normal_stiffness, params.shear_stiffness, params.normal_damping, params.shear_damping, params.friction, params.gravity, params.local_damping, damping)
    elif isinstance(params, HertzMindlin):
        HertzMindlin.create(params.shear_modulus, params.poisson_ratio, params.normal_damping, params.shear_damping, params.friction, params.gravity, params.local_damping, damping)
    else:
        raise ParameterError(f"params must be LinearContact, HertzMindlin or DEMParams; got {type(params).__name__}")
    g = jnp.shape(params.gravity)
    if g != (dim,):
        raise ParameterError(f"gravity must have shape ({dim},) for a {dim}D scene; got shape {g}")


# -- optional physics (off unless given) ----------------------------------


@pytree_dataclass
class RollingResistance:
    """PFC ``rrlinear``-type rolling resistance (Itasca PFC 5 manual; Ai et al. 2011, type C without dashpot).

    A rolling spring of stiffness ``k_r = rolling_stiffness_factor * k_s * R~^2``
    (``k_s`` the contact's tangent shear stiffness, ``R~ = R1 R2 / (R1 + R2)``,
    ``R~ = R`` on a wall; PFC's default is factor 1) accumulates the relative
    bend rotation ``(omega_2 - omega_1) dt`` (its tangential part in 3D: twist
    is not resisted) into a moment, capped at ``mu_r R~ F_n``.

    Attributes:
      rolling_friction: mu_r >= 0 (dimensionless).
      rolling_stiffness_factor: > 0, multiplies PFC's k_s R~^2.
    """

    rolling_friction: jax.Array
    rolling_stiffness_factor: jax.Array

    @staticmethod
    def create(rolling_friction, rolling_stiffness_factor=1.0) -> "RollingResistance":
        _check_scalars(rolling_friction=rolling_friction, rolling_stiffness_factor=rolling_stiffness_factor)
        check_range("rolling_friction", rolling_friction, 0.0)
        check_positive("rolling_stiffness_factor", rolling_stiffness_factor)
        return RollingResistance(_as_float(rolling_friction), _as_float(rolling_stiffness_factor))


@pytree_dataclass
class ParallelBond:
    """Parallel bond of Potyondy & Cundall (2004), acting in parallel with the contact law.

    A bond is a cylinder (3D) or a slab of unit thickness (2D) of radius
    ``R_b = radius_multiplier * min(R1, R2)`` glued between two particles:
    area A = pi R_b^2, I = pi R_b^4 / 4, J = pi R_b^4 / 2 (3D); A = 2 R_b,
    I = 2 R_b^3 / 3 (2D).  It carries a normal force (total form,
    ``F_n = k_n A (d - d_0)``, tension > 0), a shear force and bending/twisting
    moments (incremental, P&C eq. 5-8) and breaks irreversibly when
    ``sigma_max = F_n / A + |M_b| R_b / I >= tensile_strength`` or
    ``tau_max = |F_s| / A + |M_t| R_b / J >= shear_strength`` (P&C eq. 9-10).

    Attributes:
      normal_stiffness: k_n per area [Pa/m] (> 0).
      shear_stiffness: k_s per area [Pa/m] (>= 0).
      radius_multiplier: lambda (> 0).
      tensile_strength: sigma_c [Pa] (>= 0; 0 breaks a bond on the first step it is not in compression:
        P&C's ``>=`` holds for an unloaded bond, sigma_max = 0, too).
      shear_strength: tau_c [Pa] (>= 0; 0 breaks every bond on its first step, as tau_max >= 0 always).
    """

    normal_stiffness: jax.Array
    shear_stiffness: jax.Array
    radius_multiplier: jax.Array
    tensile_strength: jax.Array
    shear_strength: jax.Array

    @staticmethod
    def create(normal_stiffness, shear_stiffness, tensile_strength=float("inf"), shear_strength=float("inf"),
               radius_multiplier=1.0) -> "ParallelBond":
        _check_scalars(**{"bond normal_stiffness": normal_stiffness, "bond shear_stiffness": shear_stiffness,
                          "bond tensile_strength": tensile_strength, "bond shear_strength": shear_strength,
                          "bond radius_multiplier": radius_multiplier})
        check_positive("bond normal_stiffness (per area)", normal_stiffness)
        check_range("bond shear_stiffness (per area)", shear_stiffness, 0.0)
        check_positive("bond radius_multiplier", radius_multiplier)
        for name, value in (("bond tensile_strength", tensile_strength), ("bond shear_strength", shear_strength)):
            if isinstance(value, jax.core.Tracer):  # vmap/grad over the strengths: checked on the concrete values
                continue
            arr = np.asarray(value, dtype=float)
            if np.any(np.isnan(arr)) or np.any(arr < 0):
                raise ParameterError(f"{name} must be in [0, inf]; got {value}")
        return ParallelBond(*map(_as_float, (normal_stiffness, shear_stiffness, radius_multiplier, tensile_strength, shear_strength)))


@pytree_dataclass
class DEMParams:
    """A contact law plus optional physics; ``step(state, DEMParams(...))``.

    Every member is a pytree leaf group: ``jax.grad`` over a ``DEMParams``
    gives gradients for the contact law, the rolling resistance and the bonds.
    Members left ``None`` are not traced.
    """

    contact: LinearContact | HertzMindlin
    rolling: RollingResistance | None = None
    bond: ParallelBond | None = None

    @property
    def gravity(self) -> jax.Array:
        return self.contact.gravity

    @property
    def local_damping(self) -> jax.Array:
        return self.contact.local_damping


def split(params) -> tuple[LinearContact | HertzMindlin, RollingResistance | None, ParallelBond | None]:
    """(contact law, rolling resistance or None, bond parameters or None) of any accepted params."""
    if isinstance(params, DEMParams):
        return params.contact, params.rolling, params.bond
    return params, None, None
