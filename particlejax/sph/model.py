"""Weakly compressible SPH: state, parameters, one symplectic kick-drift-kick step.

Particles ``0 .. n_fluid-1`` are fluid, the rest are fixed wall (dummy)
particles.  Per step (velocity Verlet in kick-drift-kick form, dt limited by
CFL, force and viscous criteria):

1. ``v½ = v + dt/2 a``; drift ``x += dt (v½ + δv)`` with ``δv`` the XSPH or
   transport-velocity correction from the previous force pass.
2. Density at ``x_new``: summation ``ρ_a = Σ_b m_b W_ab`` (the seed's eq. 33
   with W -- the seed prints ∇W, a slip) or continuity
   ``dρ_a/dt = Σ_b m_b v_ab·∇_a W_ab`` (eq. 34 in its energy-consistent form,
   see docs/sph.md) integrated exactly over the drift: it is the time
   derivative of the kernel sum ``S_a = Σ_b m_b W_ab``, so
   ``ρ_a += S_a(x_new) - S_a(x)`` (``State.kernel_sum`` carries S_a(x));
   plus the optional δ-SPH diffusion term (dt times its rate).
3. Equation of state; wall pressure, density and (no-slip) ghost velocity by
   the Adami, Hu & Adams (2012) extrapolation from the fluid neighbours.
4. Accelerations (symmetric pressure form, Monaghan artificial viscosity,
   Morris laminar viscosity, gravity, softened self-gravity);
   ``v = v½ + dt/2 a``.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import clock, pytree_dataclass, static_field, replace
from particlejax.core.pytree import fit_buffer_widths
from particlejax.core.precision import require_param_dtypes, require_scope, safe_sqrt
from particlejax.sph.kernels import Kernel

DENSITY_MODES = ("summation", "continuity")
EOS_KINDS = ("tait", "linear", "polytropic")
WALL_MODES = ("free_slip", "no_slip")


@dataclasses.dataclass(frozen=True)
class Config:
    """Static description of a scene: shapes, resolution, and which physics are traced."""

    dim: int
    n_fluid: int
    n_total: int
    dx: float  # particle spacing
    h: float  # smoothing length
    box: tuple  # side lengths of the (padded) domain
    periodic: tuple  # per axis
    kernel: Kernel
    density: str = "continuity"
    eos: str = "tait"
    gamma: float = 7.0
    artificial_viscosity: bool = True
    laminar_viscosity: bool = False
    delta_sph: bool = False
    xsph: bool = False
    transport_velocity: bool = False
    gravity: bool = True
    self_gravity: bool = False
    confinement: bool = False  # linear restoring force -ν x towards the world origin (toy stars)
    damping: bool = False  # velocity damping -λ v (relaxation to an equilibrium)
    wall: str = "free_slip"
    cfl: float = 0.25
    force_factor: float = 0.25
    viscous_factor: float = 0.125
    origin: tuple = ()  # world coordinates of the internal origin (positions are stored shifted)
    wall_pressure_floor: bool = False  # clip extrapolated wall pressures at p_bg (no tensile pull into walls)
    backend: str = "xla"  # "xla" or "native" (the fused C++ particle pass, particlejax.sph.native)

    @property
    def cutoff(self) -> float:
        return self.kernel.support * self.h


@pytree_dataclass
class Params:
    """Differentiable parameters (all leaves)."""

    dt: jax.Array  # largest time step; the step uses min(dt, CFL, force, viscous limits)
    sound_speed: jax.Array  # c0, reference speed of sound
    reference_density: jax.Array  # ρ0
    alpha: jax.Array  # Monaghan artificial viscosity coefficient
    viscosity: jax.Array  # kinematic viscosity ν (Morris laminar term)
    delta: jax.Array  # δ-SPH density-diffusion coefficient
    gravity: jax.Array  # (dim,) body acceleration
    background_pressure: jax.Array  # constant added to the EOS pressure
    transport_pressure: jax.Array  # p_b of the transport-velocity correction (Adami et al. 2013)
    xsph_epsilon: jax.Array  # XSPH coefficient ε
    polytropic_constant: jax.Array  # K in p = K ρ^γ
    gravitational_constant: jax.Array  # G for self-gravity
    softening: jax.Array  # Plummer softening length ε for self-gravity
    confinement: jax.Array  # ν of the toy-star force -ν x (Monaghan & Price 2004, 2006); x from the world origin
    damping: jax.Array  # λ of the relaxation force -λ v


# Allowed range of each parameter: (low, high, low_inclusive); None is unbounded.  Every value must be finite.
# Shared by make_params, Scene.build and State.check_params (the runner's hook), so that all three agree.
PARAM_RANGES = {
    "dt": (0.0, None, False),
    "sound_speed": (0.0, None, False),
    "reference_density": (0.0, None, False),
    "alpha": (0.0, None, True),
    "viscosity": (0.0, None, True),  # ν < 0 pumps energy in
    "delta": (0.0, 1.0, True),  # δ-SPH diffusion: δ = 2 diverged without a NaN (DualSPHysics uses 0.1)
    "gravity": (None, None, True),
    "background_pressure": (None, None, True),
    "transport_pressure": (0.0, None, True),  # p_b < 0 would pull particles into clumps, not regularise them
    "xsph_epsilon": (0.0, 1.0, True),
    "polytropic_constant": (0.0, None, False),
    "gravitational_constant": (0.0, None, True),  # G < 0 is repulsive: no self-gravity
    "softening": (0.0, None, False),
    "confinement": (0.0, None, True),
    "damping": (0.0, None, True),
}


def check_param_values(params, dim: int | None = None, *, scalar: bool = False) -> None:
    """Refuse concrete parameter values outside :data:`PARAM_RANGES` (traced values pass: see ``check_range``).

    ``dim``: check that gravity is a vector of that length; ``scalar``: the parameters of one run (not a batch),
    every parameter but gravity a scalar."""
    from particlejax.core import ParameterError, check_range

    for name, (low, high, low_inclusive) in PARAM_RANGES.items():
        value = getattr(params, name, None)
        if value is None:
            continue
        check_range(name, value, low, high, low_inclusive=low_inclusive)
        shape = np.shape(value)
        if name == "gravity":
            if dim is not None and (shape[-1:] != (dim,) or (scalar and len(shape) != 1)):
                raise ParameterError(f"gravity must be a vector of length {dim}; got shape {shape}")
        elif scalar and shape != ():
            raise ParameterError(f"{name} must be a scalar; got shape {shape}")


def make_params(dim: int, dtype=None, **kw) -> Params:
    """SPH parameters (defaults below); values outside their range (:data:`PARAM_RANGES`) are refused."""
    defaults = dict(
        dt=1e-4,
        sound_speed=10.0,
        reference_density=1000.0,
        alpha=0.0,
        viscosity=0.0,
        delta=0.0,
        gravity=np.zeros(dim),
        background_pressure=0.0,
        transport_pressure=0.0,
        xsph_epsilon=0.0,
        polytropic_constant=1.0,
        gravitational_constant=0.0,
        softening=1.0,
        confinement=0.0,
        damping=0.0,
    )
    from particlejax.core import ParameterError
    from particlejax.core.validation import real_array

    unknown = set(kw) - set(defaults)
    if unknown:
        raise ParameterError(f"unknown SPH parameter(s) {sorted(unknown)}; allowed: {sorted(defaults)}")
    defaults.update(kw)
    for name, value in kw.items():  # before the cast: "abc" raised a raw error, True became 1.0, a complex its real part
        real_array(name, value)
    dtype = dtype or jnp.zeros(()).dtype
    params = Params(**{k: jnp.asarray(v, dtype) for k, v in defaults.items()})
    check_param_values(params, dim)  # after the cast: a dt that rounds to 0 in float32 is refused too
    return params


class _Fns:
    """Holder of the neighbour-list functions (static field of the state, used host side to reallocate).

    Hashable by value -- the backend and the list's defining arguments -- so that it does not
    split the jit cache between scenes of the same structure."""

    def __init__(self, fns, backend: str, key: tuple = ()):
        self.fns = fns
        self.backend = backend
        self.key = key

    def __hash__(self):
        return hash((self.backend, self.key))

    def __eq__(self, other):
        return isinstance(other, _Fns) and (self.backend, self.key) == (other.backend, other.key)


@pytree_dataclass
class State:
    position: jax.Array  # (N, dim); walls after fluid
    velocity: jax.Array  # (N, dim); walls: 0 (ghost velocities are computed, not stored)
    density: jax.Array  # (N,); walls: extrapolated
    pressure: jax.Array  # (N,)
    acceleration: jax.Array  # (N, dim), from the last force pass
    velocity_correction: jax.Array  # (N, dim): XSPH / transport-velocity drift correction
    mass: jax.Array  # (N,)
    nbrs: object  # jax-md NeighborList (Dense)
    step_count: jax.Array
    time: jax.Array
    time_error: jax.Array  # Kahan compensation of `time` (particlejax.core.clock): float32 time + dt drifts
    dt_last: jax.Array
    closest_wall: jax.Array  # (n_fluid,): closest approach of each fluid particle to a wall particle so far (inf: none)
    # (n_fluid,) with continuity density: S_a = Σ_b m_b W_ab (self term included) at `position`, from the last pass
    # (initialise_forces recomputes it, as it does the accelerations, after positions are edited); (0,) with summation.
    kernel_sum: jax.Array
    # What Scene.build used, for check_params: the parameters it baked into the arrays above (the masses ρ0 dx^dim
    # and the start densities: ρ0; c0 and g for the hydrostatic Tait start) and "expected_speed" (its Mach check).
    # Leaves, not Config fields, so that scenes built with other values share the compiled step.
    build_values: dict
    config: Config = static_field()
    neighbor_fns: _Fns = static_field()

    # --- runner protocol -------------------------------------------------
    def frame(self) -> dict:
        check_precision(self)
        nf = self.config.n_fluid
        v = self.velocity[:nf]
        return {
            "position": self.position[:nf] + jnp.asarray(self.config.origin, self.position.dtype),
            "velocity": v,
            "density": self.density[:nf],
            "pressure": self.pressure[:nf],
            "observables/time": self.time,
            "observables/dt": self.dt_last,
            "observables/kinetic_energy": 0.5 * jnp.sum(self.mass[:nf] * jnp.sum(v * v, -1)),
        }

    def overflowed(self) -> jax.Array:
        return jnp.asarray(self.nbrs.did_buffer_overflow, bool)

    fit_checkpoint = fit_buffer_widths  # resume: its neighbour buffers at a checkpoint's widths

    def reallocated(self) -> "State":
        check_precision(self)
        nbrs = _grow(self.neighbor_fns, self.nbrs, self.position)
        return replace(self, nbrs=nbrs)

    def check_params(self, params) -> None:
        """Refuse values outside their range (as Scene.build does), and a nonzero value of a term this state was
        built without (it would be silently ignored)."""
        check_precision(self, params)
        cfg = self.config
        check_param_values(params, cfg.dim, scalar=True)
        check_eos_params(cfg.eos, params)
        if not cfg.self_gravity:  # only self-gravity reads the softening: 9 ran as 1
            refuse_unread(params, "softening", 1.0, "is read by self-gravity only, and this state has none")
        if cfg.density == "summation":
            try:
                delta = np.asarray(params.delta)
            except Exception:  # traced
                delta = np.zeros(())
            if np.any(delta != 0):
                from particlejax.core import ParameterError

                raise ParameterError(f"{_DELTA_NEEDS_CONTINUITY}; got delta={_show_value(delta)}")
        _check_build_values(self, params)
        for name, flag, switch in _SWITCHED_TERMS:
            value = getattr(params, name, None)
            if value is None or getattr(cfg, flag):
                continue
            arr = np.asarray(value)
            if np.any(arr != 0):
                from particlejax.core import ParameterError

                raise ParameterError(
                    f"{name} must be 0 for this state, built without the {flag} term (it is not traced: the value "
                    f"would be ignored and its gradient would be 0); got {name}={_show_value(arr)}. Build the scene "
                    f"with a nonzero {name} (or {switch}=True) to trace it"
                )

    health_checks = frozenset({"fluid_inside_wall", "positive_density"})  # pass/fail flags, not quantities (core.runner)

    def health(self) -> dict:
        """Arrays that must stay finite; ``fluid_inside_wall`` is +inf for a fluid particle that entered a wall,
        ``positive_density`` for a fluid density at or below zero (finite: δ = 2 drove densities negative and the
        run went on, the Tait pressure of a negative density being a finite tension)."""
        nf = self.config.n_fluid
        out = {"position": self.position, "velocity": self.velocity, "density": self.density,
               "positive_density": jnp.where(self.density[:nf] > 0, 0.0, jnp.inf)}
        if self.config.n_total > self.config.n_fluid:
            # Checked every step (closest_wall is a running minimum), so a particle that crossed a wall within
            # one chunk is still caught.
            out["fluid_inside_wall"] = jnp.where(self.closest_wall < WALL_ENTRY_FRACTION * self.config.dx, jnp.inf, 0.0)
        return out

    def locate_nonfinite(self, quantity: str) -> str:
        """Which particle went bad, and why (called by the runner on the first bad state)."""
        cfg = self.config
        nf = cfg.n_fluid
        origin = np.asarray(cfg.origin) if cfg.origin else 0.0
        if quantity == "fluid_inside_wall":
            dist = np.asarray(self.closest_wall)
            i = int(np.argmin(dist))
            x = np.asarray(self.position[i]) + origin
            v = np.asarray(self.velocity[i])
            return (
                f"(fluid particle {i} at {np.round(x, 6).tolist()} moving at {np.round(v, 4).tolist()} is "
                f"{dist[i] / cfg.dx:.3g} dx from a wall particle (closer than {WALL_ENTRY_FRACTION} dx), i.e. inside the wall: the Adami wall "
                f"pressure could not stop it -- raise sound_speed (the impact speed must stay below ~c0/10), lower dt, "
                f"or thicken the wall)"
            )
        if quantity == "positive_density":
            rho = np.asarray(self.density[:nf])
            i = int(np.argmin(rho))
            x = np.asarray(self.position[i]) + origin
            return (f"(fluid particle {i} at {np.round(x, 6).tolist()} has density {rho[i]:.4g}: the density "
                    f"diffusion (delta) or the time step is too large for this resolution, or c0 is too low)")
        arr = np.asarray(getattr(self, quantity, self.position))
        bad = ~np.isfinite(arr.reshape(arr.shape[0], -1)).all(-1) if arr.ndim else np.array([False])
        if bad.any():
            i = int(np.argmax(bad))
            kind = "fluid" if i < nf else "wall"
            return f"(first at {kind} particle {i})"
        return ""

    def instability_hint(self, params) -> str:
        cfg = self.config
        c0 = float(np.max(np.asarray(params.sound_speed)))
        dt = float(np.max(np.asarray(params.dt)))
        cfl = cfg.cfl * cfg.h / c0
        return (
            f"dt={dt:.3g} against the CFL limit {cfg.cfl}*h/c0={cfl:.3g} (h={cfg.h:.3g}, c0={c0:.3g}); "
            "the step caps dt at the CFL/force/viscous limits, so a blow-up usually means c0 is below "
            "10x the flow speed, particles entered a wall, or alpha/delta are too small for this resolution"
        )


WALL_ENTRY_FRACTION = 0.25  # a fluid particle this close (in dx) to a wall particle has entered the wall

# (parameter, Config flag, Scene.build switch): terms compiled in only when switched on at build time
def refuse_unread(params, name: str, default: float, reason: str) -> None:
    """Refuse a concrete ``params.<name>`` other than ``default`` that the state's options never read (it would be
    ignored, with a zero gradient); ``reason`` says what reads it.  Traced values pass."""
    try:
        value = np.asarray(getattr(params, name))
    except Exception:  # traced
        return
    if np.any(value != default):
        from particlejax.core import ParameterError

        raise ParameterError(f"{name} {reason}, so the value would be ignored (leave it at {default:g}); "
                             f"got {_show_value(value)}")


def check_eos_params(eos: str, params) -> None:
    """A nonzero ``background_pressure`` with the polytropic EOS (``p = K rho^gamma`` has no such term: it was
    ignored, with a zero gradient) is refused, and a ``polytropic_constant`` other than its default 1 with another
    EOS (only the polytropic one reads it: 123 ran as 1)."""
    if eos != "polytropic":
        refuse_unread(params, "polytropic_constant", 1.0, f"is read by eos='polytropic' only, not eos={eos!r}")
    else:
        refuse_unread(params, "background_pressure", 0.0,
                      "must be 0 with eos='polytropic' (p = K rho^gamma has no background term)")


# Summation density is recomputed from the positions every step: the δ-SPH rate would be added for one step and
# thrown away at the next, diffusing nothing.
_DELTA_NEEDS_CONTINUITY = ("delta must be 0 with density='summation' (delta_sph needs density='continuity': a summation "
                           "density is the kernel sum of the positions each step, the diffusion would be discarded)")

_BAKED_INTO = {
    "reference_density": "the particle masses (rho0 dx^dim) and the start densities",
    "sound_speed": "the hydrostatic start densities (Tait, B = rho0 c0^2 / gamma)",
    "gravity": "the hydrostatic start densities (p = rho0 |g| times the depth below the column's surface)",
}


def _check_build_values(state: "State", params) -> None:
    """A concrete parameter that Scene.build baked into the state's arrays must keep its build value: replacing c0
    after a hydrostatic start (50 -> 100) gave a peak pressure of 36.8 kPa against rho g H = 9.8 kPa, and a new rho0
    left the masses at the old one.  Traced values pass (a gradient is taken at the given state).  Then the Mach
    number of a concrete sound speed against the build's expected speed (Scene.build's check)."""
    from particlejax.core import ParameterError

    for name, built in state.build_values.items():
        if name not in _BAKED_INTO:
            continue
        try:
            value, built = np.asarray(getattr(params, name), float), np.asarray(built, float)
        except Exception:  # traced
            continue
        if not np.allclose(value, built, rtol=1e-6, atol=0.0):
            raise ParameterError(
                f"{name} must be {_show_value(built)} for this state, the value Scene.build computed {_BAKED_INTO[name]} "
                f"from; got {name}={_show_value(value)}. Build the scene again with the new {name} to change it")
    if "expected_speed" in state.build_values:
        try:
            c0 = float(np.min(np.asarray(params.sound_speed, float)))
            speed = float(np.asarray(state.build_values["expected_speed"]))
        except Exception:  # traced
            return
        check_mach(c0, speed, stacklevel=4)


def check_mach(c0: float, expected_speed: float, stacklevel: int = 2) -> None:
    """Weakly compressible SPH needs Mach = v / c0 <= 0.1 (δρ/ρ ~ Ma²): refuse Ma >= 1, warn above 0.1."""
    mach = expected_speed / c0
    if mach >= 1.0:
        from particlejax.core import ParameterError

        # Supersonic: the weakly compressible model does not apply at all.
        raise ParameterError(
            f"sound_speed must be in [{10 * expected_speed:.4g}, inf) (10x the expected maximum velocity "
            f"{expected_speed:.4g}, Mach <= 0.1); got sound_speed={c0:.4g}, Mach {mach:.3g} >= 1, "
            "outside the weakly compressible regime"
        )
    if mach > 0.1 * (1 + 1e-6):
        warnings.warn(
            f"sound_speed={c0:.4g} is below 10x the expected maximum velocity {expected_speed:.4g} "
            f"(Mach {mach:.3g} > 0.1): density errors (compressibility, δρ/ρ ~ Ma²) will exceed ~1%; "
            f"use sound_speed >= {10 * expected_speed:.4g}",
            stacklevel=stacklevel,
        )


_SWITCHED_TERMS = (
    ("alpha", "artificial_viscosity", "artificial_viscosity"),
    ("viscosity", "laminar_viscosity", "laminar_viscosity"),
    ("delta", "delta_sph", "delta_sph"),
    ("xsph_epsilon", "xsph", "xsph"),
    ("transport_pressure", "transport_velocity", "transport_velocity"),
    ("gravity", "gravity", "use_gravity"),
    ("gravitational_constant", "self_gravity", "self_gravity"),
    ("confinement", "confinement", "use_confinement"),
    ("damping", "damping", "use_damping"),
)


def _show_value(arr) -> str:
    flat = np.ravel(arr)
    return f"{float(flat[0]):g}" if flat.size == 1 else np.array2string(flat, precision=4, threshold=6)


def check_precision(state: "State", params: "Params | None" = None) -> None:
    """Refuse a float64 state (or parameters) used outside a ``precision("float64")`` scope, and mixed precisions.

    Outside the scope JAX silently truncates every float64 constant and new array to float32, so a float64
    state would be stepped partly in float32 (the origin added in :meth:`State.frame`, the time-step limits,
    the neighbour rebuild) -- results that look like float64 but are not.  Runs at trace time (dtypes are
    static): no cost in the compiled step.
    """
    dtype = jnp.dtype(state.position.dtype)
    require_scope(dtype, "a float64 SPH state",
                  "this state was built inside `with particlejax.core.precision(\"float64\")` but is stepped (or "
                  "framed) outside it, where JAX would truncate it to float32; step it inside the same scope")
    if params is not None:
        require_param_dtypes(params, dtype, "build the scene and its parameters in the same precision scope "
                                            "(Scene.build returns both)")


def wall_distance(state: "State"):
    """Distance from each fluid particle to its nearest wall neighbour (inf when none is within the cut-off)."""
    cfg = state.config
    nf, n = cfg.n_fluid, cfg.n_total
    nb, d, r, valid = _pairs(state.position, state.nbrs.idx, slice(0, nf), cfg)
    wall_b = valid & (nb >= nf) & (nb < n)
    return jnp.min(jnp.where(wall_b, r, jnp.inf), -1)


def _grow(holder: _Fns, nbrs, position):
    if holder.backend == "particlejax":
        from particlejax.core.neighbors import grow

        return grow(nbrs, position)
    new = holder.fns.allocate(position)
    want = int(math.ceil(1.5 * nbrs.max_occupancy))
    if new.max_occupancy < want:
        new = holder.fns.allocate(position, extra_capacity=want - new.max_occupancy)
    return new


# ----------------------------------------------------------------------------
# Equation of state
# ----------------------------------------------------------------------------


def pressure_of(rho, params: Params, cfg: Config):
    rho0, c0 = params.reference_density, params.sound_speed
    if cfg.eos == "tait":
        b = rho0 * c0**2 / cfg.gamma
        return b * ((rho / rho0) ** cfg.gamma - 1.0) + params.background_pressure
    if cfg.eos == "linear":
        return c0**2 * (rho - rho0) + params.background_pressure
    return params.polytropic_constant * jnp.clip(rho, 0.0) ** cfg.gamma


def density_of(p, params: Params, cfg: Config):
    """Inverse of the EOS (used for the wall density of Adami et al. 2012)."""
    rho0, c0 = params.reference_density, params.sound_speed
    if cfg.eos == "tait":
        b = rho0 * c0**2 / cfg.gamma
        return rho0 * jnp.clip((p - params.background_pressure) / b + 1.0, 1e-3) ** (1.0 / cfg.gamma)
    if cfg.eos == "linear":
        return jnp.clip(rho0 + (p - params.background_pressure) / c0**2, 1e-3 * rho0)
    return (jnp.clip(p, 0.0) / params.polytropic_constant) ** (1.0 / cfg.gamma)


def sound_speed_of(rho, p, params: Params, cfg: Config):
    if cfg.eos == "polytropic":
        return jnp.sqrt(cfg.gamma * jnp.clip(p, 0.0) / jnp.clip(rho, 1e-30))
    return jnp.broadcast_to(params.sound_speed, rho.shape)


def internal_energy(rho, params: Params, cfg: Config):
    """Specific internal energy u(ρ) with du = p/ρ² dρ, u(ρ0) = 0 (for energy bookkeeping)."""
    rho0, c0 = params.reference_density, params.sound_speed
    pb = params.background_pressure
    if cfg.eos == "tait":
        g = cfg.gamma
        b = rho0 * c0**2 / g
        return b * ((rho ** (g - 1) - rho0 ** (g - 1)) / ((g - 1) * rho0**g) - (1 / rho0 - 1 / rho)) + pb * (1 / rho0 - 1 / rho)
    if cfg.eos == "linear":
        return c0**2 * (jnp.log(rho / rho0) + rho0 / rho - 1.0) + pb * (1 / rho0 - 1 / rho)
    g = cfg.gamma
    return params.polytropic_constant * rho ** (g - 1) / (g - 1)


# ----------------------------------------------------------------------------
# Pair geometry
# ----------------------------------------------------------------------------


def _pad(a, fill=0.0):
    """Append the row for jax-md's empty-neighbour marker N (densities get 1 so masked quotients stay finite)."""
    return jnp.concatenate([a, jnp.full((1,) + a.shape[1:], fill, a.dtype)], 0)


