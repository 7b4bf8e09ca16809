"""Scene builder: fluid blocks, tanks and obstacles on a lattice of spacing ``dx``.

``dx`` (particle spacing) and ``h_factor`` (smoothing length h = h_factor dx)
are the resolution knobs.  Walls are layers of fixed dummy particles on the
same lattice, thick enough to fill the kernel support (Adami et al. 2012), so
a fluid particle next to a wall sees a full kernel.
"""

from __future__ import annotations

import dataclasses
import math
import warnings

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core import ParameterError, check_positive, check_range
from particlejax.sph.kernels import Kernel, KERNELS
from particlejax.sph.model import (
    DENSITY_MODES,
    EOS_KINDS,
    WALL_MODES,
    Config,
    State,
    _Fns,
    check_eos_params,
    check_mach,
    _DELTA_NEEDS_CONTINUITY,
    check_param_values,
    initialise_forces,
    make_params,
)


MIN_PARTICLES_ACROSS = 4  # fewest particles across a fluid block (see Scene._check_resolution)
FLUID_MIN_SEPARATION = 0.01  # in dx; closer fluid particles are duplicates (the wall de-duplication tolerance)


def is_whole_cells(length: float, dx: float) -> bool:
    """Whether ``length`` is a whole number of lattice spacings ``dx`` (to 1e-6 relative)."""
    cells = length / dx
    return abs(cells - round(cells)) <= 1e-6 * max(cells, 1.0)


def lattice(lower, upper, dx) -> np.ndarray:
    """Cell-centred lattice points filling the box [lower, upper]."""
    check_positive("dx", dx)  # dx <= 0 gave an empty lattice and RuntimeWarnings
    lower, upper = np.asarray(lower, float), np.asarray(upper, float)
    check_range("lower", lower)
    check_range("upper", upper)
    counts = np.maximum(np.round((upper - lower) / dx).astype(int), 0)
    axes = [lower[i] + (np.arange(counts[i]) + 0.5) * dx for i in range(len(lower))]
    grid = np.meshgrid(*axes, indexing="ij")
    return np.stack([g.ravel() for g in grid], -1)


def make_neighbor_fns(box, cutoff: float, skin: float, periodic_any: bool, backend: str = "auto"):
    """A Dense neighbour list: ``particlejax.core.neighbors`` (backend "auto", "particlejax") or jax-md's ("jax_md").

    The holder compares equal for equal arguments (and the displacement function is shared per
    space), so two scenes of the same structure share one compiled step: a fresh closure here made
    every ``build`` recompile ``initialise_forces`` and the runner's chunk for the same shapes."""
    from jax_md import partition

    from particlejax.core import neighbors as core_neighbors

    box = np.asarray(box, float)
    if periodic_any:
        displacement = core_neighbors.periodic_displacement(box)
    else:
        displacement = core_neighbors.FREE_DISPLACEMENT
    if backend not in ("auto", "particlejax", "jax_md"):
        raise ParameterError(f"neighbor_backend must be 'auto', 'particlejax' or 'jax_md'; got {backend!r}")
    key = (tuple(float(b) for b in box), float(cutoff), float(skin), bool(periodic_any), jnp.dtype(jnp.result_type(float)).name)
    if backend in ("auto", "particlejax"):
        fns = core_neighbors.neighbor_list(displacement, box, cutoff, skin, periodic=periodic_any)
        return _Fns(fns, "particlejax", key)
    # jax-md's update function is a closure per call: its states still compile separately
    fns = partition.neighbor_list(displacement, jnp.asarray(box), cutoff, skin, format=partition.Dense)
    return _Fns(fns, "jax_md", key)


