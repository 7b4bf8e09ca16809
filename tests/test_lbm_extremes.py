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
from particlejax.lbm import lattice as L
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


def test_grid_writer_reopened_without_resuming_keeps_every_frame(tmp_path):
    """Mode "a" dropped the frames past the checkpoint on opening, so frames appended by hand after a run (or a
    file only reopened) were lost; a resumed run's frames still replace them (the test above)."""
    from particlejax.lbm.io import GridWriter, read_fields

    path = tmp_path / "g.h5"
    with GridWriter(path) as out:
        out.append_frames([0, 10], [0, 10], {"density": np.ones((2, 3, 4))})
        out.write_checkpoint(lbm.init(lbm.make_geometry((3, 4))))  # the resume point: step 0
        out.append_frames([20], [20], {"density": np.ones((1, 3, 4))})
    with GridWriter(path, mode="a"):
        pass
    assert read_fields(path)["step"].tolist() == [0, 10, 20]
    with GridWriter(path, mode="a") as out:
        out.append_frames([30], [30], {"density": np.ones((1, 3, 4))})
    assert read_fields(path)["step"].tolist() == [0, 10, 20, 30]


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
    # the fields stay in lattice units beside the physical x and t, and say so
    with GridWriter(tmp_path / "u.h5", dx=0.01, dt=0.001) as out:
        out.append_frames([0], [0], {"density": np.ones((1, 3, 4)), "velocity": np.zeros((1, 3, 4, 2))})
    import h5py

    with h5py.File(tmp_path / "u.h5", "r") as f:
        assert f["fields/velocity"].attrs["unit"] == "lattice (dx/dt; times 10 for physical)"
        assert f["fields/density"].attrs["unit"] == "lattice"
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


# --------------------------------------------------------------------------- input validation (audit 2)
@pytest.mark.parametrize("call, match", [
    (lambda: lbm.UnitConverter.from_velocity(1e-3, 1.0, lattice_velocity=0.9), r"lattice_velocity must be in \(0, 0\.57735\); got 0\.9"),
    (lambda: lbm.UnitConverter.from_velocity(1e-3, 1.0, lattice_velocity=1 / np.sqrt(3)), r"lattice_velocity must be in \(0, 0\.57735\)"),
    (lambda: lbm.UnitConverter.from_velocity(1e-3, 1.0, lattice_velocity=np.nan), r"lattice_velocity must be finite and in \(0, 0\.57735\)"),
    (lambda: lbm.UnitConverter.from_reynolds(1.0, 100, 1.0, 1e-2, lattice_velocity=0.9), r"lattice_velocity must be in \(0, 0\.57735\)"),
    (lambda: lbm.UnitConverter.from_reynolds(1.0, 2.5, 1.0, 1e-2), r"n_nodes must be an integer >= 1; got 2\.5"),
    (lambda: lbm.UnitConverter(1e-3, 1e-4).lattice_velocity(np.nan), r"velocity must be finite"),
    (lambda: lbm.UnitConverter(1e-3, 1e-4).lattice_steps(np.nan), r"time must be finite and in \[0, inf\)"),
    (lambda: lbm.UnitConverter(1e-3, 1e-4).lattice_steps(-1.0), r"time must be in \[0, inf\); got -1"),
    (lambda: lbm.UnitConverter(1e-3, 1e-4).lattice_force_density(np.inf), r"force_density must be finite"),
])
def test_unit_converter_refuses_a_supersonic_lattice_velocity_and_non_finite_input(call, match):
    """from_velocity(lattice_velocity=0.9) built a Ma = 1.56 lattice (refused only by a later lattice_velocity());
    lattice_velocity(nan) returned nan, lattice_steps(-1) returned -10000 and lattice_steps(nan) a raw ValueError."""
    with pytest.raises(ParameterError, match=match):
        call()