def minimum_image(d, cfg: Config):
    if not any(cfg.periodic):
        return d
    box = jnp.asarray(cfg.box, d.dtype)
    per = jnp.asarray(cfg.periodic)
    return jnp.where(per, d - box * jnp.round(d / box), d)


def wrap(x, cfg: Config):
    if not any(cfg.periodic):
        return x
    box = jnp.asarray(cfg.box, x.dtype)
    return jnp.where(jnp.asarray(cfg.periodic), jnp.mod(x, box), x)


def _pairs(x, idx, rows, cfg: Config):
    """Displacements r_ab = x_a - x_b, distances and validity for the rows ``rows`` (a slice)."""
    n = cfg.n_total
    nb = idx[rows]
    xa = x[rows]
    xb = _pad(x)[nb]
    d = minimum_image(xa[:, None, :] - xb, cfg)
    r2 = jnp.sum(d * d, -1)
    valid = (nb < n) & (r2 < cfg.cutoff**2)
    r2 = jnp.where(valid, r2, 1.0)  # keep sqrt and its gradient finite on masked entries
    r = jnp.sqrt(r2)
    return nb, d, r, valid


# ----------------------------------------------------------------------------
# Physics passes
# ----------------------------------------------------------------------------


def summation_density(x, mass, idx, cfg: Config):
    """ρ_a = m_a W(0) + Σ_b m_b W_ab over fluid and wall neighbours (seed eq. 33, with W not ∇W)."""
    nb, _, r, valid = _pairs(x, idx, slice(0, cfg.n_fluid), cfg)
    return _kernel_sum(nb, r, valid, mass, cfg)