class Scene:
    """Collects fluid and wall particles, then :meth:`build` returns ``(state, params)``.

    Args:
      dx: particle spacing.
      dim: 2 or 3 (1 also works for fluid-only scenes).
      h_factor: smoothing length in units of dx (must be >= 1).
      kernel: ``"wendland"`` (default), ``"cubic_spline"`` or ``"gaussian"``.
      periodic: per-axis periodicity (a bare bool: every axis); periodic axes need ``domain``.
      domain: ``(lower, upper)`` of the periodic box (non-periodic axes: ignored).
    """

    def __init__(self, dx: float, dim: int = 2, *, h_factor: float = 1.3, kernel: str = "wendland", periodic=None, domain=None):
        check_positive("dx", dx)
        check_positive("h_factor", h_factor)
        if h_factor < 1.0:
            raise ParameterError(
                f"h_factor must be in [1, inf): the smoothing length h = h_factor*dx must not be below the particle spacing; got {h_factor:g}"
            )
        if kernel not in KERNELS:
            raise ParameterError(f"kernel must be one of {KERNELS}; got {kernel!r}")
        if isinstance(dim, bool) or not isinstance(dim, (int, np.integer)) or dim not in (1, 2, 3):
            raise ParameterError(f"dim must be an integer in [1, 3]; got {dim!r}")
        dim = int(dim)
        self.dx = float(dx)
        self.dim = dim
        self.h = float(h_factor * dx)
        self.kernel = Kernel(kernel, dim)
        if periodic is None or isinstance(periodic, (bool, np.bool_)):
            self.periodic = (bool(periodic),) * dim  # a bare bool: every axis (as H5MDWriter)
        else:
            self.periodic = tuple(bool(p) for p in np.asarray(periodic).reshape(-1))
        if len(self.periodic) != dim:
            raise ParameterError(f"periodic must be a bool or have {dim} entries (one per axis); got {periodic!r}")
        if any(self.periodic) and domain is None:
            raise ParameterError("domain=(lower, upper) is required when an axis is periodic")
        self.domain = None if domain is None else self._domain(domain)
        self._fluid: list[np.ndarray] = []
        self._fluid_v: list[np.ndarray] = []
        self._walls: list[np.ndarray] = []

    def _domain(self, domain):
        """``(lower, upper)`` as arrays; on the periodic axes (the only ones used) finite with upper > lower."""
        try:
            lower, upper = (np.asarray(c, float) for c in domain)
        except (TypeError, ValueError):
            raise ParameterError(f"domain must be (lower, upper), each of shape ({self.dim},); got {domain!r}") from None
        if lower.shape != (self.dim,) or upper.shape != (self.dim,):
            raise ParameterError(f"domain must be (lower, upper), each of shape ({self.dim},); got shapes {lower.shape}, {upper.shape}")
        per = np.asarray(self.periodic)
        if not np.all(np.isfinite(lower[per]) & np.isfinite(upper[per])) or np.any(upper[per] <= lower[per]):
            raise ParameterError(f"domain must be (lower, upper) with upper > lower (finite) on the periodic axes; got "
                                 f"lower={_fmt(lower)}, upper={_fmt(upper)}")
        return lower, upper

    @property
    def wall_layers(self) -> int:
        """Number of wall-particle layers that fill the kernel support."""
        return int(math.ceil(self.kernel.support * self.h / self.dx))

    # --- fluid -------------------------------------------------------------
    def add_fluid_block(self, lower, upper, velocity=None):
        lower, upper = self._corners(lower, upper)
        pts = lattice(lower, upper, self.dx)
        if len(pts) == 0:  # inverted or thinner than dx/2: the block was silently dropped
            raise ParameterError(f"the fluid block holds no lattice point at dx={self.dx:g}: upper must exceed lower by at "
                                 f"least dx/2 in every axis; got lower={_fmt(lower)}, upper={_fmt(upper)}")
        return self.add_fluid_points(pts, velocity)

    def add_fluid_points(self, points, velocity=None):
        pts = self._points("points", points)
        if velocity is None:
            vel = np.zeros_like(pts)
        else:
            name = "velocity(points)" if callable(velocity) else "velocity"
            vel = np.asarray(velocity(pts) if callable(velocity) else velocity, float)
            if self.dim == 1 and vel.shape == (len(pts),) and len(pts) > 1:
                vel = vel[:, None]
            try:
                vel = np.broadcast_to(vel, pts.shape).copy()
            except ValueError:
                raise ParameterError(f"{name} must have shape ({self.dim},) or ({len(pts)}, {self.dim}) (one row per point); got {vel.shape}") from None
            _check_finite_rows(name, vel)
        self._fluid.append(pts)
        self._fluid_v.append(vel)
        return self

    # --- walls -------------------------------------------------------------
    def add_wall_points(self, points):
        self._walls.append(self._points("points", points))
        return self

    def _points(self, name, points):
        """``points`` as (N, dim); refuse other shapes instead of reshaping them."""
        pts = np.asarray(points, float)
        if self.dim == 1 and pts.ndim == 1:
            pts = pts[:, None]
        if pts.ndim != 2 or pts.shape[1] != self.dim:
            raise ParameterError(f"{name} must have shape (N, {self.dim}) in a {self.dim}D scene; got {pts.shape}")
        _check_finite_rows(name, pts)  # else a raw scipy error at build (or NaN positions)
        return pts

    def _corners(self, lower, upper):
        lower, upper = np.asarray(lower, float), np.asarray(upper, float)
        for name, c in (("lower", lower), ("upper", upper)):
            if c.shape != (self.dim,):
                raise ParameterError(f"{name} must have shape ({self.dim},) in a {self.dim}D scene; got {c.shape}")
            check_range(name, c)
        return lower, upper

    def add_tank(self, lower, upper, open_top: bool = True):
        """Walls around the box [lower, upper] (inner faces there), ``wall_layers`` thick.

        Axes marked periodic get no walls.  The top (last axis, upper side) is
        left open when ``open_top``.
        """
        lower, upper = self._corners(lower, upper)
        if np.any(upper <= lower):  # an inverted box has no inside: it gave no wall particles at all
            raise ParameterError(f"upper must be > lower in every axis (the tank's inner box); got lower={_fmt(lower)}, "
                                 f"upper={_fmt(upper)}")
        t = self.wall_layers * self.dx
        lo = np.where(self.periodic, lower, lower - t)
        hi = np.where(self.periodic, upper, upper + t)
        if open_top:
            hi = hi.copy()
            hi[-1] = upper[-1]
        pts = lattice(lo, hi, self.dx)
        inside = np.all((pts > lower) & (pts < upper), axis=1)
        self._walls.append(pts[~inside])
        return self

    def add_obstacle_box(self, lower, upper):
        """A solid block of wall particles filling [lower, upper]."""
        lower, upper = self._corners(lower, upper)
        pts = lattice(lower, upper, self.dx)
        if len(pts) == 0:  # inverted or thinner than dx/2: silently no obstacle
            raise ParameterError(f"the box obstacle holds no lattice point at dx={self.dx:g}: upper must exceed lower by at "
                                 f"least dx/2 in every axis; got lower={_fmt(lower)}, upper={_fmt(upper)}")
        self._walls.append(pts)
        return self

    def add_obstacle_polygon(self, vertices):
        """A 2D solid obstacle from a closed polygon (a 2D mesh outline): lattice points inside it."""
        if self.dim != 2:
            raise ParameterError(f"add_obstacle_polygon needs dim == 2; got dim={self.dim}")
        from matplotlib.path import Path

        v = np.asarray(vertices, float)
        if v.ndim != 2 or v.shape[1] != 2 or len(v) < 3:  # fewer than 3 vertices enclose nothing
            raise ParameterError(f"vertices must have shape (N, 2) with N >= 3 (a closed polygon); got {v.shape}")
        _check_finite_rows("vertices", v)
        pts = lattice(v.min(0), v.max(0), self.dx)
        pts = pts[Path(v).contains_points(pts)]
        if len(pts) == 0:
            raise ParameterError(f"the polygon obstacle holds no lattice point at dx={self.dx:g}: dx must be below the obstacle's size")
        self._walls.append(pts)
        return self

    def add_obstacle_mesh(self, mesh, *, scale: float = 1.0, translate=None, thickness: float | None = None, carve: bool = True):
        """A 3D obstacle from a triangle mesh: wall particles on the scene's lattice, filling a shell under its surface.

        ``mesh``: a ``trimesh.Trimesh``, a path trimesh can load (STL, OBJ, PLY, ...), or ``(vertices, faces)``;
        scaled by ``scale`` then moved by ``translate``.  The surface is sampled onto the global lattice
        (points at (i + ½) dx, the lattice of fluid blocks whose corners are multiples of dx): a watertight mesh
        gets the lattice points *inside* it (generalised winding number > ½, Jacobson et al. 2013) within
        ``thickness`` (default ``wall_layers`` dx, the kernel support, Adami et al. 2012) of its surface -- a
        shell, the interior is never seen by the fluid; an open mesh (a plate, a shell) needs ``thickness`` and
        gets the points within ``thickness / 2`` of the surface on both sides.  ``carve``: remove fluid particles
        already added that lie inside a watertight obstacle or closer than dx/2 to its wall particles.
        Returns ``self``; the number of wall particles added is ``self.last_obstacle_count``.
        """
        if self.dim != 3:
            raise ParameterError(f"add_obstacle_mesh needs dim == 3 (2D: add_obstacle_polygon); got dim={self.dim}")
        vertices, faces, watertight = _load_mesh(mesh)
        _check_finite_rows("mesh vertices", vertices)  # else reported as a non-finite lattice corner
        check_positive("scale", scale)
        shift = np.zeros(3) if translate is None else np.asarray(translate, float)
        if shift.shape != (3,):  # a reshape raised a raw numpy ValueError
            raise ParameterError(f"translate must have shape (3,) (a 3D shift); got {shift.shape}")
        check_range("translate", shift)
        vertices = vertices * float(scale) + shift
        if thickness is None:
            if not watertight:
                raise ParameterError("thickness must be in (0, inf) for an open (not watertight) mesh: it has no inside to fill; "
                                     "give the wall thickness, e.g. thickness=2*scene.wall_layers*dx for fluid on both sides")
            thickness = self.wall_layers * self.dx
        check_positive("thickness", thickness)
        tri = vertices[faces]
        pad = thickness + self.dx
        lo = np.floor((tri.reshape(-1, 3).min(0) - pad) / self.dx) * self.dx
        hi = np.ceil((tri.reshape(-1, 3).max(0) + pad) / self.dx) * self.dx
        pts = lattice(lo, hi, self.dx)
        dist = mesh_distance(pts, tri)
        if watertight:
            inside = winding_number(pts, tri) > 0.5
            keep = inside & (dist < thickness)
        else:
            keep = dist < 0.5 * thickness
        walls = pts[keep]
        if len(walls) == 0:
            raise ParameterError(f"the mesh obstacle holds no lattice point at dx={self.dx:g}: dx must be below the obstacle's size")
        self._walls.append(walls)
        self.last_obstacle_count = len(walls)
        if carve and self._fluid:
            from scipy.spatial import cKDTree

            tree = cKDTree(walls)
            for i, fluid in enumerate(self._fluid):
                if len(fluid) == 0:
                    continue
                near = tree.query(fluid, k=1)[0] < 0.5 * self.dx - 1e-9 * self.dx
                if watertight:
                    near = near | (winding_number(fluid, tri) > 0.5)
                self._fluid[i] = fluid[~near]
                self._fluid_v[i] = self._fluid_v[i][~near]
        return self

    # --- build -------------------------------------------------------------
    def build(
        self,
        *,
        density: str = "continuity",
        eos: str = "tait",
        gamma: float = 7.0,
        wall: str = "free_slip",
        artificial_viscosity: bool | None = None,
        laminar_viscosity: bool | None = None,
        delta_sph: bool | None = None,
        xsph: bool | None = None,
        transport_velocity: bool | None = None,
        use_gravity: bool | None = None,
        self_gravity: bool | None = None,
        use_confinement: bool | None = None,
        use_damping: bool | None = None,
        expected_max_velocity: float | None = None,
        cfl: float = 0.25,
        skin_factor: float = 0.3,
        neighbor_backend: str = "auto",
        initial_density=None,
        particle_mass=None,
        neighbor_capacity: float = 1.0,
        backend: str = "xla",
        wall_pressure_floor: bool = False,
        **param_values,
    ):
        """Return ``(state, params)``.  Feature switches default to on when their parameter is given nonzero.

        ``expected_max_velocity`` (default: sqrt(2 |g| H) from the fluid height
        under gravity) is checked against the sound speed (warning below 10x).
        ``initial_density``: callable of positions or array (default ρ0, or
        the hydrostatic Tait density when gravity is on and density='continuity').
        ``particle_mass``: mass of each fluid particle (scalar or array; default ρ0 dx^dim); walls keep ρ0 dx^dim.
        ``neighbor_capacity``: grow the neighbour buffers by this factor up front (>= 1), for scenes that
        compress (each overflow otherwise costs a redo and a recompilation).
        ``backend``: "xla" (default), "native" (the fused C++ particle pass of :mod:`particlejax.sph.native`;
        refused for features it lacks) or "auto" (native where it applies and builds, else XLA).

        A term built off (e.g. ``viscosity=0``, the default, or ``alpha=0``) is not traced: setting its parameter
        later changes nothing and its gradient is zero (``run`` refuses a nonzero value for it).  To vary or
        differentiate it, build with a nonzero value or its switch on (``laminar_viscosity=True``, ...).
        """
        if density not in DENSITY_MODES:
            raise ParameterError(f"density must be one of {DENSITY_MODES}; got {density!r}")
        if eos not in EOS_KINDS:
            raise ParameterError(f"eos must be one of {EOS_KINDS}; got {eos!r}")
        if wall not in WALL_MODES:
            raise ParameterError(f"wall must be one of {WALL_MODES}; got {wall!r}")
        if not sum(len(f) for f in self._fluid):
            raise ParameterError("the scene has no fluid particles (n_fluid must be >= 1): call add_fluid_block with lower < upper first")
        traced = sorted(k for k, v in param_values.items() if any(isinstance(x, jax.core.Tracer) for x in jax.tree_util.tree_leaves(v)))
        if traced:  # (np.asarray of a tracer raised TracerArrayConversionError further down)
            raise ParameterError(
                f"Scene.build needs concrete parameter values; got traced {traced} (build inside jax.grad/vmap). Build "
                "once with concrete values and pass traced parameters to step / rollout (sph.make_params or "
                "dataclasses.replace on the built params)")
        if eos != "linear":
            check_positive("gamma", gamma)
            if gamma == 1:  # total_energy's internal energy divides by gamma - 1 (NaN / inf)
                raise ParameterError(f"gamma must not be 1 with eos={eos!r} (its internal energy divides by gamma - 1); "
                                     "eos='linear' is Tait's gamma = 1 limit")
        if initial_density is not None and density != "continuity":
            raise ParameterError(f"initial_density is used with density='continuity' only; with density={density!r} "
                                 "the density is the kernel sum of the positions (the value would be ignored)")
        check_range("cfl", cfl, 0.0, 1.0, low_inclusive=False)
        check_range("skin_factor", skin_factor, 0.0, None)  # NaN gave an empty neighbour list: no interactions
        if expected_max_velocity is not None:
            check_range("expected_max_velocity", expected_max_velocity, 0.0, None)
        dim = self.dim
        params = make_params(dim, **param_values)
        # the ranges of model.PARAM_RANGES (make_params checked them), and one state: scalars, gravity (dim,)
        check_param_values(params, dim, scalar=True)
        check_eos_params(eos, params)
        pv = {k: np.asarray(getattr(params, k)) for k in ("dt", "sound_speed", "reference_density", "alpha", "viscosity", "delta", "gravity", "xsph_epsilon", "transport_pressure", "gravitational_constant", "softening", "polytropic_constant", "confinement", "damping")}
        on = lambda flag, value: bool(np.any(value != 0)) if flag is None else bool(flag)  # noqa: E731
        artificial_viscosity = on(artificial_viscosity, pv["alpha"])
        laminar_viscosity = on(laminar_viscosity, pv["viscosity"])
        delta_sph = on(delta_sph, pv["delta"])
        if delta_sph and density == "summation":
            raise ParameterError(_DELTA_NEEDS_CONTINUITY)
        xsph = on(xsph, pv["xsph_epsilon"])
        transport_velocity = on(transport_velocity, pv["transport_pressure"])
        if xsph and transport_velocity:
            # the XSPH velocity and the TVF acceleration share one correction array and would be added in the
            # wrong units (xsph_epsilon = 0 moved particles 2000x further per step)
            raise ParameterError("xsph and transport_velocity cannot be combined: use one velocity correction")
        gravity = on(use_gravity, pv["gravity"])
        self_gravity = on(self_gravity, pv["gravitational_constant"])
        confinement = on(use_confinement, pv["confinement"])
        damping = on(use_damping, pv["damping"])
        if any(self.periodic) and (self_gravity or confinement):
            # both act on the wrapped position with no minimum image: a uniform periodic lattice under self-gravity
            # pulled its corner particle at 3.0, the confinement force jumped by nu L across the seam
            which = "self_gravity" if self_gravity else "confinement"
            raise ParameterError(f"{which} cannot be used with periodic axes (periodic={tuple(self.periodic)}): it acts on "
                                 "the wrapped position without a minimum image (no Ewald sum); use a non-periodic domain")

        self._check_resolution()
        fluid = np.concatenate(self._fluid)
        fluid_v = np.concatenate(self._fluid_v)
        walls = np.concatenate(self._walls) if self._walls else np.zeros((0, dim))
        self._check_walls_in_periodic_domain(walls)
        walls = _dedupe(walls, self.dx)
        self._check_fluid_outside_walls(fluid, walls)
        self._check_fluid_in_periodic_domain(fluid)
        self._check_fluid_apart(fluid)

        # Time-step limits at the start (c0-based CFL; gravity force limit).  The polytropic step's sound speed is
        # sqrt(gamma p / rho), capped every step (time_step_limits), and ignores c0 -- except in the delta-SPH term.
        c0 = float(np.max(pv["sound_speed"]))
        dt_cfl = cfl * self.h / c0
        if (eos != "polytropic" or delta_sph) and float(np.max(pv["dt"])) > dt_cfl * (1 + 1e-5):
            raise ParameterError(f"dt must be in (0, {dt_cfl:.4g}] (CFL limit {cfl}*h/c0 with h={self.h:.4g}, c0={c0:.4g}); got {float(np.max(pv['dt'])):.4g}")
        g_vec = _hydrostatic_gravity(pv["gravity"], self.periodic) if gravity else np.zeros(dim)
        g = float(np.linalg.norm(g_vec))
        if expected_max_velocity is None:
            height = float(np.ptp(fluid @ g_vec) / g + self.dx) if g > 0 else 0.0
            expected_max_velocity = max(math.sqrt(2 * g * height), float(np.max(np.linalg.norm(fluid_v, axis=1), initial=0.0)))
        if expected_max_velocity > 0 and eos != "polytropic":
            check_mach(c0, expected_max_velocity, stacklevel=3)

        # Domain: periodic axes from `domain`, others the particle extent padded by two cut-offs.
        pts = np.concatenate([fluid, walls])
        margin = 2.0 * self.kernel.support * self.h
        lo = pts.min(0) - margin
        hi = pts.max(0) + margin
        if self.domain is not None:
            lo = np.where(self.periodic, self.domain[0], lo)
            hi = np.where(self.periodic, self.domain[1], hi)
        # headroom for splashes, against gravity on each non-periodic axis it has a part along (g_vec: periodic
        # parts zeroed); the last axis only, whatever gravity's direction, left none for gravity pointing up or sideways
        for axis in np.nonzero(g_vec)[0]:
            room = 0.5 * np.ptp(fluid[:, axis]) + margin
            if g_vec[axis] < 0:
                hi[axis] = max(hi[axis], pts[:, axis].max() + room)
            else:
                lo[axis] = min(lo[axis], pts[:, axis].min() - room)
        box = hi - lo
        origin = lo
        cutoff = self.kernel.support * self.h
        skin = skin_factor * self.h
        cfg = Config(
            dim=dim,
            n_fluid=len(fluid),
            n_total=len(fluid) + len(walls),
            dx=self.dx,
            h=self.h,
            box=tuple(float(b) for b in box),
            periodic=self.periodic,
            kernel=self.kernel,
            density=density,
            eos=eos,
            gamma=float(gamma),
            artificial_viscosity=artificial_viscosity,
            laminar_viscosity=laminar_viscosity,
            delta_sph=delta_sph,
            xsph=xsph,
            transport_velocity=transport_velocity,
            gravity=gravity,
            self_gravity=self_gravity,
            confinement=confinement,
            damping=damping,
            wall=wall,
            cfl=cfl,
            origin=tuple(float(o) for o in origin),
            wall_pressure_floor=bool(wall_pressure_floor),
        )
        from particlejax.sph import native

        cfg = dataclasses.replace(cfg, backend=native.resolve(backend, cfg))
        if any(self.periodic):
            for i in range(dim):
                if self.periodic[i] and box[i] < 2 * (cutoff + skin):
                    raise ParameterError(f"periodic box side {i} must be >= 2*(cutoff+skin)={2 * (cutoff + skin):.4g}; got {box[i]:.4g}")
        holder = make_neighbor_fns(box, cutoff, skin, any(self.periodic), neighbor_backend)
        dtype = jnp.zeros(()).dtype
        x = jnp.asarray(pts - origin, dtype)
        rho0 = float(np.max(pv["reference_density"]))
        mass_np = np.full(cfg.n_total, rho0 * self.dx**dim)
        if particle_mass is not None:
            pm = np.asarray(particle_mass, float)
            if pm.shape not in ((), (1,), (cfg.n_fluid,)):
                raise ParameterError(f"particle_mass must be a scalar or have shape ({cfg.n_fluid},) (one per fluid particle); got {pm.shape}")
            check_positive("particle_mass", pm)
            pm = np.broadcast_to(pm, (cfg.n_fluid,))
            mass_np[: cfg.n_fluid] = pm
        mass = jnp.asarray(mass_np, dtype)
        if initial_density is None:
            rho_init = np.full(len(fluid), rho0)
            if gravity and density == "continuity" and eos in ("tait", "linear") and g > 0:
                # Hydrostatic start: p = ρ0 |g| (depth below the free surface of the particle's column), inverted
                # through the EOS (the linear one started at p = 0 everywhere: an acoustic transient)
                p = rho0 * g * _depth_below_surface(fluid, g_vec / g, self.dx)
                if eos == "tait":
                    b = rho0 * c0**2 / gamma
                    rho_init = rho0 * (p / b + 1.0) ** (1.0 / gamma)
                else:
                    rho_init = rho0 + p / c0**2
        else:
            rho_init = np.asarray(initial_density(fluid) if callable(initial_density) else initial_density, float)
            if rho_init.shape not in ((), (1,), (len(fluid),)):
                raise ParameterError(f"initial_density must be a scalar or have shape ({len(fluid)},) (one per fluid particle); got {rho_init.shape}")
            check_positive("initial_density", rho_init)
            rho_init = np.broadcast_to(rho_init, (len(fluid),))
        density_arr = jnp.asarray(np.concatenate([rho_init, np.full(len(walls), rho0)]), dtype)
        vel = jnp.asarray(np.concatenate([fluid_v, np.zeros_like(walls)]), dtype)
        check_range("neighbor_capacity", neighbor_capacity, 1.0, None)
        nbrs = holder.fns.allocate(x)
        if neighbor_capacity > 1.0:
            if holder.backend == "particlejax":
                from particlejax.core.neighbors import grow

                nbrs = grow(nbrs, x, factor=float(neighbor_capacity))
            else:
                nbrs = holder.fns.allocate(x, extra_capacity=int(math.ceil((neighbor_capacity - 1.0) * nbrs.max_occupancy)))
        zeros = jnp.zeros_like(x)
        state = State(
            position=x,
            velocity=vel,
            density=density_arr,
            pressure=jnp.zeros((cfg.n_total,), dtype),
            acceleration=zeros,
            velocity_correction=zeros,
            mass=mass,
            nbrs=nbrs,
            step_count=jnp.zeros((), jnp.int32),
            time=jnp.zeros((), dtype),
            time_error=jnp.zeros((), dtype),
            dt_last=jnp.zeros((), dtype),
            closest_wall=jnp.full((cfg.n_fluid,), jnp.inf, dtype),
            kernel_sum=jnp.zeros((cfg.n_fluid if cfg.density == "continuity" else 0,), dtype),  # set by initialise_forces
            build_values=_build_values(pv, density, eos, gravity, dtype, walls=len(walls) > 0, initial_density=initial_density,
                                       particle_mass=particle_mass, expected_speed=expected_max_velocity),
            config=cfg,
            neighbor_fns=holder,
        )
        state = jax.jit(initialise_forces)(state, params)
        self.origin = origin
        return state, params

    def _check_fluid_in_periodic_domain(self, fluid: np.ndarray) -> None:
        """On a periodic axis the fluid must lie in ``[lower, upper)``: a block longer than the domain wrapped onto
        itself (78 particles where the box holds 60) and was NaN after one step.  A length that is not a whole
        number of dx leaves a gap (or a crowd) at the seam, so it warns."""
        self._refuse_outside_periodic_domain(fluid, "fluid particle", "the fluid blocks")
        if not any(self.periodic):
            return
        lower, upper = self.domain
        for axis in (i for i in range(self.dim) if self.periodic[i]):
            cells = (upper[axis] - lower[axis]) / self.dx
            if not is_whole_cells(upper[axis] - lower[axis], self.dx):
                warnings.warn(
                    f"the periodic length {upper[axis] - lower[axis]:g} on axis {axis} is {cells:.4g} dx, not a whole "
                    f"number: the lattice leaves a gap at the seam (the density there is off); use a multiple of dx",
                    UserWarning, stacklevel=3)

    def _check_walls_in_periodic_domain(self, walls: np.ndarray) -> None:
        """On a periodic axis the walls must lie in ``[lower, upper)`` too: a tank or obstacle longer than the domain
        wrapped onto itself and doubled the wall mass (summation density 1227 where 1010)."""
        self._refuse_outside_periodic_domain(walls, "wall particle", "tanks and obstacles")

    def _refuse_outside_periodic_domain(self, points: np.ndarray, what: str, which: str) -> None:
        if not any(self.periodic) or len(points) == 0:
            return
        lower, upper = self.domain
        for axis in (i for i in range(self.dim) if self.periodic[i]):
            outside = (points[:, axis] < lower[axis] - 1e-9 * self.dx) | (points[:, axis] >= upper[axis] - 1e-9 * self.dx)
            if np.any(outside):
                k = int(np.argmax(outside))
                raise ParameterError(
                    f"{what} {k} at {points[k].tolist()} lies outside the periodic domain on axis {axis} "
                    f"([{lower[axis]:g}, {upper[axis]:g})): on a periodic axis {which} must fit in the domain")

    def _check_resolution(self):
        """Each fluid block needs MIN_PARTICLES_ACROSS particles across its thinnest side (non-periodic axes).

        Below that a block is thinner than the kernel support (2h = 2.6 dx): its particles never see a full
        kernel, the summation/pressure field is wrong everywhere, not only near the surface.
        """
        for pts in self._fluid:
            if len(pts) == 0:
                continue
            extent = np.ptp(pts, axis=0) + self.dx
            axes = [i for i in range(self.dim) if not self.periodic[i]] or list(range(self.dim))
            i = min(axes, key=lambda k: extent[k])
            across = extent[i] / self.dx
            if across < MIN_PARTICLES_ACROSS - 1e-6:
                raise ParameterError(
                    f"dx must be in (0, {extent[i] / MIN_PARTICLES_ACROSS:.4g}]: a fluid block {extent[i]:.4g} thick "
                    f"(axis {i}) has only {across:.3g} particles across at dx={self.dx:.4g}; at least "
                    f"{MIN_PARTICLES_ACROSS} are needed (low resolution: the kernel support {self.kernel.support * self.h:.3g} "
                    "is wider than the block)"
                )

    def _check_fluid_apart(self, fluid):
        """Coincident fluid particles (a block added twice) give r = 0 pairs: NaN at the first step."""
        if len(fluid) < 2:
            return
        from scipy.spatial import cKDTree

        tol = FLUID_MIN_SEPARATION * self.dx
        d = cKDTree(fluid).query(fluid, k=2)[0][:, 1]
        bad = d < tol
        if np.any(bad):
            raise ParameterError(
                f"fluid particles must be at least {FLUID_MIN_SEPARATION:g} dx={tol:g} apart: {int(bad.sum())} fluid particles "
                f"(near-)coincide with another, e.g. at {fluid[bad][0]} (was the same block added twice?)"
            )

    def _check_fluid_outside_walls(self, fluid, walls):
        if len(walls) == 0:
            return
        from scipy.spatial import cKDTree

        d, _ = cKDTree(walls).query(fluid, k=1)
        bad = d < 0.5 * self.dx - 1e-9 * self.dx
        if np.any(bad):
            raise ParameterError(
                f"fluid particles must be at least dx/2={0.5 * self.dx:g} from wall particles (particles inside walls): "
                f"{int(bad.sum())} fluid particles are closer, e.g. at {fluid[bad][0]}"
            )


