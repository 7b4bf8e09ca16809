"""Building a DEM state from particles, walls and a contact law, with input validation."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_integer, check_positive, check_range
from particlejax.core import neighbors as nbr
from particlejax.dem.params import ContactParams, LinearContact, check_scalar, split, validate
from particlejax.dem.state import DEMConfig, DEMState, Walls
from particlejax.dem.timestep import critical_time_step

# Largest dt as a fraction of the linear contact's critical time step: the
# leapfrog two-body oscillator is stable up to the critical step, but a contact
# that opens and closes within 2-3 steps creates energy above ~0.6 of it
# (measured restitution up to 2.5 at 0.6-1.0 of critical, docs/dem.md
# "Extremes and specialisation"); up to 0.5 it never gains more than ~5%.
LINEAR_DT_FRACTION = 0.5
# The same cap on the Hertz-Mindlin contact's Rayleigh time step: it is a wave-speed bound, not the stiffening
# Hertz spring's period, and a fast collision is short.  Two undamped soft spheres (G = 1 MPa, R = 1 cm) meeting
# at 2 m/s rebounded with e = 1.011 at 0.5 of it and 2.45 at 0.95 (accepted before); practice (EDEM, LIGGGHTS'
# check/timestep/gran) is 0.1-0.4.  A faster impact shortens the contact further (t_c ~ v^-1/5).  With
# damping="ratio" the Rayleigh step is first reduced by the damping (timestep.py): beta_n = 0.7 with the
# predictor gives 0.32 of it, so the cap is 0.16 (e = 0.95 at 0.4 of the plain Rayleigh step, 0.02 converged).
HERTZ_DT_FRACTION = 0.5


def make_walls(points, normals, velocities=None) -> Walls:
    """Plane walls from points and (not necessarily unit) inward normals."""
    point = jnp.asarray(points, dtype=float)
    normal = np.asarray(normals, dtype=float)
    if point.ndim != 2 or normal.shape != point.shape:
        raise ParameterError(f"wall points and normals must both have shape (W, dim); got {point.shape} and {normal.shape}")
    length = np.linalg.norm(normal, axis=1)
    if np.any(length == 0):
        raise ParameterError("wall normals must be non-zero vectors")
    normal = jnp.asarray(normal / length[:, None], dtype=float)
    velocity = jnp.zeros_like(point) if velocities is None else jnp.asarray(velocities, dtype=float)
    if velocity.shape != point.shape:
        raise ParameterError(f"wall velocities must have shape {point.shape}; got {velocity.shape}")
    for name, value in (("wall points", point), ("wall normals", normal), ("wall velocities", velocity)):
        if not isinstance(value, jax.core.Tracer) and not np.all(np.isfinite(np.asarray(value))):
            raise ParameterError(f"{name} must be finite; got {np.asarray(value).tolist()}")
    return Walls(point=point, normal=normal, velocity=velocity)


def box_walls(lower: Sequence[float], upper: Sequence[float], open_top: bool = False) -> Walls:
    """Walls on the faces of an axis-aligned box (inward normals); ``open_top`` omits the upper face of the last axis."""
    lower = np.asarray(lower, float)
    upper = np.asarray(upper, float)
    if lower.ndim != 1 or lower.shape != upper.shape or lower.size not in (2, 3):
        raise ParameterError(f"box_walls needs lower and upper corners of the same length 2 or 3; got shapes {lower.shape} and {upper.shape}")
    if not (np.all(np.isfinite(lower)) and np.all(np.isfinite(upper))):
        raise ParameterError(f"box_walls needs finite corners; got lower {lower.tolist()}, upper {upper.tolist()}")
    if np.any(upper <= lower):  # the walls would face outwards, and init blamed the particles ("overlaps wall")
        raise ParameterError(f"box_walls needs upper > lower on every axis; got lower {lower.tolist()}, upper {upper.tolist()}")
    dim = lower.size
    points, normals = [], []
    for axis in range(dim):
        e = np.eye(dim)[axis]
        points.append(lower.copy())
        normals.append(e)
        if not (open_top and axis == dim - 1):
            points.append(upper.copy())
            normals.append(-e)
    return make_walls(np.array(points), np.array(normals))


def init(
    position,
    radius,
    params: ContactParams,
    *,
    dt: float,
    density: float | np.ndarray = 1.0,
    velocity=None,
    angular_velocity=None,
    fixed=None,
    walls: Walls | None = None,
    box=None,
    origin=None,
    periodic: bool = False,
    rotation: bool | None = None,
    friction: bool | None = None,
    damping: str | None = None,
    local_damping: bool = False,
    skin: float | None = None,
    predict_velocity: bool = True,
    capacity_multiplier: float = 1.5,
    min_neighbours: int | None = None,
    max_initial_overlap: float = 0.1,
    allow_unstable_dt: bool = False,
    wall_friction: bool = True,
    position_resolution: float = 1e-4,
    meshes=None,
    backend: str = "xla",
) -> DEMState:
    """A validated DEM state.

    Args:
      position: (N, dim) centres, dim 2 (discs) or 3 (spheres).
      radius: (N,) or scalar radii (> 0).
      params: :class:`LinearContact` or :class:`HertzMindlin` (values validated here), or
        :class:`DEMParams` that adds rolling resistance (then the state keeps a
        rolling-moment history) and bond parameters (bonds are made afterwards
        with :func:`particlejax.dem.bonds.bond_contacts`).
      dt: time step (> 0); refused at or above :func:`critical_time_step` (and, for the linear
        contact law, above ``LINEAR_DT_FRACTION`` = 0.5 of it, where contacts resolved in 2-3 steps
        create energy) unless ``allow_unstable_dt``.
      density: material density (> 0), scalar or (N,); mass = rho * volume (disc: area per unit thickness).
      velocity, angular_velocity: initial values (default 0); leapfrog half-step values.
      fixed: (N,) bool, kinematic particles that keep their velocity (prescribed motion) and spin; or
        (N, dim) bool, per axis: a True component keeps its velocity, the False ones are integrated under
        the forces (a row all True is a fully fixed particle, all False a free one).  A partly fixed
        particle rotates freely and counts as moving for the time step; ``state.fixed`` holds the fully
        fixed rows, ``state.fixed_axes`` the (N, dim) mask (None when no row is partly fixed).
      walls: plane walls (:func:`make_walls`, :func:`box_walls`).
      box, origin: periodic box (side lengths) or the region of the neighbour grid in free
        space, and its lower corner (default 0; origin without box is refused in free space);
        default: bounding box of the particles and walls.
      periodic: periodic boundaries (jax-md periodic space) on ``box``.
      rotation, friction: trace rotation / shear history; default: shear history when
        mu > 0, rotation when something exerts moments (mu > 0, rolling resistance or bond
        parameters in ``DEMParams``).
      damping: "ratio" (beta, seed eq. 7) or "per_unit_mass" (LAMMPS gamma); default: the mode the
        contact parameters were created with (``create(..., damping=...)``), else "ratio".  Refused when
        it contradicts theirs.
      local_damping: PFC local damping with ``params.local_damping``.
      skin: neighbour-list skin (default 0.2 * mean diameter).
      predict_velocity: second-order velocity in the dashpots (see :class:`DEMConfig`).
      max_initial_overlap: largest allowed initial overlap as a fraction of the smaller radius
        (coincident centres are always refused: their contact normal is undefined).
      position_resolution: largest allowed rounding step of the coordinates in the working
        precision, as a fraction of the smallest radius (overlaps are differences of
        coordinates, so they are resolved no finer than that): float32 accepts coordinates up
        to ~840 smallest radii from the origin with the default 1e-4.
      meshes: mesh walls, triangle meshes in 3D and polylines in 2D: a
        :class:`particlejax.dem.mesh.MeshSpec` or a list of them (:func:`~particlejax.dem.mesh.load_mesh`
        for STL/OBJ, ``mesh_wall``, ``box_mesh``, ``grid_mesh``; ``polyline_wall``, ``segment_wall``,
        ``rectangle_polyline`` in 2D), each with its prescribed velocity and angular velocity; their shear
        (and, with rolling resistance, rolling) history follows ``friction`` and ``wall_friction`` like
        the plane walls'.  Not with ``periodic=True`` (mesh contacts take no periodic image).
      backend: "xla" (the jitted JAX step, every feature) or "native" (the fused C++ step of
        :mod:`particlejax.dem.native`: 2D/3D, linear or Hertz-Mindlin, friction, plane walls,
        gravity, fixed particles; anything else is refused here with a ParameterError).
      min_neighbours: smallest neighbour-table width (default 8 in 2D, 16 in 3D: a dense
        packing's coordination plus skin), so that a pour does not reallocate (and
        recompile) several times while it densifies; 0 sizes the table to the start.
    """
    if backend not in ("xla", "native"):
        raise ParameterError(f"backend must be 'xla' or 'native'; got {backend!r}")
    try:
        position = jnp.asarray(np.asarray(position, dtype=float))
    except (TypeError, ValueError) as exc:
        raise ParameterError(f"position must be an (N, 2) or (N, 3) array of numbers ({exc})") from None
    if position.ndim != 2 or position.shape[1] not in (2, 3):
        raise ParameterError(f"position must have shape (N, 2) or (N, 3); got {position.shape}")
    n, dim = position.shape
    if n < 1:
        raise ParameterError("position must hold at least one particle (N >= 1)")
    pos_np = np.asarray(position)
    if not np.all(np.isfinite(pos_np)):
        raise ParameterError("position must be finite")
    for name, value in (("radius", radius), ("density", density)):
        shape = np.shape(value)
        if shape not in ((), (n,)):
            raise ParameterError(f"{name} must be a scalar or one value per particle, shape ({n},); got shape {shape}")
    radius = jnp.broadcast_to(jnp.asarray(radius, dtype=float), (n,))
    check_positive("radius", radius)
    check_positive("density", density)
    check_scalar("dt", dt)
    check_positive("dt", dt)
    check_positive("position_resolution", position_resolution)
    check_scalar("capacity_multiplier", capacity_multiplier)
    check_range("capacity_multiplier", capacity_multiplier, 1.0)
    # inf switches the overlap checks off; NaN or a negative limit did so silently (every comparison False)
    check_scalar("max_initial_overlap", max_initial_overlap)
    if not float(max_initial_overlap) >= 0:
        raise ParameterError(f"max_initial_overlap must be in [0, inf]; got {float(max_initial_overlap):g}")
    if min_neighbours is not None:
        check_integer("min_neighbours", min_neighbours, 0)
    declared = getattr(split(params)[0], "damping", None)
    if damping is None:
        damping = declared or "ratio"
    elif declared is not None and declared != damping:
        raise ParameterError(f"damping={damping!r} given to dem.init, but the contact parameters were created with "
                             f"damping={declared!r}: give one mode (or none here to take theirs)")
    validate(params, damping, dim)
    full_params = params
    params, rolling_params, _ = split(params)
    fixed_arr, fixed_axes = fixed_masks(fixed, n, dim)
    # non-finite starts: run catches them, rollout (under grad) would carry them silently
    if velocity is not None:
        velocity = _finite_array("velocity", velocity, (n, dim))
    if angular_velocity is not None:
        angular_velocity = _finite_array("angular_velocity", angular_velocity, (n, 3) if dim == 3 else (n,))
    if backend == "native":  # before any allocation: refuse early, naming the feature
        _check_native(full_params, periodic=bool(periodic), local_damping=bool(local_damping),
                      meshes=bool(meshes is not None and (not isinstance(meshes, (list, tuple)) or len(meshes))),
                      fixed_axes=fixed_axes is not None)
    if skin is None:
        skin = 0.2 * 2.0 * float(np.mean(np.asarray(radius)))
    check_range("skin", skin, 0.0)
    volume = (4.0 / 3.0) * np.pi * radius**3 if dim == 3 else np.pi * radius**2
    mass = jnp.asarray(density, dtype=float) * volume
    mass_np = np.asarray(mass)
    if not np.all(np.isfinite(mass_np)) or np.any(mass_np <= 0):
        dtype = mass_np.dtype
        raise ParameterError(
            f"density * volume must give finite, positive masses in {dtype} (largest {np.finfo(dtype).max:.3g}); "
            f"got masses from {np.min(mass_np):.3g} to {np.max(mass_np):.3g}: rescale the units (density {np.max(np.asarray(density)):.3g})"
        )
    if rotation is None:
        # Only moments need spins: friction (mu > 0), rolling resistance, bonds.  A shear
        # stiffness without friction exerts no force (the Coulomb cap is 0), so no rotation.
        rotation = bool(np.any(np.asarray(params.friction) > 0) or rolling_params is not None or split(full_params)[2] is not None)
    if rolling_params is not None and not rotation:
        raise ParameterError("rolling resistance needs rotation=True (it is a moment)")
    if friction is None:
        friction = bool(np.any(np.asarray(params.friction) > 0))
    if friction and not rotation:
        raise ParameterError("friction=True needs rotation=True (tangential forces exert moments)")
    inertia = None
    if rotation:
        inertia = (0.4 if dim == 3 else 0.5) * mass * radius**2  # J = 2/5 m R^2 (sphere), 1/2 m R^2 (disc)

    if walls is not None and walls.point.shape[1] != dim:  # before the domain bounds mix their coordinates
        raise ParameterError(f"walls are {walls.point.shape[1]}D but particles are {dim}D")
    mesh_specs = _mesh_specs(meshes, dim, rolling_params is not None)
    if mesh_specs and periodic:
        # the mesh contacts and their candidate lists take no periodic image: a particle wrapped across the
        # boundary passed through a mesh 0.45 R inside the other side without a force
        raise ParameterError("meshes cannot be used with periodic=True (mesh contacts take no periodic image); use "
                             "plane walls (dem.make_walls), which are infinite, or a free-space box")
    walls_np = None if walls is None else np.asarray(walls.point)
    if mesh_specs:
        mesh_points = np.concatenate([s.vertices for s in mesh_specs])
        walls_np = mesh_points if walls_np is None else np.concatenate([walls_np, mesh_points])
    r_np = np.asarray(radius)
    if periodic:
        if box is None:
            raise ParameterError("box (side lengths) is required when periodic=True")
        box_arr = _per_axis("box", box, dim)
        check_positive("box", box_arr)
        origin_arr = np.zeros(dim) if origin is None else _per_axis("origin", origin, dim)
        # minimum image: a pair closer than the contact distance 2 r_max through two images at once (or a
        # particle touching its own image) is counted once, with the wrong force
        small = box_arr <= 4.0 * r_np.max()
        if np.any(small):
            axis = int(np.argmax(small))
            raise ParameterError(f"periodic box side {box_arr[axis]:.6g} on axis {axis} must exceed twice the largest contact "
                                 f"distance, 2 * 2 r_max = {4.0 * r_np.max():.6g} (a pair would touch through two images)")
        pos_np = origin_arr + np.mod(pos_np - origin_arr, box_arr)
        position = jnp.asarray(pos_np, dtype=float)
        disp = nbr.periodic_displacement(box_arr)
    else:
        lo = pos_np.min(axis=0) - r_np.max()
        hi = pos_np.max(axis=0) + r_np.max()
        if walls_np is not None:
            lo = np.minimum(lo, walls_np.min(axis=0))
            hi = np.maximum(hi, walls_np.max(axis=0))
        if box is not None:
            box_arr = _per_axis("box", box, dim)
            check_positive("box", box_arr)
            origin_arr = np.zeros(dim) if origin is None else _per_axis("origin", origin, dim)
            outside = np.any((pos_np < origin_arr) | (pos_np > origin_arr + box_arr), axis=1)
            if np.any(outside):
                raise ParameterError(
                    f"{int(outside.sum())} particle(s) lie outside the domain [{origin_arr}, {origin_arr + box_arr}] "
                    f"(first: index {int(np.argmax(outside))} at {pos_np[np.argmax(outside)]})"
                )
        else:
            if origin is not None:  # it used to be ignored silently
                raise ParameterError("origin is the corner of box (the neighbour grid's region in free space), but no box "
                                     "was given, so it would be ignored (the grid spans the particles' and walls' bounding "
                                     "box): pass box=... with it, or drop origin")
            origin_arr = lo
            box_arr = np.maximum(hi - lo, 1e-12)
        disp = nbr.FREE_DISPLACEMENT
    if walls is not None:
        _check_walls(walls, pos_np, r_np, max_initial_overlap)
    _check_resolution(position, r_np, walls, position_resolution)

    cutoff = 2.0 * float(r_np.max())
    if min_neighbours is None:
        min_neighbours = min(16 if dim == 3 else 8, n - 1)
    neighbor_fns = nbr.neighbor_list(
        disp, box_arr, cutoff, float(skin), capacity_multiplier, periodic=periodic, origin=origin_arr,
        min_capacity=min_neighbours,
        min_cell_capacity=_dense_cell_capacity(cutoff + float(skin), float(r_np.min()), dim),
    )
    neighbors = neighbor_fns.allocate(position)
    _check_overlaps(position, radius, neighbors, box_arr if periodic else None, max_initial_overlap)

    velocity = jnp.zeros_like(position) if velocity is None else jnp.asarray(velocity, dtype=float)
    if velocity.shape != position.shape:
        raise ParameterError(f"velocity must have shape {position.shape}; got {velocity.shape}")
    spin_shape = (n, 3) if dim == 3 else (n,)
    if rotation:
        angular_velocity = jnp.zeros(spin_shape) if angular_velocity is None else jnp.asarray(angular_velocity, dtype=float)
        if angular_velocity.shape != spin_shape:
            raise ParameterError(f"angular_velocity must have shape {spin_shape}; got {angular_velocity.shape}")
    elif angular_velocity is not None:
        raise ParameterError("angular_velocity given but rotation=False")

    config = DEMConfig(
        dim=dim,
        contact="linear" if isinstance(params, LinearContact) else "hertz",
        damping=damping,
        rotation=bool(rotation),
        friction=bool(friction),
        local_damping=bool(local_damping),
        periodic=bool(periodic),
        box=tuple(float(v) for v in box_arr),
        origin=tuple(float(v) for v in origin_arr),
        skin=float(skin),
        predict_velocity=bool(predict_velocity),
        rolling=rolling_params is not None,
        backend=backend,
    )
    m = neighbors.idx.shape[1]
    shear = jnp.zeros((dim, n, m)) if friction else None
    wall_shear = jnp.zeros((dim, n, walls.count)) if (friction and walls is not None and wall_friction) else None
    state = DEMState(
        position=position,
        velocity=velocity,
        acceleration=jnp.zeros_like(position) if predict_velocity else None,
        angular_acceleration=jnp.zeros(spin_shape) if (predict_velocity and rotation) else None,
        angular_velocity=angular_velocity if rotation else None,
        radius=radius,
        mass=mass,
        inertia=inertia,
        fixed=fixed_arr,
        fixed_axes=fixed_axes,
        neighbors=neighbors,
        shear=shear,
        walls=walls,
        wall_shear=wall_shear,
        dt=jnp.asarray(dt, dtype=float),
        time=jnp.zeros((), dtype=float),
        time_error=jnp.zeros((), dtype=float),
        step_count=jnp.zeros((), dtype=jnp.int32),
        overflow=jnp.zeros((), bool),
        config=config,
        rolling=jnp.zeros((3 if dim == 3 else 1, n, m)) if rolling_params is not None else None,
        wall_rolling=jnp.zeros((3 if dim == 3 else 1, n, walls.count)) if (rolling_params is not None and walls is not None) else None,
        meshes=None,
    )
    if mesh_specs:
        from particlejax.dem import mesh as mesh_mod

        mesh_walls = mesh_mod.make_mesh_walls(mesh_specs, position, radius, float(skin), bool(friction and wall_friction),
                                              rolling=rolling_params is not None)
        mesh_mod.check_initial_overlap(mesh_walls, position, radius, max_initial_overlap)
        state = dataclasses.replace(state, meshes=mesh_walls)
    check_time_step(state, full_params, allow_unstable_dt)
    return dataclasses.replace(state, allow_unstable_dt=bool(allow_unstable_dt))  # runs check it again unless allowed


def _per_axis(name: str, value, dim: int) -> np.ndarray:
    """A scalar or one finite value per axis, as a (dim,) array (a wrong length was a raw broadcast error)."""
    try:
        arr = np.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be a scalar or {dim} numbers (one per axis); got {value!r}") from None
    if arr.shape not in ((), (dim,)):
        raise ParameterError(f"{name} must be a scalar or {dim} values (one per axis); got shape {arr.shape}")
    if not np.all(np.isfinite(arr)):  # a NaN origin let every particle pass the outside-the-domain check
        raise ParameterError(f"{name} must be finite; got {arr.tolist()}")
    return np.broadcast_to(arr, (dim,)).copy()


def _finite_array(name: str, value, shape: tuple) -> jax.Array:
    try:
        arr = jnp.asarray(value, dtype=float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} must be an array of numbers of shape {shape}; got {value!r}") from None
    if arr.shape != shape:
        raise ParameterError(f"{name} must have shape {shape}; got {arr.shape}")
    if not np.all(np.isfinite(np.asarray(arr))):
        raise ParameterError(f"{name} must be finite; got {int(np.sum(~np.isfinite(np.asarray(arr))))} NaN/Inf value(s)")
    return arr


def fixed_masks(fixed, n: int, dim: int):
    """(fully fixed (N,) bool, per-axis mask (N, dim) bool or None) from ``init``'s ``fixed`` argument."""
    if fixed is None:
        return jnp.zeros(n, bool), None
    arr = np.asarray(fixed)
    # a mask: bools, or integers 0/1 (fixed=[0.2, 0] was cast to [True, False] without a word)
    if arr.dtype != bool and not (arr.dtype.kind in "iuf" and np.all((arr == 0) | (arr == 1))):
        raise ParameterError(f"fixed must be a boolean mask (True/False or 0/1 per particle or per axis); "
                             f"got values {np.unique(arr)[:5]} of dtype {arr.dtype}")
    arr = arr.astype(bool)
    if arr.shape == (n,):
        return jnp.asarray(arr), None
    if arr.shape != (n, dim):
        raise ParameterError(f"fixed must have shape ({n},) or ({n}, {dim}) (per axis); got {arr.shape}")
    full = arr.all(axis=1)
    partial = arr.any(axis=1) & ~full
    return jnp.asarray(full), (jnp.asarray(arr) if partial.any() else None)