@pytest.mark.parametrize("kw, geo_kw, match", [
    (dict(tau=np.full((3, 3), 0.8)), {}, r"params\.tau must be a scalar or broadcast to the lattice shape \(6, 8\) \(ny, nx\); got shape \(3, 3\)"),
    (dict(tau=np.array([0.8, 0.9])), {}, r"params\.tau must be .*got shape \(2,\)"),
    (dict(tau=0.8, magic=np.ones(3), collision="trt"), {}, r"params\.magic must be a scalar or broadcast to the lattice shape \(6, 8\)"),
    (dict(tau=0.8, outlet_density=np.ones(3)), dict(walls=("bottom", "top"), velocity_side="left", pressure_side="right"),
     r"params\.outlet_density must be a scalar or one value per node along the pressure side 'right', shape \(6,\); got shape \(3,\)"),
])
def test_per_node_parameter_that_does_not_fit_the_lattice_is_refused(kw, geo_kw, match):
    """These failed inside the step as raw JAX broadcasting TypeErrors / ValueErrors."""
    state = lbm.init(lbm.make_geometry((6, 8), **geo_kw))
    params = lbm.make_params(**kw)
    with pytest.raises(ParameterError, match=match):
        lbm.step(state, params)
    with pytest.raises(ParameterError, match=match):
        lbm.run(state, params, 2, save_every=1)


def test_per_node_parameters_that_fit_are_accepted():
    with pytest.raises(ParameterError, match=r"^tau must be a scalar or broadcast to the lattice shape \(ny, nx\); got shape \(2, 2, 2\)"):
        lbm.make_params(np.full((2, 2, 2), 0.8))
    state = lbm.init(lbm.make_geometry((6, 8)), 1.0, (0.01, 0.0))
    scalar = lbm.step(state, lbm.make_params(0.8, collision="trt"))
    field = lbm.step(state, lbm.make_params(np.full((6, 8), 0.8), magic=np.full((1, 8), M.TRT_MAGIC_HALFWAY), collision="trt"))
    np.testing.assert_allclose(np.asarray(field.f), np.asarray(scalar.f), atol=1e-7)
    geo = lbm.make_geometry((6, 8), walls=("bottom", "top"), velocity_side="left", pressure_side="right")
    s2 = lbm.init(geo)
    a = lbm.step(s2, lbm.make_params(0.8, inlet_velocity=(0.01, 0.0), outlet_density=1.01))
    b = lbm.step(s2, lbm.make_params(0.8, inlet_velocity=(0.01, 0.0), outlet_density=np.full(6, 1.01)))
    np.testing.assert_allclose(np.asarray(b.f), np.asarray(a.f), atol=1e-7)


def _non_equilibrium_periodic_state(shape=(6, 16)):
    """Random density and velocity, streamed once: init is at equilibrium (BGK and TRT would do nothing to it)."""
    rng = np.random.default_rng(4)
    state = lbm.init(lbm.make_geometry(shape), 1.0 + 0.02 * rng.standard_normal(shape), 0.03 * rng.standard_normal(shape + (2,)))
    return lbm.step(state, lbm.make_params(0.8))


def test_per_node_tau_relaxes_each_node_with_its_own_tau():
    """Collision is local and periodic streaming a pure shift: one step with tau = 0.6 on the left half and 1.3
    on the right gives, in each population i at node x, the scalar-tau run whose tau is that of the source node
    x - e_i.  (The uniform fields of the test above cannot tell a per-node tau from its first value.)"""
    state = _non_equilibrium_periodic_state()
    nx = 16
    left = np.arange(nx) < nx // 2
    kw = dict(body_force=(1e-4, -5e-5))  # the Guo term's (1 - omega/2) is per node too
    field = lbm.step(state, lbm.make_params(np.broadcast_to(np.where(left, 0.6, 1.3), (6, nx)), **kw))
    a = lbm.step(state, lbm.make_params(0.6, **kw))
    b = lbm.step(state, lbm.make_params(1.3, **kw))
    fa, fb = np.asarray(a.f), np.asarray(b.f)
    expected = np.stack([np.where(left[(np.arange(nx) - L.EX[i]) % nx], fa[i], fb[i]) for i in range(9)])
    assert np.abs(fa - fb).max() > 1e-4  # the two taus are told apart (measured 3e-2, 1e3 x the tolerance below)
    # float32: the same arithmetic per node; a field instead of a scalar may change only XLA's operation
    # order (|f - w| < 0.05, eps 6e-8 -> < 1e-8; measured 0)
    np.testing.assert_allclose(np.asarray(field.f), expected, rtol=0, atol=1e-7)


