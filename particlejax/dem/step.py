"""One DEM time step: contacts, forces and moments, leapfrog update (seed §2.3-2.4).

``step(state, params) -> state`` is pure and module-level; everything static
(dimension, contact law, which physics are on) comes from ``state.config``,
so a scene without friction, rotation, walls or meshes traces none of that code.
"""

from __future__ import annotations

import dataclasses
import functools

import jax
import jax.numpy as jnp

from typing import NamedTuple

from particlejax.core import clock
from particlejax.core.precision import require_scope
from particlejax.core.runner import scan_steps
from particlejax.core.validation import ParameterError, check_integer
from particlejax.dem.contact import cadd, cdot, contact_response_c, cmoment, cscale, csub, cspin_velocity, dot, stiffness
from particlejax.dem.params import ContactParams, HertzMindlin, LinearContact, RollingResistance, split
from particlejax.dem.state import DEMConfig, DEMState, check_static_params, remap_history


def _minimum_image(dx: jax.Array, config: DEMConfig) -> jax.Array:
    if not config.periodic:
        return dx
    side = jnp.asarray(config.box, dx.dtype).reshape((-1,) + (1,) * (dx.ndim - 1))
    return dx - side * jnp.round(dx / side)


def _wrap(position: jax.Array, config: DEMConfig) -> jax.Array:
    if not config.periodic:
        return position
    origin = jnp.asarray(config.origin, position.dtype)
    side = jnp.asarray(config.box, position.dtype)
    return origin + jnp.mod(position - origin, side)


def _current_velocity(state: DEMState) -> jax.Array:
    """Velocity used in the dashpots: v(t - dt/2), or its second-order prediction v(t)."""
    if state.acceleration is None:
        return state.velocity
    return state.velocity + 0.5 * state.dt * state.acceleration


def _current_spin(state: DEMState) -> jax.Array:
    if state.angular_acceleration is None:
        return state.angular_velocity
    return state.angular_velocity + 0.5 * state.dt * state.angular_acceleration


def _rolling_moment(rolling, params, normal, normal_force, overlap, touching, relative_spin, reduced_radius, history, dt):
    from particlejax.dem.rolling import rolling_response

    _, _, k_shear = stiffness(params, jnp.where(touching, overlap, 1.0), reduced_radius)
    f_n = -dot(normal_force, normal)
    return rolling_response(rolling, k_shear, f_n, normal, touching, relative_spin, reduced_radius, history, dt)


def _columns(a: jax.Array) -> tuple[jax.Array, ...]:
    """(N, dim) -> one (N,) array per coordinate."""
    return tuple(a[:, c] for c in range(a.shape[1]))


def _spin_columns(state: DEMState):
    """Spin used in the dashpots: a 3-tuple of (N,) in 3D, one (N,) array in 2D."""
    w = _current_spin(state)
    return _columns(w) if state.config.dim == 3 else w


def _pair_effective_mass(state: DEMState, j: jax.Array) -> jax.Array:
    """Dashpot mass m* of each neighbour slot (i, j), (N, M): the reduced mass m_i m_j / (m_i + m_j) of two
    moving particles; a moving particle on a fully fixed one (``state.fixed``) meets an immovable partner,
    like a wall: m* = the moving particle's own mass (LAMMPS gran/*: ``meff = mj`` when i is frozen).

    A per-axis fixed particle (``state.fixed_axes``) is not in ``state.fixed`` -- it moves along its free
    axes -- and keeps the reduced mass.  Two fixed particles keep the reduced mass too (neither moves; the
    pair's forces stay equal and opposite in the contact list).  The analysis forces
    (``analysis._slot_forces_jit``) and the native kernel (``_native/dem_step.cc``, ``pair_geometry``)
    use this same rule.  ``state.fixed`` is a traced (N,) array with no static flag, so the selection is
    always traced: one gather of a bool per slot and two selects."""
    mass_i = state.mass[:, None]
    mass_j = state.mass[j]
    fixed_i = state.fixed[:, None]
    fixed_j = state.fixed[j]
    reduced = mass_i * mass_j / (mass_i + mass_j)
    return jnp.where(fixed_j & ~fixed_i, mass_i, jnp.where(fixed_i & ~fixed_j, mass_j, reduced))


