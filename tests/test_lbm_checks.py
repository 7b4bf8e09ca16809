"""Checks of particlejax.lbm found by the LBM audit: two-component boundaries and walls, 16-bit
images, frame 0 of lbm.run, perpendicular Zou-He sides, lbm.kick and lbm.populations."""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import lbm
from particlejax.core import ParameterError, precision, replace
from particlejax.lbm import accuracy, flows, native
from particlejax.lbm import lattice as L
from particlejax.lbm import model as M
from particlejax.lbm.io import solid_from_image

# --- two-component Shan-Chen --------------------------------------------------------


def test_two_component_pressure_side_refused():
    """Zou-He pressure imposes outlet_density on each component (rho_2 = 1 flooded in): refused."""
    geo = lbm.make_geometry((6, 8), walls=("bottom", "top"), velocity_side="left", pressure_side="right")
    msg = r"pressure_side='right' cannot be used with shan_chen='two'.*per-component outlet density is not implemented"
    with pytest.raises(ParameterError, match=msg):
        lbm.init(geo, 1.0, density_2=0.05, shan_chen="two")
    # a state that reached the geometry some other way is refused by step (static check, trace time)
    ok = lbm.init(lbm.make_geometry((6, 8), walls=("bottom", "top"), velocity_side="left"), 1.0, density_2=0.05, shan_chen="two")
    with pytest.raises(ParameterError, match=msg):
        lbm.step(replace(ok, geometry=geo), lbm.make_params(1.0, sc_coupling=0.5, inlet_velocity=(0.01, 0.0)))
    with pytest.raises(ParameterError, match=msg):
        replace(ok, geometry=geo).check_params(lbm.make_params(1.0, sc_coupling=0.5))
    lbm.init(geo, 1.0)  # one component: fine


def test_two_component_walls_carry_no_psi_hand_calculation():
    """Uniform mixture at rest between walls: F_1 = -G rho_1 sum_i w_i psi_2(x + e_i) e_i (Shan & Chen 1993)
    with psi = 0 on the solid row below: at y = 1 only the e_y = +1 neighbours (w = 1/9, 1/36, 1/36) count,
    F_1y = -G rho_1(1) rho_2(2) (1/9 + 2/36) = -0.9 * 0.3 * 0.3 / 6 = -1.35e-2, at step 0 and after a step."""
    G, r = 0.9, 0.3
    with precision("float64"):
        geo = lbm.make_geometry((12, 2), walls=("bottom", "top"))
        p = lbm.make_params(1.0, sc_coupling=G)
        s0 = lbm.init(geo, r, density_2=r, shan_chen="two")
        s1 = lbm.step(s0, p)
        for s, label in ((s0, "step 0"), (s1, "step 1")):
            rho1 = np.asarray(1.0 + L.moments(s.f)[0])
            rho2 = np.asarray(1.0 + L.moments(s.g)[0])
            (_, fy1), (_, fy2) = M._forces(s, p, jnp.asarray(rho1), jnp.asarray(rho2))
            hand1 = -G * rho1[1, 0] * rho2[2, 0] / 6.0
            hand2 = -G * rho2[1, 0] * rho1[2, 0] / 6.0
            np.testing.assert_allclose(float(fy1[1, 0]), hand1, rtol=1e-12, err_msg=label)
            np.testing.assert_allclose(float(fy2[1, 0]), hand2, rtol=1e-12, err_msg=label)
            np.testing.assert_allclose(float(fy1[-2, 0]), G * rho1[-2, 0] * rho2[-3, 0] / 6.0, rtol=1e-12, err_msg=label)  # top wall
        np.testing.assert_allclose(-G * r * r / 6.0, -1.35e-2, rtol=1e-12)
        (_, fy1), _ = M._forces(s0, p, jnp.full((12, 2), r), jnp.full((12, 2), r))
        np.testing.assert_allclose(float(fy1[1, 0]), -1.35e-2, rtol=1e-12)
        # the same through the public API: Guo velocity (F_1 + F_2)/2 / (rho_1 + rho_2) at rest
        _, u = lbm.macroscopic(s0, p)
        np.testing.assert_allclose(float(u[1, 0, 1]), 0.5 * (2 * -1.35e-2) / (2 * r), rtol=1e-12)


