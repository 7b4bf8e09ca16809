"""Fluid scenes for calibration: viscosity from start-up velocity profiles (LBM and SPH).

Both scenes are a force-driven plane channel started from rest (walls at
``y = 0`` and ``y = H``, periodic along the flow).  The velocity profile at
time ``t`` is the start-up Poiseuille solution (Morris, Fox & Zhu 1997, eq. 22)

    u(y, t) = G/(2 rho nu) y (H - y)
              - sum_{n odd} 4 G H^2 / (rho nu pi^3 n^3) sin(n pi y / H) exp(-n^2 pi^2 nu t / H^2)

with ``G`` the driving pressure gradient (a force per unit volume).  A steady
profile only fixes ``G / nu``; the *transient* separates them: the diffusion
time ``H^2 / nu`` sets how fast each profile approaches the parabola and
``G / nu`` its final amplitude.  So profiles at several times identify both
the viscosity and the driving (the scenes calibrate ``viscosity`` and, for
LBM, also ``pressure_gradient``).

* :func:`lbm_channel` -- D2Q9 TRT channel (``particlejax.lbm``, halfway
  bounce-back with the magic parameter 3/16, so the walls sit exactly halfway
  for every tau), in physical units through a fixed lattice (``dx``, ``dt``): the
  calibrated viscosity enters as the relaxation time ``tau = 3 nu dt / dx^2 + 1/2``
  (seed eq. 43), i.e. tau is calibrated through a log transform of nu and can
  never reach the forbidden ``tau <= 1/2``.
* :func:`sph_channel` -- WCSPH channel (``particlejax.sph.cases.poiseuille``:
  summation density, Morris laminar viscosity, Adami no-slip walls); the
  calibrated viscosity is ``params.viscosity``; the profile is the mean
  ``v_x`` of each initial particle row.

Both return a :class:`particlejax.calibrate.scenes.CurveModel` whose ``x`` is
the wall-normal coordinate and whose curves are ``u_<t>`` (one per save time),
so :func:`particlejax.calibrate.optimize.calibrate_curves` and
:func:`particlejax.calibrate.uncertainty.laplace` apply unchanged.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.calibrate.scenes import CurveModel, _given
from particlejax.calibrate.spaces import Parameter, ParameterSpace
from particlejax.core import ParameterError, check_integer, check_positive, check_range, replace
from particlejax.core.validation import real_array


def startup_poiseuille(y, t, width: float, pressure_gradient: float, viscosity: float, density: float = 1.0, terms: int = 200):
    """Start-up plane Poiseuille velocity (Morris, Fox & Zhu 1997, eq. 22), walls at 0 and ``width``; numpy.

    The series of :func:`particlejax.sph.cases.poiseuille_series`, driven by the acceleration
    ``pressure_gradient / density``."""
    from particlejax.sph.cases import poiseuille_series

    for name, value in (("width", width), ("viscosity", viscosity), ("density", density)):
        check_positive(name, value)  # 0 raised a bare ZeroDivisionError, a negative viscosity gave finite garbage
    check_range("t", t, 0.0, None)  # NaN gave NaN, t < 0 a bare OverflowError
    check_range("pressure_gradient", pressure_gradient)
    check_integer("terms", terms, 1)
    return poiseuille_series(y, t, width, pressure_gradient / density, viscosity, terms)


def curve_name(t: float) -> str:
    """Name of the profile curve at time ``t`` (also the CSV column name)."""
    return f"u_{t:g}s"


def _check_times(times) -> list[float]:
    """``times`` as floats: finite, positive and increasing (ParameterError naming ``times`` otherwise)."""
    try:
        arr = real_array("times", times)
    except ParameterError:
        arr = None
    if arr is None or arr.ndim != 1:  # a scalar raised a raw "float object is not iterable", ['a'] a raw float() error
        raise ParameterError(f"save times `times` must be a sequence of numbers (positive, increasing); got {times!r}")
    times = [float(t) for t in times]
    if not times:
        raise ParameterError("save times `times` must be a non-empty sequence of positive, increasing times; got []")
    check_range("times", times, 0.0, None, low_inclusive=False)
    if any(b <= a for a, b in zip(times, times[1:])):
        raise ParameterError(f"save times `times` must be positive and increasing; got {times}")
    return times


def _save_steps(times, dt: float, rtol: float = 1e-6) -> tuple[list[int], list[float]]:
    """Save times -> step numbers on the dt grid and the step times ``step * dt``.

    Every time must be a whole number of steps (``t / dt`` within ``rtol`` relative of an integer >= 1):
    a time between steps used to be moved to the nearest step while its curve kept the requested time's
    name (``u_0.01s`` was the profile at 0.010156 s), so it is refused, naming the nearest allowed times.
    """
    times = _check_times(times)
    steps = []
    for t in times:
        n = t / dt
        k = int(round(n))
        if k < 1 or abs(n - k) > rtol * k:
            lo, hi = math.floor(n), math.floor(n) + 1
            near = [f"{j * dt:.10g}" for j in (lo, hi) if j >= 1]
            raise ParameterError(f"times must be whole multiples of the time step dt = {dt:.10g} s (within {rtol:g} relative); "
                                 f"got t = {t:g} s = {n:.6g} steps; nearest allowed: {' or '.join(near)} s")
        steps.append(k)
    if any(b <= a for a, b in zip(steps, steps[1:])):
        raise ParameterError(f"save times `times` must be at least one time step ({dt:.10g} s) apart; got {times}")
    return steps, [k * dt for k in steps]


def _profiles_at(step_fn, state, steps: list[int], observe):
    """``observe(state)`` (an array or a pytree of arrays) after each of ``steps`` (increasing step numbers).

    One ``lax.scan`` over segments of ``gcd(steps)`` steps (one compiled loop body whatever
    the number of save times; unrolling a loop per save time multiplied the compile time),
    then the requested segments are picked.  Returns ``(final_state, observed)``.
    """
    seg = math.gcd(*steps)
    n_seg = steps[-1] // seg

    def body(s, _):
        s = jax.lax.fori_loop(0, seg, lambda _, x: step_fn(x), s)
        return s, observe(s)

    final, obs = jax.lax.scan(body, state, None, length=n_seg)
    pick = np.asarray(steps) // seg - 1
    return final, jax.tree_util.tree_map(lambda o: o[pick], obs)


# ---------------------------------------------------------------------------------------------- LBM


def lbm_channel(
    width: float = 1e-3,
    nodes: int = 16,
    viscosity: float = 1e-6,
    pressure_gradient: float = 8.0,
    density: float = 1000.0,
    reference_tau: float = 0.8,
    times=(0.025, 0.05, 0.1, 0.2),
    initial: dict | None = None,
) -> CurveModel:
    """Force-driven D2Q9 channel started from rest; curves = ``u_x(y)`` [m/s] at ``times`` [s].

    ``times`` must be whole multiples of the lattice time step ``dt`` (below; the defaults are 64, 128,
    256 and 512 steps): a time between steps is refused (the error names the nearest allowed times).

    Physical units: a channel of ``width`` [m] resolved by ``nodes`` fluid nodes
    (``dx = width / nodes``), water-like ``viscosity`` [m^2/s] and ``density`` [kg/m^3],
    driven by ``pressure_gradient`` [Pa/m].  The lattice time step is fixed by the
    *reference* viscosity (the truth of the synthetic target) at ``reference_tau``:
    ``dt = (tau - 1/2) / 3 dx^2 / nu``; a trial viscosity ``nu`` then runs at
    ``tau = 3 nu dt / dx^2 + 1/2`` on the same lattice and time grid.  The force
    density in lattice units is ``G dt^2 / (rho dx)`` (``lbm.units``).
    Parameters: ``viscosity`` (log), ``pressure_gradient`` (log).  Default start: 50% off
    (viscosity x1.5, pressure gradient x0.5).
    """
    from particlejax import lbm

    for name, value in (("width", width), ("viscosity", viscosity), ("pressure_gradient", pressure_gradient), ("density", density)):
        check_positive(name, value)
    check_integer("nodes", nodes, 4)
    if not reference_tau > 0.5:
        raise ParameterError(f"reference_tau must be in (0.5, inf); got {reference_tau}")
    dx = width / nodes
    dt = (reference_tau - 0.5) / 3.0 * dx * dx / viscosity
    times = _check_times(times)
    steps, snapped = _save_steps(times, dt)
    geo = lbm.make_geometry((nodes + 2, 1), walls=("bottom", "top"))
    template = lbm.make_params(reference_tau, body_force=(0.0, 0.0), collision="trt")
    y = (np.arange(nodes) + 0.5) * dx  # halfway bounce-back: first fluid node dx/2 from the wall
    names = [curve_name(t) for t in times]

    def curves(values):
        nu = jnp.asarray(values["viscosity"])
        grad_p = jnp.asarray(values["pressure_gradient"])
        dtype = jnp.result_type(nu, grad_p, jnp.zeros(()).dtype)
        tau = (3.0 * nu * (dt / dx**2) + 0.5).astype(dtype)
        force_lat = (grad_p * (dt * dt / (density * dx))).astype(dtype)
        params = replace(
            jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), template),
            tau=tau, body_force=jnp.stack([force_lat, jnp.zeros((), dtype)]),
        )
        state = lbm.init(geo, dtype=dtype)
        _, profiles = _profiles_at(lambda s: lbm.step(s, params), state, steps,
                                   lambda s: lbm.macroscopic(s, params)[1][1:-1, 0, 0] * (dx / dt))
        return {name: profiles[i] for i, name in enumerate(names)}

    truth = {"viscosity": float(viscosity), "pressure_gradient": float(pressure_gradient)}
    space = ParameterSpace([
        Parameter("viscosity", 0.0, math.inf, "log", "m^2/s"),
        Parameter("pressure_gradient", 0.0, math.inf, "log", "Pa/m"),
    ])
    start = space.point(_given(initial, {"viscosity": 1.5 * viscosity, "pressure_gradient": 0.5 * pressure_gradient}), "initial")
    units = {n: "m/s" for n in names}
    return CurveModel("lbm_channel", space, y, "y", "m", units, curves, truth, start,
                      setup={"dx": dx, "dt": dt, "steps": steps, "times": snapped, "width": width,
                             "density": density, "reference_tau": reference_tau, "nodes": nodes})


# ---------------------------------------------------------------------------------------------- SPH


def sph_channel(
    particles_across: int = 10,
    width: float = 1.0,
    viscosity: float = 0.1,
    v_max: float = 1.0,
    times=(0.25, 0.5, 1.0),
    dt_fraction: float = 0.2,
    initial: dict | None = None,
) -> CurveModel:
    """WCSPH start-up channel (``particlejax.sph.cases.poiseuille``); curves = row-mean ``v_x`` at ``times``.

    ``dt`` is chosen so that ``times[0]`` is a whole number of steps; the later times must be whole
    multiples of that ``dt`` too (e.g. multiples of ``times[0]``), else they are refused.

    Units of the SPH verification case (width 1, rho0 = 1, body force F = 8 nu v_max / H^2 from
    the *true* viscosity, c0 = 10 v_max).  The time step is fixed at ``dt_fraction * h / c0``
    (below the CFL limit 0.25 h / (c0 + |v|) for |v| < 0.25 c0 and below the viscous limit
    0.125 h^2 / nu for nu < ~5x the truth), so every trial viscosity runs on the same time grid
    (the step's ``min(dt, limits)`` keeps the given dt, and its derivative is that of dt: zero).
    Parameter: ``viscosity`` (log).  Default start: 50% off (x1.5).
    """
    from particlejax.sph import cases

    check_integer("particles_across", particles_across, 4)  # the SPH case's smallest resolvable channel
    for name, value in (("width", width), ("viscosity", viscosity), ("v_max", v_max), ("dt_fraction", dt_fraction)):
        check_positive(name, value)
    if dt_fraction >= 0.25:
        raise ParameterError(f"dt_fraction must be in (0, 0.25) (below the CFL number); got {dt_fraction}")
    state0, params0, force = cases.poiseuille(particles_across, width=width, nu=viscosity, v_max=v_max)
    cfg = state0.config
    c0 = float(params0.sound_speed)
    # the largest dt <= dt_fraction h / c0 that puts the first save time on the step grid (the later
    # ones must be on it too: whole multiples of dt, else refused by _save_steps)
    times = _check_times(times)
    dt = times[0] / math.ceil(times[0] / (dt_fraction * cfg.h / c0))
    params0 = replace(params0, dt=jnp.asarray(dt, params0.dt.dtype))
    steps, snapped = _save_steps(times, dt)
    nf = cfg.n_fluid
    origin = np.asarray(cfg.origin) if cfg.origin else np.zeros(cfg.dim)
    y0 = np.asarray(state0.position[:nf, 1]) + origin[1]
    dx = cfg.dx
    rows = np.round(y0 / dx - 0.5).astype(int)
    n_rows = int(rows.max()) + 1
    if not (np.all(rows >= 0) and np.all(np.bincount(rows, minlength=n_rows) > 0)):
        raise ParameterError("SPH channel: fluid particles are not on a row lattice (unexpected scene)")
    y = (np.arange(n_rows) + 0.5) * dx
    one_hot = np.zeros((n_rows, nf))
    one_hot[rows, np.arange(nf)] = 1.0
    one_hot /= one_hot.sum(1, keepdims=True)
    names = [curve_name(t) for t in times]

    from particlejax import sph

    def curves(values):
        nu = jnp.asarray(values["viscosity"])
        dtype = jnp.result_type(nu, jnp.zeros(()).dtype)
        params = jax.tree_util.tree_map(lambda a: jnp.asarray(a, dtype), params0)
        params = replace(params, viscosity=nu.astype(dtype))
        state = jax.tree_util.tree_map(lambda a: a.astype(dtype) if jnp.issubdtype(jnp.asarray(a).dtype, jnp.floating) else a, state0)
        # A fluid exactly at rest makes the CFL limit's |v|_max = sqrt(max v^2) = sqrt(0), whose forward-mode
        # derivative (dense zero tangent of the loop carry) is 0/0 = NaN: start from a 1e-9 v_max plug instead
        # (a change far below float32 resolution of the profiles).
        state = replace(state, velocity=state.velocity.at[:nf, 0].add(jnp.asarray(1e-9 * v_max, dtype)))
        avg = jnp.asarray(one_hot, dtype)
        final, (profiles, reached) = _profiles_at(lambda s: sph.step(s, params), state, steps,
                                                  lambda s: (avg @ s.velocity[:nf, 0], s.time))
        # a neighbour table that overflowed (sticky flag) dropped neighbours: NaN, not plausible wrong profiles
        profiles = jnp.where(final.overflowed(), jnp.nan, profiles)
        # the step takes min(dt, CFL, force, viscous limits): where a limit cut it (a viscosity above the
        # viscous limit, a fast flow at a low one) the saves fall before their times -- NaN, not profiles at
        # the wrong times (float32 time sums drift ~1e-5 relative over these runs)
        late = jnp.abs(reached - jnp.asarray(step_times, dtype)) > 1e-3 * jnp.asarray(step_times, dtype)
        profiles = jnp.where(late[:, None], jnp.nan, profiles)
        return {name: profiles[i] for i, name in enumerate(names)}

    step_times = np.asarray(steps, float) * dt
    viscous_max = cfg.viscous_factor * cfg.h**2 / dt  # the viscosity whose viscous limit is dt

    def check(values):
        nu = np.asarray(values["viscosity"], float)
        if np.any(nu > viscous_max):
            raise ParameterError(
                f"sph_channel: viscosity = {float(nu[np.argmax(nu > viscous_max)]):.4g} m^2/s would cut the time step "
                f"below dt = {dt:.4g} s (viscous limit {cfg.viscous_factor} h^2 / nu) and put the profiles at the wrong "
                f"times; allowed: viscosity <= {viscous_max:.4g} m^2/s here (a lower dt_fraction allows more)")

    truth = {"viscosity": float(viscosity)}
    space = ParameterSpace([Parameter("viscosity", 0.0, math.inf, "log", "m^2/s")])
    start = space.point(_given(initial, {"viscosity": 1.5 * viscosity}), "initial")
    return CurveModel("sph_channel", space, y, "y", "m", {n: "m/s" for n in names}, curves, truth, start,
                      setup={"dt": dt, "steps": steps, "times": snapped, "width": width, "force": float(force),
                             "particles_across": particles_across, "dx": dx, "n_particles": cfg.n_total,
                             "state": state0, "params": params0}, check=check)
