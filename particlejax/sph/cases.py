"""Standard scenes (used by verification, examples and the benchmark)."""

from __future__ import annotations

import math
from importlib import resources

import numpy as np

from particlejax.core import ParameterError, check_integer, check_positive, check_range
from particlejax.sph.scene import Scene, is_whole_cells, lattice


def _check(counts=(), **positive) -> None:
    """Particle counts whole numbers >= 1, the physical inputs > 0 (finite): a zero g or viscosity raised a bare
    ZeroDivisionError, a negative one a math domain error, and a negative mass gave a complex radius."""
    for name, value in counts:
        check_integer(name, value, 1)
    for name, value in positive.items():
        check_positive(name, value)


def _whole_cells(name: str, length: float, dx: float) -> None:
    """``length`` a whole number of ``dx``: the lattice rounds the cell count, so the fluid (and the reference built
    from the requested size) moved by up to dx/2 (sloshing(length=0.93) built a 0.95 tank: period -1.3 %)."""
    if not is_whole_cells(length, dx):
        raise ParameterError(f"{name} = {length:g} must be a whole number of particle spacings dx = {dx:g} "
                             f"({length / dx:.4g} of them); change it or the particle count")


def martin_moyce(a_inch: float = 2.25) -> tuple[np.ndarray, np.ndarray]:
    """(T, Z) of Martin & Moyce (1952) fig. 3, n² = 2, as digitised in PySPH (see the CSV header)."""
    path = resources.files("particlejax.data").joinpath("martin_moyce_1952.csv")
    rows = np.loadtxt(str(path), delimiter=",", comments="#", skiprows=7)
    sel = np.isclose(rows[:, 0], a_inch)
    if not sel.any():  # other column widths returned empty arrays
        raise ParameterError(f"a_inch must be one of Martin & Moyce's column widths {sorted(set(rows[:, 0].tolist()))}; "
                             f"got {a_inch!r}")
    return rows[sel, 1], rows[sel, 2]


def dam_break(
    particles_per_a: int = 40,
    a: float = 1.0,
    g: float = 9.81,
    tank_length: float = 5.0,
    alpha: float = 0.02,
    delta: float = 0.1,
    wall: str = "free_slip",
    h_factor: float = 1.3,
    kernel: str = "wendland",
    obstacle=None,
    wall_pressure_floor: bool = True,
    **build_kw,
):
    """Column of width a, height 2a against the left wall of a tank of length ``tank_length * a``.

    ``wall_pressure_floor``: extrapolated wall pressures are clipped at 0 (Config.wall_pressure_floor): without
    it, at a/40 a particle left isolated on the back wall (p < 0) is pulled into it by the negative wall pressures.

    c0 = 10 sqrt(2 g 2a) (10x the free-fall speed from the column top), ρ0 = 1000,
    dt at the CFL limit 0.25 h / c0 (capped further by the force limit).
    ``obstacle``: optional ``(lower, upper)`` box of wall particles on the floor.
    """
    _check([("particles_per_a", particles_per_a)], a=a, g=g, tank_length=tank_length)
    dx = a / particles_per_a
    _whole_cells("tank_length * a", tank_length * a, dx)
    c0 = 10.0 * math.sqrt(2.0 * g * 2.0 * a)
    scene = Scene(dx, 2, h_factor=h_factor, kernel=kernel)
    scene.add_fluid_block([0.0, 0.0], [a, 2.0 * a])
    scene.add_tank([0.0, 0.0], [tank_length * a, 3.0 * a])
    if obstacle is not None:
        scene.add_obstacle_box(*obstacle)
    h = h_factor * dx
    state, params = scene.build(
        sound_speed=c0,
        reference_density=1000.0,
        alpha=alpha,
        delta=delta,
        gravity=[0.0, -g],
        dt=0.25 * h / c0,
        wall=wall,
        wall_pressure_floor=wall_pressure_floor,
        **build_kw,
    )
    return state, params


def front_position(positions: np.ndarray, dx: float, a: float = 1.0) -> np.ndarray:
    """Z = (max x of fluid + dx/2) / a for each frame (positions (frames, N, 2), world coordinates)."""
    return (positions[..., 0].max(-1) + 0.5 * dx) / a