def particle_contacts(state: DEMState, params: ContactParams, shear: jax.Array | None,
                      rolling_history: jax.Array | None = None, rolling: RollingResistance | None = None):
    """Forces and moments on every particle from its neighbour slots.

    Returns ``(force (dim, N), torque (3, N) | (N,) | None, new_shear)``, plus
    the new rolling history when ``rolling_history`` is given.

    Works coordinate by coordinate on (N, M) arrays (one gather per particle
    quantity and coordinate), which XLA on a CPU turns into a few fused loops.
    """
    config = state.config
    n = state.n_particles
    idx = state.neighbors.idx
    valid = idx < n
    j = jnp.minimum(idx, n - 1)
    x = _columns(state.position)
    dx = tuple(xc[j] - xc[:, None] for xc in x)  # x_j - x_i
    if config.periodic:
        dx = tuple(d - side * jnp.round(d / side) for d, side in zip(dx, config.box))
    dist2 = cdot(dx, dx)
    radius_i = state.radius[:, None]
    radius_j = state.radius[j]
    reach = radius_i + radius_j
    touching = valid & (dist2 < reach * reach)
    dist = jnp.sqrt(jnp.where(touching, dist2, 1.0))
    normal = cscale(jnp.where(touching, 1.0 / dist, 0.0), dx)  # from i to j, seed eq. 9
    overlap = jnp.where(touching, reach - dist, 0.0)
    # Contact point (seed eq. 10): arm_i = lever_i n from i, arm_j = -lever_j n from j.
    lever_i = radius_i - 0.5 * overlap
    relative_velocity = tuple(vc[j] - vc[:, None] for vc in _columns(_current_velocity(state)))
    if config.rotation:
        w = _spin_columns(state)
        lever_j = radius_j - 0.5 * overlap
        # (v_j + w_j x arm_j) - (v_i + w_i x arm_i) = dv - (lever_j w_j + lever_i w_i) x n   (seed eq. 20)
        if config.dim == 3:
            w_i = tuple(wc[:, None] for wc in w)
            w_j = tuple(wc[j] for wc in w)
            lever_w = tuple(lever_j * b + lever_i * a for a, b in zip(w_i, w_j))
        else:
            w_i, w_j = w[:, None], w[j]
            lever_w = lever_j * w_j + lever_i * w_i
        relative_velocity = csub(relative_velocity, cspin_velocity(lever_w, normal))
    effective_mass = _pair_effective_mass(state, j)
    reduced_radius = radius_i * radius_j / reach
    shear_c = None if shear is None else tuple(shear[c] for c in range(config.dim))
    f_n, f_normal, f_tangent, new_shear = contact_response_c(
        params, config.damping, normal, overlap, touching, relative_velocity, effective_mass, reduced_radius, shear_c,
        state.dt,
    )
    force, torque, new_shear = _sum_over_partners(config, n, normal, lever_i, f_normal, f_tangent, new_shear)
    if rolling_history is None:
        return force, torque, new_shear
    relative_spin = jnp.stack(csub(w_j, w_i)) if config.dim == 3 else (w_j - w_i)[None]
    m_roll = _rolling_moment(rolling, params, jnp.stack(normal), jnp.stack(f_normal), overlap, touching,
                             relative_spin, reduced_radius, rolling_history, state.dt)
    torque = torque + (jnp.sum(m_roll, axis=-1) if config.dim == 3 else jnp.sum(m_roll[0], axis=-1))
    return force, torque, new_shear, m_roll


def _sum_over_partners(config, n, normal, lever, f_normal, f_tangent, new_shear):
    """Per-particle force (dim, N), torque and stacked shear history from per-partner components (N, K)."""
    total = f_normal if f_tangent is None else cadd(f_normal, f_tangent)
    force = jnp.stack([jnp.sum(f, axis=1) for f in total])
    torque = None
    if config.rotation:
        if f_tangent is None:
            torque = jnp.zeros((3, n) if config.dim == 3 else (n,), force.dtype)
        else:
            m = cmoment(normal, cscale(lever, f_tangent))  # arm x F_t, seed eq. 17 (the normal part has no arm)
            torque = jnp.stack([jnp.sum(c, axis=1) for c in m]) if config.dim == 3 else jnp.sum(m, axis=1)
    return force, torque, (None if new_shear is None else jnp.stack(new_shear))