def _kernel_sum(nb, r, valid, mass, cfg: Config):
    w = jnp.where(valid, cfg.kernel.w(r, cfg.h), 0.0)
    return mass[: cfg.n_fluid] * cfg.kernel.w(jnp.zeros((), mass.dtype), cfg.h) + jnp.sum(_pad(mass)[nb] * w, -1)


def _kernel_sum_and_delta(x, rho, mass, idx, params: Params, cfg: Config):
    """(the kernel sums S_a of :func:`summation_density`, the δ-SPH rate or 0) at positions ``x``, from one
    pair pass.  Continuity density's rate Σ_b m_b v_ab·∇_a W_ab is dS_a/dt (see ``_update_density_pressure``)."""
    nb, d, r, valid = _pairs(x, idx, slice(0, cfg.n_fluid), cfg)
    kernel_sum = _kernel_sum(nb, r, valid, mass, cfg)
    if not cfg.delta_sph:
        return kernel_sum, jnp.zeros_like(kernel_sum)
    dw = jnp.where(valid, cfg.kernel.dw(r, cfg.h), 0.0)
    grad = (dw / r)[..., None] * d
    return kernel_sum, _delta_term(d, r, valid, grad, nb, rho, mass, params, cfg)


def _delta_term(d, r, valid, grad, nb, rho, mass, params, cfg):
    """Molteni & Colagrossi (2009) diffusion δ h c0 Σ_b V_b 2(ρ_a-ρ_b) r_ab·∇W/(r²+η²), fluid pairs only,
    with the hydrostatic part of ρ_a - ρ_b removed (Fourtakas et al. 2019) so a resting column is not diffused."""
    nf = cfg.n_fluid
    rho_a = rho[:nf, None]
    rho_b = _pad(rho, 1.0)[nb]
    drho = rho_a - rho_b
    if cfg.gravity:
        drho = drho - params.reference_density * jnp.sum(params.gravity * d, -1) / params.sound_speed**2
    fluid_b = valid & (nb < nf)
    vb = _pad(mass)[nb] / jnp.where(fluid_b, rho_b, 1.0)
    eta2 = 0.01 * cfg.h**2
    term = vb * 2.0 * drho * jnp.sum(d * grad, -1) / (r * r + eta2)
    return params.delta * cfg.h * params.sound_speed * jnp.sum(jnp.where(fluid_b, term, 0.0), -1)