def hydrostatic_tank(particles_per_h: int = 20, depth: float = 1.0, width: float = 1.0, g: float = 9.81, alpha: float = 0.1, kernel: str = "cubic_spline",
                     dim: int = 2, **build_kw):
    """A resting layer of depth H in a closed-bottom tank (``dim`` = 2 or 3: a square box tank); c0 = 10 sqrt(2 g H).

    Cubic spline at h = 1.3 dx: on a lattice its discrete gradient factor is 1.0105 (2D) / 0.9935 (3D); Wendland C2
    at the same h gives 0.9739 / 0.9789, so its settled pressure would exceed ρ g (H - y) by ~2.6% at the bottom
    (docs/sph.md, the kernel note below the verification table).
    The last axis is vertical; in 3D the tank is ``width`` x ``width`` with walls on all four sides.
    """
    _check([("particles_per_h", particles_per_h)], depth=depth, width=width, g=g)
    dx = depth / particles_per_h
    _whole_cells("width", width, dx)
    c0 = 10.0 * math.sqrt(2.0 * g * depth)
    scene = Scene(dx, dim, h_factor=1.3, kernel=kernel)
    scene.add_fluid_block([0.0] * dim, [width] * (dim - 1) + [depth])
    scene.add_tank([0.0] * dim, [width] * (dim - 1) + [1.5 * depth])
    h = 1.3 * dx
    gravity = [0.0] * (dim - 1) + [-g]
    return scene.build(sound_speed=c0, reference_density=1000.0, alpha=alpha, gravity=gravity, dt=0.25 * h / c0, **build_kw)


def poiseuille_series(y, t, width: float, force: float, nu: float, terms: int = 200):
    """Start-up plane Poiseuille flow between plates at y=0, L driven by a body force F (Morris et al. 1997, eq. 22).

    v_x = F/(2ν) y (L - y) - Σ_{n odd} 4 F L² / (ν π³ n³) sin(nπ y/L) exp(-n² π² ν t / L²)
    """
    _check(width=width, nu=nu)
    y = np.asarray(y, float)
    v = force / (2 * nu) * y * (width - y)
    for k in range(terms):
        n = 2 * k + 1
        v = v - 4 * force * width**2 / (nu * math.pi**3 * n**3) * np.sin(n * math.pi * y / width) * math.exp(-(n**2) * math.pi**2 * nu * t / width**2)
    return v


def poiseuille(particles_across: int = 20, width: float = 1.0, nu: float = 0.1, v_max: float = 1.0, length_cutoffs: float = 3.0, kernel: str = "cubic_spline", **build_kw):
    """Periodic channel (x) between no-slip plates (y), body force F = 8 ν v_max / L², c0 = 10 v_max.

    Summation density, Morris viscosity, no artificial viscosity.
    """
    _check([("particles_across", particles_across)], width=width, nu=nu, v_max=v_max, length_cutoffs=length_cutoffs)
    dx = width / particles_across
    h = 1.3 * dx
    force = 8.0 * nu * v_max / width**2
    support = 2.0 * h
    length = dx * math.ceil(length_cutoffs * (support + 0.3 * h) * 2 / dx)
    c0 = 10.0 * v_max
    # Cubic spline at h = 1.3 dx: its lattice Laplacian (Morris form) is exact to 0.02%; Wendland C2 at the
    # same h under-estimates it by ~4%, which would show up directly as a 4% too fast steady profile.
    scene = Scene(dx, 2, h_factor=1.3, kernel=kernel, periodic=(True, False), domain=([0.0, 0.0], [length, width]))
    scene.add_fluid_block([0.0, 0.0], [length, width])
    scene.add_tank([0.0, 0.0], [length, width], open_top=False)
    dt = min(0.25 * h / c0, 0.125 * h * h / nu)
    state, params = scene.build(
        density="summation",
        eos="linear",
        wall="no_slip",
        sound_speed=c0,
        reference_density=1.0,
        viscosity=nu,
        gravity=[force, 0.0],
        use_gravity=True,
        dt=dt,
        expected_max_velocity=v_max,
        **build_kw,
    )
    return state, params, force


