"""D2Q9 lattice Boltzmann: state, parameters, one fused collide-and-stream step.

One step (all in one jitted function, which XLA fuses):

1. moments of the stored (post-streaming) populations: rho, j (eq. 46);
   body force F = body_force + rho * gravity (+ Shan-Chen interaction);
   velocity u = (j + F/2) / rho (Guo, Zheng & Shi 2002, the half-force shift);
2. collision, BGK (eq. 43-44) or TRT, with Guo's forcing term;
3. pull streaming f_i(x, t+1) = f*_i(x - e_i, t) (eq. 44, left side); where the
   upstream node x - e_i is solid, halfway bounce-back replaces it by
   f*_opp(i)(x, t) + 6 w_i rho (e_i . u_wall) (Ladd 1994; moving wall when the
   solid node belongs to ``moving``);
4. Zou-He velocity / pressure boundaries on the selected sides (Zou & He 1997).

Lattice units throughout: dx = dt = 1, c_s^2 = 1/3, nu = (tau - 1/2) / 3.
Use :mod:`particlejax.lbm.units` to get there from physical units.
"""

from __future__ import annotations

import operator
import warnings
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_range, pytree_dataclass, replace, static_field
from particlejax.core.precision import require_param_dtypes, require_scope
from particlejax.lbm import lattice as L

SIDES = ("left", "right", "bottom", "top")
# inward normal of each side (x, y)
_NORMALS = {"left": (1, 0), "right": (-1, 0), "bottom": (0, 1), "top": (0, -1)}
COLLISIONS = ("bgk", "trt")
BACKENDS = ("xla", "native", "auto")  # see particlejax.lbm.native
TRT_MAGIC_HALFWAY = 3.0 / 16.0  # Lambda that puts bounce-back walls exactly halfway (Ginzburg 2008)


SOUND_SPEED = 1.0 / np.sqrt(3.0)  # c_s in lattice units (dx = dt = 1)
MACH_WARN = 0.3  # above it the O(Ma^2) compressibility error of the weakly compressible LBM is no longer small
# Grid Reynolds number |u| dx / nu: a 32^2 lid-driven cavity (lid speed 0.1) ran 25 lid-travel times
# at 20 (BGK) and 31 (TRT) and blew up at 25 (BGK) and 37 (TRT) (measured, docs/lbm.md);
# a warning threshold, not a guarantee: the limit depends on the flow.
GRID_REYNOLDS_LIMIT = {"bgk": 20.0, "trt": 30.0}


def _check_tau(tau) -> None:
    """tau > 1/2, i.e. positive viscosity nu = (tau - 1/2)/3 (eq. 43), element-wise; traced values pass."""
    if isinstance(tau, jax.core.Tracer):  # validated where it was concrete
        return
    t = np.asarray(tau, float)
    bad = ~np.isfinite(t) | (t <= 0.5)
    if np.any(bad):
        tb = t[bad] if t.ndim else t
        shown = f"{float(tb):g}" if tb.ndim == 0 else f"{tb.tolist()} ({int(bad.sum())} of {t.size} values)"
        nu = (float(np.ravel(tb)[0]) - 0.5) / 3.0
        raise ParameterError(
            f"tau must be in (0.5, inf): the lattice viscosity nu = (tau - 1/2)/3 must be positive; got tau = {shown} "
            f"(nu = {nu:.3g}). Remedy: a larger tau means a larger dt at fixed dx for the same physical viscosity "
            "(UnitConverter.from_viscosity), or a finer lattice (tau - 1/2 = 3 nu dt / dx^2)"
        )


def _check_velocity_field(name: str, vel, params: "Params | None") -> None:
    """The speed checks of :func:`_check_speed` on the fastest node of a concrete (..., 2) field."""
    try:
        v = np.asarray(vel, float).reshape(-1, 2)
    except Exception:  # traced
        return
    if not v.size:
        return
    k = int(np.argmax(np.hypot(v[:, 0], v[:, 1])))
    tau = None if params is None else params.tau
    _check_speed(f"{name} (fastest node)", v[k], tau, "bgk" if params is None else params.collision, stacklevel=4)


def _check_speed(name: str, vec, tau, collision: str, stacklevel: int = 3) -> None:
    """Refuse |u| >= c_s, warn above Ma = 0.3 and above the grid Reynolds number limit."""
    speed = float(np.hypot(*vec))
    mach = speed / SOUND_SPEED
    if speed >= SOUND_SPEED:
        raise ParameterError(
            f"{name} = {tuple(float(v) for v in vec)}: |u| = {speed:.4g} must be below the lattice sound speed "
            f"c_s = 1/sqrt(3) = {SOUND_SPEED:.4f} (Ma = |u|/c_s = {mach:.3g} >= 1); keep Ma <= {MACH_WARN} (|u| <= "
            f"{MACH_WARN * SOUND_SPEED:.3f}): lower the lattice velocity by a smaller dt"
        )
    if mach > MACH_WARN:
        warnings.warn(
            f"{name} = {tuple(float(v) for v in vec)} is Mach {mach:.3g} > {MACH_WARN} (|u| = {speed:.3g} > "
            f"{MACH_WARN * SOUND_SPEED:.3f} = 0.3 c_s, c_s = 1/sqrt(3)); compressibility errors grow like Ma^2: "
            "lower the lattice velocity (a smaller dt)",
            stacklevel=stacklevel,
        )
    try:
        nu = (float(tau) - 0.5) / 3.0
    except Exception:  # None or traced
        return
    grid_re = speed / nu
    limit = GRID_REYNOLDS_LIMIT.get(collision, 40.0)
    if grid_re > limit:
        warnings.warn(
            f"{name}: grid Reynolds number |u| dx/nu = {grid_re:.3g} > ~{limit:g} (tau = {float(tau):.4g}, nu = {nu:.3g}): "
            "this under-resolved flow is likely to blow up; use more lattice nodes per length (which raises tau at "
            "fixed Re), lower the lattice velocity, or collision='trt'",
            stacklevel=stacklevel,
        )


@pytree_dataclass
class Params:
    """Differentiable parameters (lattice units).  Build with :func:`make_params`.

    tau: relaxation time (eq. 43), > 1/2; kinematic viscosity nu = (tau - 1/2)/3.
      tau and magic may be per node (broadcast to (ny, nx)); outlet_density per node along its side.
    body_force: uniform force density (Fx, Fy) per unit volume (pressure-gradient driving).
    gravity: acceleration (gx, gy); adds rho * g to the force.
    wall_velocity: velocity (ux, uy) of the solid nodes flagged ``moving`` (a lid).
    inlet_velocity: Zou-He velocity (ux, uy), times the geometry's inlet profile.
    outlet_density: Zou-He pressure boundary density (p = rho / 3).
    magic: TRT magic parameter Lambda = (tau+ - 1/2)(tau- - 1/2); 3/16 by default.
    sc_coupling: Shan-Chen interaction strength G (single component: G < 0
      attracts; two components: G > 0 repels the other component).
    sc_wall_density: density (> 0) whose psi solid nodes carry in the single-component
      Shan-Chen force (wetting: near rho_liquid wets, near rho_vapour does not).
    collision: "bgk" or "trt" (static).
    backend: "xla" (the jitted JAX step, default), "native" (the fused C++
      kernel of :mod:`particlejax.lbm.native`, CPU) or "auto" (native where it
      applies and builds, else XLA) (static).
    """

    tau: jax.Array
    body_force: jax.Array
    gravity: jax.Array
    wall_velocity: jax.Array
    inlet_velocity: jax.Array
    outlet_density: jax.Array
    magic: jax.Array
    sc_coupling: jax.Array
    sc_wall_density: Any = 1.0
    collision: str = static_field("bgk")
    backend: str = static_field("xla")


