"""DEM scenes for calibration: each maps a dict of physical parameters to curves on fixed abscissae.

A :class:`CurveModel` bundles a parameter space, the abscissae of its output
and a pure, jittable, vmappable ``curves(values) -> {name: y}``; the
calibration, uncertainty and sweep code only ever sees that function.

* :func:`bouncing_sphere` -- one sphere dropped on a floor; the centre height
  ``z(t)``.  Parameters: ``restitution`` (the normal coefficient e, mapped to the
  damping ratio ``beta = -ln e / sqrt(pi^2 + ln^2 e)`` of the linear
  spring-dashpot, exact for ``particlejax.dem``'s ratio damping) and
  ``normal_stiffness`` (contact duration ``pi / omega``, penetration ``v / omega``).
* :func:`compression` -- a small 2D packing of polydisperse discs in a walled
  box, compressed by the top wall at constant speed (strain-controlled
  oedometric test).  Curves: axial stress ``sigma_yy`` (top-wall force / width)
  and lateral stress ``sigma_xx`` (right-wall force / height) against axial
  strain.  Parameters: ``normal_stiffness`` (with ``shear_stiffness =
  shear_ratio * normal_stiffness``), ``friction`` and ``normal_damping``.
  ``n_packings > 1`` vmaps the same test over several random packings and
  returns the ensemble mean curve (smoother loss, see docs/calibration.md).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Mapping

import jax
import jax.numpy as jnp
import numpy as np

from particlejax import dem
from particlejax.calibrate.batching import _scan_segments, batched_rollout, stack
from particlejax.calibrate.spaces import Parameter, ParameterSpace
from particlejax.core import ParameterError
from particlejax.core.validation import check_integer, check_positive, check_range
from particlejax.core.runner import advance, rollout
from particlejax.dem.step import wall_contacts


@dataclasses.dataclass(frozen=True, eq=False)
class CurveModel:
    """A calibratable simulation: ``curves(values)`` gives each output curve on ``x``."""

    name: str
    space: ParameterSpace
    x: np.ndarray
    x_name: str
    x_unit: str
    units: Mapping[str, str]
    curves: Callable[[Mapping[str, jax.Array]], dict[str, jax.Array]]
    truth: Mapping[str, float]
    initial: Mapping[str, float]
    setup: Mapping[str, object] = dataclasses.field(default_factory=dict)
    # values {name: (B,)} -> {curve: (B, len(x))}: the same curves for B parameter sets in one
    # program with one neighbour-list decision per step (particlejax.calibrate.batching);
    # use it instead of jax.vmap(curves), whose per-member rebuild branch becomes a select.
    batch_curves: Callable[[Mapping[str, jax.Array]], dict[str, jax.Array]] | None = None
    # host-side check of concrete values {name: (M,)} (every parameter of the space) that raises
    # ParameterError for points the scene cannot run; use check_values, which also fills in and checks names
    check: Callable[[Mapping[str, np.ndarray]], None] | None = None

    def check_values(self, values: Mapping[str, float]) -> None:
        """Refuse concrete parameter values (scalars, or equal-length arrays over points) that this scene
        cannot simulate: outside the space's closed bounds, or failing the scene's ``check`` (the DEM
        scenes: a stable time step, see :func:`_stable_time_step_check`; the bouncing sphere: no sinking
        through the floor, :func:`_floor_check`).  A parameter of the space that
        is not given takes its ``truth`` value, as in a sweep of some of the parameters."""
        unknown = sorted(set(values) - set(self.space.names))
        if unknown:
            raise ParameterError(f"{unknown} are not parameters of model {self.name!r} (allowed: {self.space.names})")
        given = {k: np.atleast_1d(np.asarray(v, dtype=float)) for k, v in values.items()}
        shape = np.broadcast_shapes(*(v.shape for v in given.values())) if given else (1,)
        full = {k: np.broadcast_to(given[k] if k in given else np.asarray(float(self.truth[k])), shape)
                for k in self.space.names}
        self.space.check(full, closed=True)
        if self.check is not None:
            self.check(full)

    def curves_batched(self, values: Mapping[str, jax.Array]) -> dict[str, jax.Array]:
        """``batch_curves`` when the scene has it, else ``jax.vmap(curves)``."""
        if self.batch_curves is not None:
            return self.batch_curves(values)
        return jax.vmap(self.curves)(values)


def restitution_to_damping_ratio(e):
    """Damping ratio beta of a linear spring-dashpot with restitution coefficient e (0 < e <= 1)."""
    log_e = jnp.log(e)
    return -log_e / jnp.sqrt(math.pi**2 + log_e**2)


def damping_ratio_to_restitution(beta):
    return jnp.exp(-math.pi * beta / jnp.sqrt(1.0 - beta**2))


def _refuse_points(scene: str, bad: np.ndarray, values: Mapping[str, np.ndarray], would: str,
                   detail: Callable[[int], str]) -> None:
    """Raise the ParameterError of a ``CurveModel.check``: how many points would ``would``, the first of them
    (every parameter's value) and ``detail(i)`` about it."""
    i = int(np.argmax(bad))
    point = ", ".join(f"{k} = {float(v[i]):.4g}" for k, v in values.items())
    raise ParameterError(f"{scene}: {int(bad.sum())} of {bad.size} parameter points would {would}, the first at {point}: "
                         f"{detail(i)}")


def _stable_time_step_check(scene: str, state, contact, dt: float):
    """A ``CurveModel.check`` refusing points whose contact makes the scene's ``dt`` unstable.

    The rule of :func:`particlejax.dem.init.check_time_step`: a linear contact needs
    ``dt <= LINEAR_DT_FRACTION * dem.critical_time_step`` (the damping of the point included).
    Inside a sweep or an optimiser the points are traced, so ``dem.run`` cannot see them; an
    unstable point would give finite nonsense (k_n = 1e9 in the bouncing sphere: a height of 7 m).
    """
    from particlejax.dem.init import LINEAR_DT_FRACTION

    limits = jax.jit(jax.vmap(lambda values: dem.critical_time_step(state, contact(values))))

    def check(values):
        crit = np.asarray(limits({k: jnp.asarray(v) for k, v in values.items()}), dtype=float)
        allowed = LINEAR_DT_FRACTION * crit
        bad = ~(dt <= allowed)
        if np.any(bad):
            _refuse_points(scene, bad, values, "run unstable", lambda i: (
                f"the scene's dt = {dt:g} s exceeds {LINEAR_DT_FRACTION} x its critical time step there "
                f"({LINEAR_DT_FRACTION} x {crit[i]:.4g} = {allowed[i]:.4g} s, dem.critical_time_step; allowed: "
                f"dt <= that); lower normal_stiffness, or build the scene with a smaller dt"))

    return check


def deepest_wall_overlap(mass, normal_stiffness, restitution, impact_speed, gravity):
    """Deepest overlap of a sphere hitting a plane at ``impact_speed`` under ``gravity`` (numpy, element-wise).

    The linear spring-dashpot with ratio damping (damping ratio ``zeta`` from the restitution, as
    :func:`restitution_to_damping_ratio`) and gravity pressing it in: with ``d_s = m g / k`` the static
    overlap, ``x = overlap - d_s`` obeys ``x'' + 2 zeta w x' + w^2 x = 0`` from ``x(0) = -d_s``, ``x'(0) = v``
    (``w = sqrt(k / m)``), so the overlap is deepest at the first zero of ``x'``,
    ``tan(w_d t) = v / (zeta w C + x0 w_d)`` with ``C = (v + zeta w x0) / w_d``, ``w_d = w sqrt(1 - zeta^2)``.
    """
    m, k, v, g = (np.asarray(a, float) for a in (mass, normal_stiffness, impact_speed, gravity))
    zeta = np.asarray(restitution_to_damping_ratio(np.asarray(restitution, float)), float)
    w = np.sqrt(k / m)
    w_d = w * np.sqrt(1.0 - zeta**2)
    x0 = -m * g / k
    c = (v + zeta * w * x0) / w_d
    t = np.arctan2(v, zeta * w * c + x0 * w_d) / w_d
    return -x0 + np.exp(-zeta * w * t) * (x0 * np.cos(w_d * t) + c * np.sin(w_d * t))


def _floor_check(mass: float, radius: float, drop_height: float, gravity: float):
    """A ``CurveModel.check`` refusing bouncing-sphere points whose sphere would sink past its radius into the
    floor: there the centre crosses the floor plane, and the curve is a spring's, not a bounce (k_n = 1e3 N/m:
    centre 0.09 m below the floor; k_n = 10 N/m: it settles 3.4 m below)."""
    speed = math.sqrt(2.0 * gravity * max(drop_height - radius, 0.0))  # impact speed (a start touching the floor: 0)
    # without damping the overlap is deepest: 1/2 k r^2 = m g r + 1/2 m v^2 gives a stiffness that always suffices
    always = mass * (2.0 * gravity * radius + speed**2) / radius**2

    def check(values):
        deepest = deepest_wall_overlap(mass, values["normal_stiffness"], values["restitution"], speed, gravity)
        bad = ~(deepest < radius)
        if np.any(bad):
            _refuse_points("bouncing_sphere", bad, values, "push the sphere through the floor", lambda i: (
                f"its deepest overlap {float(deepest[i]):.4g} m (linear spring-dashpot, impact at {speed:.3g} m/s) "
                f"reaches its radius {radius:g} m, where the centre crosses the floor plane; allowed: overlap < radius "
                f"(normal_stiffness > {always:.4g} N/m suffices at any restitution), or drop from lower"))

    return check


def _given(values, default):
    """``values``, or ``default`` where it is None (only then: an explicit ``{}`` or ``0`` is refused by
    ``ParameterSpace.point``, not replaced by the default)."""
    return default if values is None else values


def _checks(*checks):
    """One ``CurveModel.check`` running ``checks`` in turn."""
    def check(values):
        for c in checks:
            c(values)
    return check


def _linear(template: dem.LinearContact, **values) -> dem.LinearContact:
    """``template`` with traced values substituted (no validation: values may be tracers)."""
    return dataclasses.replace(template, **{k: jnp.asarray(v, template.normal_stiffness.dtype) for k, v in values.items()})


# ---------------------------------------------------------------------------- bouncing sphere
def bouncing_sphere(*, duration: float = 1.0, dt: float = 5e-4, save_every: int = 4, drop_height: float = 0.5,
                    radius: float = 0.1, density: float = 1000.0, truth=None, initial=None) -> CurveModel:
    """A sphere of ``radius`` dropped from centre height ``drop_height`` onto the plane z = 0 (g = 9.81 m/s^2)."""
    check_positive("dt", dt)
    check_positive("duration", duration)
    check_integer("save_every", save_every, 1)
    check_positive("radius", radius)
    # the centre at or below the floor plane: the error named the box dem.init was given
    check_range("drop_height", drop_height, radius, None)
    n_steps = int(round(duration / dt))
    n_steps -= n_steps % save_every
    if n_steps < save_every:
        raise ParameterError(f"duration must be at least save_every * dt = {save_every * dt:g} s; got {duration:g}")
    space = ParameterSpace([
        Parameter("restitution", 0.05, 0.995, "logit", ""),
        Parameter("normal_stiffness", 0.0, math.inf, "log", "N/m"),
    ])
    # None only is the default: `truth or ...` silently replaced an explicit {} (or 0) by it; space.point refuses those
    truth = space.point(_given(truth, {"restitution": 0.7, "normal_stiffness": 2e4}), "truth")
    initial = space.point(_given(initial, {"restitution": 0.35, "normal_stiffness": 3e4}), "initial")
    template = dem.LinearContact.create(normal_stiffness=truth["normal_stiffness"], normal_damping=0.1, gravity=(0.0, 0.0, -9.81))
    walls = dem.make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    # dt checked against the stiffest contact the space may reach in practice (10x the truth)
    stiff = dem.LinearContact.create(normal_stiffness=10 * truth["normal_stiffness"], gravity=(0.0, 0.0, -9.81))
    state = dem.init([[0.0, 0.0, drop_height]], radius, stiff, dt=dt, density=density, walls=walls,
                     box=(4 * radius, 4 * radius, drop_height + 2 * radius), origin=(-2 * radius, -2 * radius, 0.0))
    state = dataclasses.replace(state)  # same state object for every call: one compiled program
    x = np.arange(n_steps // save_every + 1) * save_every * dt

    def contact(values):
        return _linear(template, normal_stiffness=values["normal_stiffness"],
                       normal_damping=restitution_to_damping_ratio(values["restitution"]))

    def curves(values):
        out = rollout(dem.step, state, contact(values), n_steps, save_every=save_every)
        z = jnp.concatenate([state.position[:1, 2], out.frames["position"][:, 0, 2]])
        return {"height": z}

    def batch_curves(values):
        # One sphere: dem.step keeps no neighbour list for it, so there is no per-member rebuild branch for
        # batching.batched_rollout to share, and a plain vmap of the single run is faster (it also leaves the
        # unbatched state unstacked): 64 runs of 1000 steps in 0.4 ms against 1.4 ms, 1 core.
        return jax.vmap(curves)(values)

    return CurveModel("bouncing_sphere", space, x, "time", "s", {"height": "m"}, curves, truth, initial,
                      {"n_steps": n_steps, "dt": dt, "save_every": save_every, "radius": radius, "density": density,
                       "drop_height": drop_height, "state": state, "template": template}, batch_curves,
                      _checks(_stable_time_step_check("bouncing_sphere", state, contact, dt),
                              _floor_check(float(state.mass[0]), radius, drop_height, -float(template.gravity[2]))))


# ---------------------------------------------------------------------------- compression test
def observed_rollout(step, state, params, n_steps: int, save_every: int, observe, *, drive=None, drive_values=None):
    """Like :func:`particlejax.core.runner.rollout` but records ``observe(state, params)`` every ``save_every`` steps.

    Each segment is wrapped in ``jax.checkpoint`` (memory ~ number of frames in reverse mode).
    ``drive(state, value)`` with ``drive_values`` (one row per segment, ``n_steps // save_every``
    rows) sets up each segment before it runs, e.g. a wall speed that changes between the
    stages of a test: one scan then holds every stage, so the compiled program holds one copy of
    the step (a scan per stage compiles one per stage, and the gradient's three per stage).
    """
    @jax.checkpoint
    def segment(s, p):
        s = advance(step, s, p, save_every)  # the step's fused path where it has one (dem.step, native)
        return s, observe(s, p)

    return _scan_segments(segment, state, params, n_steps, save_every, drive, drive_values)


def wall_pushes(state, params) -> jax.Array:
    """Force with which the particles push each wall along its normal, (W,) (> 0 in compression).

    ``wall_contacts`` gives the wall forces on the particles; the push on wall w
    is ``sum_i f_iw . n_w`` (the reaction, -f, projected on the outward
    direction -n_w).  One call per wall so the force includes damping and friction exactly.
    """
    walls = state.walls
    pushes = []
    for w in range(walls.count):
        sub = dataclasses.replace(walls, point=walls.point[w:w + 1], normal=walls.normal[w:w + 1], velocity=walls.velocity[w:w + 1])
        shear = None if state.wall_shear is None else state.wall_shear[:, :, w:w + 1]
        s = dataclasses.replace(state, walls=sub, wall_shear=shear)
        f, _, _ = wall_contacts(s, params, shear)  # (dim, N) on the particles
        pushes.append(jnp.sum(f, axis=1) @ walls.normal[w])
    return jnp.stack(pushes)


def wall_stress(state, params) -> jax.Array:
    """(sigma_xx, sigma_yy) of the 2D box of :func:`compression` (walls: left, right, bottom, top), force per length."""
    push = wall_pushes(state, params)
    width = state.walls.point[1, 0] - state.walls.point[0, 0]
    height = state.walls.point[3, 1] - state.walls.point[2, 1]
    return jnp.stack([0.5 * (push[0] + push[1]) / height, 0.5 * (push[2] + push[3]) / width])


def _packing(n_side: int, seed: int, r_mean: float, polydispersity: float, radius_seed: int | None = None):
    """Polydisperse discs on a jittered triangular lattice (rows offset by half a spacing), not touching.

    The radii are drawn with ``radius_seed`` (default ``seed``), the jitter with ``seed``: the
    packings of an ensemble share one size distribution (so one neighbour-list configuration).
    Returns (position, radius, width, height) of the box that holds them.
    """
    rng = np.random.default_rng(seed)
    n = n_side * n_side
    radius = r_mean * (1.0 + polydispersity * rng.uniform(-1.0, 1.0, n))
    if radius_seed is not None and radius_seed != seed:
        radius = r_mean * (1.0 + polydispersity * np.random.default_rng(radius_seed).uniform(-1.0, 1.0, n))
    spacing = 2.0 * r_mean * (1.0 + polydispersity) * 1.01
    rows = spacing * math.sqrt(3.0) / 2.0
    i, j = np.meshgrid(np.arange(n_side), np.arange(n_side), indexing="xy")
    x = (i + 0.5 + 0.5 * (j % 2)) * spacing
    y = r_mean * (1.0 + polydispersity) + j * rows
    position = np.stack([x.ravel(), y.ravel()], -1)
    position += 0.4 * (spacing - 2 * radius[:, None]) * rng.uniform(-1.0, 1.0, (n, 2))
    width = (n_side + 0.5) * spacing
    height = float(np.max(position[:, 1] + radius)) + 0.01 * spacing
    return position, radius, width, height


def _stack_states(states):
    leaves0, treedef = jax.tree_util.tree_flatten(states[0])
    stacked = []
    for s in states:
        leaves, td = jax.tree_util.tree_flatten(s)
        if td != treedef or any(np.shape(a) != np.shape(b) for a, b in zip(leaves, leaves0)):
            raise ParameterError("packings of an ensemble must have identical structure and shapes "
                                 "(neighbour capacity); use a larger capacity_multiplier")
        stacked.append(leaves)
    return jax.tree_util.tree_unflatten(treedef, [jnp.stack(ls) for ls in zip(*stacked)])


@functools.lru_cache(maxsize=16)
def _prepare(n_side: int, seed: int, r_mean: float, poly: float, stiffness: float, dt: float, pressure: float,
             radius_seed: int | None = None):
    """A jammed sample: compress a loose lattice with a frictionless, strongly damped contact until the
    axial wall stress reaches ``pressure``, then let it settle.  Returns (position, radius, width, height)."""
    from particlejax.core.runner import run

    position, radius, width, height = _packing(n_side, seed, r_mean, poly, radius_seed)
    prep = dem.LinearContact.create(normal_stiffness=stiffness, normal_damping=0.7, gravity=(0.0, 0.0))
    speed = 0.05 * width
    walls = dem.make_walls([[0.0, 0.0], [width, 0.0], [0.0, 0.0], [0.0, height]],
                           [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]],
                           [[0.0, 0.0], [0.0, 0.0], [0.0, 0.0], [0.0, -speed]])
    state = dem.init(position, radius, prep, dt=dt, density=1.0, walls=walls, box=(width, height), origin=(0.0, 0.0),
                     rotation=False, friction=False, capacity_multiplier=3.0)
    stress = jax.jit(wall_stress)
    for _ in range(400):
        state = run(dem.step, state, prep, int(state.step_count) + 100, save_every=100, keep_frames=False, progress=False).state
        if float(stress(state, prep)[1]) >= pressure:
            break
    else:  # pragma: no cover - the lattice always jams well before this
        raise ParameterError("sample preparation did not reach the confining pressure")
    state = dataclasses.replace(state, walls=dataclasses.replace(state.walls, velocity=jnp.zeros_like(state.walls.velocity)))
    state = run(dem.step, state, prep, int(state.step_count) + 1000, save_every=100, keep_frames=False, progress=False).state
    top = float(state.walls.point[3, 1])
    position = np.asarray(state.position)
    position.setflags(write=False)
    radius.setflags(write=False)
    return position, radius, width, top


def compression(*, n_side: int = 4, n_packings: int = 1, seed: int = 0, strain: float = 0.02, unload: float = 0.5,
                load_time: float = 0.8, dt: float = 2e-3, save_every: int = 10, shear_ratio: float = 0.5,
                pressure: float = 5.0, truth=None, initial=None, n_points: int = 40, capacity_multiplier: float = 3.0,
                min_neighbours: int | None = None) -> CurveModel:
    """Strain-controlled load-unload test of ``n_side**2`` polydisperse discs (mean radius 0.5, density 1) in a walled box.

    Preparation (fixed, not calibrated): a jittered triangular lattice is
    compressed by the top wall with a frictionless, strongly damped contact of
    the reference stiffness to the axial stress ``pressure`` and settled.  Test:
    the top wall moves down at constant speed to the axial strain ``strain``
    in ``load_time``, then back up by ``unload * strain`` at the same speed.  No
    gravity; the walls have the particles' contact law.  Curves (on the time
    axis, ``x``): axial stress ``sigma_yy`` and lateral stress ``sigma_xx``
    (force per unit length, 2D); ``setup["strain"]`` is the axial strain at ``x``.
    With ``n_packings > 1`` the test runs (vmapped) on that many packings
    (seeds ``seed ... seed + n_packings - 1``) and the curves are ensemble means.
    Each packing starts under its own top wall at its prepared height
    (``setup["heights"]``); all top walls then travel the same distance, and
    ``setup["height"]`` (their mean) converts it to the strain.

    ``capacity_multiplier`` and ``min_neighbours`` size the neighbour table as in
    :func:`particlejax.dem.init`; inside the compiled curves it cannot grow.  A run
    whose table overflowed would miss contacts, so its curves are NaN (never
    plausible but wrong numbers); the optimisers and the sweep report NaN results
    with this cause.  A host callback that raised instead would cost ~0.1-0.7 ms
    per call (1 core), 10-40 % of a small test's forward, for an overflow that a
    2D jammed sample (at most ~8 listed partners per disc) does not reach at the defaults.
    """
    check_integer("n_side", n_side, 2)
    check_integer("n_packings", n_packings, 1)
    check_integer("save_every", save_every, 1)
    check_integer("n_points", n_points, 2)
    check_range("strain", strain, 0.0, 1.0, low_inclusive=False, high_inclusive=False)
    check_range("unload (fraction of the strain taken back)", unload, 0.0, 1.0, low_inclusive=False)
    for name, value in (("load_time", load_time), ("dt", dt), ("pressure", pressure)):
        check_positive(name, value)
    # friction is always a parameter here: without a shear spring (k_s = 0) it had no effect and a zero gradient
    check_range("shear_ratio", shear_ratio, 0.0, low_inclusive=False)
    check_range("capacity_multiplier", capacity_multiplier, 1.0)
    space = ParameterSpace([
        Parameter("normal_stiffness", 0.0, math.inf, "log", "N/m"),
        Parameter("friction", 0.0, 2.0, "logit", ""),
        Parameter("normal_damping", 0.0, 1.0, "logit", ""),
    ])
    truth = space.point(_given(truth, {"normal_stiffness": 2e3, "friction": 0.4, "normal_damping": 0.3}), "truth")
    initial = space.point(_given(initial, {"normal_stiffness": 3e3, "friction": 0.2, "normal_damping": 0.45}), "initial")
    r_mean, poly = 0.5, 0.1
    ref = dem.LinearContact.create(normal_stiffness=truth["normal_stiffness"], shear_stiffness=shear_ratio * truth["normal_stiffness"],
                                   normal_damping=truth["normal_damping"], friction=truth["friction"], gravity=(0.0, 0.0))
    # dt is checked against a contact 5x stiffer than the truth (the optimiser may wander)
    stiff = dem.LinearContact.create(normal_stiffness=5 * truth["normal_stiffness"], friction=truth["friction"], gravity=(0.0, 0.0))
    samples = []
    for p in range(n_packings):
        position, radius, width, top = _prepare(n_side, seed + p, r_mean, poly, truth["normal_stiffness"], dt, pressure,
                                                radius_seed=seed)
        samples.append((position, radius, top))
    # each packing starts under its own top wall, where its preparation left it: one shared wall (packing 0's
    # height) squeezed or released the others before the test (sigma_yy 3.5 -> 5.0 and 5.5 -> 3.2 at the start)
    heights = [top for _, _, top in samples]
    height = float(np.mean(heights))  # of the strain axis; the packings' heights differ by a fraction of a percent
    grid_height = max(heights) * 1.05  # the neighbour grid (static config) is shared by the stacked ensemble

    def build(position, radius, top, **capacity):
        walls = dem.make_walls([[0.0, 0.0], [width, 0.0], [0.0, 0.0], [0.0, top]],
                               [[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]])
        return dem.init(position, radius, stiff, dt=dt, density=1.0, walls=walls, box=(width, grid_height),
                        origin=(0.0, 0.0), rotation=True, friction=True, max_initial_overlap=0.2, **capacity)

    states = [build(*sample, capacity_multiplier=capacity_multiplier, min_neighbours=min_neighbours) for sample in samples]
    if n_packings > 1:  # one neighbour-table width for the ensemble (the widest packing's)
        width_max = max(int(s.neighbors.idx.shape[1]) for s in states)
        states = [build(*sample, capacity_multiplier=1.0, min_neighbours=width_max) for sample in samples]
    speed = strain * height / load_time
    n_load = int(math.ceil(load_time / dt / save_every)) * save_every
    n_unload = int(math.ceil(unload * load_time / dt / save_every)) * save_every
    t_frames = np.arange(1, (n_load + n_unload) // save_every + 1) * save_every * dt
    x = np.linspace(t_frames[0], t_frames[-1], n_points)
    travel = np.where(x <= n_load * dt, speed * x, speed * (2 * n_load * dt - x))
    ensemble = _stack_states(states) if n_packings > 1 else states[0]

    # the top wall's speed in each segment: down while loading, up while unloading
    wall_speeds = np.concatenate([np.full(n_load // save_every, -speed), np.full(n_unload // save_every, speed)])

    def with_wall_speed(state, v):
        vel = jnp.zeros_like(state.walls.velocity).at[..., 3, 1].set(v)
        return dataclasses.replace(state, walls=dataclasses.replace(state.walls, velocity=vel))

    def one(state, params):
        # loading and unloading in one scan (the wall speed set per segment): one copy of the step to compile
        state, stress = observed_rollout(dem.step, state, params, n_load + n_unload, save_every, wall_stress,
                                         drive=with_wall_speed, drive_values=wall_speeds)
        # the flag is sticky (any step of either stage); a table that overflowed dropped contacts: no curve
        return jnp.where(state.overflowed(), jnp.nan, stress)  # (frames, 2): sigma_xx, sigma_yy

    def many(states, params):  # stacked states and params (K,): one neighbour decision for all K runs
        states, stress = batched_rollout(dem.step, states, params, n_load + n_unload, save_every, wall_stress,
                                         drive=with_wall_speed, drive_values=wall_speeds)  # (K, frames, 2)
        return jnp.where(states.overflowed()[:, None, None], jnp.nan, stress)

    def contact(values):
        return _linear(ref, normal_stiffness=values["normal_stiffness"],
                       shear_stiffness=shear_ratio * values["normal_stiffness"],
                       friction=values["friction"], normal_damping=values["normal_damping"])

    def to_curves(stress):
        return {"axial_stress": jnp.interp(x, t_frames, stress[:, 1]),
                "lateral_stress": jnp.interp(x, t_frames, stress[:, 0])}

    def curves(values):
        params = contact(values)
        if n_packings > 1:
            stress = jnp.mean(many(ensemble, stack(params, n_packings)), axis=0)
        else:
            stress = one(ensemble, params)
        return to_curves(stress)

    def batch_curves(values):
        params = jax.vmap(contact)(values)
        b = jnp.shape(values["normal_stiffness"])[0]
        if n_packings > 1:  # (B * P,) runs: parameter set major, packing minor
            states = jax.tree_util.tree_map(lambda a: jnp.tile(a, (b,) + (1,) * (a.ndim - 1)), ensemble)
            params = jax.tree_util.tree_map(lambda a: jnp.repeat(a, n_packings, axis=0), params)
            stress = many(states, params)
            stress = jnp.mean(stress.reshape((b, n_packings) + stress.shape[1:]), axis=1)
        else:
            stress = many(stack(ensemble, b), params)
        return jax.vmap(to_curves)(stress)

    return CurveModel("compression", space, x, "time", "s", {"axial_stress": "N/m", "lateral_stress": "N/m"},
                      curves, truth, initial,
                      {"n_steps": n_load + n_unload, "dt": dt, "save_every": save_every, "n_side": n_side,
                       "n_packings": n_packings, "width": width, "height": height, "heights": heights, "wall_speed": speed,
                       "strain": travel / height, "state": ensemble, "template": ref, "shear_ratio": shear_ratio,
                       "seed": seed, "n_load": n_load, "n_unload": n_unload}, batch_curves,
                      _stable_time_step_check("compression", ensemble, contact, dt))


def params_for(model: CurveModel, values: Mapping[str, float]) -> dem.LinearContact:
    """The ``dem.LinearContact`` that ``model.curves(values)`` simulates (validated; for runs and trajectories).

    A parameter of the model that is not given takes its ``truth`` value, as in :meth:`CurveModel.check_values`."""
    unknown = sorted(set(values) - set(model.space.names))
    if unknown:
        raise ParameterError(f"{unknown} are not parameters of model {model.name!r} (allowed: {model.space.names})")
    values = {**model.truth, **values}  # a partial dict raised a bare KeyError
    t = model.setup["template"]
    if model.name == "bouncing_sphere":
        # e > 1 was refused under the name of the damping it maps to (normal_damping < 0)
        check_range("restitution", float(values["restitution"]), 0.0, 1.0, low_inclusive=False)
        beta = float(restitution_to_damping_ratio(jnp.asarray(values["restitution"])))
        return dem.LinearContact.create(normal_stiffness=float(values["normal_stiffness"]), normal_damping=beta, gravity=np.asarray(t.gravity))
    if model.name == "compression":
        k = float(values["normal_stiffness"])
        return dem.LinearContact.create(normal_stiffness=k, shear_stiffness=model.setup["shear_ratio"] * k,
                                        normal_damping=float(values["normal_damping"]), friction=float(values["friction"]),
                                        gravity=np.asarray(t.gravity))
    raise ParameterError(f"no DEM parameters for model {model.name!r}")


MODELS = {"bouncing_sphere": bouncing_sphere, "compression": compression}