def _check_native(params, *, periodic: bool, local_damping: bool, meshes: bool, fixed_axes: bool) -> None:
    """Refuse at ``init`` what the native kernel does not implement (ParameterError naming backend)."""
    from particlejax.dem.native import refuse_unsupported, unsupported_config

    _, rolling, bond = split(params)
    config = DEMConfig(dim=3, periodic=periodic, local_damping=local_damping)
    refuse_unsupported(unsupported_config(config, meshes=meshes, rolling=rolling is not None, bonds=bond is not None,
                                          fixed_axes=fixed_axes))


def _mesh_specs(meshes, dim: int, rolling: bool) -> list:
    """The list of MeshSpec given to ``init`` (validated), empty without meshes."""
    if meshes is None:
        return []
    from particlejax.dem.mesh import MeshSpec

    specs = [meshes] if isinstance(meshes, MeshSpec) else list(meshes)
    if not specs:
        return []
    for s in specs:
        if not isinstance(s, MeshSpec):
            raise ParameterError(f"meshes must be MeshSpec objects (particlejax.dem.mesh.load_mesh / mesh_wall); got {type(s).__name__}")
    from particlejax.dem.mesh import check_supported

    check_supported(specs, dim, rolling)
    return specs


def check_time_step(state: DEMState, params, allow_unstable_dt: bool = False) -> float:
    """Refuse ``state.dt`` at or above the critical time step (returns the estimate).

    At the critical step itself the leapfrog oscillator is marginal (a double
    eigenvalue -1: linear growth), so it is refused too.  With the linear
    contact law dt is also refused above ``LINEAR_DT_FRACTION`` of it: a
    collision then lasts 2-3 steps and the switched spring creates energy.
    """
    crit = float(critical_time_step(state, params))
    dt = float(state.dt)
    if allow_unstable_dt:
        return crit
    if dt >= crit:
        raise ParameterError(
            f"dt = {dt:.4g} is at or above the critical time step {crit:.4g} of this scene "
            f"(allowed: 0 < dt < {crit:.4g}; reduce dt, or pass allow_unstable_dt=True to override)"
        )
    check_dt_fraction(dt, crit, split(params)[0])
    return crit