def make_params(
    tau: float = 1.0,
    *,
    body_force=(0.0, 0.0),
    gravity=(0.0, 0.0),
    wall_velocity=(0.0, 0.0),
    inlet_velocity=(0.0, 0.0),
    outlet_density: float = 1.0,
    collision: str = "bgk",
    magic: float = TRT_MAGIC_HALFWAY,
    sc_coupling: float = 0.0,
    sc_wall_density: float = 1.0,
    backend: str = "xla",
    dtype=None,
) -> Params:
    """Validated :class:`Params`.  tau <= 1/2 (zero or negative viscosity) is refused."""
    _check_tau(tau)
    if collision not in COLLISIONS:
        raise ParameterError(f"collision must be one of {COLLISIONS}; got {collision!r}")
    if backend not in BACKENDS:
        raise ParameterError(f"backend must be one of {BACKENDS}; got {backend!r}")
    check_range("magic", magic, 0.0, None, low_inclusive=False)
    check_range("outlet_density", outlet_density, 0.0, None, low_inclusive=False)
    # per-node values are allowed; whether they fit the lattice is checked where it is known (step, run)
    for name, value, most, what in (("tau", tau, 2, "broadcast to the lattice shape (ny, nx)"),
                                    ("magic", magic, 2, "broadcast to the lattice shape (ny, nx)"),
                                    ("outlet_density", outlet_density, 1, "one value per node along the pressure side, shape (n,)")):
        if len(shape := _shape_of(name, value)) > most:  # these used to fail as raw JAX broadcasting errors
            raise ParameterError(f"{name} must be a scalar or {what}; got shape {shape}")
    for name, value in (("sc_coupling", sc_coupling), ("sc_wall_density", sc_wall_density)):
        if (shape := _shape_of(name, value)) != ():
            raise ParameterError(f"{name} must be a scalar; got shape {shape}")
    check_range("sc_coupling", sc_coupling)  # finite (check_range passes traced values)
    # a density: psi(rho) of a negative one is negative, which came out as a "supersonic initial velocity" error
    check_range("sc_wall_density", sc_wall_density, 0.0, None, low_inclusive=False)
    for name, vec, parts in (("body_force", body_force, "(Fx, Fy)"), ("gravity", gravity, "(gx, gy)"),
                             ("wall_velocity", wall_velocity, "(ux, uy)"), ("inlet_velocity", inlet_velocity, "(ux, uy)")):
        if (shape := _shape_of(name, vec)) != (2,):  # tracers have a shape too
            raise ParameterError(f"{name} must be a 2-vector {parts}, shape (2,) on the D2Q9 lattice; got shape {shape}")
        check_range(name, vec)
        if name in ("wall_velocity", "inlet_velocity"):
            try:
                arr = np.asarray(vec, dtype=float)
            except Exception:  # traced (inside grad/vmap): validated where it was concrete
                arr = None
            if arr is not None:
                _check_speed(name, arr, tau, collision)
    dtype = dtype or jnp.zeros(()).dtype
    vec = lambda v: jnp.asarray(v, dtype).reshape(2)  # noqa: E731
    return Params(
        tau=jnp.asarray(tau, dtype),
        body_force=vec(body_force),
        gravity=vec(gravity),
        wall_velocity=vec(wall_velocity),
        inlet_velocity=vec(inlet_velocity),
        outlet_density=jnp.asarray(outlet_density, dtype),
        magic=jnp.asarray(magic, dtype),
        sc_coupling=jnp.asarray(sc_coupling, dtype),
        sc_wall_density=jnp.asarray(sc_wall_density, dtype),
        collision=collision,
        backend=backend,
    )


def _shape_of(name: str, value) -> tuple[int, ...]:
    """Shape of a number, sequence or array, concrete or traced (a tracer inside a tuple too)."""
    try:
        return np.shape(np.asarray(value, dtype=float))
    except Exception:  # traced, or not numeric
        pass
    try:
        return tuple(jnp.shape(jnp.asarray(value)))
    except (TypeError, ValueError, OverflowError):
        raise ParameterError(f"{name} must be numeric and finite; got {value!r:.80}") from None


def _lattice_field(name: str, value, shape: tuple[int, int], dtype) -> jax.Array:
    """``value`` (a scalar or an array that broadcasts to the (ny, nx) lattice) broadcast to ``shape``."""
    arr = jnp.asarray(value, dtype)
    try:
        fits = np.broadcast_shapes(arr.shape, shape) == shape
    except ValueError:
        fits = False
    if not fits:
        raise ParameterError(f"{name} must be a scalar or broadcast to the lattice shape {shape} (ny, nx); got shape {arr.shape}")
    return jnp.broadcast_to(arr, shape)


def _broadcasts(shape: tuple[int, ...], target: tuple[int, ...]) -> bool:
    try:
        return np.broadcast_shapes(tuple(shape), target) == target
    except ValueError:
        return False


def _check_boundaries_for_components(geo: "Geometry", shan_chen: str) -> None:
    """Refuse a Zou-He pressure side on a two-component state (static: checked at trace time too).

    The pressure condition prescribes the density of the populations it is applied to, so on two
    components it forced outlet_density on each of them (rho_2 = 1 at the outlet: the minor
    component flooded in, its mass x6.7 in 200 steps); a per-component outlet is not implemented."""
    if shan_chen == "two" and geo.pressure_side is not None:
        raise ParameterError(
            f"pressure_side={geo.pressure_side!r} cannot be used with shan_chen='two': the Zou-He pressure boundary would "
            "impose outlet_density on each component (a per-component outlet density is not implemented). Use "
            "pressure_side=None (periodic or walls) with two components, or a velocity side only")


def _check_lid_tangential(geo: "Geometry", wall_velocity) -> None:
    """Refuse a wall velocity with a component normal to a moving side (a lid).

    The geometry does not move, so the Ladd term's normal part is a mass flux of
    rho u_n through an impermeable wall: a 16-node lid at (0.05, 0.02) drained 0.32
    mass units a step (39 % of the cavity's mass in 400 steps)."""
    if isinstance(geo.moving, jax.core.Tracer) or isinstance(wall_velocity, jax.core.Tracer):
        return  # validated where it was concrete
    moving = np.asarray(geo.moving)
    velocity = np.asarray(wall_velocity, float).reshape(-1, 2)
    for side in SIDES:
        if not moving[_side_slice(side)].all():
            continue
        axis = 0 if side in ("left", "right") else 1
        normal = velocity[:, axis]
        if np.any(normal != 0.0):
            k = int(np.argmax(np.abs(normal)))
            raise ParameterError(
                f"params.wall_velocity = {np.round(velocity[k], 6).tolist()} has a component "
                f"{'ux' if axis == 0 else 'uy'} = {normal[k]:.6g} normal to the moving {side!r} side: the wall does not "
                "move through the lattice, so that component would pump mass through it; only the tangential "
                f"component may be non-zero ({'ux' if axis == 0 else 'uy'} = 0)")


