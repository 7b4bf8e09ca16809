"""Sample preparation: radius expansion to a target porosity, servo compaction to an isotropic stress, bonding.

The usual bonded-particle recipe (Potyondy & Cundall 2004, sec. 3.1):

1. place particles at low density (:func:`particlejax.dem.generate.random_packing`),
2. grow the radii in stages to the target porosity, relaxing between stages
   (:func:`expand_to_porosity`),
3. hold the box walls at an isotropic stress with the servo until the sample is
   in equilibrium (:func:`compact`),
4. bond every pair closer than a gap (:func:`particlejax.dem.bonds.bond_contacts`).
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_integer, check_positive, check_range, pytree_dataclass
from particlejax.core.runner import run
from particlejax.dem.contact import stiffness
from particlejax.dem.init import init
from particlejax.dem.params import split
from particlejax.dem.servo import add_servo, box_extent_of, dense_modulus
from particlejax.dem.state import DEMState
from particlejax.dem.step import step


def _solid(radius: np.ndarray, dim: int) -> float:
    return float(np.sum(4.0 / 3.0 * np.pi * radius**3) if dim == 3 else np.sum(np.pi * radius**2))


def expand_to_porosity(position, radius, params, *, walls, volume: float, target_porosity: float, dt: float,
                       stages: int = 4, steps_per_stage: int = 2000, **init_kwargs):
    """Grow the radii in ``stages`` equal factors to reach ``target_porosity`` in ``volume``; relax after each stage.

    Returns the relaxed state (built with :func:`particlejax.dem.init`, ``init_kwargs`` passed on).
    """
    check_range("target_porosity", target_porosity, 0.0, 1.0, low_inclusive=False, high_inclusive=False)
    check_positive("volume", volume)
    check_integer("stages", stages, 1)  # 0 returned None, 1.5 raised a raw TypeError
    check_integer("steps_per_stage", steps_per_stage, 1)  # 5 was refused as "save_every ... got 0"
    position = np.asarray(position, float)
    radius = np.broadcast_to(np.asarray(radius, float), (len(position),)).copy()
    dim = position.shape[1]
    current = 1.0 - _solid(radius, dim) / volume
    if target_porosity >= current:
        raise ParameterError(f"target_porosity must be below the current porosity {current:.4f} (radius expansion only grows)")
    factor = ((1.0 - target_porosity) / (1.0 - current)) ** (1.0 / dim)
    state = None
    for stage in range(1, stages + 1):
        r = radius * factor ** (stage / stages)
        state = init(position, r, params, dt=dt, walls=walls, max_initial_overlap=1.0, **init_kwargs)
        every = steps_per_stage // 10 if steps_per_stage % 10 == 0 else steps_per_stage
        state = run(step, state, params, steps_per_stage, save_every=every, keep_frames=False).state
        position = np.asarray(state.position)
        walls = state.walls
    return state


@jax.jit  # eagerly, the force computation compiles ~40 small programs on the first call
def _net_force(state, params) -> jax.Array:
    """Net force on each free particle: contacts and body forces (gravity), as PFC's unbalanced force.  The contact
    forces alone made a sample resting under gravity read 1.0 (never converged); fixed rows carry reactions."""
    from particlejax.dem.step import compute_forces

    contact = split(params)[0]
    force = compute_forces(state, params).force + state.mass[:, None] * contact.gravity
    if state.fixed_axes is not None:
        force = jnp.where(state.fixed_axes, 0.0, force)
    return jnp.where(state.fixed[:, None], 0.0, force)


def unbalanced_force_ratio(state, params) -> float:
    """PFC's equilibrium measure: mean |net force| over the particles / mean contact normal force."""
    from particlejax.dem.analysis import contact_list, wall_contact_list

    net = np.linalg.norm(np.asarray(_net_force(state, params)), axis=1)
    fn = np.concatenate([contact_list(state, params)["normal_force"], wall_contact_list(state, params)["normal_force"]])
    return float(net.mean() / fn.mean()) if fn.size and fn.mean() > 0 else float("inf")