def check_dt_fraction(dt: float, crit: float, contact, estimate: str | None = None) -> None:
    """Refuse a stable ``dt`` above ``LINEAR_DT_FRACTION`` (linear law) or ``HERTZ_DT_FRACTION`` (Hertz) of the
    critical estimate ``crit``, where a collision lasts a few steps and creates energy (dem.init and
    :func:`particlejax.dem.clumps.check_clump_time_step`).  ``estimate`` names ``crit`` in the message (default:
    the critical time step, or for Hertz the Rayleigh time step, reduced by the damping ratio with
    ``damping="ratio"``, timestep.py)."""
    if isinstance(contact, LinearContact) and dt > LINEAR_DT_FRACTION * crit:
        raise ParameterError(
            f"dt = {dt:.4g} is {dt / crit:.2f} of {estimate or 'the critical time step'} {crit:.4g}: stable, but a linear contact "
            f"then opens and closes within {math.pi / 2 * crit / dt:.1f} steps and creates energy (restitution "
            f"above 1); allowed: 0 < dt <= {LINEAR_DT_FRACTION} * critical = {LINEAR_DT_FRACTION * crit:.4g} "
            f"(0.02-0.1 of critical for 1% restitution); reduce dt, or pass allow_unstable_dt=True to override"
        )
    if not isinstance(contact, LinearContact) and dt > HERTZ_DT_FRACTION * crit:
        raise ParameterError(
            f"dt = {dt:.4g} is {dt / crit:.2f} of {estimate or 'the Rayleigh time step'} {crit:.4g}"
            f"{'' if estimate else ' (reduced by the damping ratio with damping=ratio)'}: a fast Hertz collision then "
            f"lasts a few steps and creates energy (restitution 2.45 at 0.95 for a 2 m/s impact); allowed: "
            f"0 < dt <= {HERTZ_DT_FRACTION} * Rayleigh = {HERTZ_DT_FRACTION * crit:.4g} (0.1-0.4 is common "
            f"practice); reduce dt, or pass allow_unstable_dt=True to override"
        )