def _build_values(pv, density, eos, gravity, dtype, *, walls, initial_density, particle_mass, expected_speed) -> dict:
    """``State.build_values``: the parameters ``Scene.build`` bakes into the state's arrays (rho0 sets the default
    masses, the wall masses and the default continuity start density; c0 and g the hydrostatic Tait start), and the
    expected speed of its Mach check (not with the polytropic EOS, as there)."""
    baked = []
    if particle_mass is None or walls or (density == "continuity" and initial_density is None):
        baked.append("reference_density")
    if gravity and density == "continuity" and eos in ("tait", "linear") and initial_density is None:
        baked += ["sound_speed", "gravity"]
    values = {name: jnp.asarray(pv[name], dtype) for name in baked}
    if expected_speed > 0 and eos != "polytropic":
        values["expected_speed"] = jnp.asarray(expected_speed, dtype)
    return values


def _hydrostatic_gravity(gravity, periodic) -> np.ndarray:
    """The part of ``gravity`` that a resting fluid balances (grad p = rho g): its non-periodic components.  Along
    a periodic axis there is nothing to push against; gravity there is a body force driving a flow at uniform
    pressure."""
    g = np.broadcast_to(np.asarray(gravity, float), (len(periodic),))
    return np.where(periodic, 0.0, g)