def test_trt_magic_is_used_per_node_and_lambda_of_bgk_gives_bgk():
    """TRT with Lambda = (tau - 1/2)^2 has tau- = tau+, i.e. it is BGK (Ginzburg 2008); per node with a tau
    field, and at tau = 1 with Lambda = 1/4.  Lambda = 3/16 (the default) is not BGK there."""
    state = _non_equilibrium_periodic_state()
    kw = dict(body_force=(1e-4, -5e-5))
    tau = np.broadcast_to(np.where(np.arange(16) < 8, 0.6, 1.3), (6, 16))
    bgk = np.asarray(lbm.step(state, lbm.make_params(tau, **kw)).f)
    trt = np.asarray(lbm.step(state, lbm.make_params(tau, magic=(tau - 0.5) ** 2, collision="trt", **kw)).f)
    # float32: tau- = 1/2 + Lambda/(tau - 1/2) equals tau to a few roundings, on |f - w| < 0.05 -> < 1e-8
    # (measured 2e-9); the differences asserted below are 1e4 x larger
    np.testing.assert_allclose(trt, bgk, rtol=0, atol=1e-7)
    bgk1 = np.asarray(lbm.step(state, lbm.make_params(1.0, **kw)).f)
    trt1 = np.asarray(lbm.step(state, lbm.make_params(1.0, magic=0.25, collision="trt", **kw)).f)
    halfway = np.asarray(lbm.step(state, lbm.make_params(1.0, collision="trt", **kw)).f)
    np.testing.assert_allclose(trt1, bgk1, rtol=0, atol=1e-7)
    assert np.abs(halfway - bgk1).max() > 1e-4  # Lambda = 3/16 relaxes the odd moments differently (measured 2e-3)


def test_per_node_outlet_density_sets_each_outlet_node():
    """Zou-He pressure acts after streaming on each outlet node alone: a field 1.01 / 1.03 along the outlet gives,
    row by row, the scalar-density runs (the uniform field of the test above cannot tell it from its first value)."""
    geo = lbm.make_geometry((6, 8), walls=("bottom", "top"), velocity_side="left", pressure_side="right")
    state = lbm.init(geo)
    kw = dict(inlet_velocity=(0.01, 0.0))
    rows = np.arange(6) >= 3
    field = lbm.step(state, lbm.make_params(0.8, outlet_density=np.where(rows, 1.03, 1.01), **kw))
    a = np.asarray(lbm.step(state, lbm.make_params(0.8, outlet_density=1.01, **kw)).f)
    b = np.asarray(lbm.step(state, lbm.make_params(0.8, outlet_density=1.03, **kw)).f)
    expected = a.copy()
    expected[:, rows, -1] = b[:, rows, -1]
    assert np.abs(a - b)[:, 1:-1, -1].max() > 1e-3  # the outlet density shows in the outlet column
    # float32, the same arithmetic per node (|f - w| < 0.05, eps 6e-8 -> < 1e-8; measured 0)
    np.testing.assert_allclose(np.asarray(field.f), expected, rtol=0, atol=1e-7)