def _check_param_shapes(params: Params, geo: "Geometry") -> None:
    """tau, magic per node must fit the lattice, outlet_density the pressure side (a raw JAX error otherwise).

    Shapes are static, so traced params are checked too (at trace time, at no cost per step)."""
    lattice = tuple(geo.solid.shape)
    for name in ("tau", "magic"):
        shape = tuple(jnp.shape(getattr(params, name)))
        if not _broadcasts(shape, lattice):
            raise ParameterError(f"params.{name} must be a scalar or broadcast to the lattice shape {lattice} (ny, nx); got shape {shape}")
    side = geo.pressure_side
    if side is not None:
        n = lattice[0] if side in ("left", "right") else lattice[1]
        shape = tuple(jnp.shape(params.outlet_density))
        if not _broadcasts(shape, (n,)):
            raise ParameterError(f"params.outlet_density must be a scalar or one value per node along the pressure side "
                                 f"{side!r}, shape ({n},); got shape {shape}")


def viscosity(tau) -> jax.Array:
    """Lattice kinematic viscosity nu = c_s^2 (tau - 1/2)."""
    return L.CS2 * (tau - 0.5)


def tau_from_viscosity(nu) -> jax.Array:
    return nu / L.CS2 + 0.5


@pytree_dataclass
class Geometry:
    """Where the walls and open boundaries are.

    solid: bool (ny, nx), bounce-back nodes.  moving: bool (ny, nx), the subset of
    solid nodes that move with ``params.wall_velocity``.  inlet_profile: float
    (n,) shape factor of the Zou-He velocity along its side (ones for a plug).
    velocity_side / pressure_side: None or one of "left", "right", "bottom", "top".
    """

    solid: jax.Array
    moving: jax.Array
    inlet_profile: jax.Array
    velocity_side: str | None = static_field(None)
    pressure_side: str | None = static_field(None)
    has_solid: bool = static_field(False)
    has_moving: bool = static_field(False)


def make_geometry(
    shape: tuple[int, int],
    *,
    solid=None,
    moving=None,
    walls: tuple[str, ...] = (),
    lid: str | None = None,
    velocity_side: str | None = None,
    pressure_side: str | None = None,
    inlet_profile=None,
) -> Geometry:
    """Geometry of an (ny, nx) lattice.

    walls: sides made solid (one node thick, halfway bounce-back puts the wall
    half a node inside the domain).  lid: a side whose wall moves (cavity lid).
    solid / moving: extra boolean masks (obstacles, porous media from an image).
    """
    try:
        ny, nx = (operator.index(shape[0]), operator.index(shape[1])) if len(shape) == 2 else (None, None)
    except (TypeError, IndexError):  # int(5.7) would silently build a 5-row lattice
        ny = nx = None
    if ny is None or ny < 3 or nx < 1:
        raise ParameterError(f"shape must be two integers (ny >= 3, nx >= 1); got {shape}")
    mask = np.zeros((ny, nx), bool) if solid is None else _bool_mask("solid", solid, (ny, nx), "")
    mov = np.zeros((ny, nx), bool) if moving is None else _bool_mask("moving", moving, (ny, nx), " (ny, nx)")
    if isinstance(walls, str):  # one side: tuple("left") would be the letters 'l', 'e', ...
        walls = (walls,)
    for side in tuple(walls) + ((lid,) if lid else ()):
        if side not in SIDES:
            raise ParameterError(f"walls/lid must be among {SIDES}; got {side!r}")
        sl = _side_slice(side)
        mask[sl] = True
    stray = mov & ~mask
    if stray.any():  # they used to be dropped silently: a moving obstacle given without its solid mask stood still
        y, x = np.argwhere(stray)[0]
        raise ParameterError(f"moving nodes must be solid (bounce-back nodes whose wall moves): {int(stray.sum())} node(s) of "
                             f"the moving mask are neither in solid nor on walls/lid, the first at (y, x) = ({y}, {x}); "
                             "pass them in solid too")
    if lid:
        lid_mask = np.zeros((ny, nx), bool)
        # the whole side moves, corners included: a fluid node next to a corner then
        # gets the moving-wall term from both diagonal sources, which cancel in its
        # mass balance (with resting corners the lid would pump mass in or out)
        lid_mask[_side_slice(lid)] = True
        mov |= lid_mask
    for name, side in (("velocity_side", velocity_side), ("pressure_side", pressure_side)):
        if side is not None and side not in SIDES:
            raise ParameterError(f"{name} must be None or one of {SIDES}; got {side!r}")
        if side is not None and side in tuple(walls) + ((lid,) if lid else ()):
            raise ParameterError(f"{name}={side!r} must be an open side, not one of the walls/lid {tuple(walls) + ((lid,) if lid else ())}: "
                                 "a solid side carries no flow through it")
    if velocity_side is not None and velocity_side == pressure_side:
        raise ParameterError(f"velocity_side and pressure_side must be different sides; both are {velocity_side!r}")
    if velocity_side is not None and pressure_side is not None and \
            (velocity_side in ("left", "right")) != (pressure_side in ("left", "right")):
        # perpendicular sides share one corner node; where it is fluid both Zou-He conditions set its unknown
        # populations and the pressure one (applied second) silently overwrote the velocity one
        sides = (velocity_side, pressure_side)
        cy = 0 if "bottom" in sides else ny - 1
        cx = 0 if "left" in sides else nx - 1
        if not mask[cy, cx]:
            raise ParameterError(
                f"velocity_side={velocity_side!r} and pressure_side={pressure_side!r} are perpendicular and share the corner "
                f"node (y, x) = ({cy}, {cx}), which is fluid: both Zou-He boundaries would set its unknown populations "
                "(the pressure one overwrote the velocity one). Make that node solid (solid= mask) or put the two "
                "sides opposite each other")
    if inlet_profile is not None and velocity_side is None:  # it only scales the Zou-He velocity inlet
        raise ParameterError("inlet_profile is given but velocity_side is None: the profile scales the Zou-He velocity inlet "
                             "and would be ignored; pass velocity_side='left', 'right', 'bottom' or 'top'")
    n_along = ny if velocity_side in ("left", "right") else nx
    prof = np.ones(n_along) if inlet_profile is None else np.asarray(inlet_profile, float)
    if prof.shape != (n_along,):
        raise ParameterError(f"inlet_profile must have shape ({n_along},); got {prof.shape}")
    check_range("inlet_profile", prof)  # finite
    dtype = jnp.zeros(()).dtype
    return Geometry(
        solid=jnp.asarray(mask),
        moving=jnp.asarray(mov),
        inlet_profile=jnp.asarray(prof, dtype),
        velocity_side=velocity_side,
        pressure_side=pressure_side,
        has_solid=bool(mask.any()),
        has_moving=bool(mov.any()),
    )


