"""Verification cases for rolling resistance, parallel bonds, 2D polylines and clumps on meshes (appended to
``verification.CASES``).

Tolerances and why:

* rolling resistance: once the rolling moment sits on its cap the
  deceleration is constant and exact up to float32 round-off; the fit window
  skips the first and last 10% (spring loading, stopping); 0.5% for pure
  spin-down; 2% for rolling with friction (the shear spring carries small
  stick-slip oscillations, as in the incline case);
* bonds: a pair pulled at constant speed breaks within one step's force
  increment of sigma_c A (k_n A v dt / (sigma_c A) = 1e-4 here); statics under
  prescribed motion are exact to float64 round-off (1e-6 allows for the
  second-order geometry of a small but finite displacement); both in float64 (a float32 position of 1.0
  resolves 1.2e-7, which would bias the 1e-6 increment per step by 10 %).
"""

from __future__ import annotations

import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from particlejax.core.runner import run
from particlejax.core.verify import Case, Row
from particlejax.dem.init import init, make_walls
from particlejax.dem.params import DEMParams, LinearContact, RollingResistance
from particlejax.dem.step import step

METHOD = "dem"


def _rolling_scene(dim: int, mu_r: float, friction: float, spin0: float, v0: float = 0.0):
    radius, density, k_n, g = 0.01, 2500.0, 1.0e5, 9.81
    gravity = (0.0, -g) if dim == 2 else (0.0, 0.0, -g)
    contact = LinearContact.create(normal_stiffness=k_n, shear_stiffness=2.0 / 7.0 * k_n, normal_damping=0.5,
                                   friction=friction, gravity=gravity)
    params = DEMParams(contact, rolling=RollingResistance.create(mu_r))
    mass = density * (4.0 / 3.0 * math.pi * radius**3 if dim == 3 else math.pi * radius**2)
    settle = mass * g / k_n
    dt = 0.05 * math.pi * math.sqrt(mass / k_n)
    up = [0.0] * dim
    up[-1] = 1.0
    walls = make_walls([[0.0] * dim], [up])
    pos = [0.0] * dim
    pos[-1] = radius - settle
    vel = [0.0] * dim
    vel[0] = v0
    # rolling in +x: omega_z = -v/R in 2D (about z), omega_y = +v/R in 3D
    spin = [-spin0] if dim == 2 else [[0.0, spin0, 0.0]]
    state = init([pos], radius, params, dt=dt, density=density, walls=walls, velocity=[vel],
                 angular_velocity=spin if dim == 3 else np.array(spin), rotation=True, friction=friction > 0)
    return state, params, radius, g, dt


def _fit_rate(t, y, y0):
    """Slope of y(t) while |y| is between 10% and 90% of |y0| (constant-deceleration phase)."""
    frac = np.abs(y) / abs(y0)
    window = (frac < 0.9) & (frac > 0.1)
    return float(np.polyfit(t[window], y[window], 1)[0]), int(window.sum())