def _dense_cell_capacity(cell: float, r_min: float, dim: int) -> int:
    """Particles of the smallest radius a cell of side ``cell`` holds at dense packing (capped at 32).

    Allocating for the dense state up front avoids reallocating (and recompiling)
    while a loose start settles; beyond the cap the runner reallocates as usual."""
    if dim == 3:
        count = 0.74 * cell**3 / (4.0 / 3.0 * math.pi * r_min**3)
    else:
        count = 0.91 * cell**2 / (math.pi * r_min**2)
    return int(min(math.ceil(count) + 1, 32))


def _check_walls(walls: Walls, pos: np.ndarray, radius: np.ndarray, limit: float) -> None:
    if walls.point.shape[1] != pos.shape[1]:
        raise ParameterError(f"walls are {walls.point.shape[1]}D but particles are {pos.shape[1]}D")
    gap = np.einsum("nwd,wd->nw", pos[:, None, :] - np.asarray(walls.point)[None], np.asarray(walls.normal))
    overlap = radius[:, None] - gap
    ratio = overlap / radius[:, None]
    if np.any(ratio > limit):
        i, w = np.unravel_index(np.argmax(ratio), ratio.shape)
        raise ParameterError(
            f"particle {i} overlaps wall {w} by {overlap[i, w]:.4g} ({ratio[i, w]:.1%} of its radius; allowed up to "
            f"max_initial_overlap = {limit:.1%}); particles must start inside the walls"
        )