def wall_contacts(state: DEMState, params: ContactParams, wall_shear: jax.Array | None,
                  rolling_history: jax.Array | None = None, rolling: RollingResistance | None = None):
    """Forces and moments from plane walls (a wall is a partner of infinite radius and mass).

    Returns ``(force (dim, N), torque (3, N) | (N,) | None, new_wall_shear (dim, N, W))``.
    """
    config = state.config
    walls = state.walls
    x = _columns(state.position)
    point = _columns(walls.point)  # (W,) each
    wall_normal = _columns(walls.normal)
    offset = cdot(point, wall_normal)  # (W,)
    gap = cdot(tuple(xc[:, None] for xc in x), tuple(c[None, :] for c in wall_normal)) - offset[None, :]  # (N, W)
    radius = state.radius[:, None]
    touching = gap < radius
    overlap = jnp.where(touching, radius - gap, 0.0)
    normal = tuple(jnp.broadcast_to(-c[None, :], gap.shape) for c in wall_normal)  # from the particle to the wall
    lever = radius - 0.5 * overlap  # arm = lever * normal
    vel = tuple(c[:, None] for c in _columns(_current_velocity(state)))
    if config.rotation:
        w = _spin_columns(state)
        w = tuple(c[:, None] for c in w) if config.dim == 3 else w[:, None]
        vel = cadd(vel, cspin_velocity(w, cscale(lever, normal)))
    relative_velocity = tuple(c[None, :] - v for c, v in zip(_columns(walls.velocity), vel))
    effective_mass = jnp.broadcast_to(state.mass[:, None], gap.shape)
    reduced_radius = jnp.broadcast_to(radius, gap.shape)
    shear_c = None if wall_shear is None else tuple(wall_shear[c] for c in range(config.dim))
    f_n, f_normal, f_tangent, new_shear = contact_response_c(
        params, config.damping, normal, overlap, touching, relative_velocity, effective_mass, reduced_radius, shear_c,
        state.dt,
    )
    force, torque, new_shear = _sum_over_partners(config, state.n_particles, normal, lever, f_normal, f_tangent, new_shear)
    if rolling_history is None:
        return force, torque, new_shear
    spin = _current_spin(state)
    relative_spin = -(spin.T[:, :, None] if config.dim == 3 else spin[None, :, None])  # walls do not rotate
    relative_spin = jnp.broadcast_to(relative_spin, rolling_history.shape)
    m_roll = _rolling_moment(rolling, params, jnp.stack(normal), jnp.stack(f_normal), overlap, touching,
                             relative_spin, reduced_radius, rolling_history, state.dt)
    torque = torque + (jnp.sum(m_roll, axis=-1) if config.dim == 3 else jnp.sum(m_roll[0], axis=-1))
    return force, torque, new_shear, m_roll


def _no_pair_contacts(state: DEMState):
    """What :func:`particle_contacts` returns for a particle without partners: zero force and moment, cleared
    per-slot histories (their slots hold no pair)."""
    config = state.config
    dtype = state.position.dtype
    force = jnp.zeros((config.dim, state.n_particles), dtype)
    torque = None
    if config.rotation:
        torque = jnp.zeros((3, state.n_particles) if config.dim == 3 else (state.n_particles,), dtype)
    clear = lambda h: None if h is None else jnp.zeros_like(h)  # noqa: E731
    return force, torque, clear(state.shear), clear(state.rolling)


class ForceResult(NamedTuple):
    force: jax.Array  # (N, dim)
    torque: jax.Array | None  # (N, 3) | (N,)
    shear: jax.Array | None
    wall_shear: jax.Array | None
    rolling: jax.Array | None
    wall_rolling: jax.Array | None
    bonds: object | None
    mesh_history: jax.Array | None = None


