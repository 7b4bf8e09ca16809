"""DEM state and static configuration.

Vectors in the state are stored particle-major, ``(N, dim)``, as users expect;
the contact history is stored component-major, ``(dim, N, M)``, because the
force kernel works coordinate by coordinate (much faster on CPU, no slower on GPU).

What a scene does not use is not traced: ``angular_velocity``/``inertia`` are
``None`` without rotation, ``shear``/``wall_shear`` are ``None`` without
friction (no shear history), ``walls`` is ``None`` without walls, ``meshes``
(triangle-mesh walls, ``mesh.py``) is ``None`` without meshes.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from jax_md import partition

from particlejax.core import pytree_dataclass, static_field
from particlejax.core.pytree import fit_buffer_widths
from particlejax.core import neighbors as nbr


@dataclasses.dataclass(frozen=True)
class DEMConfig:
    """Static switches and geometry (hashable; changing them recompiles).

    Attributes:
      dim: 2 (discs) or 3 (spheres).
      contact: "linear" or "hertz".
      damping: "ratio" (beta, seed eq. 7) or "per_unit_mass" (LAMMPS gamma).
      rotation: integrate angular velocity (needed for friction torques).
      friction: keep tangential (shear) history and the Coulomb slider.
      local_damping: apply PFC local damping.
      periodic: periodic box (minimum image) instead of free space.
      box: box side lengths (periodic) or extent of the neighbour grid (free).
      origin: lower corner of the domain.
      skin: neighbour-list skin (verlet buffer).
      predict_velocity: evaluate velocity-dependent forces (dashpots, shear
        increments) with v(t) = v(t - dt/2) + a(t - dt) dt/2 instead of the
        half-step velocity; makes restitution second-order accurate in dt.
      rolling: keep a rolling-resistance moment history (``rolling.py``); needs
        ``DEMParams(rolling=...)``.
      backend: "xla" (the jitted JAX step, every feature) or "native" (a fused
        C++ kernel through the XLA FFI for the features it supports, ``native.py``).
    """

    dim: int
    contact: str = "linear"
    damping: str = "ratio"
    rotation: bool = True
    friction: bool = True
    local_damping: bool = False
    periodic: bool = False
    box: tuple[float, ...] = ()
    origin: tuple[float, ...] = ()
    skin: float = 0.0
    predict_velocity: bool = False
    rolling: bool = False
    backend: str = "xla"


@pytree_dataclass
class Bonds:
    """Parallel bonds (Potyondy & Cundall 2004) between particle pairs ``(first, second)``, B of them.

    Forces and moments are stored as acting on ``first``; ``second`` gets the opposite.

    Attributes:
      first, second: (B,) particle indices.
      rest_distance: (B,) centre distance when the bond was made (the normal force is total-form).
      shear_force: (dim, B) shear force on ``first`` (incremental, rotated with the pair).
      bend_moment: (3, B) in 3D, (1, B) in 2D: bending moment on ``first``.
      twist_moment: (B,) twisting moment on ``first`` about the normal (zero in 2D).
      intact: (B,) bool; broken bonds never carry force again.
      broken_step: (B,) int32 step at which the bond broke (-1 while intact).
      broken_mode: (B,) int32, 0 intact, 1 tensile, 2 shear failure.
    """

    first: jax.Array
    second: jax.Array
    rest_distance: jax.Array
    shear_force: jax.Array
    bend_moment: jax.Array
    twist_moment: jax.Array
    intact: jax.Array
    broken_step: jax.Array
    broken_mode: jax.Array

    @property
    def count(self) -> int:
        return self.first.shape[0]


@pytree_dataclass
class Walls:
    """Infinite planes ``(x - point) . normal >= 0`` is the inside; points move with ``velocity``.

    Attributes:
      point: (W, dim) a point on each plane.
      normal: (W, dim) unit normals pointing into the domain.
      velocity: (W, dim) prescribed velocity of each plane.
    """

    point: jax.Array
    normal: jax.Array
    velocity: jax.Array

    @property
    def count(self) -> int:
        return self.point.shape[0]


@pytree_dataclass
class DEMState:
    """Everything that evolves in a DEM run (implements the core runner protocol).

    Velocities are leapfrog half-step values v(t - dt/2) (seed eq. 22-24).
    """

    position: jax.Array  # (N, dim)
    velocity: jax.Array  # (N, dim)
    acceleration: jax.Array | None  # (N, dim) last step's acceleration, with predict_velocity
    angular_acceleration: jax.Array | None  # with predict_velocity and rotation
    angular_velocity: jax.Array | None  # (N, 3) in 3D, (N,) in 2D; None without rotation
    radius: jax.Array  # (N,)
    mass: jax.Array  # (N,)
    inertia: jax.Array | None  # (N,) moment of inertia; None without rotation
    fixed: jax.Array  # (N,) bool: fully kinematic particles keep their (prescribed) velocity and spin
    neighbors: partition.NeighborList
    shear: jax.Array | None  # (dim, N, M) tangential spring force on i from neighbour slot; None without friction
    walls: Walls | None
    wall_shear: jax.Array | None  # (dim, N, W)
    dt: jax.Array
    time: jax.Array
    step_count: jax.Array
    overflow: jax.Array  # sticky: the neighbour list overflowed
    config: DEMConfig = static_field()
    # Optional physics (None: not traced).
    rolling: jax.Array | None = None  # (3, N, M) in 3D, (1, N, M) in 2D: rolling moment on i per slot
    wall_rolling: jax.Array | None = None  # (3 | 1, N, W)
    bonds: Bonds | None = None
    servo: Any = None  # particlejax.dem.servo.Servo: stress-controlled box walls
    meshes: Any = None  # particlejax.dem.mesh.MeshWalls: triangle-mesh walls (3D)
    membrane: Any = None  # particlejax.dem.membrane: pressure-loaded bonded-particle membrane (2D biaxial)
    # (N, dim) bool, per-axis kinematics (None: none): a True component keeps its velocity, the others are
    # integrated; such a particle is not in ``fixed`` (it moves) and rotates freely.  ``dem.init(fixed=(N, dim))``.
    fixed_axes: jax.Array | None = None
    # Kahan compensation of ``time`` (particlejax.core.clock): a plain float32 time + dt per step ran 1.9 % slow
    # over 2e6 steps; None (a state built by hand) falls back to the plain add
    time_error: jax.Array | None = None
    # dem.init(allow_unstable_dt=True): the time step was not checked, so check_params does not check it
    # against a run's parameters either (static: it changes no traced array)
    allow_unstable_dt: bool = static_field(False)

    # -- runner protocol -------------------------------------------------
    def frame(self) -> dict[str, jax.Array]:
        out = {"position": self.position, "velocity": self.velocity, "radius": self.radius}
        if self.angular_velocity is not None:
            out["angular_velocity"] = self.angular_velocity
        if self.bonds is not None:
            b = self.bonds
            out["observables/bonds_intact"] = jnp.sum(b.intact.astype(jnp.int32))
            out["observables/bonds_broken_tensile"] = jnp.sum((b.broken_mode == 1).astype(jnp.int32))
            out["observables/bonds_broken_shear"] = jnp.sum((b.broken_mode == 2).astype(jnp.int32))
        if self.servo is not None:
            out["observables/wall_stress"] = self.servo.stress
            out["observables/wall_point"] = self.walls.point
        if self.meshes is not None:
            out["observables/mesh_centre"] = self.meshes.centre
        if self.membrane is not None:
            from particlejax.dem.membrane import observables

            out.update(observables(self))
        return out

    def overflowed(self) -> jax.Array:
        out = self.overflow | (self.neighbors.did_buffer_overflow != 0)
        if self.meshes is not None:
            out = out | self.meshes.overflow
        return out

    fit_checkpoint = fit_buffer_widths  # resume: its neighbour buffers at a checkpoint's widths

    def reallocated(self, overflowed: "DEMState | None" = None) -> "DEMState":
        """A copy with larger neighbour buffers (history carried over by neighbour id).

        With ``overflowed`` (the state whose list overflowed) only the buffer that
        was too small grows."""
        meshes = self.meshes
        if meshes is not None:
            from particlejax.dem.mesh import grown as grown_mesh

            mesh_full = overflowed is None or bool(overflowed.meshes.overflow)
            if mesh_full:
                if overflowed is not None:  # size by what the overflowing chunk needed
                    meshes = dataclasses.replace(meshes, max_count=jnp.maximum(meshes.max_count, overflowed.meshes.max_count))
                meshes = grown_mesh(meshes, self.position, self.radius)
            if overflowed is not None and not bool(overflowed.neighbors.did_buffer_overflow != 0) and not bool(overflowed.overflow):
                return dataclasses.replace(self, meshes=meshes, overflow=jnp.zeros((), bool))
        code = None if overflowed is None else overflowed.neighbors.error.code
        grown = nbr.grow(self.neighbors, self.position, error_code=code)
        shear = None
        if self.shear is not None:
            shear = remap_history(self.shear, self.neighbors.idx, grown.idx)
        rolling = None
        if self.rolling is not None:
            rolling = remap_history(self.rolling, self.neighbors.idx, grown.idx)
        return dataclasses.replace(self, neighbors=grown, shear=shear, rolling=rolling, meshes=meshes,
                                   overflow=jnp.zeros((), bool))

    # evaluated after every step by core.runner.run (a pass/fail entry can clear again before the chunk ends)
    step_checks = frozenset({"velocity (a particle moved more than half its radius in one step)"})

    @property
    def fused_steps(self) -> bool:
        """The native backend runs a segment in one kernel call (core.runner checks it at frames only)."""
        return self.config.backend == "native"

    def health(self) -> dict[str, jax.Array]:
        # A particle that moves more than half its radius in one step skips contacts: the
        # run is garbage even while every number is finite, so it counts as a blow-up.
        travel = jnp.max(jnp.linalg.norm(self.velocity, axis=1) * self.dt / self.radius)
        out = {
            "position": self.position,
            "velocity": self.velocity,
            "velocity (a particle moved more than half its radius in one step)": jnp.where(travel > 0.5, jnp.nan, 0.0),
        }
        if self.angular_velocity is not None:
            out["angular_velocity"] = self.angular_velocity
        if self.shear is not None:
            out["shear force history"] = self.shear
        if self.rolling is not None:
            out["rolling moment history"] = self.rolling
        if self.meshes is not None and self.meshes.history is not None:
            out["mesh shear force history"] = self.meshes.history
        if self.meshes is not None and getattr(self.meshes, "rolling", None) is not None:
            out["mesh rolling moment history"] = self.meshes.rolling
        if self.bonds is not None:
            out["bond shear force"] = self.bonds.shear_force
            out["bond bending moment"] = self.bonds.bend_moment
        return out

    def check_params(self, params: Any) -> None:
        """Refuse concrete contact parameters that this state would silently ignore (runner hook): a friction,
        local damping or rolling resistance the state was built without traces nothing, so a run (or a
        sweep's gradient) would not see it.  The time step is checked against these parameters as dem.init checks
        it (:func:`particlejax.dem.init.check_time_step`) unless the state was built with ``allow_unstable_dt``:
        parameters stiffer than those of dem.init could make ``dt`` unstable.  Other parameter pytrees (a custom
        step's) pass."""
        from particlejax.core import ParameterError
        from particlejax.dem.params import DEMParams, HertzMindlin, LinearContact, split, validate

        if not isinstance(params, (LinearContact, HertzMindlin, DEMParams)):
            return
        config = self.config
        contact, rolling, bond = split(params)
        check_static_params(config, params)
        validate(params, config.damping, config.dim)
        built = "dem.init with these parameters"

        def shown(value):
            value = np.asarray(value, float)
            return f"{value.item():.6g}" if value.size == 1 else str(np.round(value, 6).tolist())

        if not config.friction and np.any(np.asarray(contact.friction) > 0):
            raise ParameterError(f"friction = {shown(contact.friction)} in the parameters, but the state was built without "
                                 f"friction (no shear history: friction 0 at dem.init, or friction=False), so it would be "
                                 f"ignored; build the state by {built} (or friction=True)")
        if not config.local_damping and np.any(np.asarray(contact.local_damping) > 0):
            raise ParameterError(f"local_damping = {shown(contact.local_damping)} in the parameters, but the state was built "
                                 f"without local damping, so it would be ignored; build it with dem.init(..., local_damping=True)")
        if rolling is not None and not config.rolling:
            raise ParameterError("the parameters carry rolling resistance, but the state keeps no rolling history, so it "
                                 f"would be ignored; build the state by {built} (DEMParams with rolling=...)")
        if (rolling is not None and isinstance(contact, LinearContact) and np.any(np.asarray(rolling.rolling_friction) > 0)
                and np.any(np.asarray(contact.shear_stiffness) == 0)):
            # k_r = rolling_stiffness_factor * k_s * R~^2 (rolling.py): with k_s = 0 the moment stayed 0 whatever mu_r
            raise ParameterError(f"rolling_friction = {shown(rolling.rolling_friction)} needs shear_stiffness > 0: the "
                                 "rolling stiffness is rolling_stiffness_factor * shear_stiffness * R~^2, so with "
                                 "shear_stiffness = 0 the rolling moment stays 0 (the resistance would be ignored); give "
                                 "LinearContact.create(shear_stiffness=...), e.g. 2/7 of normal_stiffness")
        if (isinstance(contact, LinearContact) and config.friction and np.any(np.asarray(contact.friction) > 0)
                and np.any(np.asarray(contact.shear_stiffness) == 0)
                and (config.damping == "ratio" or np.any(np.asarray(contact.shear_damping) == 0))):
            # no shear spring and no shear dashpot (c_s = 2 beta_s sqrt(m k_s) = 0 in the ratio form): the tangential
            # force is 0 whatever mu, a sphere slid on at 1 m/s where Coulomb friction brings it to 5/7 of that
            raise ParameterError(f"friction = {shown(contact.friction)} needs shear_stiffness > 0 (it is 0, the default): "
                                 "without a shear spring there is no tangential force for friction to cap, so it would "
                                 "be ignored; give LinearContact.create(shear_stiffness=...), e.g. 2/7 of normal_stiffness")
        if bond is not None and self.bonds is None:
            raise ParameterError("the parameters carry a ParallelBond, but the state has no bonds, so it would be "
                                 "ignored (the particles move apart freely); bond the contacts first "
                                 "(dem.bonds.bond_contacts(state, params))")
        if not self.allow_unstable_dt:
            from particlejax.dem.init import check_time_step

            try:
                check_time_step(self, params)
            except ParameterError as err:
                raise ParameterError(f"with the parameters of this run: {err}") from None

    def instability_hint(self, params: Any) -> str:
        from particlejax.dem.timestep import critical_time_step

        try:
            crit = float(critical_time_step(self, params))
        except Exception:  # pragma: no cover - hint only
            return "Check the time step against particlejax.dem.critical_time_step."
        dt = float(self.dt)
        if dt >= crit:
            return (f"dt = {dt:.3g} is at or above the critical time step {crit:.3g} (seed eq. 22-24 central differences "
                    f"are unstable there); reduce dt below {crit:.3g} (0.02-0.1 of it for accurate contacts).")
        return (
            f"dt = {dt:.3g} is {dt / crit:.2f} of the two-body critical time step estimate {crit:.3g}, but a particle "
            f"pressed by Z contacts oscillates up to sqrt(Z) times faster: in a packing use dt <= {crit:.3g} / sqrt(Z) "
            f"(e.g. {crit / 6 ** 0.5:.3g} for Z = 6); also look for large initial overlaps, extreme stiffness "
            "contrasts or particles escaping through walls."
        )

    @property
    def n_particles(self) -> int:
        return self.position.shape[0]


def remap_history(history: jax.Array, old_idx: jax.Array, new_idx: jax.Array) -> jax.Array:
    """Carry per-contact history from the old neighbour slots to the new ones, matched by neighbour id.

    ``history`` is (dim, N, M_old); returns (dim, N, M_new).  Pairs absent from
    the old table start from zero (new contacts), pairs absent from the new one
    are dropped (they left the list's range, so they were not in contact).
    """
    n = old_idx.shape[0]
    match = (new_idx[:, :, None] == old_idx[:, None, :]) & (new_idx[:, :, None] < n)
    return jnp.einsum("nab,dnb->dna", match.astype(history.dtype), history)


def check_static_params(config: "DEMConfig", params: Any) -> None:
    """Refuse the other contact law's parameters, or the other damping mode's, for a state built with ``config``.

    Both are static (the parameters' type and their ``damping`` field), so this runs at trace time too: ``dem.step``
    and ``clumps.clump_step`` call it, not only the runner's :meth:`DEMState.check_params`.  Other parameter pytrees
    (a custom step's) pass."""
    from particlejax.core import ParameterError
    from particlejax.dem.params import DEMParams, HertzMindlin, LinearContact, split

    if not isinstance(params, (LinearContact, HertzMindlin, DEMParams)):
        return
    contact = split(params)[0]
    # the law is static: the step dispatches on the parameters' type, so the other law's parameters ran the
    # other physics under this state's config (and the native kernel failed on the missing fields)
    laws = {"linear": ("linear", "LinearContact"), "hertz": ("Hertz-Mindlin", "HertzMindlin")}
    given = "linear" if isinstance(contact, LinearContact) else "hertz" if isinstance(contact, HertzMindlin) else None
    if given is not None and given != config.contact:
        (built_law, built_cls), (law, cls) = laws[config.contact], laws[given]
        raise ParameterError(f"the state was built for the {built_law} contact law ({built_cls}, config.contact = "
                             f"{config.contact!r}), but the parameters are {cls} ({law}); pass {built_cls} parameters, "
                             f"or build the state by dem.init with the {cls} parameters")
    declared = getattr(contact, "damping", None)
    if declared is not None and declared != config.damping:  # before the values are range-checked in the wrong mode
        raise ParameterError(f"the contact parameters were created with damping={declared!r}, but the state was built "
                             f"with damping={config.damping!r}: the damping values would be misread; create them with "
                             f"damping={config.damping!r} or build the state with theirs")