def _check_resolution(position: jax.Array, radius: np.ndarray, walls: Walls | None, limit: float) -> None:
    """Refuse coordinates so large against the smallest radius that overlaps lose their resolution.

    Overlaps are ``R_i + R_j - |x_j - x_i|`` with the difference taken in the
    working precision, so they are rounded like the coordinates: to the float
    spacing at the largest |coordinate| (wall offsets included)."""
    dtype = np.dtype(position.dtype)
    scale = float(np.max(np.abs(np.asarray(position, dtype=np.float64))))
    if walls is not None:
        offsets = np.abs(np.sum(np.asarray(walls.point, np.float64) * np.asarray(walls.normal, np.float64), axis=1))
        scale = max(scale, float(np.max(offsets)))
    r_min = float(np.min(radius))
    spacing = float(np.spacing(dtype.type(scale)))
    ratio = spacing / r_min
    if ratio > limit:
        eps = float(np.finfo(dtype).eps)
        raise ParameterError(
            f"coordinates up to |x| = {scale:.4g} with a smallest radius of {r_min:.4g} (|x|_max / R_min = {scale / r_min:.3g}): "
            f"{dtype.name} rounds coordinates, and so overlaps, to {spacing:.3g} = {ratio:.3g} of the smallest radius; "
            f"allowed up to position_resolution = {limit:g} (|x|_max / R_min <= {limit / eps:.3g} in {dtype.name}). "
            f"Put the origin inside the scene (coordinates relative to a local origin), run in float64 "
            f"(particlejax.core.precision('float64')), or pass a larger position_resolution"
        )


def _check_overlaps(position, radius, neighbors, box, limit: float) -> None:
    pos = np.asarray(position)
    r = np.asarray(radius)
    idx = np.asarray(neighbors.idx)
    n = pos.shape[0]
    i, k = np.nonzero(idx < n)
    j = idx[i, k]
    d = pos[j] - pos[i]
    if box is not None:
        d -= box * np.round(d / box)
    distance = np.linalg.norm(d, axis=1)
    if distance.size and np.min(distance) == 0:
        a = int(np.argmin(distance))
        raise ParameterError(
            f"particles {i[a]} and {j[a]} have coincident centres (distance 0): their contact normal is undefined; "
            "move them apart (distance > 0, overlap <= max_initial_overlap of the smaller radius)"
        )
    overlap = r[i] + r[j] - distance
    ratio = overlap / np.minimum(r[i], r[j])
    if ratio.size and np.max(ratio) > limit:
        a = int(np.argmax(ratio))
        raise ParameterError(
            f"particles {i[a]} and {j[a]} overlap by {overlap[a]:.4g} ({ratio[a]:.1%} of the smaller radius); "
            f"allowed up to max_initial_overlap = {limit:.1%}"
        )