def compute_forces(state: DEMState, params) -> ForceResult:
    """Every contact, rolling and bond force and moment, with the updated histories."""
    contact, rolling, bond = split(params)
    declared = getattr(contact, "damping", None)
    if declared is not None and declared != state.config.damping:  # static: refused at trace time
        raise ParameterError(f"the contact parameters were created with damping={declared!r}, but the state was built "
                             f"with damping={state.config.damping!r}: the damping values would be misread")
    use_rolling = state.config.rolling
    if use_rolling and rolling is None:
        raise ParameterError("the state keeps rolling history (config.rolling) but params has no RollingResistance: pass DEMParams(contact, rolling=...)")
    if state.n_particles == 1:
        # One particle has no partner: its scene traces no pair kernel (under vmap, as in a sweep of a bouncing
        # sphere, the pair kernel's neighbour gathers were most of the batched step).
        force, torque, shear, roll = _no_pair_contacts(state)
    elif use_rolling:
        force, torque, shear, roll = particle_contacts(state, contact, state.shear, state.rolling, rolling)
    else:
        force, torque, shear = particle_contacts(state, contact, state.shear)
        roll = None
    wall_shear = wall_roll = None
    if state.walls is not None:
        if use_rolling:
            wall_force, wall_torque, wall_shear, wall_roll = wall_contacts(state, contact, state.wall_shear, state.wall_rolling, rolling)
        else:
            wall_force, wall_torque, wall_shear = wall_contacts(state, contact, state.wall_shear)
        force = force + wall_force
        if torque is not None:
            torque = torque + wall_torque
    mesh_history = None
    if state.meshes is not None:
        from particlejax.dem.mesh import mesh_contacts

        mesh_force, mesh_torque, mesh_history = mesh_contacts(state, contact, state.meshes.history, rolling=rolling)
        force = force + mesh_force
        if torque is not None:
            torque = torque + mesh_torque
    force, torque = force.T, (None if torque is None else torque.T)
    bonds = state.bonds
    if bonds is not None:
        from particlejax.dem.bonds import bond_forces

        if bond is None:
            raise ParameterError("the state has bonds but params has no ParallelBond: pass DEMParams(contact, bond=...)")
        b_force, b_torque, bonds = bond_forces(state, bond)
        force = force + b_force
        torque = torque + b_torque
    if state.membrane is not None:
        from particlejax.dem.membrane import membrane_forces

        force = force + membrane_forces(state, params)  # (N, dim), like the bond forces
    return ForceResult(force, torque, shear, wall_shear, roll, wall_roll, bonds, mesh_history)


def forces(state: DEMState, params):
    """Total contact force (N, dim) and moment, with the updated shear histories."""
    r = compute_forces(state, params)
    return r.force, r.torque, r.shear, r.wall_shear


def _local_damping(force: jax.Array, velocity: jax.Array, alpha: jax.Array) -> jax.Array:
    """PFC local damping: F_i - alpha |F_i| sign(v_i) per component (quasi-static work)."""
    return force - alpha * jnp.abs(force) * jnp.sign(velocity)


def _update_neighbours(state: DEMState):
    """(neighbours, shear, rolling) after the list's update; per-slot histories follow their partners.

    One ``lax.cond`` holds the rebuild and the history remap (two conditionals
    cost ~1 ms per step more on a CPU even when neither branch runs)."""
    updater = state.neighbors.update_fn
    old = state.neighbors
    if state.n_particles == 1:  # nothing to list: no rebuild test, no rebuild
        return old, state.shear, state.rolling
    if not (hasattr(updater, "needs_rebuild") and hasattr(updater, "rebuild")):
        neighbors, rebuilt = updater.with_flag(state.position, old)
        keep = lambda h, o, n: h  # noqa: E731
        shear, rolling = state.shear, state.rolling
        if shear is not None:
            shear = jax.lax.cond(rebuilt, remap_history, keep, shear, old.idx, neighbors.idx)
        if rolling is not None:
            rolling = jax.lax.cond(rebuilt, remap_history, keep, rolling, old.idx, neighbors.idx)
        return neighbors, shear, rolling

    def keep(position, nbrs, shear, rolling):
        return nbrs, shear, rolling

    return jax.lax.cond(updater.needs_rebuild(state.position, old), functools.partial(rebuild_with_history, updater),
                        keep, state.position, old, state.shear, state.rolling)


def rebuild_with_history(updater, position, neighbors, shear, rolling):
    """(neighbours, shear, rolling) rebuilt at ``position``; per-slot histories follow their partners."""
    new = updater.rebuild(position, neighbors)
    shear = None if shear is None else remap_history(shear, neighbors.idx, new.idx)
    rolling = None if rolling is None else remap_history(rolling, neighbors.idx, new.idx)
    return new, shear, rolling


def _require_state_scope(state: DEMState) -> None:
    require_scope(state.position.dtype, "a float64 DEM state",
                  "create the state and run it inside `with particlejax.core.precision('float64'):`")