def wall_extrapolation(x, v, rho, p, idx, params: Params, cfg: Config):
    """Adami, Hu & Adams (2012) eq. 27-28: pressure and ghost velocity of each wall particle.

    p_w = (Σ_f p_f W_wf + (g - a_w)·Σ_f ρ_f r_wf W_wf) / Σ_f W_wf  (fixed walls: a_w = 0)
    v_ghost = 2 v_wall - Σ_f v_f W_wf / Σ_f W_wf                     (no-slip; v_wall = 0)
    """
    nf, n = cfg.n_fluid, cfg.n_total
    nb, d, r, valid = _pairs(x, idx, slice(nf, n), cfg)
    fluid_b = valid & (nb < nf)
    w = jnp.where(fluid_b, cfg.kernel.w(r, cfg.h), 0.0)
    wsum = jnp.sum(w, -1)
    has = wsum > 0
    inv = jnp.where(has, 1.0 / jnp.where(has, wsum, 1.0), 0.0)
    pf = _pad(p)[nb]
    rhof = _pad(rho, 1.0)[nb]
    num = jnp.sum(pf * w, -1)
    if cfg.gravity:
        num = num + jnp.sum(jnp.sum(params.gravity * d, -1) * rhof * w, -1)
    p_w = jnp.where(has, num * inv, params.background_pressure if cfg.eos != "polytropic" else 0.0)
    if cfg.wall_pressure_floor:
        p_w = jnp.maximum(p_w, params.background_pressure if cfg.eos != "polytropic" else 0.0)
    rho_w = density_of(p_w, params, cfg)
    v_ghost = -jnp.sum(_pad(v)[nb] * w[..., None], 1) * inv[:, None]
    return p_w, rho_w, v_ghost


