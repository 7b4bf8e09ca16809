"""LBM at the extremes (issue 8): tau -> 1/2+, high Reynolds number at fixed resolution, Mach near 0.3.

Each case either works to a stated accuracy or fails with a message that names
the cause (tau / viscosity, Mach number against c_s = 1/sqrt(3), grid Reynolds
number), the step and the lattice node, and a remedy.
"""

import re
import warnings

import jax
import numpy as np
import pytest

from particlejax import lbm
from particlejax.core import ParameterError, SimulationError
from particlejax.lbm import flows
from particlejax.lbm import model as M

# ``flows.advance`` with the step count traced: one compiled program per lattice for any number of
# steps (``flows.advance_jit`` compiles once per distinct count).
_advance = jax.jit(flows.advance)


def _shear_layer(n=32, u0=0.1):
    """Periodic double shear layer (Minion & Brown 1997): the standard under-resolution trap."""
    c = (np.arange(n) + 0.5) / n
    X, Y = np.meshgrid(c, c)
    u = u0 * np.where(Y <= 0.5, np.tanh(80 * (Y - 0.25)), np.tanh(80 * (0.75 - Y)))
    v = 0.05 * u0 * np.sin(2 * np.pi * (X + 0.25))
    return lbm.init(lbm.make_geometry((n, n)), 1.0, np.stack([u, v], axis=-1))


def _step_and_node(msg):
    m = re.search(r"at step (\d+) at lattice node \(y=(\d+), x=(\d+)\)", msg)
    assert m, msg
    return int(m.group(1)), (int(m.group(2)), int(m.group(3)))


@pytest.mark.parametrize("tau", [0.5, 0.45, float("nan")])
def test_tau_at_or_below_half_is_refused_naming_viscosity(tau):
    with pytest.raises(ParameterError, match=r"tau must be in \(0\.5, inf\).*viscosity"):
        lbm.make_params(tau)
    with pytest.raises(ParameterError, match="tau"):
        lbm.UnitConverter.from_viscosity(1e-3, 1e-6, tau)


def test_tau_just_above_half_blows_up_with_step_node_and_cause():
    """tau = 1/2 + 1e-6 is legal (nu > 0) but BGK cannot resolve the shear layer: warned before, located when it fails."""
    state = _shear_layer()
    params = lbm.make_params(0.5 + 1e-6)
    with pytest.warns(UserWarning, match=r"grid Reynolds number \|u\| dx/nu = .* > ~20"):
        with pytest.raises(SimulationError) as err:
            lbm.run(state, params, 3000, save_every=100)
    msg = str(err.value)
    # the supersonic check fires a few steps before the density becomes NaN
    assert msg.startswith("supersonic check failed")
    assert "tau close to 1/2" in msg and "grid Reynolds number" in msg
    at, node = _step_and_node(msg)
    # the reported step and node are exact: one step earlier every node is subsonic
    before = _advance(state, params, at - 1)
    assert _first_supersonic(before) is None
    assert _first_supersonic(_advance(before, params, 1)) == node


def _first_supersonic(state):
    u = np.asarray(lbm.macroscopic(state)[1], float)
    bad = np.argwhere(~(np.hypot(u[..., 0], u[..., 1]) < M.SOUND_SPEED))
    return tuple(int(i) for i in bad[0]) if len(bad) else None


def test_high_reynolds_cavity_at_fixed_resolution_warns_then_reports_node():
    """16^2 cavity at Re = 16000 (grid Re = 1000): make_params warns, the run names the node."""
    with pytest.warns(UserWarning, match=r"wall_velocity: grid Reynolds number .* use more lattice nodes"):
        state, params = flows.cavity(16, reynolds=16000.0, lid_speed=0.1, collision="bgk")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the same warning again before the run
        with pytest.raises(SimulationError) as err:
            lbm.run(state, params, 2000, save_every=100)
    at, (y, x) = _step_and_node(str(err.value))
    assert 0 < at <= 2000 and 1 <= y <= 16 and 1 <= x <= 16  # a fluid node, not the solid ring


def test_resolved_cavity_does_not_warn():
    # Re = 100 on 16^2: grid Re = 0.1 / (0.1 * 16 / 100) = 6.25
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        flows.cavity(16, reynolds=100.0, lid_speed=0.1, collision="bgk")


