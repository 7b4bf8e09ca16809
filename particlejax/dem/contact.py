"""Contact force kernel (seed §2.2-2.3), in components: every vector is a tuple of coordinate arrays.

One function, :func:`contact_response_c` (vectors as tuples of coordinate
arrays, which XLA on a CPU fuses into far fewer loops than stacked ``(dim, ...)``
arrays), serves particle-particle and particle-wall contacts; the callers
supply the geometry.  :func:`contact_response` is its stacked-array wrapper.  Sign conventions:
``normal`` points from particle i to its partner, ``relative_velocity`` is the
partner's contact-point velocity minus i's (seed eq. 20), and every returned
force acts on particle i.

Departures from the seed, all towards the physics:
* eq. 21 subtracts magnitudes; the tangential relative velocity is the vector
  ``v_t = v_rel - (v_rel . n) n``;
* the shear force is incremental (eq. 2, 6) and the stored spring force is
  rotated into the current tangent plane each step, keeping its magnitude
  (as LAMMPS/LIGGGHTS do), so a rolling contact does not grow a normal part;
* the shear dashpot acts in parallel and is not accumulated into the history
  (eq. 6 adds c_s du_s to the increment, which integrates velocity into force);
* the Coulomb limit (eq. 8) caps the total tangential force mu |F_n| and the
  spring part is reset so that spring + dashpot equals the cap (LAMMPS).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from particlejax.core.precision import safe_sqrt
from particlejax.dem.params import ContactParams, HertzMindlin, LinearContact


def dot(a: jax.Array, b: jax.Array) -> jax.Array:
    return jnp.sum(a * b, axis=0)


def safe_norm(a: jax.Array) -> tuple[jax.Array, jax.Array]:
    """(|a|, a/|a|) with zero-length vectors mapped to (0, 0) and finite gradients."""
    sq = dot(a, a)
    nonzero = sq > 0
    norm = jnp.sqrt(jnp.where(nonzero, sq, 1.0))
    return jnp.where(nonzero, norm, 0.0), jnp.where(nonzero, a / norm, 0.0)


def spin_velocity(omega: jax.Array, arm: jax.Array) -> jax.Array:
    """omega x arm: omega (3, ...) in 3D or (...) in 2D (about z); arm (dim, ...)."""
    if arm.shape[0] == 2:
        return jnp.stack([-omega * arm[1], omega * arm[0]])
    return jnp.stack(
        [
            omega[1] * arm[2] - omega[2] * arm[1],
            omega[2] * arm[0] - omega[0] * arm[2],
            omega[0] * arm[1] - omega[1] * arm[0],
        ]
    )


def moment(arm: jax.Array, force: jax.Array) -> jax.Array:
    """arm x force: (3, ...) in 3D, (...) in 2D."""
    if arm.shape[0] == 2:
        return arm[0] * force[1] - arm[1] * force[0]
    return jnp.stack(
        [
            arm[1] * force[2] - arm[2] * force[1],
            arm[2] * force[0] - arm[0] * force[2],
            arm[0] * force[1] - arm[1] * force[0],
        ]
    )


def stiffness(params: ContactParams, overlap: jax.Array, reduced_radius: jax.Array):
    """(elastic normal force, tangent normal stiffness dF/du_n, shear stiffness) for touching overlaps."""
    if isinstance(params, LinearContact):
        k_n = params.normal_stiffness
        return k_n * overlap, jnp.broadcast_to(k_n, overlap.shape), jnp.broadcast_to(params.shear_stiffness, overlap.shape)
    if isinstance(params, HertzMindlin):
        g, nu = params.shear_modulus, params.poisson_ratio
        e_star = g / (1.0 - nu)  # two spheres of one material: E* = E / (2 (1 - nu^2)) = G / (1 - nu)
        contact_radius = jnp.sqrt(reduced_radius * overlap)  # a = sqrt(R* u_n)
        force = (4.0 / 3.0) * e_star * contact_radius * overlap  # Hertz; seed eq. 3 with PFC's 2/3
        return force, 2.0 * e_star * contact_radius, 4.0 * g * contact_radius / (2.0 - nu)  # Mindlin, seed eq. 4
    raise TypeError(f"unknown contact parameters {type(params).__name__}")


def damping_coefficient(value: jax.Array, effective_mass: jax.Array, k: jax.Array, form: str) -> jax.Array:
    if form == "ratio":
        return 2.0 * value * jnp.sqrt(effective_mass * k)  # seed eq. 7
    return value * effective_mass  # LAMMPS gran/hooke: gamma per unit effective mass


def contact_response(
    params: ContactParams,
    damping_form: str,
    normal: jax.Array,
    overlap: jax.Array,
    touching: jax.Array,
    relative_velocity: jax.Array,
    effective_mass: jax.Array,
    reduced_radius: jax.Array,
    shear: jax.Array | None,
    dt: jax.Array,
):
    """Forces on particle i from one contact, vectors stacked on axis 0.

    Returns ``(normal_force, tangential_force, new_shear)``: vectors (dim, ...),
    zero where not touching; ``new_shear`` is None when ``shear`` is None
    (frictionless scene: no history is traced).  A stacking wrapper of
    :func:`contact_response_c` (the one implementation of the law).
    """
    dim = normal.shape[0]
    f_n, normal_force, tangential, spring = contact_response_c(
        params, damping_form, tuple(normal[c] for c in range(dim)), overlap, touching,
        tuple(relative_velocity[c] for c in range(dim)), effective_mass, reduced_radius,
        None if shear is None else tuple(shear[c] for c in range(dim)), dt,
    )
    del f_n
    normal_force = jnp.stack(normal_force)
    if spring is None:
        return normal_force, jnp.zeros_like(normal_force), None
    return normal_force, jnp.stack(tangential), jnp.stack(spring)


# -- component form: a vector is a tuple of (...) arrays, one per coordinate ----------
# XLA on a CPU fuses elementwise chains on separate coordinate arrays into a few
# loops; stacked (dim, ...) arrays make it insert transposes and copies between them.

def cdot(a, b):
    out = a[0] * b[0]
    for ai, bi in zip(a[1:], b[1:]):
        out = out + ai * bi
    return out


def cscale(s, a):
    return tuple(s * ai for ai in a)


def cadd(a, b):
    return tuple(ai + bi for ai, bi in zip(a, b))


def csub(a, b):
    return tuple(ai - bi for ai, bi in zip(a, b))


def cwhere(mask, a, other=0.0):
    return tuple(jnp.where(mask, ai, other) for ai in a)


def cspin_velocity(omega, arm):
    """omega x arm in components: omega a 3-tuple in 3D or one array (about z) in 2D."""
    if len(arm) == 2:
        return (-omega * arm[1], omega * arm[0])
    return (
        omega[1] * arm[2] - omega[2] * arm[1],
        omega[2] * arm[0] - omega[0] * arm[2],
        omega[0] * arm[1] - omega[1] * arm[0],
    )


def cmoment(arm, force):
    """arm x force in components: a 3-tuple in 3D, one array (z) in 2D."""
    if len(arm) == 2:
        return arm[0] * force[1] - arm[1] * force[0]
    return (
        arm[1] * force[2] - arm[2] * force[1],
        arm[2] * force[0] - arm[0] * force[2],
        arm[0] * force[1] - arm[1] * force[0],
    )


def contact_response_c(
    params: ContactParams,
    damping_form: str,
    normal,
    overlap: jax.Array,
    touching: jax.Array,
    relative_velocity,
    effective_mass: jax.Array,
    reduced_radius: jax.Array,
    shear,
    dt: jax.Array,
):
    """Forces on particle i from one contact; vectors are tuples of coordinate arrays.

    Returns ``(f_n, normal_force, tangential_force, new_shear)``: the normal
    force magnitude (repulsive > 0) and tuples, zero where not touching;
    ``tangential_force`` and ``new_shear`` are None when ``shear`` is None
    (frictionless scene: no history is traced).
    """
    # Keep sqrt/pow arguments positive where not touching: finite gradients.
    pos_overlap = jnp.where(touching, overlap, 1.0)
    elastic, k_normal, k_shear = stiffness(params, pos_overlap, reduced_radius)
    approach = cdot(relative_velocity, normal)  # < 0 while closing
    c_n = damping_coefficient(params.normal_damping, effective_mass, k_normal, damping_form)
    f_n = jnp.where(touching, elastic - c_n * approach, 0.0)  # seed eq. 5, repulsive > 0
    normal_force = cscale(-f_n, normal)
    if shear is None:
        return f_n, normal_force, None, None

    tangential_velocity = csub(relative_velocity, cscale(approach, normal))  # vector (not eq. 21's magnitudes)
    # Rotate the stored spring force into the current tangent plane, keeping its magnitude:
    # spring = projected * |shear| / |projected| (zero when the projection vanishes).
    old_sq = cdot(shear, shear)
    projected = csub(shear, cscale(cdot(shear, normal), normal))
    new_sq = cdot(projected, projected)
    rotating = new_sq > 0
    ratio = jnp.where(rotating, safe_sqrt(old_sq) / jnp.sqrt(jnp.where(rotating, new_sq, 1.0)), 0.0)
    increment = k_shear * dt
    spring = tuple(p * ratio + increment * vt for p, vt in zip(projected, tangential_velocity))  # seed eq. 2
    c_s = damping_coefficient(params.shear_damping, effective_mass, k_shear, damping_form)
    dashpot = cscale(c_s, tangential_velocity)
    trial = cadd(spring, dashpot)
    trial_sq = cdot(trial, trial)
    limit = params.friction * jnp.abs(f_n)  # seed eq. 8
    sliding = trial_sq > limit * limit
    cap = jnp.where(sliding, limit / jnp.sqrt(jnp.where(sliding, trial_sq, 1.0)), 1.0)
    keep = jnp.where(touching, cap, 0.0)
    tangential = cscale(keep, trial)
    spring = tuple(jnp.where(sliding, t - d, s) for t, d, s in zip(tangential, dashpot, spring))
    spring = cwhere(touching, spring)
    return f_n, normal_force, tangential, spring