def taylor_green(
    n: int = 50,
    reynolds: float = 100.0,
    u0: float = 1.0,
    transport: bool = True,
    kernel: str = "cubic_spline",
    h_factor: float = 1.3,
    density: str = "continuity",
    background: float = 1.0,
    cfl: float = 0.25,
    transport_factor: float = 1.0,
    perturb: float = 0.0,
    seed: int = 0,
    **build_kw,
):
    """2D Taylor-Green vortex on [0,1]², particles on a plain lattice with the analytic velocity and pressure.

    u = -U cos(2πx) sin(2πy), v = U sin(2πx) cos(2πy), p = -ρ U²/4 (cos 4πx + cos 4πy);
    kinetic energy decays as exp(-16 π² ν t) with ν = U L / Re.  Linear EOS with background pressure
    ``background * ρ0 c0²``; with ``density="continuity"`` the initial density carries the analytic pressure
    (ρ = ρ0 + p / c0²).  Morris viscosity; optional transport-velocity correction (Adami et al. 2013, p_b = ρ0 c0²).
    """
    _check([("n", n)], reynolds=reynolds, u0=u0)
    check_range("perturb (fraction of dx)", perturb, 0.0, 0.5, high_inclusive=False)  # NaN was blamed on "points"
    dx = 1.0 / n
    h = h_factor * dx
    nu = u0 / reynolds
    c0 = 10.0 * u0
    rho0 = 1.0
    scene = Scene(dx, 2, h_factor=h_factor, kernel=kernel, periodic=(True, True), domain=([0.0, 0.0], [1.0, 1.0]))

    def vel(p):
        x, y = p[:, 0], p[:, 1]
        return np.stack([-u0 * np.cos(2 * np.pi * x) * np.sin(2 * np.pi * y), u0 * np.sin(2 * np.pi * x) * np.cos(2 * np.pi * y)], -1)

    def rho_init(p):
        x, y = p[:, 0], p[:, 1]
        pressure = -rho0 * u0**2 / 4.0 * (np.cos(4 * np.pi * x) + np.cos(4 * np.pi * y))
        return rho0 + pressure / c0**2

    from particlejax.sph.scene import lattice

    pts = lattice([0.0, 0.0], [1.0, 1.0], dx)
    if perturb:
        pts = np.mod(pts + perturb * dx * np.random.default_rng(seed).uniform(-1.0, 1.0, pts.shape), 1.0)
    scene.add_fluid_points(pts, velocity=vel)
    dt = min(cfl * h / c0, 0.125 * h * h / nu)
    extra = dict(transport_pressure=transport_factor * rho0 * c0**2) if transport else {}
    state, params = scene.build(
        density=density,
        eos="linear",
        sound_speed=c0,
        reference_density=rho0,
        viscosity=nu,
        background_pressure=background * rho0 * c0**2,
        dt=dt,
        expected_max_velocity=u0,
        cfl=cfl,
        initial_density=rho_init if density == "continuity" else None,
        **extra,
        **build_kw,
    )
    return state, params, 16.0 * math.pi**2 * nu


def toy_star_density(r, confinement: float = 1.0, polytropic_constant: float = 0.25, mass: float = math.pi / 2):
    """Equilibrium of the 2D toy star (Monaghan & Price 2006): p = K ρ², force -ν r, ρ = ν/(4K) (R² - r²).

    Hydrostatic balance 2K dρ/dr = -ν r gives the parabola; the mass M = π ν R⁴ / (8K) fixes R.
    Returns ``(ρ(r), R)`` (ρ = 0 outside R).
    """
    _check(confinement=confinement, polytropic_constant=polytropic_constant, mass=mass)
    nu, k = confinement, polytropic_constant
    radius = (8.0 * k * mass / (math.pi * nu)) ** 0.25
    r = np.asarray(r, float)
    return np.clip(nu / (4.0 * k) * (radius**2 - r**2), 0.0, None), radius


def toy_star(particles_across: int = 30, confinement: float = 1.0, polytropic_constant: float = 0.25, mass: float = math.pi / 2,
             damping: float = 1.0, h_factor: float = 1.3, kernel: str = "wendland", **build_kw):
    """2D toy star: a uniform disc of radius R (the equilibrium radius) relaxing under -ν r and p = K ρ².

    Equal-mass particles (M/N each) on a lattice of ``particles_across`` across the diameter; summation
    density; velocity damping -λ v (λ = ``damping``, of the order of the star's oscillation frequencies
    ~ sqrt(ν)) brings it to rest.  The defaults give R = 1, ρ_c = 1.  Wendland C2: the centre is
    compressed 2x (spacing / sqrt 2, h/dx 1.3 -> 1.8), where the cubic spline pairs up.
    Returns ``(state, params)``.
    """
    check_integer("particles_across", particles_across, 1)
    _, radius = toy_star_density(0.0, confinement, polytropic_constant, mass)
    dx = 2.0 * radius / particles_across
    pts = lattice([-radius, -radius], [radius, radius], dx)
    pts = pts[np.linalg.norm(pts, axis=1) < radius]
    rho_c = confinement * radius**2 / (4.0 * polytropic_constant)
    rho_uniform = mass / (math.pi * radius**2)
    c_max = 1.5 * math.sqrt(2.0 * polytropic_constant * rho_c)  # above the centre's sound speed sqrt(2 K ρ_c)
    h = h_factor * dx
    scene = Scene(dx, 2, h_factor=h_factor, kernel=kernel)
    scene.add_fluid_points(pts)
    state, params = scene.build(
        density="summation", eos="polytropic", gamma=2.0, polytropic_constant=polytropic_constant,
        reference_density=rho_uniform, sound_speed=c_max, confinement=confinement, damping=damping,
        dt=0.25 * h / c_max, expected_max_velocity=0.0, particle_mass=mass / len(pts),
        # The centre is compressed 2x as the disc relaxes: twice the neighbours per particle.  Buffers grown
        # 2.2x up front save the runner's overflow-redo-recompile cycles during the collapse.
        neighbor_capacity=2.2, **build_kw,
    )
    return state, params