def _bool_mask(name: str, value, shape: tuple[int, int], shape_note: str) -> np.ndarray:
    """A copy of a boolean (ny, nx) mask; numbers must be finite 0 or 1 (a cast made NaN or 0.3 solid)."""
    arr = np.asarray(value)
    if arr.shape != shape:
        raise ParameterError(f"{name} mask must have shape {shape}{shape_note}; got {arr.shape}")
    if arr.dtype == bool:
        return arr.copy()
    try:
        num = np.asarray(arr, float)
    except (TypeError, ValueError):
        raise ParameterError(f"{name} mask must be boolean or hold the numbers 0 and 1; got dtype {arr.dtype}") from None
    bad = ~((num == 0) | (num == 1))  # NaN is neither
    if bad.any():
        y, x = np.argwhere(bad)[0]
        raise ParameterError(f"{name} mask must be boolean or hold only 0 and 1 (finite); got {num[y, x]:g} at (y, x) = ({y}, {x}) "
                             f"({int(bad.sum())} node(s) with other values): threshold it first, e.g. mask > 0.5")
    return num == 1


def _side_slice(side: str):
    return {"left": (slice(None), 0), "right": (slice(None), -1), "bottom": (0, slice(None)), "top": (-1, slice(None))}[side]


@pytree_dataclass
class State:
    """Populations after streaming (pre-collision) and counters.  Implements the runner protocol.

    f: tuple of 9 planes (ny, nx) of the first (or only) component, stored as
       deviations f_i - w_i (see :mod:`particlejax.lbm.lattice`; use
       :func:`populations` for the full f_i).
    g: None, or the 9 planes of a second Shan-Chen component (same storage).
    shan_chen: static, "none", "single" or "two".
    """

    f: tuple
    g: Any
    geometry: Geometry
    step_count: jax.Array
    time: jax.Array  # lattice time in steps: step_count as a float (not a float sum, which stops at 2^24 in float32)
    forcing: jax.Array  # (body_force x, y, gravity x, y, sc_coupling, sc_wall_density) of the last step, for frame()
    shan_chen: str = static_field("none")

    # --- runner protocol -------------------------------------------------
    def frame(self) -> dict[str, jax.Array]:
        rho, u = macroscopic(self)
        out = {"density": rho, "velocity": u}
        if self.g is not None:
            out["density_2"] = 1.0 + L.moments(self.g)[0]
        return out

    def overflowed(self) -> jax.Array:
        return jnp.array(False)

    def reallocated(self) -> "State":
        return self

    health_checks = frozenset({"supersonic"})  # a pass/fail flag, not a quantity (see core.runner)

    def check_params(self, params: Params) -> None:
        """Refuse concrete params this state cannot run with (called by the runner before the first step)."""
        _check_tau(params.tau)
        require_param_dtypes(params, self.f[0].dtype, "make the state and the params in the same precision scope "
                                                     "(or pass dtype= to both)")
        geo = self.geometry
        _check_boundaries_for_components(geo, self.shan_chen)
        _check_param_shapes(params, geo)
        wall_psi = {"none": "no Shan-Chen forcing (lbm.init(..., shan_chen=...))",
                    "single": "no solid nodes to carry the wall psi (make_geometry(walls=...) or solid=...)",
                    "two": "two-component Shan-Chen, whose walls carry no psi (sc_wall_density is the single-component wetting density)"}
        # a parameter off its default that this geometry / state gives nothing to act on (it would be silently
        # ignored); compared with the default, so passing the default explicitly (outlet_density=1.0) is fine
        for field, used, where, default in (
                ("wall_velocity", geo.has_moving, "the state has no moving wall nodes (make_geometry(lid=...) or moving=...)", 0.0),
                ("inlet_velocity", geo.velocity_side is not None, "the state has no velocity inlet (make_geometry(velocity_side=...))", 0.0),
                ("sc_coupling", self.shan_chen != "none", "the state has no Shan-Chen forcing (lbm.init(..., shan_chen=...))", 0.0),
                ("outlet_density", geo.pressure_side is not None, "the state has no pressure boundary (make_geometry(pressure_side=...))", 1.0),
                ("magic", params.collision == "trt", "collision = 'bgk' (the TRT Lambda; use collision='trt')", TRT_MAGIC_HALFWAY),
                ("sc_wall_density", self.shan_chen == "single" and geo.has_solid, "the state has " + wall_psi[self.shan_chen], 1.0)):
            value = np.asarray(getattr(params, field), float)
            if not used and np.any(value != default):
                shown = f"{value.item():.6g}" if value.size == 1 else str(np.round(value, 6).tolist())
                raise ParameterError(f"params.{field} = {shown} but {where}: it would be ignored")
        _check_lid_tangential(geo, params.wall_velocity)
        if geo.velocity_side is not None:
            peak = float(np.max(np.abs(np.asarray(geo.inlet_profile, float)), initial=0.0))
            vec = np.asarray(params.inlet_velocity, float).reshape(-1, 2) * peak
            k = int(np.argmax(np.hypot(vec[:, 0], vec[:, 1])))
            if np.hypot(*vec[k]) >= SOUND_SPEED:
                _check_speed(f"inlet_velocity * max|inlet_profile| ({peak:.4g})", vec[k], None, params.collision)

    def health(self) -> dict[str, jax.Array]:
        """Finite checks for the runner.  A density <= 0 counts as a failure too
        (it is unphysical and precedes the NaN by a few steps): ``density`` holds
        rho - 1 where rho > 0 and NaN elsewhere.  ``supersonic`` is +inf when some
        node has |u| >= c_s (or a NaN speed): the model does not hold there."""
        drho, jx, jy = L.moments(self.f)
        out = {"density": jnp.where(drho > -1.0, drho, jnp.nan), "momentum": jnp.stack([jx, jy])}
        if self.g is not None:
            drho2 = L.moments(self.g)[0]
            out["density_2"] = jnp.where(drho2 > -1.0, drho2, jnp.nan)
        u = macroscopic(self)[1]
        umax = jnp.max(jnp.hypot(u[..., 0], u[..., 1]))
        out["supersonic"] = jnp.where(umax < SOUND_SPEED, 0.0, jnp.inf)
        return out

    def locate_nonfinite(self, quantity: str = "density") -> str:
        """Where the first bad node is, for the runner's blow-up message (called on the first bad state)."""
        if quantity == "supersonic":
            u = np.asarray(macroscopic(self)[1], float)
            speed = np.hypot(u[..., 0], u[..., 1])
            bad = ~(speed < SOUND_SPEED)
            if not bad.any():
                return ""
            y, x = (int(i) for i in np.argwhere(bad)[0])
            return (f"at lattice node (y={y}, x={x}) (first in row-major order), where |u| = {speed[y, x]:.4g} >= the lattice "
                    f"sound speed c_s = 1/sqrt(3) = {SOUND_SPEED:.4f} (Ma = {speed[y, x] / SOUND_SPEED:.3g}): supersonic, "
                    "outside the weakly compressible LBM; lower the driving (body force, lid or inlet speed) or dt")
        where = locate_nonfinite(self)
        if where is None:
            return ""
        y, x = where
        drho, jx, jy = (np.asarray(m) for m in L.moments(self.f))
        rho = 1.0 + drho[y, x]
        what = "not finite" if not np.isfinite(rho) else ("not positive" if rho <= 0 else f"momentum ({jx[y, x]:.3g}, {jy[y, x]:.3g}) not finite")
        return f"at lattice node (y={y}, x={x}) (first in row-major order), where the density is {rho:.4g}: {what}"

    def instability_hint(self, params: Params) -> str:
        tau = float(np.min(np.asarray(params.tau, float)))  # the smallest tau is the least stable
        nu = (tau - 0.5) / 3.0
        u = np.asarray(macroscopic(self)[1])
        speed = np.hypot(u[..., 0], u[..., 1])
        speed = speed[np.isfinite(speed)]
        umax = float(speed.max()) if speed.size else float("nan")
        peak = float(np.max(np.abs(np.asarray(self.geometry.inlet_profile, float)), initial=1.0))
        for name, scale in (("wall_velocity", 1.0), ("inlet_velocity", peak)):
            v = np.asarray(getattr(params, name), float).reshape(-1, 2)
            umax = max(umax, float(np.max(np.hypot(v[:, 0], v[:, 1]))) * scale)
        mach = umax * np.sqrt(3.0)
        grid_re = umax / nu if nu > 0 else float("inf")
        msg = (
            f"tau = {tau:.7g} (nu = {nu:.3g}), max |u| = {umax:.3g} lattice units (Ma = |u|/c_s = {mach:.3g}, c_s = 1/sqrt(3)), "
            f"grid Reynolds number |u| dx/nu = {grid_re:.3g}. "
        )
        if tau < 0.55:
            msg += "tau close to 1/2 (vanishing viscosity) makes BGK unstable: raise tau (finer lattice or larger dt at fixed Re), or use collision='trt'. "
        if mach > 0.3:
            msg += "Ma > 0.3 (|u| > 0.173): lower the lattice velocity (smaller dt). "
        if grid_re > GRID_REYNOLDS_LIMIT[params.collision]:
            msg += (
                f"Grid Reynolds number above ~{GRID_REYNOLDS_LIMIT[params.collision]:g} ({params.collision.upper()}): "
                "the flow is under-resolved for this Reynolds number: use more lattice nodes per length, "
                "or collision='trt'. "
            )
        if self.shan_chen != "none":
            msg += "Shan-Chen: |G| too large or density ratio too high for this tau. "
        return msg