def test_native_backend_with_a_per_node_tau_falls_back_or_is_refused():
    """backend='auto' crashed (cannot reshape (6, 8) into (1,)) instead of running the XLA step."""
    state = lbm.init(lbm.make_geometry((6, 8), walls=("bottom", "top")))
    tau = np.full((6, 8), 0.8)
    ref = lbm.step(state, lbm.make_params(tau, body_force=(1e-5, 0.0)))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # no compiler here: 'auto' says so once
        auto = lbm.step(state, lbm.make_params(tau, body_force=(1e-5, 0.0), backend="auto"))
    np.testing.assert_array_equal(np.asarray(auto.f), np.asarray(ref.f))
    with pytest.raises(ParameterError, match=r"backend='native' .* does not support: per-node tau \(shape \(6, 8\); a scalar only\)"):
        lbm.step(state, lbm.make_params(tau, body_force=(1e-5, 0.0), backend="native"))
    assert "per-node magic (shape (3, 1); a scalar only)" in lbm.native.unsupported(
        state, lbm.make_params(0.8, magic=np.ones((3, 1)), collision="trt"))


@pytest.mark.parametrize("shan_chen, params_kw, match", [
    ("none", dict(outlet_density=1.2), r"params\.outlet_density = 1\.2 but the state has no pressure boundary \(make_geometry\(pressure_side=\.\.\.\)\): it would be ignored"),
    ("none", dict(magic=0.25), r"params\.magic = 0\.25 but collision = 'bgk' \(the TRT Lambda; use collision='trt'\): it would be ignored"),
    ("two", dict(sc_coupling=0.9, sc_wall_density=0.05), r"params\.sc_wall_density = 0\.05 but the state has two-component Shan-Chen, whose walls carry no psi"),
    ("none", dict(sc_wall_density=0.05), r"params\.sc_wall_density = 0\.05 but the state has no Shan-Chen forcing"),
])
def test_more_parameters_with_nothing_to_act_on_are_refused(shan_chen, params_kw, match):
    """outlet_density without a pressure side, Lambda with BGK and a wall density with two components changed
    nothing at all (max |f_a - f_b| = 0 between runs with different values)."""
    geo = lbm.make_geometry((8, 8), walls=("bottom", "top"))
    rho = 1.0 + 0.1 * np.random.default_rng(1).random((8, 8))
    state = lbm.init(geo, rho, density_2=2.0 - rho, shan_chen="two") if shan_chen == "two" else lbm.init(geo)
    with pytest.raises(ParameterError, match=match):
        lbm.run(state, lbm.make_params(1.0, **params_kw), 10, save_every=10)


def test_default_valued_parameters_and_the_single_component_wall_density_still_run():
    """The refusals compare with the defaults: passing a default explicitly (flows.inflow_channel passes
    outlet_density=1.0) is fine, and the single-component wall density with walls is used."""
    geo = lbm.make_geometry((8, 8), walls=("bottom", "top"))
    explicit = lbm.make_params(1.0, outlet_density=1.0, magic=M.TRT_MAGIC_HALFWAY, sc_wall_density=1.0)
    lbm.run(lbm.init(geo), explicit, 2, save_every=2)
    single = lbm.init(geo, 0.5 + 0.5 * np.random.default_rng(1).random((8, 8)), shan_chen="single")
    lbm.run(single, lbm.make_params(1.0, sc_coupling=-3.0, sc_wall_density=0.5), 2, save_every=2)
    with pytest.raises(ParameterError, match=r"^sc_wall_density must be in \(0, inf\); got -2"):
        lbm.make_params(1.0, sc_coupling=-3.0, sc_wall_density=-2.0)  # was a "supersonic initial velocity" error
    with pytest.raises(ParameterError, match=r"^sc_wall_density must be a scalar; got shape \(2,\)"):
        lbm.make_params(1.0, sc_wall_density=np.ones(2))