def compact(state, params, target_stress, *, relaxation: float = 0.5, tolerance: float = 0.01, chunk: int = 1000,
            max_steps: int = 200_000, balance_tolerance: float = 1e-3):
    """Servo the box walls to ``target_stress`` until every wall is within ``tolerance`` of it and the
    unbalanced-force ratio (:func:`unbalanced_force_ratio`) is below ``balance_tolerance``;
    returns (state, steps taken)."""
    check_positive("tolerance", tolerance)
    check_integer("max_steps", max_steps, 1)  # 0 raised an UnboundLocalError
    check_integer("chunk", chunk, 1)  # 0 and -100 were refused as run()'s save_every / n_steps
    check_positive("balance_tolerance", balance_tolerance)  # -1 ran to max_steps, then "did not converge"
    if state.servo is None:
        state = add_servo(state, params, target_stress, relaxation=relaxation)
    else:  # re-target the servo, keeping its walls, gain and speed cap (target_stress was silently ignored)
        old = state.servo
        fresh = add_servo(dataclasses.replace(state, servo=None), params, target_stress,
                          walls=np.flatnonzero(np.asarray(old.active)).tolist(), relaxation=relaxation).servo
        state = dataclasses.replace(state, servo=dataclasses.replace(old, target=fresh.target, relaxation=fresh.relaxation))
    target = np.asarray(state.servo.target)
    done = 0
    while done < max_steps:
        # run() counts n_steps from step 0 of the scene: ask for the total
        state = run(step, state, params, int(state.step_count) + chunk, save_every=chunk, keep_frames=False).state
        done += chunk
        stress = np.asarray(state.servo.stress)
        active = np.asarray(state.servo.active)
        calm = unbalanced_force_ratio(state, params) <= balance_tolerance
        ok = np.all(np.abs(stress - target)[active] <= tolerance * np.maximum(target[active], 1e-300))
        if ok and calm:
            return state, done
    raise ParameterError(f"compaction did not converge within max_steps = {max_steps} (wall stresses {stress}, target {target})")


# -- isotropic stress installation by radius scaling (Potyondy & Cundall 2004, sec. 3.1 step 2) ----------

@pytree_dataclass
class RadiusServo:
    """Parameters of :func:`radius_servo_step` (a pytree: the runner compiles the step once)."""

    params: Any  # the scene's contact (or DEMParams) parameters
    target: jax.Array  # target mean stress, compression-positive
    relaxation: jax.Array  # alpha: fraction of the stress error removed per step under an affine response
    max_strain: jax.Array  # cap on |radius strain| per step
    radius_limit: jax.Array  # largest radius the neighbour list covers (its cutoff / 2)
    quasi_static: jax.Array  # beta: the servo time constant is at least 1 / beta wave transits of the box


@jax.jit  # eagerly, the contact pass compiles ~33 small programs on the first call
def mean_stress_and_modulus(state: DEMState, params) -> tuple[jax.Array, jax.Array]:
    """Love-Weber mean stress ``p = sum_c f_c l_c / (dim V)`` (pairs and box walls, compression-positive) and
    its derivative under a uniform radius strain, ``D = dp/d eps = sum_c k_c l_c^2 / (dim V)``.

    ``l_c`` is the branch length (centre distance for a pair, centre-plane distance for a wall): scaling every
    radius by ``1 + eps`` at fixed centres raises each overlap by ``l_c eps``.  ``V`` is the box volume.
    """
    contact = split(params)[0]
    dim = state.config.dim
    n = state.n_particles
    idx = state.neighbors.idx
    j = jnp.minimum(idx, n - 1)
    dx = state.position[j] - state.position[:, None, :]  # (N, M, dim)
    dist = jnp.sqrt(jnp.maximum(jnp.sum(dx * dx, axis=-1), 1e-300))
    reach = state.radius[:, None] + state.radius[j]
    touching = (idx < n) & (dist < reach)
    overlap = jnp.where(touching, reach - dist, 1.0)
    force, k_n, _ = stiffness(contact, overlap, state.radius[:, None] * state.radius[j] / reach)
    fl = 0.5 * jnp.sum(jnp.where(touching, force * dist, 0.0))  # every pair is listed twice
    kl2 = 0.5 * jnp.sum(jnp.where(touching, k_n * dist**2, 0.0))
    walls = state.walls
    gap = state.position @ walls.normal.T - jnp.sum(walls.point * walls.normal, axis=1)  # (N, W)
    radius = state.radius[:, None]
    w_touch = gap < radius
    w_force, w_k, _ = stiffness(contact, jnp.where(w_touch, radius - gap, 1.0), jnp.broadcast_to(radius, gap.shape))
    fl = fl + jnp.sum(jnp.where(w_touch, w_force * gap, 0.0))
    kl2 = kl2 + jnp.sum(jnp.where(w_touch, w_k * gap * radius, 0.0))
    volume = _box_volume(walls)
    return fl / (dim * volume), kl2 / (dim * volume)