def forces(x, v, rho, p, mass, v_wall_ghost, idx, params: Params, cfg: Config, advection=None):
    """Accelerations of fluid particles and the drift correction (XSPH or transport velocity).

    ``advection``: the fluid particles' advection velocity ũ of the last drift (transport velocity only;
    ``None`` means ũ = v, so the extra stress A vanishes).
    """
    nf, n = cfg.n_fluid, cfg.n_total
    h = cfg.h
    nb, d, r, valid = _pairs(x, idx, slice(0, nf), cfg)
    dw = jnp.where(valid, cfg.kernel.dw(r, h), 0.0)
    grad = (dw / r)[..., None] * d
    mb = _pad(mass)[nb]
    rho_a, rho_b = rho[:nf, None], _pad(rho, 1.0)[nb]
    p_a, p_b = p[:nf, None], _pad(p)[nb]
    fluid_b = valid & (nb < nf)
    wall_b = valid & (nb >= nf) & (nb < n)

    if cfg.transport_velocity:
        # Adami, Hu & Adams (2013) eq. 13: -(1/m_a) Σ_b (V_a² + V_b²) p̃_ab ∇W_ab, V = m/ρ and the
        # density-weighted inter-particle pressure p̃_ab = (ρ_b p_a + ρ_a p_b)/(ρ_a + ρ_b).
        vol2 = ((mass[:nf, None] / rho_a) ** 2 + (mb / rho_b) ** 2) / mass[:nf, None]
        coef = -vol2 * (rho_b * p_a + rho_a * p_b) / (rho_a + rho_b)
    else:
        # Symmetric pressure gradient, momentum-conserving (Monaghan 1992).
        coef = -mb * (p_a / rho_a**2 + p_b / rho_b**2)
    eta2 = 0.01 * h**2
    vb = _pad(v)[nb]
    vab = v[:nf, None, :] - vb  # walls: v_b = 0 (their actual velocity)
    vr = jnp.sum(vab * d, -1)
    if cfg.artificial_viscosity:
        c_a = sound_speed_of(rho[:nf], p[:nf], params, cfg)[:, None]
        c_b = _pad(sound_speed_of(rho, p, params, cfg))[nb]
        mu = h * vr / (r * r + eta2)
        pi = jnp.where(vr < 0, -params.alpha * 0.5 * (c_a + c_b) * mu / (0.5 * (rho_a + rho_b)), 0.0)
        coef = coef - mb * pi
    acc = jnp.sum(jnp.where(valid, coef, 0.0)[..., None] * grad, 1)
    if cfg.transport_velocity and advection is not None:
        # The extra stress of the transport-velocity formulation (Adami et al. 2013 eq. 8, 13):
        # A = ρ u ⊗ (ũ - u) corrects the material derivative taken along ũ instead of u;
        # (1/m_a) Σ_b (V_a² + V_b²) ½(A_a + A_b)·∇W_ab.  Walls carry A = 0.
        stress = rho[:nf, None, None] * v[:nf, :, None] * (advection - v[:nf])[:, None, :]
        stress_b = _pad(jnp.concatenate([stress, jnp.zeros((n - nf, cfg.dim, cfg.dim), stress.dtype)], 0))[nb]
        mean = 0.5 * (stress[:, None] + stress_b)
        term = jnp.einsum("nkij,nkj->nki", mean, grad)
        acc = acc + jnp.sum(jnp.where(valid, vol2, 0.0)[..., None] * term, 1)

    if cfg.laminar_viscosity:
        # Morris, Fox & Zhu (1997): Σ m_b (μ_a+μ_b)/(ρ_a ρ_b) (r_ab·∇W)/(r²+η²) v_ab, μ = ρν.
        if cfg.wall == "no_slip":
            ghost = _pad(jnp.concatenate([jnp.zeros((nf, cfg.dim), v.dtype), v_wall_ghost], 0))[nb]
            vb_visc = jnp.where(wall_b[..., None], ghost, vb)
            use = valid
        else:
            vb_visc = vb
            use = fluid_b
        vab_visc = v[:nf, None, :] - vb_visc
        nu = params.viscosity
        visc = mb * nu * (rho_a + rho_b) / (rho_a * rho_b) * jnp.sum(d * grad, -1) / (r * r + eta2)
        acc = acc + jnp.sum(jnp.where(use, visc, 0.0)[..., None] * vab_visc, 1)

    if cfg.gravity:
        acc = acc + params.gravity
    if cfg.self_gravity:
        acc = acc + self_gravity(x[:nf], mass[:nf], params, cfg)
    if cfg.confinement:
        acc = acc - params.confinement * _world(x[:nf], cfg)
    if cfg.damping:
        acc = acc - params.damping * v[:nf]

    correction = jnp.zeros_like(v[:nf])
    if cfg.xsph:
        # XSPH (Monaghan 1989): δv_a = ε Σ_b m_b/ρ̄_ab (v_b - v_a) W_ab over fluid neighbours.
        w = jnp.where(fluid_b, cfg.kernel.w(r, h), 0.0)
        correction = params.xsph_epsilon * jnp.sum((mb * w / (0.5 * (rho_a + rho_b)))[..., None] * (-vab), 1)
    if cfg.transport_velocity:
        # Adami, Hu & Adams (2013): background-pressure acceleration -p_b/m_a Σ_b (V_a²+V_b²) ∇W_ab,
        # applied to the advection velocity only; the extra stress A above accounts for ũ ≠ u.
        va = mass[:nf, None] / rho_a
        vbv = mb / rho_b
        shift = -params.transport_pressure / mass[:nf, None] * jnp.sum(jnp.where(valid, va**2 + vbv**2, 0.0)[..., None] * grad, 1)
        correction = correction + shift  # an acceleration; the step multiplies it by dt/2
    closest = jnp.min(jnp.where(wall_b, r, jnp.inf), -1)  # nearest wall particle of each fluid particle
    return acc, correction, closest