def rolling_resistance(size: str = "full") -> list[Row]:
    rows = []
    mu_r = 0.1
    src_spin = "rrlinear moment cap mu_r R F_n on a sphere spinning on a frictionless plane: omega = omega0 - 5 mu_r g t / (2R) (disc: 2 mu_r g t / R)"
    for dim in (3, 2):
        state, params, radius, g, dt = _rolling_scene(dim, mu_r, friction=0.0, spin0=10.0)
        n = int(math.ceil(10.0 / (5 * mu_r * g / (2 * radius) if dim == 3 else 2 * mu_r * g / radius) / dt / 50.0)) * 50
        result = run(step, state, params, n, save_every=n // 50, frames_per_chunk=50)
        spin = result.frames["angular_velocity"]
        w = spin[:, 0, 1] if dim == 3 else -spin[:, 0]
        rate, points = _fit_rate(result.times, w.astype(float), 10.0)
        ref = -(5 * mu_r * g / (2 * radius) if dim == 3 else 2 * mu_r * g / radius)
        label = "sphere" if dim == 3 else "disc"
        rows.append(Row.compare(METHOD, f"rolling resistance spin-down ({label})", "d omega / dt", ref, rate, 5e-3, src_spin))
        rows.append(Row.at_least(METHOD, f"rolling resistance spin-down ({label})", "fit points (guard)", 10, points, "a fit needs points"))
    # Rolling without slip: the rolling moment decelerates the translation at 5/7 mu_r g.
    v0 = 0.05
    radius = 0.01
    state, params, radius, g, dt = _rolling_scene(3, mu_r, friction=0.5, spin0=v0 / radius, v0=v0)
    n = int(math.ceil(v0 / (5.0 / 7.0 * mu_r * g) / dt / 50.0)) * 50
    result = run(step, state, params, n, save_every=n // 50, frames_per_chunk=50)
    vx = result.frames["velocity"][:, 0, 0].astype(float)
    rate, _ = _fit_rate(result.times, vx, v0)
    rows.append(Row.compare(METHOD, "rolling resistance, rolling sphere", "dv/dt", -5.0 / 7.0 * mu_r * g, rate, 2e-2,
                            "rolling without slip against the moment mu_r R m g: a = -5 mu_r g / 7"))
    return rows


CASES = [
    Case(METHOD, "rolling resistance", rolling_resistance),
]


def parallel_bond(size: str = "full") -> list[Row]:
    """A parallel bond (Potyondy & Cundall 2004) between two spheres R = 0.5 with prescribed motion (both fixed):
    pulled apart at v, the bond force k_n A v t reaches sigma_c A at step sigma_c / (k_n v dt) (= 1000) and it breaks
    in tension there; opposite spins omega bend it by theta = 2 omega t, M = E I theta / L with E = k_n L, I = pi R_b^4/4."""
    from particlejax.core.precision import precision
    from particlejax.dem.bonds import bond_contacts
    from particlejax.dem.params import ParallelBond
    from particlejax.dem.step import compute_forces

    radius, dt, steps, k_n, sigma_c = 0.5, 1e-5, 1200, 1e6, 1e3
    src = "Potyondy & Cundall (2004) parallel bond: F_n = k_n A du, break at sigma_c A; M = k_n I dtheta"
    rows = []
    with precision("float64"):
        contact = LinearContact.create(normal_stiffness=1e4, shear_stiffness=3e3, gravity=(0.0, 0.0, 0.0))
        bond = ParallelBond.create(normal_stiffness=k_n, shear_stiffness=4e5, tensile_strength=sigma_c,
                                   shear_strength=1.5e3)
        params = DEMParams(contact, bond=bond)
        inertia = 0.25 * math.pi * radius**4  # R_b = 1 x min(R1, R2); the break step does not depend on A

        def pair(velocity, spin):
            state = init([[0.0, 0.0, 0.0], [2 * radius, 0.0, 0.0]], radius, params, dt=dt,
                         velocity=[[0.0, 0.0, 0.0], velocity], angular_velocity=spin, fixed=[True, True],
                         rotation=True, box=[6.0] * 3, origin=[-3.0] * 3)
            return bond_contacts(state, params, gap=0.0)

        speed = 0.1
        pulled = run(step, pair([speed, 0.0, 0.0], np.zeros((2, 3))), params, steps, save_every=steps).state
        broke = int(pulled.bonds.broken_step[0])
        expected = sigma_c / (k_n * speed * dt)
        # within one step: the force of step k is k increments (broken_step counts the step that broke it)
        rows.append(Row.compare(METHOD, "parallel bond", "tensile break step", expected, float(broke), 1.5 / expected, src))
        rows.append(Row.compare(METHOD, "parallel bond", "broken in tension (mode 1)", 1.0,
                                float(int(pulled.bonds.broken_mode[0]) == 1), 0.0, src))
        omega, n_bend = 1e-2, 400
        bent = run(step, pair([0.0, 0.0, 0.0], np.array([[0.0, 0.0, -omega], [0.0, 0.0, omega]])), params, n_bend,
                   save_every=n_bend).state
        theta = 2 * omega * n_bend * dt
        length = 2 * radius
        moment = float(np.asarray(compute_forces(bent, params).torque)[0, 2])
        rows.append(Row.compare(METHOD, "parallel bond", "bending moment", k_n * length * inertia * theta / length,
                                moment, 1e-6, src))
    return rows


CASES += [
    Case(METHOD, "parallel bond", parallel_bond),
]


# --- 2D polyline walls and clumps on meshes --------------------------------------------------------------------
# Tolerances: one contact per step across shared vertices is exact (0); the normal force of a resting/rolling disc
# is m g cos(theta) to float32 round-off (1e-4); the acceleration fit carries the shear spring's small stick-slip
# oscillation (1 %, as the 3D mesh incline); the rest overlap of a damped clump after settling is within 1 % of the
# static m g / (2 k) (residual oscillation amplitude after the settle time, beta_n = 0.5).


@functools.partial(jax.jit, static_argnums=2)
def _polyline_scan(state, params, n_steps):
    """Per step: velocity, active wall contacts and summed normal force of particle 0 (one program per scene
    structure: both inclines share it, the wall geometry and the friction are data)."""
    from particlejax.dem.mesh import active_contact_count, mesh_contacts
    from particlejax.dem.params import split

    def body(s, _):
        s = step(s, params)
        _, _, _, info = mesh_contacts(s, split(params)[0], s.meshes.history, details=True)
        return s, (s.velocity[0], active_contact_count(s)[0], jnp.sum(info["normal_force_magnitude"][0]))

    return jax.lax.scan(body, state, None, length=n_steps)


def _polyline_incline_run(theta_deg: float, friction: float, duration: float):
    from particlejax.dem.mesh import polyline_wall

    radius, density, k_n, g = 0.01, 2500.0, 1.0e5, 9.81
    theta = math.radians(theta_deg)
    mass = density * math.pi * radius**2  # disc, per unit thickness
    c, s = math.cos(theta), math.sin(theta)
    downhill = np.array([c, -s])
    normal = np.array([s, c])
    xs = np.linspace(-0.05, 0.25, 31)  # segments of one radius: the disc crosses a shared vertex every 0.01
    wall = polyline_wall(np.stack([xs * c, -xs * s], axis=1))
    params = LinearContact.create(normal_stiffness=k_n, shear_stiffness=0.25 * k_n, normal_damping=0.5,
                                  shear_damping=0.0, friction=friction, gravity=(0.0, -g))
    settle = mass * g * c / k_n
    dt = 0.05 * math.pi * math.sqrt(mass / k_n)
    n_steps = int(round(duration / dt / 100)) * 100
    start = 0.003 * downhill + (radius - settle) * normal
    state = init(start[None], radius, params, dt=dt, density=density, meshes=wall, box=[0.6, 0.6],
                 origin=[-0.1, -0.4])

    _, (velocity, contacts, normal_force) = _polyline_scan(state, params, n_steps)
    t = dt * (1 + np.arange(n_steps))
    v_down = np.asarray(velocity, float) @ downhill
    third = n_steps // 3
    slope = np.polyfit(t[third:], v_down[third:], 1)[0]
    return dict(mass=mass, g=g, theta=theta, contacts=np.asarray(contacts), slope=slope,
                normal_force=float(np.mean(np.asarray(normal_force)[third:])))


def polyline_incline(size: str = "full") -> list[Row]:
    """A disc on a tilted 2D polyline (30 segments, vertical gravity): rolling a = 2/3 g sin(theta) when
    tan(theta) <= 3 mu (disc, I = m R^2 / 2), sliding a = g (sin - mu cos) otherwise; one contact at every step."""
    duration = 0.2 if size == "full" else 0.1
    src = "rigid disc on an incline (I = m R^2/2): rolling 2/3 g sin(theta), sliding g(sin - mu cos); one contact"
    rows = []
    for theta_deg, mu in ((20.0, 0.5), (40.0, 0.1)):
        r = _polyline_incline_run(theta_deg, mu, duration)
        th, g = r["theta"], r["g"]
        rolling = math.tan(th) <= 3.0 * mu
        expected = 2.0 / 3.0 * g * math.sin(th) if rolling else g * (math.sin(th) - mu * math.cos(th))
        name = f"polyline incline theta={theta_deg:g} mu={mu:g} ({'rolling' if rolling else 'sliding'})"
        rows += [
            Row.compare(METHOD, name, "most contacts in a step", 1.0, float(r["contacts"].max()), 0.0, src),
            Row.compare(METHOD, name, "fewest contacts in a step", 1.0, float(r["contacts"].min()), 0.0, src),
            Row.compare(METHOD, name, "normal force / (m g cos theta)", 1.0,
                        r["normal_force"] / (r["mass"] * g * math.cos(th)), 1e-4, src),
            Row.compare(METHOD, name, "acceleration", expected, r["slope"], 1e-2, src),
        ]
    return rows


def clump_on_mesh(size: str = "full") -> list[Row]:
    """A tilted two-pebble clump dropped on a tessellated mesh floor (6 x 6 quads, both diagonals) lands on one
    pebble, tips onto the other and comes to rest on both: two contacts, each pebble's overlap m g / (2 k)."""
    from particlejax.dem import clumps, mesh

    r, g, k = 0.05, 9.81, 1e5
    contact = LinearContact.create(normal_stiffness=k, shear_stiffness=k / 2, friction=0.5, normal_damping=0.5,
                                   gravity=(0.0, 0.0, -g))
    floor = mesh.grid_mesh([-0.3, -0.3, 0.0], [0.3, 0.3, 0.0], (6, 6), alternate=True)
    tilt = 0.3
    q = [math.cos(tilt / 2), 0.0, math.sin(tilt / 2), 0.0]
    state = clumps.init_clumps([[0.013, -0.021, 0.12]], [[-r, 0, 0], [r, 0, 0]], r, contact, dt=2e-4,
                               density=2500.0, orientation=[q], method="pebbles", box=[1.0, 1.0, 1.0],
                               origin=[-0.5, -0.5, -0.1], meshes=floor)
    n = 6000 if size == "full" else 3000

    @jax.jit
    def go(s0):
        return jax.lax.fori_loop(0, n, lambda i, s: clumps.clump_step(s, contact), s0)

    end = go(state)
    m = float(end.mass[0])
    overlap = r - np.asarray(end.pebbles.position[:, 2], float)
    src = "static equilibrium of a rigid two-pebble clump on a plane: two contacts, overlap m g / (2 k) each"
    name = "clump on mesh floor"
    return [
        Row.compare(METHOD, name, "contacts at rest", 2.0, float(mesh.active_contact_count(end.pebbles).sum()), 0.0, src),
        Row.compare(METHOD, name, "overlap, pebble 1", m * g / (2 * k), float(overlap[0]), 1e-2, src),
        Row.compare(METHOD, name, "overlap, pebble 2", m * g / (2 * k), float(overlap[1]), 1e-2, src),
    ]


CASES += [
    Case(METHOD, "polyline incline", polyline_incline),
    Case(METHOD, "clump on mesh", clump_on_mesh),
]