def step(state: DEMState, params) -> DEMState:
    """Advance one time step (seed eq. 9-24; gravity with a = F/m + g, not eq. 15's -g)."""
    config = state.config
    _require_state_scope(state)
    check_static_params(config, params)  # the other law's parameters would run the other physics
    if config.backend == "native":
        from particlejax.dem.native import native_step

        return native_step(state, params)
    neighbors, shear, rolling = _update_neighbours(state)
    state = dataclasses.replace(state, neighbors=neighbors, shear=shear, rolling=rolling)
    meshes = state.meshes
    if meshes is not None:
        from particlejax.dem.mesh import update_candidates

        meshes = update_candidates(meshes, state.position, state.radius)
        state = dataclasses.replace(state, meshes=meshes)

    result = compute_forces(state, params)
    force, torque, shear, wall_shear = result.force, result.torque, result.shear, result.wall_shear
    if state.bonds is not None:
        from particlejax.dem.bonds import record_breakage

        result = result._replace(bonds=record_breakage(result.bonds, state.step_count))
    full_params = params
    params = split(params)[0]
    force = force + state.mass[:, None] * params.gravity
    if config.local_damping:
        force = _local_damping(force, state.velocity, params.local_damping)
    moving = ~state.fixed  # fully fixed particles keep velocity and spin
    acceleration = force / state.mass[:, None]
    acceleration = jnp.where(moving[:, None], acceleration, 0.0)
    if state.fixed_axes is not None:  # per-axis kinematics: the fixed components keep their velocity
        acceleration = jnp.where(state.fixed_axes, 0.0, acceleration)
    velocity = state.velocity + acceleration * state.dt  # eq. 23
    position = _wrap(state.position + velocity * state.dt, config)  # eq. 24
    angular_velocity = state.angular_velocity
    angular_acceleration = None
    if config.rotation:
        if config.local_damping:
            torque = _local_damping(torque, angular_velocity, params.local_damping)
        inertia = state.inertia[:, None] if config.dim == 3 else state.inertia
        mask = moving[:, None] if config.dim == 3 else moving
        angular_acceleration = jnp.where(mask, torque / inertia, 0.0)
        angular_velocity = angular_velocity + angular_acceleration * state.dt  # eq. 23
    walls = state.walls
    servo = state.servo
    if servo is not None:
        from particlejax.dem.servo import servo_update

        walls, servo = servo_update(state, full_params)
    if walls is not None:
        walls = dataclasses.replace(walls, point=walls.point + walls.velocity * state.dt)
    if meshes is not None:
        from particlejax.dem.mesh import advance

        meshes = advance(dataclasses.replace(meshes, history=result.mesh_history), state.dt)
    time, time_error = clock.advance(state.time, state.time_error, state.dt)
    return dataclasses.replace(
        state,
        position=position,
        velocity=velocity,
        acceleration=acceleration if config.predict_velocity else None,
        angular_velocity=angular_velocity,
        angular_acceleration=angular_acceleration if (config.predict_velocity and config.rotation) else None,
        shear=shear,
        walls=walls,
        wall_shear=wall_shear,
        rolling=result.rolling,
        wall_rolling=result.wall_rolling,
        bonds=result.bonds,
        servo=servo,
        meshes=meshes,
        time=time,
        time_error=time_error,
        step_count=state.step_count + 1,
        overflow=state.overflow | (neighbors.did_buffer_overflow != 0),
    )


def advance(state: DEMState, params, n_steps: int) -> DEMState:
    """``n_steps`` calls of :func:`step`.  On ``backend="native"`` they run in one kernel call (and
    one reverse call under ``jax.grad``), bit for bit the same state as ``n_steps`` single native
    steps; on ``"xla"``, a ``lax.scan`` of :func:`step`.  The runner and the calibration scenes
    call this through ``step.advance`` (:func:`particlejax.core.runner.advance`)."""
    check_integer("n_steps", n_steps, 0)
    if state.config.backend == "native":
        from particlejax.dem.native import native_steps

        _require_state_scope(state)  # native_steps does not pass through step()
        return native_steps(state, params, n_steps)
    return scan_steps(step, state, params, n_steps)


# the runner's hook for a method's fused multi-step path (particlejax.core.runner.advance)
step.advance = advance


