"""Checks from the SPH scene/cases audit: the hydrostatic start of a pool under a second body and with the linear
EOS, walls beyond a periodic domain, and the case builders' inputs (counts, positive quantities, whole cells)."""

import warnings

import numpy as np
import pytest

from particlejax.core import ParameterError
from particlejax.sph import cases
from particlejax.sph.scene import Scene

G, RHO0, DX = 9.81, 1000.0, 0.05


def _bottom_pressures(scene, **build):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the Mach/resolution advice of a coarse test scene
        state, _ = scene.build(reference_density=RHO0, gravity=[0.0, -G], dt=1e-4, **build)
    n = state.config.n_fluid
    x = np.asarray(state.position[:n]) + np.asarray(state.config.origin)
    return x, np.asarray(state.pressure[:n])


def test_a_pool_under_a_drop_starts_at_its_own_hydrostatic_pressure():
    """Each column's surface was its highest particle: the pool under a drop 0.3 above it started with the head of
    the gap and the drop, 8584 Pa at the bottom where rho0 g (0.4 - y) = 3679."""
    scene = Scene(DX, 2).add_fluid_block([0, 0], [1.0, 0.4]).add_fluid_block([0.4, 0.7], [0.6, 0.9])
    x, p = _bottom_pressures(scene.add_tank([0, 0], [1.0, 1.5]), sound_speed=60.0)
    pool = x[:, 1] < 0.4
    np.testing.assert_allclose(p[pool], RHO0 * G * (0.4 - x[pool, 1]), rtol=1e-4, atol=0.5)  # under the drop and beside it; atol: float32 rho quantum (6e-5) x c0^2
    drop = x[:, 1] > 0.6
    np.testing.assert_allclose(p[drop], RHO0 * G * (0.9 - x[drop, 1]), rtol=1e-4, atol=0.5)


def test_fluid_under_a_submerged_obstacle_keeps_the_surface_above_it():
    """The column was split at the obstacle (a gap > 1.5 dx), so the fluid under it, connected to the pool around it,
    started at the depth below the obstacle's underside: 1471 Pa where rho0 g (H - y) = 8338 (dx = 0.05)."""
    dx, depth = 0.1, 1.0
    scene = Scene(dx, 2)
    pts = np.stack(np.meshgrid(np.arange(dx / 2, 2.0, dx), np.arange(dx / 2, depth, dx), indexing="ij"), -1).reshape(-1, 2)
    inside = np.all((pts > [0.8, 0.3]) & (pts < [1.2, 0.6]), axis=1)
    scene.add_fluid_points(pts[~inside]).add_obstacle_box([0.8, 0.3], [1.2, 0.6]).add_tank([0, 0], [2.0, 1.5])
    x, p = _bottom_pressures(scene, sound_speed=60.0)
    np.testing.assert_allclose(p, RHO0 * G * (depth - x[:, 1]), rtol=1e-4, atol=0.5)


def test_tilted_gravity_columns_lie_in_the_plane_normal_to_it():
    """Columns were cells of the dim-component projection across g: with gravity 20 degrees off the axis some were
    slivers, split inside the fluid, and 22 % of the particles started more than 2 dx too shallow (max error 5476 Pa
    of 6161).  Columns that enter the fluid through a side wall still start at that wall (about 3 %)."""
    import math

    tilt = math.radians(20.0)
    g_hat = np.array([math.sin(tilt), -math.cos(tilt)])
    pts = np.stack(np.meshgrid(np.arange(DX / 2, 1.0, DX), np.arange(DX / 2, 1.0, DX), indexing="ij"), -1).reshape(-1, 2)
    surface = -np.array([0.5, 0.5]) @ g_hat
    scene = Scene(DX, 2).add_fluid_points(pts[-pts @ g_hat < surface]).add_tank([0, 0], [1.0, 1.0])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        state, _ = scene.build(reference_density=RHO0, gravity=list(G * g_hat), dt=1e-4, sound_speed=50.0)
    n = state.config.n_fluid
    x = np.asarray(state.position[:n]) + np.asarray(state.config.origin)
    exact = RHO0 * G * (surface + x @ g_hat)
    shallow = np.asarray(state.pressure[:n]) < exact - 2 * RHO0 * G * DX
    assert shallow.mean() < 0.05, shallow.mean()