def test_single_component_wall_density_wets_or_dewets_the_wall():
    """Walls carry psi(sc_wall_density) (Martys & Chen 1996): on a uniform rho = 1 liquid with attractive G < 0, a
    wall denser than the fluid pulls fluid into the first fluid row (wetting), a lighter one pulls it away; a wall
    at the fluid's density exerts no net force.  (The run above only shows the parameter is accepted.)"""
    geo = lbm.make_geometry((8, 8), walls=("bottom", "top"))
    state = lbm.init(geo, 1.0, shan_chen="single")
    first_rows = {}
    for wall in (0.16, 1.0, 1.95):
        params = lbm.make_params(1.0, sc_coupling=-3.0, **({} if wall == 1.0 else dict(sc_wall_density=wall)))
        rho = np.asarray(lbm.macroscopic(_advance(state, params, 5), params)[0])
        first_rows[wall] = (rho[1].mean(), rho[-2].mean())
    # measured after 5 steps: 0.743 (dry wall), 1.000, 1.124 (wet wall) in both first fluid rows; the bounds
    # are a quarter of the smaller shift and far above float32 roundoff
    assert all(abs(r - 1.0) < 1e-5 for r in first_rows[1.0]), first_rows
    assert all(r < 0.97 for r in first_rows[0.16]), first_rows
    assert all(r > 1.03 for r in first_rows[1.95]), first_rows


def test_geometry_refuses_an_unused_profile_and_a_non_binary_mask():
    """inlet_profile without velocity_side was kept and ignored; a NaN or 0.3 mask was cast to True (all solid)."""
    with pytest.raises(ParameterError, match=r"inlet_profile is given but velocity_side is None: .*would be ignored"):
        lbm.make_geometry((8, 10), inlet_profile=np.full(10, 7.0))
    for bad, shown in ((np.nan, "nan"), (0.3, "0.3")):
        mask = np.zeros((5, 6))
        mask[2, 3] = bad
        with pytest.raises(ParameterError, match=rf"solid mask must be boolean or hold only 0 and 1 \(finite\); got {shown} at \(y, x\) = \(2, 3\)"):
            lbm.make_geometry((5, 6), solid=mask)
    with pytest.raises(ParameterError, match=r"moving mask must be boolean or hold only 0 and 1"):
        lbm.make_geometry((5, 6), walls=("bottom",), moving=np.full((5, 6), 0.5))
    mask = np.zeros((5, 6))
    mask[2, 3] = 1.0
    np.testing.assert_array_equal(np.asarray(lbm.make_geometry((5, 6), solid=mask).solid), mask == 1)


def test_channel_with_a_negative_force_starts_from_the_mirrored_parabola():
    """np.clip(profile, 0, None) zeroed the whole analytic start of a negative force: it started from rest."""
    from particlejax.lbm import accuracy

    up, down = flows.channel(8, 0.8, 1e-5)[0], flows.channel(8, 0.8, -1e-5)[0]
    u_up, u_down = (np.asarray(lbm.macroscopic(s)[1])[..., 0] for s in (up, down))
    np.testing.assert_allclose(u_down, -u_up, atol=1e-12)
    assert u_up[0].max() == u_up[-1].max() == 0.0 and u_up[1:-1].min() > 0  # solid rows at rest
    e_up = accuracy.poiseuille_error(8, "trt", "float64", force=1e-5)["poiseuille_error"]
    e_down = accuracy.poiseuille_error(8, "trt", "float64", force=-1e-5)["poiseuille_error"]
    assert e_down == pytest.approx(e_up, rel=1e-6, abs=1e-12)


def test_ghia_comparison_refuses_a_reynolds_number_without_a_table():
    """reynolds=1000 ran a Re = 1000 cavity and scored it against the Re = 100 table."""
    from particlejax.lbm import accuracy

    with pytest.raises(ParameterError, match=r"reynolds must be 100: only the Ghia et al\. \(1982\) Re = 100 table is shipped.*got 1000"):
        accuracy.ghia_error(8, "trt", "float32", lid_times=2.0, reynolds=1000.0)
    with pytest.raises(ParameterError, match=r"reynolds must be 100"):
        accuracy.errors(8, "trt", "float32", reynolds=400.0)  # before its Poiseuille run
    # the low-level comparison too: it scored a Re = 400 cavity against the Re = 100 table without a word
    state, params = flows.cavity(16, 400.0, 0.1)  # grid Re = Re / n = 25: no under-resolution warning
    with pytest.raises(ParameterError, match=r"Reynolds number U n / nu must be 100 \(within 0\.1 %\); got (400|399\.99)"):
        flows.cavity_error_vs_ghia(state, params)
    state, params = flows.cavity(8, 100.0, 0.05)  # Re = 100 at another lid speed: compared
    assert all(np.isfinite(flows.cavity_error_vs_ghia(state, params)))