def init(
    geometry: Geometry,
    density=1.0,
    velocity=(0.0, 0.0),
    *,
    density_2=None,
    shan_chen: str = "none",
    params: Params | None = None,
    dtype=None,
) -> State:
    """Equilibrium populations for the given density field and velocity field.

    density: scalar or (ny, nx).  velocity: (2,) or (ny, nx, 2).
    shan_chen: "none", "single" (liquid-vapour, psi = 1 - exp(-rho)) or "two"
    (two components; ``density_2`` gives the second one).
    params: when given, the populations carry momentum rho u - F/2 so that the
    Guo velocity (j + F/2)/rho at step 0 is exactly ``velocity`` (matters for
    Shan-Chen interfaces, whose forces are large).
    """
    if shan_chen not in ("none", "single", "two"):
        raise ParameterError(f"shan_chen must be 'none', 'single' or 'two'; got {shan_chen!r}")
    if shan_chen == "two" and density_2 is None:
        raise ParameterError("shan_chen='two' needs density_2 (the second component's density field)")
    if shan_chen != "two" and density_2 is not None:  # it would be dropped: a one-component state
        raise ParameterError(f"density_2 is given but shan_chen = {shan_chen!r}: a second component needs shan_chen='two'")
    _check_boundaries_for_components(geometry, shan_chen)
    dtype = dtype or jnp.zeros(()).dtype
    shape = geometry.solid.shape
    rho = _lattice_field("density", density, shape, dtype)
    check_range("density", rho, 0.0, None, low_inclusive=False)
    vel = jnp.asarray(velocity, dtype)
    if vel.shape == (2,):
        vel = jnp.broadcast_to(vel, shape + (2,))
    if vel.shape != shape + (2,):
        raise ParameterError(f"velocity must be (2,) or {shape + (2,)}; got {vel.shape}")
    check_range("velocity", vel, -1.0 / np.sqrt(3.0), 1.0 / np.sqrt(3.0))
    _check_velocity_field("velocity", vel, params)
    ux, uy = vel[..., 0], vel[..., 1]
    solid = geometry.solid
    ux = jnp.where(solid, 0.0, ux)
    uy = jnp.where(solid, 0.0, uy)
    rho2 = None
    if shan_chen == "two":
        rho2 = _lattice_field("density_2", density_2, shape, dtype)
        check_range("density_2", rho2, 0.0, None, low_inclusive=False)
    ux1, uy1, ux2, uy2 = ux, uy, ux, uy
    if params is not None:
        probe = State((), None, geometry, jnp.array(0), jnp.array(0.0), jnp.zeros(6), shan_chen)
        (fx, fy), second = _forces(probe, params, rho, rho2)
        ux1, uy1 = ux - 0.5 * fx / rho, uy - 0.5 * fy / rho
        if second is not None:
            ux2, uy2 = ux - 0.5 * second[0] / rho2, uy - 0.5 * second[1] / rho2
    f = L.equilibrium_deviation(rho - 1.0, ux1, uy1)
    g = None if rho2 is None else L.equilibrium_deviation(rho2 - 1.0, ux2, uy2)
    return State(
        f=tuple(f),
        g=None if g is None else tuple(g),
        geometry=geometry,
        step_count=jnp.array(0, jnp.int32),
        time=jnp.array(0.0, dtype),
        forcing=jnp.zeros(6, dtype).at[5].set(1.0) if params is None else _forcing_of(params, dtype),
        shan_chen=shan_chen,
    )


# --- physics pieces ------------------------------------------------------


def psi_single(rho):
    """Shan-Chen pseudopotential psi = rho0 (1 - exp(-rho / rho0)), rho0 = 1 (Shan & Chen 1993)."""
    return 1.0 - jnp.exp(-rho)