def _box_extent(walls) -> jax.Array:
    return box_extent_of(walls)


def _box_volume(walls) -> jax.Array:
    return jnp.prod(box_extent_of(walls))


def transit_steps(state: DEMState, modulus: jax.Array) -> jax.Array:
    """Steps a compression wave takes to cross the box's longest side, ``L / (c dt)`` with
    ``c = sqrt(modulus / rho_bulk)`` and ``rho_bulk`` = particle mass / box volume."""
    walls = state.walls
    volume = _box_volume(walls)
    extent = jnp.max(_box_extent(walls))
    wave_speed = jnp.sqrt(jnp.maximum(modulus, 1e-300) * volume / jnp.sum(state.mass))
    return jnp.maximum(extent / (wave_speed * state.dt), 1.0)


def radius_servo_step(state: DEMState, servo: RadiusServo) -> DEMState:
    """Scale every radius by ``1 + eps`` with ``eps = alpha (p_target - p) / D`` (capped), then one DEM step.

    Masses and moments of inertia follow the radii at constant density.  A uniform radius change strains the
    sample homogeneously, so unlike a wall servo it launches no compaction wave from the boundary and converges
    in a dense, stiff (rock-like) packing where wall servoing alone rings (the stress of a rigid-grain skeleton
    jumps by orders of magnitude over a wall travel of sigma / E).
    """
    p, modulus = mean_stress_and_modulus(state, servo.params)
    alpha = jnp.minimum(servo.relaxation,
                        servo.quasi_static / transit_steps(state, jnp.maximum(modulus, dense_modulus(state, servo.params))))
    eps = jnp.where(modulus > 0, alpha * (servo.target - p) / jnp.where(modulus > 0, modulus, 1.0), servo.max_strain)
    eps = jnp.clip(eps, -servo.max_strain, servo.max_strain)
    scale = jnp.minimum(1.0 + eps, servo.radius_limit / jnp.max(state.radius))
    dim = state.config.dim
    state = dataclasses.replace(
        state, radius=state.radius * scale, mass=state.mass * scale**dim,
        inertia=None if state.inertia is None else state.inertia * scale ** (dim + 2))
    return step(state, servo.params)


def _from_state(state: DEMState, params, cutoff_radius=None, **overrides) -> DEMState:
    """A fresh state (new neighbour list sized for radii up to ``cutoff_radius``) with the motion of ``state``."""
    config = state.config
    r = np.asarray(state.radius, float)
    dim = config.dim
    volume = 4.0 / 3.0 * np.pi * r**3 if dim == 3 else np.pi * r**2
    density = np.asarray(state.mass, float) / volume
    big = r if cutoff_radius is None else np.maximum(r, np.asarray(cutoff_radius, float))
    kwargs = dict(dt=float(state.dt), density=density * (r / big) ** dim, walls=state.walls, rotation=config.rotation,
                  friction=config.friction, damping=config.damping, local_damping=config.local_damping,
                  predict_velocity=config.predict_velocity, wall_friction=state.wall_shear is not None or state.walls is None,
                  skin=config.skin, max_initial_overlap=1e9, allow_unstable_dt=True)
    kwargs.update(overrides)
    fresh = init(np.asarray(state.position), big, params, **kwargs)
    fresh = dataclasses.replace(fresh, radius=jnp.asarray(r, fresh.radius.dtype), mass=state.mass,
                                inertia=state.inertia, velocity=state.velocity, angular_velocity=state.angular_velocity,
                                fixed=state.fixed, fixed_axes=state.fixed_axes)
    return fresh


def _on_backend(state: DEMState, backend: str) -> DEMState:
    """``state`` on ``backend`` (checked: a native state must hold only what the kernel implements)."""
    if backend == state.config.backend:
        return state
    from particlejax.dem.native import _with_backend, check_supported

    state = _with_backend(state, backend)
    if backend == "native":
        check_supported(state)
    return state


def grow_step(state: DEMState, servo: RadiusServo) -> DEMState:
    """Radius expansion at ``max_strain`` per step up to ``radius_limit`` (largest radius), then one DEM step."""
    scale = jnp.minimum(1.0 + servo.max_strain, servo.radius_limit / jnp.max(state.radius))
    dim = state.config.dim
    state = dataclasses.replace(
        state, radius=state.radius * scale, mass=state.mass * scale**dim,
        inertia=None if state.inertia is None else state.inertia * scale ** (dim + 2))
    return step(state, servo.params)