# --- images ---------------------------------------------------------------------------


def _grey_columns(dtype, full):
    img = np.zeros((4, 8), dtype)
    img[:, 4:] = full
    img[:, 2:4] = round(0.46 * full)  # mid-grey, darker than 0.5 of full scale: solid
    return img


def test_two_component_body_force_is_shared_by_mass_fraction():
    """A uniform 0.7/0.3 mixture under body_force F: both components gain F t / rho (no relative drift).

    All of F went on component 1, which then moved through component 2: u_1 = 5.013e-4, u_2 = 4.970e-4 after
    50 steps (0.9 % apart) where both are 50 F / rho = 5e-4 exactly (momentum balance of a uniform periodic box).
    """
    geo = lbm.make_geometry((4, 6))
    with precision("float64"):
        state = lbm.init(geo, np.full((4, 6), 0.7), density_2=np.full((4, 6), 0.3), shan_chen="two")
        params = lbm.make_params(0.8, body_force=(1e-5, -2e-6), sc_coupling=0.5)  # uniform: no Shan-Chen force
        state = flows.advance_jit(state, params, 50)
        d1, jx1, jy1 = L.moments(state.f)
        d2, jx2, jy2 = L.moments(state.g)
        for j, d in ((jx1, d1), (jx2, d2)):
            np.testing.assert_allclose(np.asarray(j / (1.0 + d)), 50 * 1e-5, rtol=1e-10)
        for j, d in ((jy1, d1), (jy2, d2)):
            np.testing.assert_allclose(np.asarray(j / (1.0 + d)), -50 * 2e-6, rtol=1e-10)
        rho, u = lbm.macroscopic(state, params)  # with the Guo half-force shift of the whole force
        np.testing.assert_allclose(np.asarray(u[..., 0]), 50.5 * 1e-5, rtol=1e-10)


def test_solid_from_image_uses_the_dtype_full_scale(tmp_path):
    expected = np.array([1, 1, 1, 1, 0, 0, 0, 0], bool)
    img16 = _grey_columns(np.uint16, 65535)
    np.testing.assert_array_equal(solid_from_image(img16, 0.5)[0], expected)  # was 0.46 * 257 > 1: fluid
    np.testing.assert_array_equal(solid_from_image(_grey_columns(np.uint8, 255), 0.5)[0], expected)
    np.testing.assert_array_equal(solid_from_image(img16.astype(float) / 65535, 0.5)[0], expected)
    Image = pytest.importorskip("PIL.Image")
    path = tmp_path / "grey16.tif"
    Image.fromarray(img16).save(path)  # matplotlib reads it as uint16
    np.testing.assert_array_equal(solid_from_image(path, 0.5)[0], expected)
    # "darker than threshold": a pixel exactly at it is fluid (and solid with solid_is_dark=False, the complement)
    edge = np.array([[0.25, 0.5, 0.75]])
    np.testing.assert_array_equal(solid_from_image(edge, 0.5)[0], [True, False, False])
    np.testing.assert_array_equal(solid_from_image(edge, 0.5, solid_is_dark=False)[0], [False, True, True])
    with pytest.raises(ParameterError, match=r"floats in \[0, 1\].*got 255"):
        solid_from_image(_grey_columns(np.uint8, 255).astype(float), 0.5)  # 0..255 as floats: ambiguous, refused
    with pytest.raises(ParameterError, match=r"floats in \[0, 1\].*got nan"):
        solid_from_image(np.full((3, 3), np.nan), 0.5)
    with pytest.raises(ParameterError, match=r"unsigned integers.*got dtype int64"):
        solid_from_image(np.array([[0, 255], [255, 0]]), 0.5)


# --- frame 0 of lbm.run -----------------------------------------------------------------