def shan_chen_force(coupling, psi_self, psi_other, open_sides: tuple[str, ...] = ()):
    """F(x) = -G psi_self(x) sum_i w_i psi_other(x + e_i) e_i (periodic neighbours).

    open_sides: Zou-He sides, which have no periodic neighbour: there psi_other is
    extended with zero gradient (the boundary node's own value).  Wrapped, an inlet in
    uniform vapour felt the interface force of a liquid touching the outlet."""
    if open_sides:
        ny, nx = jnp.shape(psi_other)
        ghost = jnp.pad(psi_other, 1, mode="wrap")
        for side in open_sides:  # overwrite the wrapped ghost row/column by the edge
            if side == "left":
                ghost = ghost.at[:, 0].set(ghost[:, 1])
            elif side == "right":
                ghost = ghost.at[:, -1].set(ghost[:, -2])
            elif side == "bottom":
                ghost = ghost.at[0, :].set(ghost[1, :])
            else:
                ghost = ghost.at[-1, :].set(ghost[-2, :])
    sx = 0.0
    sy = 0.0
    for i in range(1, L.Q):
        if open_sides:  # the value at x + e_i, from the ghost-padded field
            nb = ghost[1 + L.EY[i]:1 + L.EY[i] + ny, 1 + L.EX[i]:1 + L.EX[i] + nx]
        else:
            nb = L.shift_to(psi_other, i)
        w = L.WEIGHTS[i]
        if L.EX[i]:
            sx = sx + (w * L.EX[i]) * nb
        if L.EY[i]:
            sy = sy + (w * L.EY[i]) * nb
    return -coupling * psi_self * sx, -coupling * psi_self * sy


def shan_chen_pressure(rho, coupling):
    """Single-component Shan-Chen equation of state, p = rho c_s^2 + G c_s^2 psi^2 / 2."""
    return L.CS2 * rho + 0.5 * L.CS2 * coupling * psi_single(rho) ** 2


def _forces(state: State, params: Params, rho, rho2=None):
    """Total force density on each component (Fx, Fy) and the component list."""
    fx = params.body_force[0] + rho * params.gravity[0]
    fy = params.body_force[1] + rho * params.gravity[1]
    open_sides = tuple(side for side in (state.geometry.velocity_side, state.geometry.pressure_side) if side is not None)
    if state.shan_chen == "single":
        psi = psi_single(rho)
        if state.geometry.has_solid:
            psi = jnp.where(state.geometry.solid, psi_single(params.sc_wall_density), psi)
        sx, sy = shan_chen_force(params.sc_coupling, psi, psi, open_sides)
        fx, fy = fx + sx, fy + sy
    if state.shan_chen == "two":
        # the body force (a pressure-gradient drive per unit volume) is shared by mass fraction rho_s / rho,
        # as gravity is: all of it on component 1 pushed component 1 through component 2 (a relative velocity
        # ~ tau F rho_2 / (rho_1 rho), spurious diffusion along the drive)
        total = rho + rho2
        share2 = rho2 / jnp.where(total > 0, total, 1.0)  # an empty node (a solid's stored 0) shares nothing
        fx = params.body_force[0] * (1.0 - share2) + rho * params.gravity[0]
        fy = params.body_force[1] * (1.0 - share2) + rho * params.gravity[1]
        gx = params.body_force[0] * share2 + rho2 * params.gravity[0]
        gy = params.body_force[1] * share2 + rho2 * params.gravity[1]
        psi1, psi2 = rho, rho2  # two components: psi_sigma = rho_sigma (Shan & Chen 1993)
        if state.geometry.has_solid:
            # walls carry no psi (docs/lbm.md): solid nodes hold init's density at step 0 and the stored
            # rest state (rho = 1) after a step, which made the wall force change after the first step
            solid = state.geometry.solid
            psi1, psi2 = jnp.where(solid, 0.0, rho), jnp.where(solid, 0.0, rho2)
        ax, ay = shan_chen_force(params.sc_coupling, psi1, psi2, open_sides)
        bx, by = shan_chen_force(params.sc_coupling, psi2, psi1, open_sides)
        return (fx + ax, fy + ay), (gx + bx, gy + by)
    return (fx, fy), None


def macroscopic(state: State, params: Params | None = None):
    """Density (ny, nx) and velocity (ny, nx, 2), u = (j + F/2)/rho (Guo forcing).

    With ``params=None`` the forces of the last step (``state.forcing``) are used.
    """
    drho, jx, jy = L.moments(state.f)
    rho = 1.0 + drho
    rho_t = rho
    rho2 = None
    if state.g is not None:
        drho2, jx2, jy2 = L.moments(state.g)
        rho2 = 1.0 + drho2
        jx, jy, rho_t = jx + jx2, jy + jy2, rho + rho2
    # Guo: the half-force shift of the velocity
    p = params if params is not None else _params_from_forcing(state.forcing)
    (fx, fy), second = _forces(state, p, rho, rho2)
    if second is not None:
        fx, fy = fx + second[0], fy + second[1]
    jx, jy = jx + 0.5 * fx, jy + 0.5 * fy
    ux, uy = jx / rho_t, jy / rho_t
    solid = state.geometry.solid
    u = jnp.stack([jnp.where(solid, 0.0, ux), jnp.where(solid, 0.0, uy)], axis=-1)
    return rho_t if state.g is None else rho, u


def _forcing_of(params: Params, dtype) -> jax.Array:
    """The ``State.forcing`` record of ``params`` (what a step with them stores)."""
    return jnp.concatenate([params.body_force, params.gravity, params.sc_coupling[None], jnp.reshape(params.sc_wall_density, (1,))]).astype(dtype)


def _params_from_forcing(forcing) -> Params:
    one, z2 = jnp.ones((), forcing.dtype), jnp.zeros(2, forcing.dtype)
    return Params(one, forcing[0:2], forcing[2:4], z2, z2, one, one, forcing[4], forcing[5])


def _collide(f, drho, ux, uy, fx, fy, params: Params):
    """BGK or TRT collision with Guo's forcing term; returns the post-collision planes.

    Guo et al. (2002): S_i = w_i [3 (e_i - u) + 9 (e_i.u) e_i] . F, weighted by
    (1 - omega/2).  TRT splits f, f_eq and S into symmetric (+) and antisymmetric
    (-) parts relaxed with omega+ = 1/tau (viscosity) and omega- from Lambda.
    """
    omega_p = 1.0 / params.tau
    if params.collision == "trt":
        tau_m = 0.5 + params.magic / (params.tau - 0.5)
        omega_m = 1.0 / tau_m
    else:
        omega_m = omega_p
    feq = L.equilibrium_deviation(drho, ux, uy)
    with_force = fx is not None
    if with_force:
        uf = ux * fx + uy * fy
    out = [None] * L.Q
    # rest population: purely symmetric
    s0 = (-3.0 * L.WEIGHTS[0]) * uf if with_force else 0.0
    out[0] = f[0] - omega_p * (f[0] - feq[0]) + (1.0 - 0.5 * omega_p) * s0
    for i in range(1, L.Q):
        j = L.OPPOSITE[i]
        if j < i:
            continue
        # symmetric / antisymmetric halves of the pair (i, opposite)
        fp = 0.5 * (f[i] + f[j])
        fm = 0.5 * (f[i] - f[j])
        ep = 0.5 * (feq[i] + feq[j])
        em = 0.5 * (feq[i] - feq[j])
        dp = omega_p * (fp - ep)
        dm = omega_m * (fm - em)
        if with_force:
            w = L.WEIGHTS[i]
            ef = L.EX[i] * fx + L.EY[i] * fy
            eu = L.EX[i] * ux + L.EY[i] * uy
            sp = w * (9.0 * eu * ef - 3.0 * uf)  # even in e_i
            sm = w * 3.0 * ef  # odd in e_i
            dp = dp - (1.0 - 0.5 * omega_p) * sp
            dm = dm - (1.0 - 0.5 * omega_m) * sm
        out[i] = f[i] - dp - dm
        out[j] = f[j] - dp + dm
    return out