def test_the_linear_eos_starts_hydrostatic_too():
    """eos='linear' started at rho0 everywhere (p = 0: an acoustic transient); the Tait start was hydrostatic."""
    for eos in ("tait", "linear"):
        scene = Scene(DX, 2).add_fluid_block([0, 0], [0.5, 0.5]).add_tank([0, 0], [0.5, 1.0])
        x, p = _bottom_pressures(scene, eos=eos, sound_speed=40.0)
        np.testing.assert_allclose(p, RHO0 * G * (0.5 - x[:, 1]), rtol=1e-4, atol=0.5, err_msg=eos)


def test_self_gravity_and_confinement_are_refused_on_periodic_axes():
    """Both act on the wrapped position with no minimum image: a uniform periodic lattice under self-gravity pulled
    its corner particle at 3.0 (0 by symmetry), and the confinement force jumped by nu L across the seam."""
    for kwargs, which in ((dict(gravitational_constant=1.0), "self_gravity"), (dict(confinement=1.0), "confinement")):
        scene = Scene(0.1, 2, periodic=(True, True), domain=([0, 0], [1.0, 1.0])).add_fluid_block([0, 0], [1.0, 1.0])
        with pytest.raises(ParameterError, match=rf"{which} cannot be used with periodic axes"):
            scene.build(sound_speed=10.0, reference_density=1.0, dt=1e-4, density="summation", **kwargs)


def test_walls_beyond_a_periodic_domain_are_refused():
    """A tank twice the periodic length wrapped onto itself: 60 wall particles, 30 distinct, density 1227 for 1010."""
    scene = Scene(0.1, 2, periodic=(True, False), domain=([0, 0], [1.0, 1.0]))
    scene.add_fluid_block([0, 0], [1.0, 0.4]).add_tank([0, 0], [2.0, 1.0])
    with pytest.raises(ParameterError, match=r"wall particle .* lies outside the periodic domain on axis 0"):
        scene.build(sound_speed=50.0, reference_density=RHO0, dt=1e-4, density="summation")


@pytest.mark.parametrize("call, match", [
    (lambda: cases.dam_break(10, g=0.0), r"g must be in \(0, inf\)"),  # ZeroDivisionError
    (lambda: cases.dam_break(10.5), r"particles_per_a must be an integer >= 1"),  # a 0.9524 column
    (lambda: cases.dam_break(10, tank_length=4.25), r"tank_length \* a = 4\.25 must be a whole number"),
    (lambda: cases.hydrostatic_tank(10, g=-9.81), r"g must be in \(0, inf\)"),  # math domain error
    (lambda: cases.sloshing(10, length=0.93), r"length = 0\.93 must be a whole number of particle spacings"),
    (lambda: cases.sloshing(10, depth=-0.5), r"depth must be in \(0, inf\)"),
    (lambda: cases.taylor_green(16, reynolds=0.0), r"reynolds must be in \(0, inf\)"),
    (lambda: cases.poiseuille(10, nu=0.0), r"nu must be in \(0, inf\)"),
    (lambda: cases.toy_star(10, mass=-1.0), r"mass must be in \(0, inf\)"),  # TypeError (complex radius)
    (lambda: cases.toy_star_density(0.0, mass=-1.0), r"mass must be in \(0, inf\)"),  # a complex radius
    (lambda: cases.polytrope_n1_density(0.0, mass=-1.0), r"mass must be in \(0, inf\)"),  # rho = -0.5
    (lambda: cases.martin_moyce(3.0), r"a_inch must be one of Martin & Moyce's column widths \[1\.125, 2\.25\]"),
    (lambda: cases.sloshing(10, amplitude=float("nan")), r"amplitude \(a/h\) must be finite"),  # blamed on "points"
    (lambda: cases.sloshing(10, amplitude=1.5), r"amplitude \(a/h\) must be in \(-1, 1\)"),
    (lambda: cases.taylor_green(16, perturb=float("nan")), r"perturb \(fraction of dx\) must be finite"),
    (lambda: cases.taylor_green(16, perturb=0.6), r"perturb \(fraction of dx\) must be in \[0, 0\.5\)"),
])
def test_case_builders_name_a_bad_input(call, match):
    with pytest.raises(ParameterError, match=match):
        call()