def test_run_frame0_is_macroscopic_with_the_run_params():
    """frame 0 used init's forcing record (zero without params): no Guo F/2 shift, no Shan-Chen force."""
    with precision("float64"):
        geo = lbm.make_geometry((6, 4), walls=("bottom", "top"))
        state = lbm.init(geo)
        p = lbm.make_params(0.8, body_force=(1e-4, 0.0))
        res = lbm.run(state, p, 2, save_every=1)
        u0 = np.asarray(res.frames["velocity"][0])
        np.testing.assert_allclose(u0[1:-1, :, 0], 0.5e-4, rtol=1e-12)  # u = (j + F/2)/rho, j = 0, rho = 1
        np.testing.assert_allclose(u0, np.asarray(lbm.macroscopic(state, p)[1]), rtol=0, atol=1e-15)
        # the trajectory is the steps' (the forcing record is not read by a step)
        ref = lbm.step(lbm.step(state, p), p)
        for a, b in zip(res.state.f, ref.f):
            np.testing.assert_allclose(np.asarray(a), np.asarray(b), rtol=1e-12, atol=1e-18)  # jit vs eager roundoff
        # single-component Shan-Chen: the interaction force is in frame 0 too
        rho = 1.0 + 0.1 * np.random.default_rng(0).random((8, 8))
        sc = lbm.init(lbm.make_geometry((8, 8)), rho, shan_chen="single")
        psc = lbm.make_params(1.0, sc_coupling=-4.0)
        res = lbm.run(sc, psc, 1, save_every=1)
        want = np.asarray(lbm.macroscopic(sc, psc)[1])
        assert np.abs(want).max() > 1e-3
        np.testing.assert_allclose(np.asarray(res.frames["velocity"][0]), want, rtol=0, atol=1e-15)


# --- perpendicular Zou-He sides -----------------------------------------------------------


@pytest.mark.parametrize("vside, pside, walls, corner", [
    ("left", "top", ("bottom", "right"), (5, 0)),
    ("bottom", "right", ("left", "top"), (0, 7)),
    ("top", "right", ("left", "bottom"), (5, 7)),
    ("right", "bottom", (), (0, 7)),
])
def test_perpendicular_velocity_and_pressure_sides_with_fluid_corner_refused(vside, pside, walls, corner):
    msg = (rf"velocity_side='{vside}' and pressure_side='{pside}' are perpendicular and share the corner node "
           rf"\(y, x\) = \({corner[0]}, {corner[1]}\), which is fluid")
    with pytest.raises(ParameterError, match=msg):
        lbm.make_geometry((6, 8), walls=walls, velocity_side=vside, pressure_side=pside)
    solid = np.zeros((6, 8), bool)
    solid[corner] = True  # a solid corner belongs to neither boundary: fine
    geo = lbm.make_geometry((6, 8), walls=walls, solid=solid, velocity_side=vside, pressure_side=pside)
    assert geo.pressure_side == pside
    lbm.make_geometry((6, 8), walls=("bottom", "top"), velocity_side="left", pressure_side="right")  # opposite sides


# --- kick and populations ---------------------------------------------------------------