def test_mach_limits_name_speed_and_sound_speed():
    with pytest.warns(UserWarning, match=r"wall_velocity = \(0\.2, 0\.0\) is Mach 0\.346 > 0\.3.*c_s = 1/sqrt\(3\)"):
        lbm.make_params(0.8, wall_velocity=(0.2, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lbm.make_params(0.8, inlet_velocity=(0.17, 0.0))  # Ma = 0.294: no warning
    with pytest.raises(ParameterError, match=r"inlet_velocity.*lattice sound speed c_s = 1/sqrt\(3\) = 0\.5774"):
        lbm.make_params(0.8, inlet_velocity=(0.6, 0.0))
    geo = lbm.make_geometry((8, 8))
    with pytest.raises(ParameterError, match=r"velocity \(fastest node\).*sound speed"):
        lbm.init(geo, 1.0, (0.45, 0.45))  # each component < c_s, |u| = 0.64 > c_s
    with pytest.warns(UserWarning, match=r"velocity \(fastest node\).* is Mach 0\.39"):
        lbm.init(geo, 1.0, (0.16, 0.16))


def test_mach_029_taylor_green_stays_accurate():
    """Just below the warning (Ma = 0.289) the Taylor-Green decay differs from a Ma = 0.052 run by < 2 %.

    The weakly compressible LBM carries O(Ma^2) errors; measured 0.8 % here at
    n = 16, Re = 10, t = Re/4, while the lattice error at n = 16 is 2.5 % (both
    runs are within 3 % of exp(-2 nu k^2 t)).
    """
    amps = {}
    for u0 in (0.03, 0.167):
        with warnings.catch_warnings():
            warnings.simplefilter("error")
            state, params, nu, k = flows.taylor_green(16, u0, 10.0)
        steps = int(round(2.5 / (u0 * k)))
        t = steps * u0 * k
        shape0 = np.asarray(lbm.macroscopic(state, params)[1][..., 0], float)
        u = np.asarray(lbm.macroscopic(_advance(state, params, steps), params)[1][..., 0], float)
        amps[u0] = float(np.sum(u * shape0) / np.sum(shape0**2))
        assert abs(amps[u0] / np.exp(-2.0 * t / 10.0) - 1.0) < 0.03
    assert abs(amps[0.167] / amps[0.03] - 1.0) < 0.02


def test_negative_density_counts_as_a_failure():
    state = lbm.init(lbm.make_geometry((8, 8)))
    f = list(state.f)
    f[0] = f[0].at[3, 5].set(-1.5)  # rho = 1 - 1.5 < 0 at (y=3, x=5), still finite
    bad = M.replace(state, f=tuple(f))
    assert not np.isfinite(np.asarray(bad.health()["density"])[3, 5])
    assert lbm.locate_nonfinite(bad) == (3, 5)
    assert "at lattice node (y=3, x=5)" in bad.locate_nonfinite("density") and "not positive" in bad.locate_nonfinite("density")
    with pytest.raises(SimulationError, match="initial state is not finite: density"):
        lbm.run(bad, lbm.make_params(0.8), 10, save_every=10)


# --------------------------------------------------------------------------- input validation (audit)
@pytest.mark.parametrize("tau", [np.array([0.4, 0.9]), [0.4]])
def test_tau_array_is_checked_element_wise(tau):
    with pytest.raises(ParameterError, match=r"tau must be in \(0\.5, inf\).*got tau = \[0\.4\] \(1 of"):
        lbm.make_params(tau)


def test_run_rechecks_tau_and_param_dtype():
    from particlejax.core import precision, replace

    state = lbm.init(lbm.make_geometry((8, 8)))
    p = lbm.make_params(0.8)
    with pytest.raises(ParameterError, match=r"tau must be in \(0\.5, inf\).*got tau = 0\.2"):
        lbm.run(state, replace(p, tau=0.2), 10, save_every=10)
    with precision("float64"):
        p64 = lbm.make_params(0.8)
        with pytest.raises(ParameterError, match=r"params\.tau must have the state's dtype float32; got float64"):
            state.check_params(p64)  # what the runner calls first
    assert "tau = 0.6" in state.instability_hint(lbm.make_params(np.array([0.6, 0.9])))


@pytest.mark.parametrize("kw, match", [
    (dict(wall_velocity=(0.1, 0.0)), r"params.wall_velocity = \[0.1, 0.0\] but the state has no moving wall nodes"),
    (dict(inlet_velocity=(0.05, 0.0)), r"params.inlet_velocity = .* no velocity inlet"),
    (dict(sc_coupling=-5.0), r"params.sc_coupling = -5 but the state has no Shan-Chen forcing"),
])
def test_a_parameter_with_nothing_to_act_on_is_refused(kw, match):
    """A lid speed without moving nodes, an inflow without an inlet, a Shan-Chen coupling without Shan-Chen: each
    ran silently with no flow at all (max |u| = 0)."""
    state = lbm.init(lbm.make_geometry((8, 8), walls=("bottom", "top")))
    with pytest.raises(ParameterError, match=match):
        lbm.run(state, lbm.make_params(0.8, **kw), 10, save_every=10)


def test_supersonic_flow_is_stopped_naming_the_node():
    """A body force driving a periodic flow past c_s: the health check stops the run."""
    state = lbm.init(lbm.make_geometry((32, 32)))  # the shear layer's lattice and chunks: its compiled run is reused
    params = lbm.make_params(0.8, body_force=(0.1, 0.0))  # |u| = 0.1 (t + 1/2): 0.65 >= c_s at step 6
    with pytest.raises(SimulationError, match=r"supersonic check failed at step 6 at lattice node \(y=0, x=0\).*\|u\| = 0\.65 >= the lattice sound speed"):
        lbm.run(state, params, 3000, save_every=100)


def test_inlet_profile_counts_in_the_inlet_mach_limit():
    geo = lbm.make_geometry((8, 8), walls=("bottom", "top"), velocity_side="left", pressure_side="right", inlet_profile=np.full(8, 4.0))
    state = lbm.init(geo)
    params = lbm.make_params(0.8, inlet_velocity=(0.15, 0.0))
    with pytest.raises(ParameterError, match=r"inlet_velocity \* max\|inlet_profile\| \(4\).*must be below the lattice sound speed"):
        lbm.run(state, params, 10, save_every=10)
    assert "max |u| = 0.6 " in state.instability_hint(params)


@pytest.mark.parametrize("kw, match", [
    (dict(velocity_side="left", pressure_side="left"), r"velocity_side and pressure_side must be different sides; both are 'left'"),
    (dict(walls=("left", "bottom", "top"), velocity_side="left", pressure_side="right"), r"velocity_side='left' must be an open side"),
    (dict(walls=("bottom",), lid="top", pressure_side="top"), r"pressure_side='top' must be an open side"),
])
def test_contradictory_boundaries_are_refused(kw, match):
    with pytest.raises(ParameterError, match=match):
        lbm.make_geometry((8, 8), **kw)


def test_init_with_params_reports_the_given_velocity_at_frame_0():
    params = lbm.make_params(0.8, body_force=(1e-3, 0.0))
    state = lbm.init(lbm.make_geometry((4, 4)), 1.0, (0.05, 0.0), params=params)
    np.testing.assert_allclose(np.asarray(state.frame()["velocity"])[..., 0], 0.05, rtol=1e-6)


def test_grid_writer_append_drops_frames_after_the_checkpoint(tmp_path):
    from particlejax.lbm.io import GridWriter, read_fields

    state = lbm.init(lbm.make_geometry((4, 4)))
    params = lbm.make_params(0.8)
    path = tmp_path / "resume.h5"
    with GridWriter(path) as out:
        lbm.run(state, params, 20, save_every=10, frames_per_chunk=1, output=out)
        ckpt = lbm.run(state, params, 10, save_every=10).state
        out.write_checkpoint(ckpt)  # as if killed after the chunk ending at 10, before the checkpoint at 20
    with GridWriter(path, mode="a") as out:
        lbm.run(state, params, 30, save_every=10, frames_per_chunk=1, output=out, resume=str(path))
    fields = read_fields(path)
    assert fields["step"].tolist() == [0, 10, 20, 30]
    assert len(fields["velocity"]) == 4


def test_grid_writer_append_keeps_the_files_dx_and_dt(tmp_path):
    """Mode "a" took dx = dt = 1 by default and overwrote the file's: a resumed run's times were in lattice
    units after physical ones (steps 0, 100, 200 at times 0, 0.1, 200)."""
    from particlejax.lbm.io import GridWriter, read_fields

    path = tmp_path / "g.h5"
    field = {"density": np.ones((2, 3, 4))}
    with GridWriter(path, dx=0.01, dt=0.001) as out:
        out.append_frames([0, 100], [0, 100], field)
    with GridWriter(path, mode="a") as out:
        assert (out.dx, out.dt) == (0.01, 0.001)
        out.append_frames([200], [200], {"density": np.ones((1, 3, 4))})
    np.testing.assert_allclose(read_fields(path)["time"], [0.0, 0.1, 0.2])
    with pytest.raises(ParameterError, match=r"dt=0.002 differs from the dt = 0.001 of .*g.h5"):
        GridWriter(path, mode="a", dt=0.002)
    with GridWriter(path, mode="a", dx=0.01, dt=0.001):  # repeating the file's values is fine
        pass


@pytest.mark.parametrize("kw, match", [
    (dict(dx=np.inf), r"dx must be finite and in \(0, inf\); got inf"),  # was accepted
    (dict(dt="1"), r"dt must be a number in \(0, inf\); got '1'"),  # a raw TypeError
    (dict(dx=None, dt=0.0), r"dt must be in \(0, inf\); got 0"),
])
def test_grid_writer_refuses_bad_spacing_and_step(tmp_path, kw, match):
    from particlejax.lbm.io import GridWriter

    with pytest.raises(ParameterError, match=match):
        GridWriter(tmp_path / "g.h5", **kw)


def test_grid_writer_refuses_a_changed_field_set(tmp_path):
    """The datasets got different lengths, and the XDMF frame k read other frames' rows."""
    from particlejax.lbm.io import GridWriter, read_fields

    path = tmp_path / "g.h5"
    both = {"density": np.ones((1, 3, 4)), "velocity": np.zeros((1, 3, 4, 2))}
    with GridWriter(path) as out:
        out.append_frames([0], [0], both)
        with pytest.raises(ParameterError, match=r"frame fields changed: the file holds \['density', 'velocity'\]"):
            out.append_frames([1], [1], {"density": np.ones((1, 3, 4))})
    with GridWriter(path, mode="a") as out:  # the set is read back from the file
        with pytest.raises(ParameterError, match=r"frame fields changed"):
            out.append_frames([1], [1], {"velocity": np.zeros((1, 3, 4, 2))})
        out.append_frames([1], [1], both)
    fields = read_fields(path)
    assert len(fields["step"]) == len(fields["density"]) == len(fields["velocity"]) == 2


@pytest.mark.parametrize("name, value", [
    ("body_force", (np.nan, 0.0)),
    ("gravity", (np.inf, 0.0)),
    ("wall_velocity", (np.nan, 0.0)),
    ("inlet_velocity", (0.0, -np.inf)),
    ("sc_coupling", np.nan),
    ("sc_wall_density", np.inf),
])
def test_non_finite_parameters_are_refused_by_name(name, value):
    """A NaN force, lid speed or coupling ran until "density became NaN at step 1 ... max |u| = 0", naming nothing."""
    with pytest.raises(ParameterError, match=rf"^{name} must be finite"):
        lbm.make_params(0.8, **{name: value})


@pytest.mark.parametrize("name, value, match", [
    ("body_force", (1e-5, 0.0, 0.0), r"body_force must be a 2-vector \(Fx, Fy\), shape \(2,\) on the D2Q9 lattice; got shape \(3,\)"),
    ("gravity", 9.81, r"gravity must be a 2-vector \(gx, gy\), shape \(2,\) on the D2Q9 lattice; got shape \(\)"),
    ("wall_velocity", np.zeros((2, 2)), r"wall_velocity must be a 2-vector \(ux, uy\), shape \(2,\) on the D2Q9 lattice; got shape \(2, 2\)"),
    ("sc_coupling", (1.0, 2.0), r"sc_coupling must be a scalar; got shape \(2,\)"),
])
def test_parameter_of_the_wrong_shape_is_refused(name, value, match):
    with pytest.raises(ParameterError, match=match):
        lbm.make_params(0.8, **{name: value})


def test_make_params_accepts_traced_values():
    """Calibration differentiates through the parameters: the checks skip tracers (no compilation here)."""
    def force_x(f):
        p = lbm.make_params(0.8 + f, body_force=(f, 0.0), gravity=(0.0, -f), wall_velocity=(f, 0.0), sc_coupling=f)
        return p.body_force[0] + p.sc_coupling
    assert float(jax.grad(force_x)(1e-3)) == 2.0


@pytest.mark.parametrize("kw, match", [
    (dict(moving=np.ones(6, bool)), r"moving mask must have shape \(5, 6\) \(ny, nx\); got \(6,\)"),
    (dict(moving=np.ones((5, 7), bool)), r"moving mask must have shape \(5, 6\) \(ny, nx\); got \(5, 7\)"),
    (dict(velocity_side="left", inlet_profile=np.full(5, np.nan)), r"inlet_profile must be finite"),
])
def test_geometry_masks_and_profile_are_checked(kw, match):
    with pytest.raises(ParameterError, match=match):
        lbm.make_geometry((5, 6), walls=("bottom", "top"), **kw)


def test_moving_nodes_must_be_solid():
    """A moving mask given without its solid mask was dropped (moving &= solid): the "moving obstacle" stood
    still and the run gave a plain channel.  Refused, naming the first such node; moving nodes that are solid,
    or on a wall, are kept."""
    block = np.zeros((5, 6), bool)
    block[2, 3] = True
    with pytest.raises(ParameterError, match=r"moving nodes must be solid .*1 node\(s\) of the moving mask .*\(y, x\) = \(2, 3\); pass them in solid too"):
        lbm.make_geometry((5, 6), walls=("bottom", "top"), moving=block)
    kept = lbm.make_geometry((5, 6), walls=("bottom", "top"), solid=block, moving=block)
    assert kept.has_moving and bool(kept.moving[2, 3]) and int(kept.moving.sum()) == 1
    on_wall = np.zeros((5, 6), bool)
    on_wall[0, :] = True  # the bottom wall's row moving (a belt)
    assert int(lbm.make_geometry((5, 6), walls=("bottom", "top"), moving=on_wall).moving.sum()) == 6


@pytest.mark.parametrize("kw, match", [
    (dict(density=np.ones((7, 8))), r"density must be a scalar or broadcast to the lattice shape \(6, 8\) \(ny, nx\); got shape \(7, 8\)"),
    (dict(density_2=np.ones(6), shan_chen="two"), r"density_2 must be a scalar or broadcast to the lattice shape \(6, 8\) \(ny, nx\); got shape \(6,\)"),
])
def test_init_field_of_the_wrong_shape_is_refused(kw, match):
    with pytest.raises(ParameterError, match=match):
        lbm.init(lbm.make_geometry((6, 8)), **kw)


def test_grid_writer_append_refuses_steps_already_in_the_file(tmp_path):
    """Re-running from step 0 without ``resume`` into an appended file stored steps [0 10 20 0 10 20]."""
    from particlejax.lbm.io import GridWriter, read_fields

    path = tmp_path / "again.h5"
    frames = lambda n: {"density": np.ones((n, 4, 4)), "velocity": np.zeros((n, 4, 4, 2))}  # noqa: E731
    with GridWriter(path) as out:
        out.append_frames([0, 10, 20], [0.0, 10.0, 20.0], frames(3))
    with GridWriter(path, mode="a") as out:
        with pytest.raises(ParameterError, match=r"increasing step order: .* already ends at step 20, got step 0 \(resume with run\(\.\.\., resume=\.\.\.\) or open the file with mode='w'"):
            out.append_frames([0, 10, 20], [0.0, 10.0, 20.0], frames(3))
        with pytest.raises(ParameterError, match=r"steps must increase strictly within a call; got \[30, 30\]"):
            out.append_frames([30, 30], [30.0, 30.0], frames(2))
        with pytest.raises(ParameterError, match=r"frame field 'velocity' has 1 frames, expected 2"):
            out.append_frames([30, 40], [30.0, 40.0], {"density": np.ones((2, 4, 4)), "velocity": np.zeros((1, 4, 4, 2))})
        out.append_frames([30], [30.0], frames(1))  # continuing after the last step is fine
    fields = read_fields(path)
    assert fields["step"].tolist() == [0, 10, 20, 30]  # nothing written twice, nothing lost, nothing half-written
    assert len(fields["time"]) == len(fields["density"]) == len(fields["velocity"]) == 4


def test_a_fractional_lattice_shape_and_an_unused_second_density_are_refused():
    # (5.7, 6) was silently truncated to a (5, 6) lattice; density_2 without shan_chen="two" was silently dropped
    with pytest.raises(ParameterError, match=r"shape must be two integers \(ny >= 3, nx >= 1\); got \(5.7, 6\)"):
        lbm.make_geometry((5.7, 6))
    with pytest.raises(ParameterError, match=r"density_2 is given but shan_chen = 'none': .*shan_chen='two'"):
        lbm.init(lbm.make_geometry((6, 8)), density_2=1.0)