def _with_friction(params, friction):
    from particlejax.dem.params import DEMParams

    if friction is None:
        return params
    if isinstance(params, DEMParams):
        return dataclasses.replace(params, contact=_with_friction(params.contact, friction))
    return dataclasses.replace(params, friction=jnp.asarray(friction, jnp.asarray(params.friction).dtype))


def install_stress(state: DEMState, params, target_stress: float, *, genesis_porosity: float | None = None,
                   genesis_friction: float | None = 0.0, relaxation: float = 0.5, quasi_static: float = 0.5,
                   max_strain: float = 2e-5, tolerance: float = 0.01, balance_tolerance: float = 1e-2,
                   wall_tolerance: float | None = 0.02, chunk: int = 1000, relax_steps: int = 2000,
                   max_steps: int = 200_000, verbose: bool = False):
    """Bonded-particle genesis (Potyondy & Cundall 2004, sec. 3.1) in a fixed box: radius expansion, then the
    isotropic stress installed by a radius servo.

    1. Radii grow uniformly (``max_strain`` per step) until the porosity is ``genesis_porosity`` (default
       0.15 in 2D, 0.35 in 3D: just denser than frictionless random close packing, phi_J ~ 0.84 / 0.64), with
       the contact friction set to ``genesis_friction`` (PFC practice: 0, for a dense isotropic packing; None
       keeps it), then ``relax_steps`` of local-damped cycling.  Growing straight to a stress from a loose
       packing does not work for rock stiffness: the skeleton's stress rises by orders of magnitude over
       a strain of sigma / E ~ 1e-4, far below the ~10 % strain of rearrangement.
    2. :func:`radius_servo_step` scales the radii to bring the Love-Weber mean stress to ``target_stress``
       with gain ``alpha = min(relaxation, quasi_static / n_transit)`` (:func:`transit_steps`), until it is
       within ``tolerance`` and the unbalanced-force ratio is below ``balance_tolerance``.

    3. With ``wall_tolerance`` (default 2 %), the box walls are then put under the PFC servo
       (:func:`particlejax.dem.servo.add_servo`, quasi-static gain) until every wall stress is within it
       (the fixed box leaves a few % anisotropy); the returned walls are at rest, without servo.

    Phase 2 runs with the friction of ``params`` (the shear springs start at zero, so the genesis equilibrium
    is unchanged).  Returns (state, steps taken, mean stress after each chunk); the state's neighbour list
    is sized for the genesis radii + 2 %.
    """
    check_positive("target_stress", target_stress)
    check_range("relaxation (alpha, 0 < alpha <= 1)", relaxation, 0.0, 1.0, low_inclusive=False)
    check_range("quasi_static (beta, 0 < beta <= 1)", quasi_static, 0.0, 1.0, low_inclusive=False)
    check_positive("max_strain", max_strain)
    check_positive("tolerance", tolerance)
    check_positive("balance_tolerance", balance_tolerance)
    if wall_tolerance is not None:
        check_positive("wall_tolerance", wall_tolerance)
    check_integer("chunk", chunk, 1)  # 0 raised a raw OverflowError
    check_integer("relax_steps", relax_steps, 0)
    check_integer("max_steps", max_steps, 1)  # -5 ran the whole growth phase first
    if genesis_friction is not None:
        # set on the params directly, past LinearContact.create's check: -0.5 reversed the tangential force
        check_range("genesis_friction", genesis_friction, 0.0)
        if genesis_friction > 0 and not state.config.friction:
            raise ParameterError(f"genesis_friction = {genesis_friction:g} but the state was built without friction (no "
                                 "shear history), so it would be ignored; use genesis_friction=0 or None, or build the "
                                 "state with friction")
    if state.walls is None:
        raise ParameterError("install_stress needs box walls (dem.box_walls) in the state")
    # it rebuilds the state with dem.init from the positions, radii and walls, so anything else would be dropped
    # (a mesh floor silently was)
    for name in ("meshes", "bonds", "membrane"):
        if getattr(state, name, None) is not None:
            raise ParameterError(f"install_stress prepares a sample in a box of plane walls: this state has {name}, which "
                                 f"the prepared state would not keep; prepare the sample first, then add the {name}")
    dim = state.config.dim
    # the preparation runs on XLA (the radius and wall servos are not in the native kernel); the prepared state goes
    # back to the caller's backend (it came back as "xla", and with the default skin)
    backend = state.config.backend
    if genesis_porosity is None:
        genesis_porosity = 0.15 if dim == 2 else 0.35
    check_range("genesis_porosity", genesis_porosity, 0.0, 1.0, low_inclusive=False, high_inclusive=False)
    r0 = np.asarray(state.radius, float)
    volume = float(_box_volume(state.walls))
    current = 1.0 - _solid(r0, dim) / volume
    factor = max(((1.0 - genesis_porosity) / (1.0 - current)) ** (1.0 / dim), 1.0)
    # the neighbour list is built for the grown radii (+2 % for the servo): its cutoff must cover them
    state = _from_state(dataclasses.replace(state, servo=None), params, cutoff_radius=1.02 * factor * r0)
    dtype = state.position.dtype
    genesis_params = _with_friction(params, genesis_friction)
    servo = RadiusServo(params=genesis_params, target=jnp.asarray(target_stress, dtype),
                        relaxation=jnp.asarray(relaxation, dtype), max_strain=jnp.asarray(max_strain, dtype),
                        radius_limit=jnp.asarray(factor * r0.max(), dtype), quasi_static=jnp.asarray(quasi_static, dtype))
    grow_steps = int(np.ceil(np.log(factor) / np.log1p(max_strain) / chunk)) * chunk
    done = 0
    # growth and relaxation run chunks of one frame of ``chunk`` steps, one compiled program for both (grow_step at
    # the radius limit is a plain step); a chunk of another length would compile again (~2-4 s of a DEM step)
    if grow_steps:
        state = run(grow_step, state, servo, int(state.step_count) + grow_steps, save_every=chunk, frames_per_chunk=1,
                    keep_frames=False).state
        done += grow_steps
    if relax_steps:
        every = chunk if relax_steps % chunk == 0 else relax_steps
        state = run(grow_step, state, servo, int(state.step_count) + relax_steps, save_every=every, frames_per_chunk=1,
                    keep_frames=False).state
        done += relax_steps
    # phase 2 with the real friction: a frictional packing is hyperstatic, so the servo is not chasing the slow
    # rearrangements of a marginally jammed frictionless one (seen: +-15 % wander over 1e5 steps)
    servo = dataclasses.replace(servo, params=params, radius_limit=jnp.asarray(1.02 * factor * r0.max(), dtype))
    genesis_params = params
    history = []
    p = float(mean_stress_and_modulus(state, genesis_params)[0])
    while done < max_steps:
        state = run(radius_servo_step, state, servo, int(state.step_count) + chunk, save_every=chunk, keep_frames=False).state
        done += chunk
        p = float(mean_stress_and_modulus(state, genesis_params)[0])
        history.append(p)
        ufr = unbalanced_force_ratio(state, genesis_params)
        if verbose:
            print(f"install_stress: step {done}, mean stress {p:.5g} (target {target_stress:.5g}), unbalanced force ratio {ufr:.3g}")
        if abs(p - target_stress) <= tolerance * target_stress and ufr <= balance_tolerance:
            if wall_tolerance is None:
                return _on_backend(state, backend), done, history
            # phase 3: the box walls under servo control remove the small anisotropy the fixed box leaves
            if done >= max_steps:  # phase 2 used the whole budget (compact(max_steps=0) raised UnboundLocalError)
                raise ParameterError(f"install_stress: max_steps = {max_steps} was used up by the radius expansion "
                                     f"(mean stress {p:.4g} reached); give more steps for the wall servo phase")
            held, steps = compact(state, params, target_stress, relaxation=relaxation, tolerance=wall_tolerance,
                                  chunk=chunk, max_steps=max_steps - done, balance_tolerance=balance_tolerance)
            walls = dataclasses.replace(held.walls, velocity=jnp.zeros_like(held.walls.velocity))
            history.append(float(mean_stress_and_modulus(held, params)[0]))
            return _on_backend(dataclasses.replace(held, servo=None, walls=walls), backend), done + steps, history
        if float(np.max(np.asarray(state.radius))) >= float(servo.radius_limit) * (1 - 1e-6):
            raise ParameterError(f"install_stress: the mean stress {p:.4g} is still below target_stress {target_stress:.4g} at the "
                                 f"genesis radii + 2 %; lower genesis_porosity ({genesis_porosity})")
    raise ParameterError(f"install_stress did not converge within max_steps = {max_steps} (mean stress {p:.4g}, "
                         f"target {target_stress:.4g}, unbalanced force ratio {unbalanced_force_ratio(state, genesis_params):.3g})")
