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


def test_the_linear_eos_starts_hydrostatic_too():
    """eos='linear' started at rho0 everywhere (p = 0: an acoustic transient); the Tait start was hydrostatic."""
    for eos in ("tait", "linear"):
        scene = Scene(DX, 2).add_fluid_block([0, 0], [0.5, 0.5]).add_tank([0, 0], [0.5, 1.0])
        x, p = _bottom_pressures(scene, eos=eos, sound_speed=40.0)
        np.testing.assert_allclose(p, RHO0 * G * (0.5 - x[:, 1]), rtol=1e-4, atol=0.5, err_msg=eos)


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
])
def test_case_builders_name_a_bad_input(call, match):
    with pytest.raises(ParameterError, match=match):
        call()