def _depth_below_surface(fluid, g_hat, dx) -> np.ndarray:
    """Depth of each fluid particle along ``g_hat`` below the free surface of its own column and run (the highest
    particle of its run + dx/2).  Columns: particles grouped by their coordinates across ``g_hat`` (in an orthonormal
    basis of the plane normal to it) in cells of dx, so a shallow bed beside a taller column gets its own surface
    (one surface for the whole scene started the bed at the column's pressure).  Runs: a column is split where
    consecutive particles are more than 1.5 dx apart and belong to different bodies of fluid (connected through
    neighbours within 1.5 dx), so a pool under a drop takes its own surface (it started with the head of the air gap
    and the drop: 8584 Pa for 3679), while the fluid under a submerged obstacle keeps the surface above it (split at
    the obstacle, it started at 1471 Pa for 8338)."""
    s = -fluid @ g_hat  # height against gravity
    dim = fluid.shape[1]
    axis = np.flatnonzero(np.abs(g_hat) > 1e-12)
    if len(axis) == 1:  # along an axis: the other coordinates
        across = np.delete(fluid, axis[0], axis=1)
    else:  # tilted: coordinates in the plane normal to g (the projection's dim components made sliver cells)
        across = fluid @ np.linalg.svd(np.eye(dim) - np.outer(g_hat, g_hat))[0][:, : dim - 1]
    # floor, not round: lattice points sit at (i + 1/2) dx, halfway between multiples of dx (the 1e-6: points on them)
    _, column = np.unique(np.floor(across / dx + 1e-6).astype(np.int64), axis=0, return_inverse=True)
    column = column.reshape(-1)
    body = _fluid_bodies(fluid, 1.5 * dx)
    order = np.lexsort((-s, column))  # by column, then from the top down
    cs, ss, bs = column[order], s[order], body[order]
    new_run = np.ones(len(s), bool)
    new_run[1:] = (cs[1:] != cs[:-1]) | ((ss[:-1] - ss[1:] > 1.5 * dx) & (bs[1:] != bs[:-1]))
    run_top = ss[new_run][np.cumsum(new_run) - 1]
    depth = np.empty(len(s))
    depth[order] = run_top + 0.5 * dx - ss
    return depth