def energy(state: DEMState, params) -> dict[str, jax.Array]:
    """Kinetic, rotational, elastic (normal + shear spring) and gravitational energy.

    The shear spring energy is |F_t|^2 / (2 k_s) per contact (for Hertz-Mindlin with the k_s of its current
    overlap; the incremental Mindlin law is not exactly conservative).  In a periodic box gravity has no
    potential (``gravitational`` is 0): the positions wrap, and -m g.x jumped by m g L at every wrap.

    Kinetic energies use the velocity at full steps, v(t) ~ v(t - dt/2) + a dt/2,
    when the state carries accelerations (``predict_velocity``); otherwise the
    leapfrog half-step velocity (an O(dt) offset in the energy).
    """
    full_params = params
    params = split(params)[0]
    config = state.config
    velocity = _current_velocity(state)
    kinetic = 0.5 * jnp.sum(state.mass * jnp.sum(velocity**2, axis=1))
    rotational = jnp.zeros(())
    if config.rotation:
        spin = _current_spin(state)
        w2 = jnp.sum(spin**2, axis=1) if config.dim == 3 else spin**2
        rotational = 0.5 * jnp.sum(state.inertia * w2)
    # gravity in a periodic box has no potential: -m g.x of the wrapped position jumped by m g L at every wrap (a
    # periodic chute); its work then shows in the kinetic energy, which this total does not balance
    gravitational = jnp.zeros(()) if config.periodic else -jnp.sum(state.mass * (state.position @ params.gravity))
    n = state.n_particles
    idx = state.neighbors.idx
    j = jnp.minimum(idx, n - 1)
    x = state.position.T
    dx = _minimum_image(x[:, j] - x[:, :, None], config)
    dist = jnp.sqrt(jnp.maximum(dot(dx, dx), 1e-30))
    reach = state.radius[:, None] + state.radius[j]
    overlap = jnp.where((idx < n) & (dist < reach), reach - dist, 0.0)
    reduced = state.radius[:, None] * state.radius[j] / reach
    elastic = 0.5 * jnp.sum(_normal_energy(params, overlap, reduced))  # every pair is listed twice
    if state.walls is not None:
        gap = jnp.einsum("nd,wd->nw", state.position, state.walls.normal) - jnp.sum(state.walls.point * state.walls.normal, axis=1)
        w_overlap = jnp.maximum(state.radius[:, None] - gap, 0.0)
        elastic = elastic + jnp.sum(_normal_energy(params, w_overlap, jnp.broadcast_to(state.radius[:, None], gap.shape)))
    if state.meshes is not None:
        from particlejax.dem.mesh import mesh_elastic_energy

        elastic = elastic + mesh_elastic_energy(state, params)
    if state.shear is not None:
        # |F_t|^2 / (2 k_s) per contact, with the Mindlin k_s = 4 G a / (2 - nu) of its overlap for Hertz (it was
        # left out: an undamped sticking oblique Hertz impact lost 8 % of its total mid-contact, 1 % with it)
        spring = 0.5 * _shear_spring_energy(params, state.shear, overlap, reduced)  # every pair is listed twice
        if state.wall_shear is not None:
            spring = spring + _shear_spring_energy(params, state.wall_shear, w_overlap,
                                                   jnp.broadcast_to(state.radius[:, None], w_overlap.shape))
        if state.meshes is not None and state.meshes.history is not None:
            from particlejax.dem.mesh import mesh_overlap

            m_overlap = mesh_overlap(state)
            spring = spring + _shear_spring_energy(params, state.meshes.history, m_overlap,
                                                   jnp.broadcast_to(state.radius[:, None], m_overlap.shape))
        elastic = elastic + spring
    bond = split(full_params)[2]
    if state.bonds is not None and bond is not None:
        from particlejax.dem.bonds import bond_energy

        elastic = elastic + bond_energy(state, bond)
    return {
        "kinetic": kinetic,
        "rotational": rotational,
        "elastic": elastic,
        "gravitational": gravitational,
        "total": kinetic + rotational + elastic + gravitational,
    }


def _shear_spring_energy(params: ContactParams, history: jax.Array, overlap: jax.Array, reduced_radius: jax.Array) -> jax.Array:
    """Sum of |F_t|^2 / (2 k_s) over the slots of a (dim, N, M) shear history; k_s = 0 (no spring) stores nothing."""
    if isinstance(params, LinearContact):
        k_s = jnp.broadcast_to(params.shear_stiffness, overlap.shape)
    else:  # Mindlin's k_s grows with the contact radius; a slot out of contact holds no force
        touching = overlap > 0
        k_s = jnp.where(touching, stiffness(params, jnp.where(touching, overlap, 1.0), reduced_radius)[2], 0.0)
    stored = dot(history, history) / (2.0 * jnp.where(k_s > 0, k_s, 1.0))
    return jnp.sum(jnp.where(k_s > 0, stored, 0.0))


def _normal_energy(params: ContactParams, overlap: jax.Array, reduced_radius: jax.Array) -> jax.Array:
    if isinstance(params, LinearContact):
        return 0.5 * params.normal_stiffness * overlap**2
    assert isinstance(params, HertzMindlin)
    e_star = params.shear_modulus / (1.0 - params.poisson_ratio)
    return (8.0 / 15.0) * e_star * jnp.sqrt(reduced_radius) * overlap**2.5