def sloshing_period(length: float = 1.0, depth: float = 0.5, g: float = 9.81) -> float:
    """Linear first sloshing mode of a 2D tank: ω² = g k tanh(k h), k = π / L (Lamb 1932, §257)."""
    _check(length=length, depth=depth, g=g)
    k = math.pi / length
    return 2.0 * math.pi / math.sqrt(g * k * math.tanh(k * depth))


def sloshing(particles_per_depth: int = 10, length: float = 1.0, depth: float = 0.5, amplitude: float = 0.05, g: float = 9.81,
             alpha: float = 0.02, delta: float = 0.1, h_factor: float = 1.3, kernel: str = "cubic_spline", **build_kw):
    """Fluid of depth h in a tank of length L, at rest, surface tilted into the first mode η = a cos(πx/L).

    ``amplitude`` is a/h.  The lattice columns are stretched vertically by (1 + η/h) so the surface is
    smooth below the particle spacing; each particle's mass is ρ times its cell area, and its density
    carries the linear-theory pressure at t = 0 (at rest, the surface displaced):
    p = ρ0 g (h - y) + ρ0 g a cos(kx) cosh(ky)/cosh(kh) (zero at the surface to first order in a), so the
    fluid starts in the mode, not with an acoustic transient.  c0 = 10 sqrt(g h) (density varies by
    g h / c0² = 1% over the depth), free-slip walls, Tait EOS, α = 0.02, δ-SPH 0.1.  Cubic spline: exact
    lattice gradient at h = 1.3 dx (see ``hydrostatic_tank``).  Returns ``(state, params)``.
    """
    _check([("particles_per_depth", particles_per_depth)], length=length, depth=depth, g=g)
    # the columns stretch by 1 + a cos(kx)/h, which must stay > 0 (NaN was blamed on "points", 1.5 on the walls)
    check_range("amplitude (a/h)", amplitude, -1.0, 1.0, low_inclusive=False, high_inclusive=False)
    dx = depth / particles_per_depth
    _whole_cells("length", length, dx)
    k = math.pi / length
    a = amplitude * depth
    c0 = 10.0 * math.sqrt(g * depth)
    rho0, gamma = 1000.0, 7.0
    pts = lattice([0.0, 0.0], [length, depth], dx)
    stretch = 1.0 + a * np.cos(k * pts[:, 0]) / depth
    pts[:, 1] *= stretch
    p = rho0 * g * (depth - pts[:, 1]) + rho0 * g * a * np.cos(k * pts[:, 0]) * np.cosh(k * pts[:, 1]) / math.cosh(k * depth)
    b = rho0 * c0**2 / gamma
    rho = rho0 * (p / b + 1.0) ** (1.0 / gamma)
    scene = Scene(dx, 2, h_factor=h_factor, kernel=kernel)
    scene.add_fluid_points(pts)
    scene.add_tank([0.0, 0.0], [length, 2.0 * depth])
    h = h_factor * dx
    wave_speed = a * math.sqrt(g * k * math.tanh(k * depth)) / math.tanh(k * depth)  # largest linear velocity (surface, walls)
    return scene.build(
        sound_speed=c0, reference_density=rho0, alpha=alpha, delta=delta, gravity=[0.0, -g], dt=0.25 * h / c0,
        initial_density=rho, particle_mass=rho * dx * dx * stretch, expected_max_velocity=max(wave_speed, math.sqrt(g * depth) / 10.0),
        **build_kw,
    )


def zero_crossing_period(t: np.ndarray, signal: np.ndarray) -> float:
    """Period from the linearly interpolated zero crossings of ``signal - mean`` (twice their mean spacing)."""
    s = np.asarray(signal, float) - np.mean(signal)
    i = np.nonzero(np.sign(s[:-1]) * np.sign(s[1:]) < 0)[0]
    tc = t[i] - s[i] * (t[i + 1] - t[i]) / (s[i + 1] - s[i])
    if len(tc) < 2:
        return float("nan")
    return float(2.0 * np.mean(np.diff(tc)))