def test_kick_checks_delta_velocity():
    geo = lbm.make_geometry((6, 6))
    state, p = lbm.init(geo), lbm.make_params(0.8)
    with pytest.raises(ParameterError, match=r"delta_velocity must be finite"):
        lbm.kick(state, p, (float("nan"), 0.0))
    with pytest.raises(ParameterError, match=r"velocity after kick.*must be below the lattice sound speed"):
        lbm.kick(state, p, (0.9, 0.0))
    with pytest.raises(ParameterError, match=r"delta_velocity must have shape \(2,\) or \(6, 6, 2\).*got shape \(3,\)"):
        lbm.kick(state, p, (0.1, 0.0, 0.0))
    with pytest.raises(ParameterError, match=r"delta_velocity must have shape.*got shape \(6, 6\)"):
        lbm.kick(state, p, np.zeros((6, 6)))
    with pytest.warns(UserWarning, match=r"velocity after kick.*Mach"):
        lbm.kick(state, p, (0.2, 0.0))
    # the bounds sit at c_s = 1/sqrt(3) = 0.577 (refused) and Ma = |u|/c_s = 0.3 (warned), not at c_s^2 = 1/3:
    # 0.6 is refused, 0.5 (Ma 0.87) only warns, 0.15 (Ma 0.26) is silent (grid Re 0.15/nu = 1.5 with nu = 0.1)
    with pytest.raises(ParameterError, match=r"velocity after kick.*must be below the lattice sound speed"):
        lbm.kick(state, p, (0.6, 0.0))
    with pytest.warns(UserWarning, match=r"velocity after kick.*Mach 0\.866"):
        lbm.kick(state, p, (0.5, 0.0))
    # the kicked flow u + du is checked, not du: 0.4 + 0.2 is supersonic though 0.2 alone is not
    with pytest.warns(UserWarning, match=r"Mach"):
        moving = lbm.kick(state, p, (0.4, 0.0))
    with pytest.raises(ParameterError, match=r"velocity after kick \(fastest node\) = \(0\.6.*must be below the lattice sound"):
        lbm.kick(moving, p, (0.2, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lbm.kick(state, p, (0.15, 0.0))
        field = np.zeros((6, 6, 2))
        field[2, 3] = (0.01, -0.02)
        _, u = lbm.macroscopic(lbm.kick(state, p, field), p)
        np.testing.assert_allclose(np.asarray(u[2, 3]), (0.01, -0.02), atol=1e-6)
        # traced values pass (checked where they were concrete)
        out = jax.jit(lambda du: lbm.kick(state, p, du).f[1])(jnp.array([0.01, 0.0]))
        assert np.isfinite(np.asarray(out)).all()


def test_populations_component_checked():
    geo = lbm.make_geometry((4, 4))
    one = lbm.init(geo)
    two = lbm.init(geo, 0.5, density_2=0.25, shan_chen="two")
    np.testing.assert_allclose(float(lbm.populations(two, 1).sum()), 0.25 * 16, rtol=1e-5)
    np.testing.assert_allclose(float(lbm.populations(two, 0).sum()), 0.5 * 16, rtol=1e-5)
    for bad in (2, -1, 0.5, True):  # 2 and -1 used to return component 1
        with pytest.raises(ParameterError, match=r"component must be 0 \(f\) or 1"):
            lbm.populations(two, bad)
    with pytest.raises(ParameterError, match=r"component=1 needs a two-component state"):
        lbm.populations(one, 1)


@pytest.mark.parametrize("call, match", [
    (lambda: accuracy.poiseuille_error(8, tau=0.5), r"tau must be in \(0\.5, inf\)"),  # ZeroDivisionError
    (lambda: accuracy.poiseuille_error(8, tau=float("nan")), r"tau must be in \(0\.5, inf\)"),
    (lambda: accuracy.poiseuille_error(8, force=0.0), r"force must be a finite, non-zero number"),  # NaN error
    (lambda: flows.poiseuille_error(8, 0.8, 0.0, "bgk", 5), r"force must be a finite, non-zero number"),
    (lambda: accuracy.poiseuille_error(8.5), r"resolution must be an integer >= 2"),
    (lambda: accuracy.ghia_error(8, lid_speed=0.0), r"lid_speed must be in \(0"),  # ZeroDivisionError
    (lambda: accuracy.ghia_error(8, lid_speed=float("nan")), r"lid_speed must be"),
    (lambda: flows.cavity(6.5), r"n must be an integer >= 4"),  # named make_geometry's shape
    (lambda: flows.channel(0, 0.8, 1e-5), r"width must be an integer >= 1"),
    (lambda: flows.inflow_channel(8, 0, 0.05, 0.8), r"length must be an integer >= 1"),
    (lambda: native.advance(lbm.init(lbm.make_geometry((4, 4))), lbm.make_params(0.8), 2.7),
     r"steps must be an integer >= 1"),  # int() ran 2 steps
])
def test_flow_builders_and_accuracy_helpers_name_bad_inputs(call, match):
    with pytest.raises(ParameterError, match=match):
        call()


def test_tau_remedy_points_the_right_way():
    """tau - 1/2 = 3 nu dt / dx^2: the messages advised a coarser lattice, which moves tau towards 1/2."""
    with pytest.raises(ParameterError, match=r"finer dx") as info:
        lbm.UnitConverter.from_viscosity(1e-3, 1e-6, tau=0.5)
    assert "coarser" not in str(info.value)
    # and the relation itself: dt = (tau - 1/2) dx^2 / (3 nu) = 0.3 * 1e-6 / (3 * 1e-6) = 0.1 s
    assert lbm.UnitConverter.from_viscosity(1e-3, 1e-6, tau=0.8).dt == pytest.approx(0.1, rel=1e-12)
    with pytest.raises(ParameterError, match=r"finer lattice") as info:
        lbm.make_params(0.5)
    assert "coarser" not in str(info.value)


def test_lid_velocity_normal_to_the_lid_refused():
    """The lattice does not move, so a lid's normal velocity pumped mass through it (-0.32 per step on 16 nodes)."""
    state = lbm.init(lbm.make_geometry((8, 8), walls=("left", "right", "bottom"), lid="top"))
    with pytest.raises(ParameterError, match=r"params.wall_velocity = \[0.05, 0.02\] has a component uy = 0.02 normal "
                                             r"to the moving 'top' side.*only the tangential component"):
        state.check_params(lbm.make_params(0.8, wall_velocity=(0.05, 0.02)))
    state.check_params(lbm.make_params(0.8, wall_velocity=(0.05, 0.0)))
    side_lid = lbm.init(lbm.make_geometry((8, 8), walls=("right", "bottom", "top"), lid="left"))
    with pytest.raises(ParameterError, match=r"component ux = 0.01 normal to the moving 'left' side"):
        side_lid.check_params(lbm.make_params(0.8, wall_velocity=(0.01, 0.03)))
    # a moving obstacle is not a side: its velocity is the user's (Ladd's moving particles exchange mass too)
    obstacle = np.zeros((8, 8), bool)
    obstacle[3:5, 3:5] = True
    lbm.init(lbm.make_geometry((8, 8), solid=obstacle, moving=obstacle)).check_params(
        lbm.make_params(0.8, wall_velocity=(0.01, 0.02)))


def test_shan_chen_force_not_wrapped_across_open_sides():
    """Zou-He sides have no periodic neighbour: psi is extended with zero gradient there.  Wrapped, the inlet in
    uniform vapour felt the force of the liquid touching the outlet (-0.101, the interface's own magnitude)."""
    with precision("float64"):
        geo = lbm.make_geometry((6, 12), walls=("bottom", "top"), velocity_side="left", pressure_side="right")
        p = lbm.make_params(1.0, sc_coupling=-5.0, inlet_velocity=(0.005, 0.0), outlet_density=0.2)
        rho = np.full((6, 12), 0.2)
        rho[1:-1, -3:] = 1.9
        (fx, _), _ = M._forces(lbm.init(geo, rho, shan_chen="single"), p, jnp.asarray(rho))
        fx = np.asarray(fx)
        np.testing.assert_allclose(fx[1:-1, 0], 0.0, atol=1e-15)  # uniform vapour around the inlet
        np.testing.assert_allclose(fx[1:-1, -1], 0.0, atol=1e-15)  # uniform liquid around the outlet
        assert abs(fx[2, -4]) > 0.05  # the interface itself still feels it
        # two components: the same rule (psi_sigma = rho_sigma)
        mix = lbm.make_geometry((6, 12), walls=("bottom", "top"), velocity_side="left")
        r1 = np.full((6, 12), 0.9)
        r1[:, -2:] = 0.1
        state = lbm.init(mix, r1, density_2=1.0 - r1, shan_chen="two")
        (ax, _), (bx, _) = M._forces(state, lbm.make_params(1.0, sc_coupling=0.9), jnp.asarray(r1), jnp.asarray(1.0 - r1))
        np.testing.assert_allclose(np.asarray(ax)[1:-1, 0], 0.0, atol=1e-15)
        np.testing.assert_allclose(np.asarray(bx)[1:-1, 0], 0.0, atol=1e-15)
        # a periodic lattice is unchanged: the wrap is its neighbour
        per = lbm.make_geometry((6, 12), walls=("bottom", "top"))
        (fx_per, _), _ = M._forces(lbm.init(per, rho, shan_chen="single"), lbm.make_params(1.0, sc_coupling=-5.0),
                                   jnp.asarray(rho))
        assert abs(float(fx_per[2, 0])) > 0.05