def _world(x, cfg: Config):
    """World coordinates of internal positions (the scene stores them shifted by ``cfg.origin``)."""
    return x + jnp.asarray(cfg.origin, x.dtype) if cfg.origin else x


def self_gravity(x, mass, params: Params, cfg: Config):
    """Softened (Plummer) direct sum a_a = -G Σ_b m_b r_ab/(r²+ε²)^{3/2}; O(N²)."""
    d = x[:, None, :] - x[None, :, :]
    r2 = jnp.sum(d * d, -1) + params.softening**2
    inv3 = r2 ** (-1.5)
    return -params.gravitational_constant * jnp.sum((mass[None, :] * inv3)[..., None] * d, 1)


# ----------------------------------------------------------------------------
# Time step
# ----------------------------------------------------------------------------


def time_step_limits(state: State, params: Params) -> dict:
    """The CFL, force and viscous time-step limits at the current state (Monaghan 1992; Morris 1997)."""
    check_precision(state, params)
    cfg = state.config
    nf = cfg.n_fluid
    v = state.velocity[:nf]
    vmax = safe_sqrt(jnp.max(jnp.sum(v * v, -1)))
    cmax = jnp.max(sound_speed_of(state.density[:nf], state.pressure[:nf], params, cfg))
    amax = safe_sqrt(jnp.max(jnp.sum(state.acceleration[:nf] ** 2, -1)))
    limits = {
        "cfl": cfg.cfl * cfg.h / (cmax + vmax),
        "force": cfg.force_factor * jnp.sqrt(cfg.h / jnp.maximum(amax, 1e-30)),
    }
    if cfg.laminar_viscosity:
        limits["viscous"] = cfg.viscous_factor * cfg.h**2 / jnp.maximum(params.viscosity, 1e-30)
    return limits