def _zou_he_sums(f, side: str):
    """(K, line) of one side: K = sum_{e.n=0} f + 2 sum_{e.n<0} f (the stored planes are f_i - w_i, whose weights
    add up to 1 in these sums, hence the 1 +), and the side's populations."""
    nx_, ny_ = _NORMALS[side]
    line = [fi[_side_slice(side)] for fi in f]
    en = [L.EX[i] * nx_ + L.EY[i] * ny_ for i in range(L.Q)]
    s_par = sum(line[i] for i in range(L.Q) if en[i] == 0)
    s_out = sum(line[i] for i in range(L.Q) if en[i] < 0)
    return 1.0 + s_par + 2.0 * s_out, line


def _zou_he_set(f, side: str, line, rho, j_normal, j_tangent, fluid):
    """Zou & He (1997): the unknown populations (e.n > 0) of a side for density ``rho`` and momentum ``j``
    (normal, tangential parts): f_i = f_opp + (2/3) j.n for the normal one, f_i = f_opp + (1/6) j.n +
    (e_i.t)/2 [j.t - (f_t+ - f_t-)] for the diagonals."""
    nx_, ny_ = _NORMALS[side]
    tx_, ty_ = -ny_, nx_  # a tangent
    sl = _side_slice(side)
    en = [L.EX[i] * nx_ + L.EY[i] * ny_ for i in range(L.Q)]
    et = [L.EX[i] * tx_ + L.EY[i] * ty_ for i in range(L.Q)]
    t_plus = next(i for i in range(L.Q) if en[i] == 0 and et[i] == 1)
    t_minus = next(i for i in range(L.Q) if en[i] == 0 and et[i] == -1)
    tang = line[t_plus] - line[t_minus]
    new = list(f)
    for i in range(1, L.Q):
        if en[i] <= 0:
            continue
        j = L.OPPOSITE[i]
        if et[i] == 0:
            val = line[j] + (2.0 / 3.0) * j_normal
        else:
            val = line[j] + (1.0 / 6.0) * j_normal + 0.5 * et[i] * (j_tangent - tang)
        val = jnp.where(fluid[sl], val, line[i])
        new[i] = f[i].at[sl].set(val)
    return new


def _zou_he_velocity(sets, side: str, u, body_force, gravity, fluid):
    """Zou-He velocity side on every component: the reported velocity (j + F/2)/rho (Guo) is ``u``.

    With the external force F_s = rho_s a on component s, a = g + B / rho (gravity, and the body force shared by
    mass fraction), the momentum is j_s = rho_s (u - a/2), and mass balance rho_s (1 - u.n + a.n/2) = K_s gives
    rho (1 - u.n + g.n/2) = sum K_s - B.n/2 for the total.  Without the half force the inlet ran at u + F/(2 rho)
    (a tangential slip under a tangential force).  Shan-Chen interaction forces at the side are not included."""
    nx_, ny_ = _NORMALS[side]
    tx_, ty_ = -ny_, nx_
    ux, uy = u
    un, ut = ux * nx_ + uy * ny_, ux * tx_ + uy * ty_
    g_n, g_t = gravity[0] * nx_ + gravity[1] * ny_, gravity[0] * tx_ + gravity[1] * ty_
    b_n, b_t = body_force[0] * nx_ + body_force[1] * ny_, body_force[0] * tx_ + body_force[1] * ty_
    sums = [_zou_he_sums(f, side) for f in sets]
    rho_total = (sum(k for k, _ in sums) - 0.5 * b_n) / (1.0 - un + 0.5 * g_n)
    a_n, a_t = g_n + b_n / rho_total, g_t + b_t / rho_total
    out = []
    for f, (k, line) in zip(sets, sums):
        rho = k / (1.0 - un + 0.5 * a_n)
        out.append(_zou_he_set(f, side, line, rho, rho * (un - 0.5 * a_n), rho * (ut - 0.5 * a_t), fluid))
    return out


def _zou_he_pressure(f, side: str, rho, body_force, gravity, fluid):
    """Zou-He pressure (density) side of one component: u.n follows from mass balance, j.n = rho - K (the
    populations' momentum; the normal velocity is free), and the reported tangential velocity is 0:
    j.t = -F.t/2 (Guo's half force, F = B + rho g)."""
    nx_, ny_ = _NORMALS[side]
    tx_, ty_ = -ny_, nx_
    k, line = _zou_he_sums(f, side)
    f_t = body_force[0] * tx_ + body_force[1] * ty_ + rho * (gravity[0] * tx_ + gravity[1] * ty_)
    return _zou_he_set(f, side, line, rho, rho - k, -0.5 * f_t, fluid)


def step(state: State, params: Params) -> State:
    """One lattice Boltzmann time step: collide (with forcing) and stream, boundaries applied.

    ``params.backend`` picks the implementation: "xla" (this module's jitted
    step), "native" (the fused C++ kernel, :mod:`particlejax.lbm.native`) or
    "auto"; both compute the same maths (equal to roundoff, tested).
    """
    require_scope(state.f[0].dtype, "a float64 LBM state",
                  "create the state and run it inside `with particlejax.core.precision('float64'):`")
    _check_boundaries_for_components(state.geometry, state.shan_chen)
    _check_param_shapes(params, state.geometry)
    if params.backend != "xla":
        from particlejax.lbm import native

        if native.use_native(state, params):
            return native.advance(state, params, 1)
    return _step_xla(state, params)