@pytest.mark.parametrize("call, match", [
    (lambda: flows.taylor_green(0, 0.01, 10.0), r"n must be an integer >= 3; got 0"),  # was ZeroDivisionError
    (lambda: flows.taylor_green(16, 0.01, -1.0), r"reynolds must be in \(0, inf\); got -1"),  # named tau
    (lambda: flows.cavity(8, 100.0, 0.0), r"lid_speed must be in \(0, inf\); got 0"),  # named tau
    (lambda: flows.cavity(8, 100.0, -0.1), r"lid_speed must be in \(0, inf\); got -0\.1"),
    (lambda: flows.droplet(32, -3.0), r"radius must be in \(0, n/2 - 2\) = \(0, 14\); got -3"),  # was accepted (no droplet)
    (lambda: flows.droplet(32, 0.0), r"radius must be in \(0, n/2 - 2\)"),
])
def test_flow_builders_name_the_bad_argument(call, match):
    with pytest.raises(ParameterError, match=match):
        call()


def test_a_single_wall_name_is_one_wall():
    """walls="left" was iterated letter by letter: "got 'l'"."""
    one = lbm.make_geometry((5, 6), walls="left")
    np.testing.assert_array_equal(np.asarray(one.solid), np.asarray(lbm.make_geometry((5, 6), walls=("left",)).solid))
    assert int(one.solid.sum()) == 5


def test_zou_he_sides_impose_the_reported_velocity_under_a_force():
    """The reported velocity is Guo's (j + F/2)/rho, but Zou-He imposed j/rho: under a body force (or gravity) the
    inlet ran at u_in + F/(2 rho) (9e-5 here, a tangential slip too) and the outlet's tangential velocity was
    F_t/(2 rho).  Float64: the sides are exact to roundoff; with two components the barycentric velocity."""
    from particlejax.core import precision

    with precision("float64"):
        geo = lbm.make_geometry((10, 12), walls=("bottom", "top"), velocity_side="left", pressure_side="right")
        params = lbm.make_params(0.8, inlet_velocity=(0.03, 0.0), body_force=(2e-4, 1e-4), gravity=(-1e-5, 2e-5),
                                 outlet_density=1.0)
        rho, u = (np.asarray(a) for a in lbm.macroscopic(flows.advance_jit(lbm.init(geo), params, 30), params))
        np.testing.assert_allclose(u[1:-1, 0], np.broadcast_to([0.03, 0.0], (8, 2)), rtol=0, atol=1e-14)
        np.testing.assert_allclose(u[1:-1, -1, 1], 0.0, atol=1e-14)  # outlet: no tangential velocity
        np.testing.assert_allclose(rho[1:-1, -1], 1.0, atol=1e-14)
        mixture = lbm.make_geometry((10, 12), walls=("bottom", "top"), velocity_side="left")
        params = lbm.make_params(0.8, inlet_velocity=(0.03, 0.01), body_force=(2e-4, 1e-4), gravity=(0.0, -1e-5),
                                 sc_coupling=0.0)
        state = lbm.init(mixture, 0.7, density_2=0.3, shan_chen="two")
        _, u = (np.asarray(a) for a in lbm.macroscopic(flows.advance_jit(state, params, 30), params))
        np.testing.assert_allclose(u[1:-1, 0], np.broadcast_to([0.03, 0.01], (8, 2)), rtol=0, atol=1e-14)