def time_step(state: State, params: Params):
    dt = params.dt
    for value in time_step_limits(state, params).values():
        dt = jnp.minimum(dt, value)
    return dt


# ----------------------------------------------------------------------------
# The step
# ----------------------------------------------------------------------------


def _update_density_pressure(x, v, rho_old, p_old, kernel_sum_old, mass, idx, params, cfg, dt):
    nf = cfg.n_fluid
    kernel_sum, diffusion = _kernel_sum_and_delta(x, rho_old, mass, idx, params, cfg)
    if cfg.density == "summation":
        rho_f = kernel_sum + dt * diffusion
        kernel_sum = kernel_sum_old  # (0,): not carried
    else:
        # Continuity, integrated exactly along the drift (whatever velocity moved the particles): dρ_a/dt =
        # Σ_b m_b v_ab·∇_a W_ab is dS_a/dt, so the change over the step is S_a(x_new) - S_a(x_old).  The flux
        # dt Σ_b m_b v½_ab·∇_a W_ab at x_new alone (explicit Euler, this code before) is first order: its energy
        # error grows like dt (docs/sph.md, "Time").
        rho_f = rho_old[:nf] + (kernel_sum - kernel_sum_old) + dt * diffusion
    p_f = pressure_of(rho_f, params, cfg)
    rho = rho_old.at[:nf].set(rho_f)
    p = p_old.at[:nf].set(p_f)
    nw = cfg.n_total - nf
    if nw:
        p_w, rho_w, ghost = wall_extrapolation(x, v, rho, p, idx, params, cfg)
        rho = rho.at[nf:].set(rho_w)
        p = p.at[nf:].set(p_w)
    else:
        ghost = jnp.zeros((0, cfg.dim), x.dtype)
    return rho, p, ghost, kernel_sum


def _fluid_pass_xla(x, v, rho_old, p_old, kernel_sum_old, mass, idx, dt, params, cfg, advection=None):
    """Density (and walls) at the drifted positions, then the forces:
    ``(rho, p, acc_f, corr_f, closest, kernel_sum)`` (``kernel_sum``: State.kernel_sum at ``x``).

    The XLA reference of the native kernel (:mod:`particlejax.sph.native`), whose backward pass is this
    function's VJP."""
    rho, p, ghost, kernel_sum = _update_density_pressure(x, v, rho_old, p_old, kernel_sum_old, mass, idx, params, cfg, dt)
    acc_f, corr_f, closest = forces(x, v, rho, p, mass, ghost, idx, params, cfg, advection)
    return rho, p, acc_f, corr_f, closest, kernel_sum


def step(state: State, params: Params) -> State:
    """One kick-drift-kick step (module level so compiled chunks are reused)."""
    check_precision(state, params)
    cfg = state.config
    nf = cfg.n_fluid
    if cfg.density == "continuity" and state.kernel_sum.shape != (nf,):
        from particlejax.core import ParameterError

        raise ParameterError(f"state.kernel_sum has shape {state.kernel_sum.shape}; continuity density needs ({nf},): build the "
                             "state with Scene.build, or pass it through sph.initialise_forces after changing Config.density")
    dt = time_step(state, params)
    fluid = (jnp.arange(cfg.n_total) < nf)[:, None]
    v_half = state.velocity + jnp.where(fluid, 0.5 * dt * state.acceleration, 0.0)
    drift = v_half
    if cfg.xsph:
        drift = drift + jnp.where(fluid, state.velocity_correction, 0.0)
    if cfg.transport_velocity:
        drift = drift + jnp.where(fluid, 0.5 * dt * state.velocity_correction, 0.0)
    x = wrap(state.position + jnp.where(fluid, dt * drift, 0.0), cfg)
    nbrs = state.nbrs.update(x)
    if cfg.backend == "native":
        from particlejax.sph import native

        rho, p, acc_f, corr_f, closest, kernel_sum = native.fluid_pass(x, v_half, state.density, state.pressure, state.kernel_sum,
                                                                       state.mass, nbrs.idx, dt, params, cfg)
    else:
        advection = drift[:nf] if cfg.transport_velocity else None
        rho, p, acc_f, corr_f, closest, kernel_sum = _fluid_pass_xla(x, v_half, state.density, state.pressure, state.kernel_sum,
                                                                     state.mass, nbrs.idx, dt, params, cfg, advection)
    acc = state.acceleration.at[:nf].set(acc_f)
    corr = state.velocity_correction.at[:nf].set(corr_f)
    v = v_half + jnp.where(fluid, 0.5 * dt * acc, 0.0)
    time, time_error = clock.advance(state.time, state.time_error, dt)
    return replace(
        state,
        position=x,
        velocity=v,
        density=rho,
        pressure=p,
        acceleration=acc,
        velocity_correction=corr,
        nbrs=nbrs,
        step_count=state.step_count + 1,
        time=time,
        time_error=time_error,
        dt_last=dt,
        closest_wall=jnp.minimum(state.closest_wall, jax.lax.stop_gradient(closest)),
        kernel_sum=kernel_sum,
    )