def _fluid_bodies(points, reach) -> np.ndarray:
    """Label of the connected body of fluid of each point (neighbours closer than ``reach`` are connected)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    pairs = cKDTree(points).query_pairs(reach, output_type="ndarray")
    n = len(points)
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n))
    return connected_components(graph, directed=False)[1]


def _check_finite_rows(name, arr):
    """Refuse non-finite rows of an (N, dim) array, naming the first."""
    bad = ~np.all(np.isfinite(arr), axis=1)
    if np.any(bad):
        i = int(np.argmax(bad))
        raise ParameterError(f"{name} must be finite; got {_fmt(arr[i])} (row {i}; {int(bad.sum())} non-finite rows)")


def _fmt(vec) -> str:
    return "[" + ", ".join(f"{float(x):g}" for x in np.ravel(vec)) + "]"


def _load_mesh(mesh):
    """(vertices (V, 3), faces (F, 3), watertight) from a trimesh.Trimesh, a file path or (vertices, faces)."""
    import trimesh

    if isinstance(mesh, (str, bytes)) or hasattr(mesh, "__fspath__"):
        mesh = trimesh.load(mesh, force="mesh")
    if isinstance(mesh, trimesh.Trimesh):
        m = mesh
    else:
        try:
            vertices, faces = mesh
        except (TypeError, ValueError):
            raise ParameterError("mesh must be a trimesh.Trimesh, a mesh file path or (vertices, faces)") from None
        m = trimesh.Trimesh(vertices=np.asarray(vertices, float), faces=np.asarray(faces, int), process=True)
    v = np.asarray(m.vertices, float)
    f = np.asarray(m.faces, int)
    if v.ndim != 2 or v.shape[1] != 3 or len(f) == 0:
        raise ParameterError(f"mesh must have 3D vertices and at least one triangle; got vertices {v.shape}, faces {f.shape}")
    return v, f, bool(m.is_watertight)


def mesh_distance(points, triangles, chunk: int = 2_000_000) -> np.ndarray:
    """Unsigned distance from each point (P, 3) to a triangle soup (T, 3, 3), in float64 (Ericson §5.1.5)."""
    from particlejax.core import precision

    points = np.asarray(points, float)
    triangles = np.asarray(triangles, float)
    step = max(1, min(len(points), chunk // max(1, len(triangles))))
    n_chunks = -(-len(points) // step)
    padded = np.zeros((n_chunks * step, 3))
    padded[: len(points)] = points
    out = np.empty(len(padded))
    with precision("float64"):
        a, b, c = (jnp.asarray(triangles[None, :, k]) for k in range(3))
        for i in range(0, len(padded), step):  # one compiled shape: the last chunk is padded
            out[i : i + step] = np.asarray(_min_distance(jnp.asarray(padded[i : i + step]), a, b, c))
    return out[: len(points)]


@jax.jit
def _min_distance(p, a, b, c):
    from particlejax.dem.mesh import closest_point_on_triangle

    q, _ = closest_point_on_triangle(p[:, None, :], a, b, c)
    return jnp.min(jnp.linalg.norm(q - p[:, None, :], axis=-1), axis=1)


def winding_number(points, triangles, chunk: int = 2_000_000) -> np.ndarray:
    """Generalised winding number of a closed triangle surface at each point (1 inside, 0 outside).

    Sum of the triangles' signed solid angles / 4π, with tan(Ω/2) = a·(b×c) / (|a||b||c| + (a·b)|c| + (b·c)|a| +
    (c·a)|b|) for the vertices a, b, c relative to the point (Van Oosterom & Strackee 1983; Jacobson et al. 2013).
    """
    points = np.asarray(points, float)
    out = np.empty(len(points))
    step = max(1, chunk // max(1, len(triangles)))
    for i in range(0, len(points), step):
        rel = triangles[None] - points[i : i + step, None, None, :]
        a, b, c = rel[..., 0, :], rel[..., 1, :], rel[..., 2, :]
        la, lb, lc = (np.linalg.norm(x, axis=-1) for x in (a, b, c))
        num = np.einsum("ptk,ptk->pt", a, np.cross(b, c))
        den = la * lb * lc + np.einsum("ptk,ptk->pt", a, b) * lc + np.einsum("ptk,ptk->pt", b, c) * la + np.einsum("ptk,ptk->pt", c, a) * lb
        out[i : i + step] = np.sum(2.0 * np.arctan2(num, den), axis=1) / (4.0 * np.pi)
    return out


def _dedupe(points, dx):
    if len(points) == 0:
        return points
    key = np.round(points / (0.01 * dx)).astype(np.int64)
    _, first = np.unique(key, axis=0, return_index=True)
    return points[np.sort(first)]