def polytrope_n1_density(r, mass: float = 1.0, gravitational_constant: float = 1.0, radius: float = 1.0):
    """Self-gravitating n = 1 polytrope (p = K ρ², Lane-Emden θ = sin ξ / ξ): ρ = ρ_c sin(ξ)/ξ, ξ = π r / R.

    R = sqrt(π K / (2 G)) fixes K = 2 G R² / π; M = 4 ρ_c R³ / π fixes ρ_c.  Returns ``(ρ(r), ρ_c, K)``
    (ρ = 0 outside R)."""
    _check(mass=mass, gravitational_constant=gravitational_constant, radius=radius)
    rho_c = math.pi * mass / (4.0 * radius**3)
    k = 2.0 * gravitational_constant * radius**2 / math.pi
    xi = math.pi * np.asarray(r, float) / radius
    with np.errstate(invalid="ignore", divide="ignore"):
        theta = np.where(xi > 1e-12, np.sin(xi) / np.where(xi > 1e-12, xi, 1.0), 1.0)
    return np.where(xi < math.pi, rho_c * theta, 0.0), rho_c, k


def polytrope_n1_enclosed(r, mass: float = 1.0, radius: float = 1.0):
    """M(<r) / M of the n = 1 polytrope: (sin ξ − ξ cos ξ) / π."""
    xi = math.pi * np.clip(np.asarray(r, float) / radius, 0.0, 1.0)
    return (np.sin(xi) - xi * np.cos(xi)) / math.pi


def polytrope_n1_rms_radius(radius: float = 1.0) -> float:
    """sqrt(<r²>) of the n = 1 polytrope's mass: ∫ r² dM / M = R² (1 − 6/π²)."""
    return radius * math.sqrt(1.0 - 6.0 / math.pi**2)


def polytrope(particles_across: int = 12, mass: float = 1.0, gravitational_constant: float = 1.0, radius: float = 1.0,
              damping: float = 2.0, h_factor: float = 1.3, softening: float = 0.5, kernel: str = "wendland", **build_kw):
    """3D n = 1 polytrope held by its own gravity (softened direct sum) and p = K ρ², relaxing to rest.

    Equal-mass particles: a cubic lattice ball (``particles_across`` over the diameter) mapped radially so that
    each particle keeps its enclosed-mass fraction, (r0/R)³ = M(<r)/M of the polytrope -- the start is close
    to the equilibrium, so there is no violent collapse (the cause of the clumps of the earlier uniform-ball
    run: it compressed 3x, h fell to ~2 local spacings... and the cubic spline paired).  Wendland C2 (no pairing
    instability), h = ``h_factor`` x the lattice spacing (the mean spacing: ~1.9 spacings at the centre, which is
    3.3x denser than the mean), summation density, damping -λv; Plummer softening ``softening`` x spacing.
    Returns ``(state, params)``.
    """
    _check([("particles_across", particles_across)], mass=mass, gravitational_constant=gravitational_constant,
           radius=radius)
    dx = 2.0 * radius / particles_across
    pts = lattice([-radius] * 3, [radius] * 3, dx)
    r0 = np.linalg.norm(pts, axis=1)
    pts, r0 = pts[r0 < radius], r0[r0 < radius]
    # (r0/R)^3 = M(<r)/M: solve for r by bisection (M(<r) is monotone)
    f = (r0 / radius) ** 3
    lo, hi = np.zeros_like(f), np.full_like(f, radius)
    for _ in range(60):
        mid = 0.5 * (lo + hi)
        below = polytrope_n1_enclosed(mid, mass, radius) < f
        lo, hi = np.where(below, mid, lo), np.where(below, hi, mid)
    r = 0.5 * (lo + hi)
    pts = pts * (r / np.maximum(r0, 1e-12))[:, None]
    _, rho_c, k = polytrope_n1_density(0.0, mass, gravitational_constant, radius)
    c_max = 1.5 * math.sqrt(2.0 * k * rho_c)
    h = h_factor * dx
    scene = Scene(dx, 3, h_factor=h_factor, kernel=kernel)
    scene.add_fluid_points(pts)
    state, params = scene.build(
        density="summation", eos="polytropic", gamma=2.0, polytropic_constant=k, reference_density=rho_c,
        sound_speed=c_max, gravitational_constant=gravitational_constant, softening=softening * dx, damping=damping,
        dt=0.25 * h / c_max, expected_max_velocity=0.0, particle_mass=mass / len(pts), use_gravity=False,
        **build_kw,
    )
    return state, params