def initialise_forces(state: State, params: Params) -> State:
    """Density, pressure, walls and accelerations at the initial positions (before the first step)."""
    check_precision(state, params)
    cfg = state.config
    nf = cfg.n_fluid
    nbrs = state.nbrs
    kernel_sum = state.kernel_sum
    if cfg.density == "summation":
        rho_f = summation_density(state.position, state.mass, nbrs.idx, cfg)
    else:
        rho_f = state.density[:nf]
        kernel_sum = summation_density(state.position, state.mass, nbrs.idx, cfg)
    p_f = pressure_of(rho_f, params, cfg)
    rho = state.density.at[:nf].set(rho_f)
    p = state.pressure.at[:nf].set(p_f)
    if cfg.n_total > nf:
        p_w, rho_w, ghost = wall_extrapolation(state.position, state.velocity, rho, p, nbrs.idx, params, cfg)
        rho = rho.at[nf:].set(rho_w)
        p = p.at[nf:].set(p_w)
    else:
        ghost = jnp.zeros((0, cfg.dim), state.position.dtype)
    acc_f, corr_f, closest = forces(state.position, state.velocity, rho, p, state.mass, ghost, nbrs.idx, params, cfg)
    return replace(
        state,
        closest_wall=jnp.minimum(state.closest_wall, closest),
        density=rho,
        pressure=p,
        acceleration=state.acceleration.at[:nf].set(acc_f),
        velocity_correction=state.velocity_correction.at[:nf].set(corr_f),
        kernel_sum=kernel_sum,
    )


# ----------------------------------------------------------------------------
# Bookkeeping
# ----------------------------------------------------------------------------


def total_momentum(state: State):
    check_precision(state)
    nf = state.config.n_fluid
    return jnp.sum(state.mass[:nf, None] * state.velocity[:nf], 0)


def total_energy(state: State, params: Params):
    """Kinetic + internal (barotropic u(ρ)) + external gravity, confinement (½ν|x|²) and self-gravity potentials of
    the fluid.

    Gravity along a periodic axis (a body force driving a flow) has no potential (it would jump by m g L at every
    wrap): it does work on the fluid, which this total does not count.  Self-gravity: the softened pair potential
    -G Σ_{a<b} m_a m_b (r² + ε²)^{-1/2} of :func:`self_gravity`'s force (O(N²)); without it the total of a
    self-gravitating star drifted by up to 39 % while the energy was conserved to 1e-6."""
    check_precision(state, params)
    cfg = state.config
    nf = cfg.n_fluid
    m, v, rho = state.mass[:nf], state.velocity[:nf], state.density[:nf]
    e = jnp.sum(0.5 * m * jnp.sum(v * v, -1)) + jnp.sum(m * internal_energy(rho, params, cfg))
    if cfg.gravity:
        # only the non-periodic components have a potential (the position wraps along a periodic axis)
        g = jnp.where(jnp.asarray(cfg.periodic), 0.0, params.gravity) if any(cfg.periodic) else params.gravity
        e = e - jnp.sum(m * jnp.sum(g * state.position[:nf], -1))
    if cfg.self_gravity:
        x = state.position[:nf]
        d = x[:, None, :] - x[None, :, :]
        inv = (jnp.sum(d * d, -1) + params.softening**2) ** -0.5
        e = e - 0.5 * params.gravitational_constant * jnp.sum(m[:, None] * m[None, :] * (inv - jnp.diag(jnp.diag(inv))))
    if cfg.confinement:
        xw = _world(state.position[:nf], cfg)
        e = e + 0.5 * params.confinement * jnp.sum(m * jnp.sum(xw * xw, -1))
    return e


def wall_force(state: State, params: Params, select) -> jax.Array:
    """Total force (dim,) the fluid exerts on the wall particles with ``select`` (bool (n_total,), e.g. one obstacle).

    The part of the fluid's accelerations due to the selected walls is acc(full neighbour table) - acc(table
    with the selected walls' columns emptied), at the state's densities and pressures; the force on the walls
    is minus its mass-weighted sum (Newton's third law: the pair forces are antisymmetric).  Emptying the
    columns removes exactly those pairs' terms, the transport-velocity ones included (zeroing the walls'
    masses instead kept the V_a^2 half of the transport-velocity pressure term: 0.51 of the force).
    """
    check_precision(state, params)
    cfg = state.config
    nf = cfg.n_fluid
    x, v, rho, p, idx = state.position, state.velocity, state.density, state.pressure, state.nbrs.idx
    select = jnp.asarray(select, bool) & (jnp.arange(cfg.n_total) >= nf)
    if cfg.n_total > nf:
        ghost = wall_extrapolation(x, v, rho, p, idx, params, cfg)[2]
    else:
        ghost = jnp.zeros((0, cfg.dim), x.dtype)
    with_walls = forces(x, v, rho, p, state.mass, ghost, idx, params, cfg)[0]
    selected = jnp.concatenate([select, jnp.zeros((1,), bool)])  # the table's empty marker is n_total
    without_idx = jnp.where(selected[jnp.clip(idx, 0, cfg.n_total)], cfg.n_total, idx)
    without = forces(x, v, rho, p, state.mass, ghost, without_idx, params, cfg)[0]
    return -jnp.sum(state.mass[:nf, None] * (with_walls - without), 0)