def _step_xla(state: State, params: Params) -> State:
    """The XLA step (also the reference of the native kernel's backward pass)."""
    geo = state.geometry
    f = state.f
    # The moments, the force, u and the collision form one expression that XLA
    # fuses into a single loop over the lattice (L.fuse_outputs): the nine planes
    # are read once and written once.  u uses L.reciprocal, not a divide, because
    # XLA CPU will not fuse a divide whose result feeds nine outputs.
    # Shan-Chen forces need the neighbours' densities, which costs extra passes.
    drho, jx, jy = L.moments(f)
    if state.shan_chen != "none":
        drho, jx, jy = L.fuse_moments((drho, jx, jy))
    rho = 1.0 + drho
    if state.g is None:
        (fx, fy), _ = _forces(state, params, rho)
        inv = L.reciprocal(rho)
        ux = (jx + 0.5 * fx) * inv
        uy = (jy + 0.5 * fy) * inv
        comps = [(f, drho, rho, fx, fy)]
    else:
        drho2, jx2, jy2 = L.fuse_moments(L.moments(state.g))
        rho2 = 1.0 + drho2
        (fx, fy), (gx, gy) = _forces(state, params, rho, rho2)
        inv = L.reciprocal(rho + rho2)
        # common (barycentric) velocity of the mixture, Guo-shifted by the total force
        ux = (jx + jx2 + 0.5 * (fx + gx)) * inv
        uy = (jy + jy2 + 0.5 * (fy + gy)) * inv
        comps = [(f, drho, rho, fx, fy), (state.g, drho2, rho2, gx, gy)]
    new_sets = []
    for planes, drho_c, rho_c, fxc, fyc in comps:
        post = tuple(_collide(planes, drho_c, ux, uy, fxc, fyc, params))
        if geo.has_moving:
            # the moving-wall term needs rho after the collision loop: one more output of it
            *post, rho_c = L.fuse_outputs(post + (rho_c,))
            post = tuple(post)
        else:
            post = L.fuse_outputs(post)
        new_sets.append(_stream_with_walls(post, rho_c, geo, params))
    if geo.velocity_side is not None or geo.pressure_side is not None:
        fluid = ~geo.solid
        if geo.velocity_side is not None:
            prof = geo.inlet_profile
            uin = (params.inlet_velocity[0] * prof, params.inlet_velocity[1] * prof)
            new_sets = _zou_he_velocity(new_sets, geo.velocity_side, uin, params.body_force, params.gravity, fluid)
        if geo.pressure_side is not None:  # one component (two are refused: _check_boundaries_for_components)
            new_sets = [_zou_he_pressure(planes, geo.pressure_side, params.outlet_density, params.body_force,
                                         params.gravity, fluid) for planes in new_sets]
    return replace(
        state,
        f=tuple(new_sets[0]),
        g=None if state.g is None else tuple(new_sets[1]),
        step_count=state.step_count + 1,
        # the lattice time is the step count: a float32 time + 1.0 stops at 2^24 = 16.8M steps
        time=(state.step_count + 1).astype(state.time.dtype),
        forcing=_forcing_of(params, state.forcing.dtype),
    )


def _stream_with_walls(post, rho, geo: Geometry, params: Params):
    streamed = L.stream(post)
    if not geo.has_solid:
        return streamed
    solid = geo.solid
    out = [None] * L.Q
    for i in range(L.Q):
        if i == 0:
            out[0] = streamed[0]
            continue
        src_solid = L.shift_from(solid, i)
        bounced = post[L.OPPOSITE[i]]
        if geo.has_moving:
            src_moving = L.shift_from(geo.moving, i)
            eu = L.EX[i] * params.wall_velocity[0] + L.EY[i] * params.wall_velocity[1]
            bounced = bounced + jnp.where(src_moving, (6.0 * L.WEIGHTS[i]) * rho * eu, 0.0)
        out[i] = jnp.where(src_solid, bounced, streamed[i])
    # solid nodes hold the rest state (never read by fluid nodes; keeps output tidy)
    return [jnp.where(solid, 0.0, out[i]) for i in range(L.Q)]


def kick(state: State, params: Params, delta_velocity) -> State:
    """Add ``delta_velocity`` (2,) or (ny, nx, 2) to the flow, keeping density and the non-equilibrium part.

    f_i += f_i^eq(rho, u + du) - f_i^eq(rho, u) for every component: a blast, a
    stirring impulse, or an initial velocity on a state whose interfaces or
    boundary layers have already relaxed (re-initialising from equilibrium
    would throw that relaxation away and launch pressure waves).  ``delta_velocity``
    must be finite and the kicked flow below c_s (ParameterError; Ma > 0.3 warns).
    """
    lattice = tuple(state.geometry.solid.shape)
    # a wrong shape used to fail as a raw JAX broadcasting error, a NaN went through into the populations
    if (shape := _shape_of("delta_velocity", delta_velocity)) not in ((2,), lattice + (2,)):
        raise ParameterError(f"delta_velocity must have shape (2,) or {lattice + (2,)} (ny, nx, 2); got shape {shape}")
    check_range("delta_velocity", delta_velocity)  # finite (traced values pass)
    rho_all, u = macroscopic(state, params)
    du = jnp.broadcast_to(jnp.asarray(delta_velocity, u.dtype), u.shape)
    du = jnp.where(state.geometry.solid[..., None], 0.0, du)
    # the kicked flow against c_s (refused) and Ma 0.3 / the grid Reynolds number (warned); traced values pass
    _check_velocity_field("velocity after kick", u + du, params)
    ux, uy = u[..., 0], u[..., 1]

    def shift(planes):
        drho = L.moments(planes)[0]
        old = L.equilibrium_deviation(drho, ux, uy)
        new = L.equilibrium_deviation(drho, ux + du[..., 0], uy + du[..., 1])
        return tuple(planes[i] + (new[i] - old[i]) for i in range(L.Q))

    return replace(state, f=shift(state.f), g=None if state.g is None else shift(state.g))


def populations(state: State, component: int = 0) -> jax.Array:
    """Full populations f_i (9, ny, nx) of a component: 0 (f), or 1 (g, two-component states only).

    The state stores f_i - w_i."""
    try:
        comp = None if isinstance(component, bool) else operator.index(component)
    except TypeError:
        comp = None
    if comp not in (0, 1):  # any other value used to return component 1 (or fail on g = None)
        raise ParameterError(f"component must be 0 (f) or 1 (g, the second Shan-Chen component); got {component!r}")
    if comp == 1 and state.g is None:
        raise ParameterError(f"component=1 needs a two-component state (lbm.init(..., shan_chen='two')); this state has "
                             f"shan_chen={state.shan_chen!r} and one component (use component=0)")
    planes = state.f if comp == 0 else state.g
    return L.stack(L.from_deviation(planes))


def locate_nonfinite(state: State) -> tuple[int, int] | None:
    """(y, x) of the first node (row-major) whose density is not finite or not positive, or whose momentum is not finite; None if none."""
    drho, jx, jy = L.moments(state.f)
    drho = np.asarray(drho)
    bad = ~(np.isfinite(drho) & (drho > -1.0) & np.isfinite(np.asarray(jx)) & np.isfinite(np.asarray(jy)))
    if state.g is not None:
        d2 = np.asarray(L.moments(state.g)[0])
        bad |= ~(np.isfinite(d2) & (d2 > -1.0))
    if not bad.any():
        return None
    y, x = np.argwhere(bad)[0]
    return int(y), int(x)


def run(state: State, params: Params, n_steps: int, *, save_every: int = 100, **kwargs):
    """:func:`particlejax.core.runner.run` with the LBM step.

    On NaN/Inf (or a density <= 0) the core runner replays the chunk step by step
    and raises ``SimulationError`` naming the quantity, the step, the first bad
    lattice node (``State.locate_nonfinite``) and :meth:`State.instability_hint`.
    """
    from particlejax.core import runner

    # frame 0 is state.frame(), which reads the forcing record; init without params leaves it zero, so
    # frame 0 lacked the Guo F/2 shift and the Shan-Chen force.  The record only feeds frame(), health()
    # and macroscopic(state) (steps never read it), so the trajectory is unchanged; a resumed run
    # replaces it with its checkpoint's.
    state = replace(state, forcing=_forcing_of(params, state.forcing.dtype))
    # before the run: the fastest node of the initial flow against Ma and the grid Reynolds number
    _check_velocity_field("initial velocity", macroscopic(state, params)[1], params)
    return runner.run(step, state, params, n_steps, save_every=save_every, **kwargs)
