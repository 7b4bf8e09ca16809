"""DEM verification cases against analytical solutions (``particlejax verify dem``).

Each case returns :class:`~particlejax.core.verify.Row` objects; the tests run
every case at ``size="small"``.  Tolerances and why:

* linear spring-dashpot restitution e = exp(-pi zeta / sqrt(1 - zeta^2)) within
  0.5% at 100 steps per contact: the leapfrog scheme with the velocity
  predictor is second order in the contact, and the remaining error is the
  O(zeta omega dt) impulse of the dashpot force that switches off between two
  steps (LAMMPS shows the same: 0.22% at 72 steps for zeta = 0.03);
* contact duration pi / omega_d within 1.5% (one step in 100 is 1%);
* Hertz peak force, maximum overlap, contact time within 1% at ~400 steps per contact;
* oblique impact in gross sliding: impulse theory is exact while the contact
  slides, so 1% covers the discretisation;
* incline: the rolling case carries small stick-slip oscillations of the shear
  spring, the sliding case is exact; 1% for both;
* forces with neighbour lists equal all-pairs forces to float32 round-off (1e-5);
* mesh incline: a tilted tessellated plane (triangles of one radius) under vertical
  gravity; the sphere rolls across edges and vertices: exactly one contact at
  every step (no tolerance), normal force m g cos(theta) to 1e-4 (float32
  resolution of the averaged overlap), acceleration 5/7 g sin(theta) to 1% as
  for the plane incline.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core.runner import run
from particlejax.core.verify import Case, Row
from particlejax.dem.init import init, make_walls
from particlejax.dem.params import HertzMindlin, LinearContact
from particlejax.dem.step import energy, forces, step

METHOD = "dem"


def head_on_restitution(size: str = "full") -> list[Row]:
    """Two equal spheres, linear spring-dashpot: restitution and contact duration."""
    rows = []
    mass, radius, k_n = 1.0, 0.5, 1.0e4
    density = mass / (4.0 / 3.0 * math.pi * radius**3)
    steps_per_contact = 100
    for zeta in (0.0, 0.05, 0.2, 0.5):
        omega_d = math.sqrt(k_n / (0.5 * mass) * (1.0 - zeta**2))
        t_contact = math.pi / omega_d
        dt = t_contact / steps_per_contact
        params = LinearContact.create(normal_stiffness=k_n, normal_damping=zeta)
        state = init([[0.0, 0.0, 0.0], [2 * radius + 1e-9, 0.0, 0.0]], radius, params, dt=dt, density=density,
                     velocity=[[1.0, 0.0, 0.0], [-1.0, 0.0, 0.0]])
        result = run(step, state, params, 2 * steps_per_contact, save_every=1, frames_per_chunk=2 * steps_per_contact)
        x = result.frames["position"][:, :, 0]
        in_contact = (x[:, 1] - x[:, 0]) < 2 * radius
        duration = float(np.sum(in_contact)) * dt
        v = np.asarray(result.state.velocity)
        e = (v[1, 0] - v[0, 0]) / 2.0
        e_ref = math.exp(-math.pi * zeta / math.sqrt(1.0 - zeta**2))
        src = "linear spring-dashpot: e = exp(-pi zeta/sqrt(1-zeta^2)), t_c = pi/omega_d"
        rows.append(Row.compare(METHOD, f"restitution zeta={zeta}", "e", e_ref, e, 5e-3, src))
        rows.append(Row.compare(METHOD, f"restitution zeta={zeta}", "contact time", t_contact, duration, 1.5e-2, src))
    return rows


def _hertz_reference(e_star, r_star, m_star, v):
    overlap = (15.0 * m_star * v**2 / (16.0 * e_star * math.sqrt(r_star))) ** 0.4
    force = 4.0 / 3.0 * e_star * math.sqrt(r_star) * overlap**1.5
    # t_c = 2 (d_max / v) * int_0^1 dx / sqrt(1 - x^(5/2)) = 2.9432 d_max / v
    return overlap, force, 2.94328 * overlap / v


def hertz_impact(size: str = "full") -> list[Row]:
    """Elastic Hertz impact of two spheres and of a sphere on a wall (glass-like, SI units)."""
    rows = []
    g_mod, nu, radius, density, v = 2.0e10, 0.25, 0.005, 2500.0, 1.0
    e_star = g_mod / (1.0 - nu)
    mass = density * 4.0 / 3.0 * math.pi * radius**3
    params = HertzMindlin.create(shear_modulus=g_mod, poisson_ratio=nu)
    steps = 400
    for case, m_star, r_star in (("sphere-sphere", mass / 2, radius / 2), ("sphere-wall", mass, radius)):
        v_rel = 2 * v if case == "sphere-sphere" else v
        overlap_ref, force_ref, time_ref = _hertz_reference(e_star, r_star, m_star, v_rel)
        dt = time_ref / steps
        if case == "sphere-sphere":
            state = init([[0.0, 0.0, 0.0], [2 * radius + 1e-12, 0.0, 0.0]], radius, params, dt=dt, density=density,
                         velocity=[[v, 0.0, 0.0], [-v, 0.0, 0.0]])
        else:
            walls = make_walls([[0.0, 0.0, 0.0]], [[1.0, 0.0, 0.0]])
            state = init([[radius + 1e-12, 0.0, 0.0]], radius, params, dt=dt, density=density,
                         velocity=[[-v, 0.0, 0.0]], walls=walls)
        result = run(step, state, params, 2 * steps, save_every=1, frames_per_chunk=2 * steps)
        x = result.frames["position"][:, :, 0].astype(float)
        gap = x[:, 1] - x[:, 0] - 2 * radius if case == "sphere-sphere" else x[:, 0] - radius
        overlap = np.maximum(-gap, 0.0)
        # the code's own contact force, from the leapfrog velocity change m (v_{n+1/2} - v_{n-1/2}) / dt of the
        # particle pushed along +x (the Hertz formula applied to the measured overlap could only repeat that row)
        pushed = 1 if case == "sphere-sphere" else 0
        v_x = result.frames["velocity"][:, pushed, 0].astype(float)
        force = float(state.mass[pushed]) * np.diff(v_x) / dt
        duration = float(np.sum(overlap > 0)) * dt
        src = "Hertz theory (Johnson 1985): d_max = (15 m* v^2 / (16 E* sqrt R*))^(2/5), t_c = 2.943 d_max / v"
        rows.append(Row.compare(METHOD, f"hertz {case}", "max overlap", overlap_ref, overlap.max(), 1e-2, src))
        rows.append(Row.compare(METHOD, f"hertz {case}", "peak force", force_ref, force.max(), 1e-2, src))
        rows.append(Row.compare(METHOD, f"hertz {case}", "contact time", time_ref, duration, 1e-2, src))
    return rows


def oblique_impact(size: str = "full") -> list[Row]:
    """Sphere hitting a wall obliquely in gross sliding: v_t' = v_t - mu (1+e) v_n, w' = 5 mu (1+e) v_n / (2R)."""
    radius, density, k_n, mu = 0.5, 1.0, 1.0e4, 0.1
    mass = density * 4.0 / 3.0 * math.pi * radius**3
    v_n, v_t = 1.0, 2.0  # v_t > 3.5 mu (1 + e) v_n: sliding throughout
    params = LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, friction=mu)
    t_contact = math.pi / math.sqrt(k_n / mass)
    dt = t_contact / 200
    walls = make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
    state = init([[0.0, 0.0, radius + 1e-9]], radius, params, dt=dt, density=density,
                 velocity=[[v_t, 0.0, -v_n]], walls=walls)
    result = run(step, state, params, 400, save_every=400)
    v = np.asarray(result.state.velocity)[0]
    w = np.asarray(result.state.angular_velocity)[0]
    e = v[2] / v_n
    src = "rigid-body impulse theory, gross sliding (e.g. Maw, Barber & Fawcett 1976)"
    rows = [Row.compare(METHOD, "oblique impact", "restitution (elastic)", 1.0, e, 1e-3, src)]
    rows.append(Row.compare(METHOD, "oblique impact", "tangential rebound velocity", v_t - mu * (1 + e) * v_n, v[0], 1e-2, src))
    # Friction on the bottom of the sphere points along -x: it spins the sphere about +y.
    rows.append(Row.compare(METHOD, "oblique impact", "spin", 5 * mu * (1 + e) * v_n / (2 * radius), w[1], 1e-2, src))
    return rows


def incline(size: str = "full") -> list[Row]:
    """Sphere on an incline: rolling a = 5/7 g sin(theta) when tan(theta) <= 3.5 mu, else sliding."""
    rows = []
    radius, density, k_n, g = 0.01, 2500.0, 1.0e5, 9.81
    mass = density * 4.0 / 3.0 * math.pi * radius**3
    duration = 0.2 if size == "full" else 0.1
    for theta_deg, mu, regime in ((20.0, 0.5, "rolling"), (30.0, 0.1, "sliding")):
        theta = math.radians(theta_deg)
        gravity = (g * math.sin(theta), 0.0, -g * math.cos(theta))  # incline = the z = 0 plane, tilted gravity
        params = LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                      shear_damping=0.0, friction=mu, gravity=gravity)
        settle = mass * g * math.cos(theta) / k_n
        dt = 0.05 * math.pi * math.sqrt(mass / k_n)
        n_steps = int(round(duration / dt / 100)) * 100
        walls = make_walls([[0.0, 0.0, 0.0]], [[0.0, 0.0, 1.0]])
        state = init([[0.0, 0.0, radius - settle]], radius, params, dt=dt, density=density, walls=walls)
        result = run(step, state, params, n_steps, save_every=100)
        t = result.times
        vx = result.frames["velocity"][:, 0, 0].astype(float)
        half = len(t) // 3
        slope = np.polyfit(t[half:], vx[half:], 1)[0]  # after the normal oscillation has died out
        ref = 5.0 / 7.0 * g * math.sin(theta) if regime == "rolling" else g * (math.sin(theta) - mu * math.cos(theta))
        src = "rigid sphere on an incline: rolling 5/7 g sin(theta), sliding g (sin(theta) - mu cos(theta))"
        rows.append(Row.compare(METHOD, f"incline {regime} theta={theta_deg:g}", "acceleration", ref, slope, 1e-2, src))
    return rows


def random_packing(n: int, box: float, dim: int, seed: int, r_min: float, r_max: float, min_gap: float = 0.98,
                   periodic: bool = False):
    """Random polydisperse particles, centre distances >= ``min_gap`` times the radius sum (rejection sampling).

    With ``periodic`` the particles fill [0, box) and distances use the minimum image,
    so contacts across the boundary occur."""
    rng = np.random.default_rng(seed)
    pos, rad = [], []
    tries = 0
    while len(pos) < n and tries < 200 * n:
        tries += 1
        r = rng.uniform(r_min, r_max)
        x = rng.uniform(0.0, box, dim) if periodic else rng.uniform(r, box - r, dim)
        def dist(p):
            d = x - p
            return np.linalg.norm(d - box * np.round(d / box) if periodic else d)
        if all(dist(p) > min_gap * (r + q) for p, q in zip(pos, rad)):
            pos.append(x)
            rad.append(r)
    return np.array(pos), np.array(rad)


def neighbour_vs_brute_force(size: str = "full") -> list[Row]:
    """Contact forces with the neighbour list equal the all-pairs forces (periodic and free)."""
    from particlejax.dem.state import remap_history

    rows = []
    n = 200 if size == "full" else 60
    box = 4.0 if size == "full" else 2.8
    r_min, r_max, min_gap = 0.2, 0.4, 0.9
    # the packing's overlaps reach (1 - min_gap) (r_i + r_j), i.e. up to (1 - min_gap) (1 + r_max / r_min) = 30 % of
    # the smaller radius: the init guard is set to that bound (at 25 % the full-size packing was refused: 26.4 %)
    max_overlap = (1.0 - min_gap) * (1.0 + r_max / r_min)
    for periodic in (False, True):
        pos, rad = random_packing(n, box, 3, seed=3, r_min=r_min, r_max=r_max, min_gap=min_gap, periodic=periodic)
        params = LinearContact.create(normal_stiffness=1e3, shear_stiffness=300.0, normal_damping=0.1, friction=0.5)
        vel = np.random.default_rng(1).normal(size=pos.shape)
        state = init(pos, rad, params, dt=1e-4, velocity=vel, box=box if periodic else None, periodic=periodic,
                     max_initial_overlap=max_overlap)
        # jitted: op by op the step and the two force evaluations compiled ~180 tiny programs (~50 s on 2 cores)
        state = jax.jit(step)(state, params)  # builds some shear history
        f_list, t_list, _, _ = jax.jit(forces)(state, params)
        n_p = state.n_particles
        all_pairs = jnp.asarray([[j for j in range(n_p) if j != i] for i in range(n_p)], dtype=jnp.int32)
        # The same contacts through an all-pairs table, history carried over by neighbour id.
        brute = dataclasses.replace(
            state,
            neighbors=dataclasses.replace(state.neighbors, idx=all_pairs, max_occupancy=n_p - 1),
            shear=remap_history(state.shear, state.neighbors.idx, all_pairs),
        )
        f_all, t_all, _, _ = jax.jit(forces)(brute, params)
        contacts = int(np.sum(np.any(np.asarray(state.shear) != 0, axis=0))) // 2
        label = "periodic" if periodic else "free"
        case = f"neighbour list vs all pairs ({label})"
        src = "all-pairs evaluation of the same contact law"
        for name, a, b in (("force", f_list, f_all), ("moment", t_list, t_all)):
            a, b = np.asarray(a), np.asarray(b)
            rows.append(Row.compare(METHOD, case, f"max {name} difference", 0.0, float(np.max(np.abs(a - b))), 1e-5, src,
                                    scale=float(np.max(np.abs(b)))))
        # Guard: the comparison means something only if there are many contacts.
        rows.append(Row.at_least(METHOD, case, "contacts (guard: >= N/3)", n_p / 3, contacts, "a comparison without contacts proves nothing"))
    return rows


def conservation(size: str = "full") -> list[Row]:
    """Zero damping and friction: total energy drift and momentum conservation in a periodic gas of spheres."""
    from particlejax.core.precision import precision

    rows = []
    n = 200 if size == "full" else 64
    box = 6.0 if size == "full" else 4.0
    n_steps = 10000 if size == "full" else 2000
    with precision("float64"):
        pos, rad = random_packing(n, box, 3, seed=5, r_min=0.25, r_max=0.35, periodic=True)
        params = LinearContact.create(normal_stiffness=1e4)
        vel = 3.0 * np.random.default_rng(2).normal(size=pos.shape)
        vel -= vel.mean(axis=0)
        state = init(pos, rad, params, dt=1e-4, velocity=vel, box=box, periodic=True)
        dt_contact = math.pi * math.sqrt(float(np.min(np.asarray(state.mass))) / 2 / 1e4)
        state = dataclasses.replace(state, dt=jnp.asarray(dt_contact / 50))
        e0 = float(energy(state, params)["total"])
        p0 = np.asarray(jnp.sum(state.mass[:, None] * state.velocity, axis=0))
        result = run(step, state, params, n_steps, save_every=n_steps // 10)
        e1 = float(energy(result.state, params)["total"])
        p1 = np.asarray(jnp.sum(result.state.mass[:, None] * result.state.velocity, axis=0))
    src = "Newton's third law and a symplectic integrator: momentum exact, energy drift O(dt^2) bounded"
    # Bound: the leapfrog (half-step) kinetic energy of a particle in contact differs from the
    # true one by O((omega dt)^2) = (pi/50)^2 ~ 4e-3 of its energy; only a few percent of the
    # particles touch at any time and the error does not accumulate (symplectic); measured 1e-4, bound 5e-4.
    rows.append(Row.compare(METHOD, "conservation (periodic gas)", "total energy", e0, e1, 5e-4, src))
    moved = np.linalg.norm(np.asarray(result.state.velocity) - vel, axis=1) > 1e-6
    rows.append(Row.at_least(METHOD, "conservation (periodic gas)", "particles that collided (guard: >= N/2)", n / 2,
                             int(moved.sum()), "a conservation check without collisions proves nothing"))
    p_scale = float(np.sum(np.asarray(state.mass)[:, None] * np.abs(vel)))
    rows.append(Row.compare(METHOD, "conservation (periodic gas)", "momentum max |p1 - p0| (error / sum m|v|)", 0.0,
                            float(np.max(np.abs(p1 - p0))), 1e-10, src, scale=p_scale))
    return rows


@jax.jit(static_argnums=2)
def _mesh_trajectory(state, params, n):
    """Per step: velocity, number of active mesh contacts, summed normal force (particle 0)."""
    from particlejax.dem.mesh import mesh_contacts

    def body(s, _):
        s = step(s, params)
        _, _, _, info = mesh_contacts(s, params, s.meshes.history, details=True)
        return s, (s.velocity[0], jnp.sum(info["active"][0]), jnp.sum(info["normal_force_magnitude"][0]))

    return jax.lax.scan(body, state, None, length=n)


def mesh_incline(size: str = "full") -> list[Row]:
    """A sphere rolling down a tilted triangle-mesh plane (vertical gravity): one contact at every step across
    the shared edges and vertices, F_n = m g cos(theta), a = 5/7 g sin(theta)."""
    from particlejax.dem.mesh import grid_mesh, mesh_wall

    radius, density, k_n, g, mu = 0.01, 2500.0, 1.0e5, 9.81, 0.5
    theta = math.radians(20.0)
    mass = density * 4.0 / 3.0 * math.pi * radius**3
    duration = 0.2 if size == "full" else 0.1
    # the plane z' = 0 of a frame turned by theta about y: normal (-sin, 0, cos), downhill -(cos, 0, sin)
    rotation = np.array([[math.cos(theta), 0, -math.sin(theta)], [0, 1, 0], [math.sin(theta), 0, math.cos(theta)]])
    normal = rotation @ np.array([0.0, 0.0, 1.0])
    downhill = -(rotation @ np.array([1.0, 0.0, 0.0]))
    flat = grid_mesh([-0.1, -0.03, 0.0], [0.02, 0.05, 0.0], (12, 8), alternate=True)  # cells of one radius
    incline_mesh = mesh_wall(flat.vertices @ rotation.T, flat.triangles)
    params = LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                  shear_damping=0.0, friction=mu, gravity=(0.0, 0.0, -g))
    settle = mass * g * math.cos(theta) / k_n
    dt = 0.05 * math.pi * math.sqrt(mass / k_n)
    n_steps = int(round(duration / dt / 100)) * 100
    start = np.array([0.003, 0.0, 0.0]) @ rotation.T + (radius - settle) * normal
    side = 0.1 * (rotation @ np.array([0.0, 1.0, 0.0]))  # a sideways drift: the path crosses edges obliquely
    state = init(start[None], radius, params, dt=dt, density=density, meshes=incline_mesh, velocity=side[None],
                 box=[0.3, 0.3, 0.3], origin=[-0.15, -0.15, -0.15])
    _, (velocity, contacts, normal_force) = _mesh_trajectory(state, params, n_steps)
    contacts = np.asarray(contacts)
    t = dt * (1 + np.arange(n_steps))
    v_down = np.asarray(velocity, float) @ downhill
    third = n_steps // 3
    slope = np.polyfit(t[third:], v_down[third:], 1)[0]
    src = "rigid sphere on an incline: rolling 5/7 g sin(theta); one contact on a tessellated plane (LIGGGHTS/Yade)"
    return [
        Row.compare(METHOD, "mesh incline theta=20", "most contacts in a step", 1.0, float(contacts.max()), 0.0, src),
        Row.compare(METHOD, "mesh incline theta=20", "fewest contacts in a step", 1.0, float(contacts.min()), 0.0, src),
        Row.compare(METHOD, "mesh incline theta=20", "normal force / (m g cos theta)", 1.0,
                    float(np.mean(np.asarray(normal_force)[third:])) / (mass * g * math.cos(theta)), 1e-4, src),
        Row.compare(METHOD, "mesh incline theta=20", "acceleration", 5.0 / 7.0 * g * math.sin(theta), slope, 1e-2, src),
    ]


CASES = [
    Case(METHOD, "restitution", head_on_restitution),
    Case(METHOD, "hertz", hertz_impact),
    Case(METHOD, "oblique impact", oblique_impact),
    Case(METHOD, "incline", incline),
    Case(METHOD, "neighbour vs brute force", neighbour_vs_brute_force),
    Case(METHOD, "conservation", conservation),
    Case(METHOD, "mesh incline", mesh_incline),
]

# Rolling resistance, parallel bonds, polylines, clumps on meshes (particlejax/dem/cases_advanced.py).
from particlejax.dem.cases_advanced import CASES as _ADVANCED_CASES  # noqa: E402

CASES += _ADVANCED_CASES
