"""Tests of the D2Q9 lattice Boltzmann package (particlejax.lbm)."""

from __future__ import annotations

import warnings
import xml.etree.ElementTree as ET

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from particlejax import lbm
from particlejax.core import ParameterError, SimulationError, precision
from particlejax.core.runner import rollout
from particlejax.lbm import flows, lattice
from particlejax.lbm import verification as V
from particlejax.lbm.io import GridWriter, plot_flow, read_fields, solid_from_image


@pytest.mark.parametrize("case", V.CASES, ids=lambda c: c.name)
def test_verification_case_small(case):
    rows = case.fn("small")
    assert rows
    failed = [f"{r.quantity}: {r.value:.4g} vs {r.reference:.4g} (err {r.rel_error:.2e} > {r.tolerance:.1e})" for r in rows if not r.passed]
    assert not failed, failed


# --- validation ---------------------------------------------------------------------


def test_tau_at_or_below_half_refused():
    for tau in (0.5, 0.3, -1.0, float("nan")):
        with pytest.raises(ParameterError, match="tau"):
            lbm.make_params(tau)
    with pytest.raises(ParameterError, match="collision"):
        lbm.make_params(0.8, collision="mrt")


def test_units_converter_checks_tau_and_mach():
    conv = lbm.UnitConverter.from_viscosity(dx=1e-3, viscosity=1e-6, tau=0.8)
    assert conv.tau(1e-6) == pytest.approx(0.8)
    assert conv.physical_viscosity(0.8) == pytest.approx(1e-6)
    np.testing.assert_allclose(conv.physical_viscosity(np.array([0.8, 1.1])), [1e-6, 2e-6])  # per-node tau
    for bad in (0.5, 0.3, float("nan"), np.array([0.8, 0.4])):  # returned zero or negative viscosities
        with pytest.raises(ParameterError, match=r"tau must be in \(0\.5, inf\) \(physical_viscosity"):
            conv.physical_viscosity(bad)
    assert float(jax.jit(conv.physical_viscosity)(0.8)) == pytest.approx(1e-6)  # traced: unchecked
    u = conv.lattice_velocity(1e-4)  # dt = 0.1 s: u_lat = 0.01
    assert u == pytest.approx(0.01)
    assert conv.physical_velocity(u) == pytest.approx(1e-4)
    with pytest.raises(ParameterError, match=r"tau must be in \(0.5"):
        lbm.UnitConverter.from_viscosity(dx=1e-3, viscosity=1e-6, tau=0.5)
    with pytest.raises(ParameterError, match="viscosity"):
        lbm.UnitConverter(dx=1e-3, dt=1e-3).tau(-1e-6)
    with pytest.warns(UserWarning, match="Mach"):
        lbm.UnitConverter(dx=1e-3, dt=1e-3).lattice_velocity(0.25)  # u_lat = 0.25, Ma = 0.43
    with pytest.raises(ParameterError, match="sound speed"):
        lbm.UnitConverter(dx=1e-3, dt=1e-3).lattice_velocity(0.7)
    with pytest.warns(UserWarning, match="Mach"):
        lbm.make_params(0.8, wall_velocity=(0.2, 0.0))
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        lbm.make_params(0.8, wall_velocity=(0.1, 0.0))  # Ma = 0.17: no warning
    # Reynolds-number set-up reproduces Re
    conv = lbm.UnitConverter.from_reynolds(length=0.1, n_nodes=100, velocity=0.01, viscosity=1e-5, lattice_velocity=0.05)
    re_lat = 0.05 * 100 / conv.lattice_viscosity(1e-5)
    assert re_lat == pytest.approx(0.1 * 0.01 / 1e-5)


def test_geometry_and_init_validation():
    with pytest.raises(ParameterError, match="walls"):
        lbm.make_geometry((10, 10), walls=("north",))
    with pytest.raises(ParameterError, match="solid mask"):
        lbm.make_geometry((10, 10), solid=np.zeros((5, 5)))
    with pytest.raises(ParameterError, match="inlet_profile"):
        lbm.make_geometry((10, 10), velocity_side="left", inlet_profile=np.ones(3))
    geo = lbm.make_geometry((10, 10))
    with pytest.raises(ParameterError, match="density"):
        lbm.init(geo, density=-1.0)
    with pytest.raises(ParameterError, match="velocity"):
        lbm.init(geo, velocity=(0.9, 0.0))
    with pytest.raises(ParameterError, match="density_2"):
        lbm.init(geo, shan_chen="two")


# --- runner integration: NaN location, frames, HDF5/XDMF -----------------------------


def test_blow_up_reports_step_and_node():
    geo = lbm.make_geometry((24, 24))
    vel = np.zeros((24, 24, 2))
    vel[12, 12] = (0.4, 0.4)  # |u| = 0.57, just below the sound speed 1/sqrt(3), at one node, tau near 1/2
    state = lbm.init(geo, velocity=np.clip(vel, -0.57, 0.57))
    params = lbm.make_params(0.5001)
    with pytest.warns(UserWarning, match="grid Reynolds number"), pytest.raises(SimulationError) as err:
        lbm.run(state, params, 2000, save_every=100)
    msg = str(err.value)
    assert "at step" in msg and "(y=" in msg and "x=" in msg
    assert "tau" in msg  # the hint names the relaxation time


def test_blow_up_keeps_the_frames_before_the_failing_step(tmp_path):
    """A blow-up in the middle of a chunk: the chunk's earlier frames are on disk and in the error's result."""
    geo = lbm.make_geometry((32, 32), walls=("left", "right", "bottom"), lid="top")
    state = lbm.init(geo)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # grid Reynolds number: the point of the test
        params = lbm.make_params(0.52, wall_velocity=(0.15, 0.0))
        path = tmp_path / "blow.h5"
        with GridWriter(path) as out, pytest.raises(SimulationError) as err:
            lbm.run(state, params, 2000, save_every=20, output=out)  # chunks of 10 frames: 200 steps
    at = int(str(err.value).split("at step ")[1].split()[0])
    assert 200 < at < 400 and at % 20  # fails inside the second chunk, between two frames
    kept = list(range(0, at, 20))
    assert read_fields(path)["step"].tolist() == kept  # was [0 .. 200]: the second chunk's good frames were lost
    result = err.value.result
    assert result.steps.tolist() == kept and len(result.frames["velocity"]) == len(kept)
    assert np.all(np.isfinite(result.frames["velocity"]))
    assert int(result.state.step_count) == 200  # the last checkpoint: the failing chunk's start
    # the kept frames are the ones a run stopped before the failure writes
    clean = lbm.run(state, params, kept[-1], save_every=20)
    np.testing.assert_array_equal(result.frames["velocity"], clean.frames["velocity"])


def test_runner_frames_and_grid_writer(tmp_path):
    state, params = flows.cavity(12, 100.0, 0.1)
    path = tmp_path / "cavity.h5"
    with GridWriter(path, dx=0.01, dt=0.001, geometry=state.geometry) as out:
        result = lbm.run(state, params, 200, save_every=50, output=out)
    assert result.frames["density"].shape == (5, 14, 14)
    assert result.frames["velocity"].shape == (5, 14, 14, 2)
    assert list(result.steps) == [0, 50, 100, 150, 200]
    fields = read_fields(path)
    assert fields["density"].shape == (5, 14, 14)
    assert fields["velocity"].shape == (5, 14, 14, 3)
    np.testing.assert_allclose(fields["velocity"][-1, ..., :2], result.frames["velocity"][-1], rtol=1e-6)
    np.testing.assert_allclose(fields["time"], np.arange(5) * 50 * 0.001)
    root = ET.parse(str(path.with_suffix(".xdmf"))).getroot()
    grids = root.findall(".//Grid[@GridType='Uniform']")
    assert len(grids) == 5
    names = {a.get("Name") for a in grids[0].findall("Attribute")}
    assert {"density", "velocity"} <= names
    # lid pulls the fluid along +x just under the lid
    assert result.frames["velocity"][-1, 12, 7, 0] > 0.01
    fig = plot_flow(result.frames["density"][-1], result.frames["velocity"][-1], str(tmp_path / "cavity.png"), solid=state.geometry.solid)
    assert (tmp_path / "cavity.png").stat().st_size > 1000
    import matplotlib.pyplot as plt

    plt.close(fig)


def test_resume_from_grid_writer_checkpoint(tmp_path):
    state, params = flows.cavity(10, 100.0, 0.1)
    path = tmp_path / "run.h5"
    with GridWriter(path) as out:
        lbm.run(state, params, 100, save_every=50, output=out, frames_per_chunk=1)
    # one frame per chunk throughout: all three runs use one compiled chunk program
    resumed = lbm.run(state, params, 150, save_every=50, resume=str(path), frames_per_chunk=1)
    direct = lbm.run(state, params, 150, save_every=50, frames_per_chunk=1)
    np.testing.assert_array_equal(np.asarray(lbm.populations(resumed.state)), np.asarray(lbm.populations(direct.state)))
    # it started from the checkpoint (step 100): only the remaining frame was made (150 steps from step 0, i.e.
    # resume= ignored, reach the same final state but save frames 50, 100, 150)
    assert list(resumed.steps) == [150] and list(direct.steps) == [0, 50, 100, 150]
    np.testing.assert_array_equal(resumed.frames["density"], direct.frames["density"][-1:])


# --- precision ---------------------------------------------------------------------------


def test_float64_scope_and_float32_default():
    s, p = flows.cavity(8)
    assert s.f[0].dtype == jnp.float32 and p.tau.dtype == jnp.float32
    with precision("float64"):
        s, p = flows.cavity(8)
        s = flows.advance_jit(s, p, 10)
        assert s.f[0].dtype == jnp.float64
        assert lbm.populations(s).dtype == jnp.float64


def test_populations_sum_to_density_and_stream_matches_roll():
    key = jax.random.PRNGKey(3)
    f = jax.random.uniform(key, (9, 6, 7))
    np.testing.assert_array_equal(lattice.stack(lattice.stream(lattice.unstack(f)))[5], jnp.roll(f[5], (1, 1), (0, 1)))
    state, params = flows.cavity(8)
    state = flows.advance_jit(state, params, 20)
    rho, _ = lbm.macroscopic(state, params)
    np.testing.assert_allclose(lbm.populations(state).sum(0), rho, rtol=1e-6)


# --- differentiability: jax.grad vs central finite differences in float64 ------------


def _cavity_energy(tau, lid, force):
    geo = lbm.make_geometry((10, 10), walls=("left", "right", "bottom"), lid="top")
    state = lbm.init(geo)
    z = jnp.zeros(2)
    params = lbm.Params(
        tau=tau,
        body_force=jnp.stack([force, 0.3 * force]),
        gravity=z,
        wall_velocity=jnp.stack([lid, 0.0 * lid]),
        inlet_velocity=z,
        outlet_density=jnp.ones(()),
        magic=jnp.asarray(lbm.TRT_MAGIC_HALFWAY),
        sc_coupling=jnp.zeros(()),
        collision="trt",
    )
    out = rollout(lbm.step, state, params, 40, save_every=20)
    _, u = lbm.macroscopic(out.state, params)
    return jnp.sum(u**2)


def test_grad_matches_finite_differences():
    """d(kinetic energy)/d(tau, lid velocity, body force) through 40 TRT steps, against central differences."""
    with precision("float64"):
        x0 = [jnp.asarray(0.7), jnp.asarray(0.05), jnp.asarray(1e-4)]
        # one compiled program for the gradient and the finite-difference values (its primal output)
        value_and_grad = jax.jit(jax.value_and_grad(_cavity_energy, argnums=(0, 1, 2)))
        grads = value_and_grad(*x0)[1]
        for argnum, name in enumerate(("tau", "lid_velocity", "body_force")):
            h = 1e-6 * abs(float(x0[argnum]))
            plus, minus = list(x0), list(x0)
            plus[argnum] = x0[argnum] + h
            minus[argnum] = x0[argnum] - h
            fd = (value_and_grad(*plus)[0] - value_and_grad(*minus)[0]) / (2 * h)
            assert float(grads[argnum]) != 0.0, name
            np.testing.assert_allclose(float(grads[argnum]), float(fd), rtol=1e-6, err_msg=name)


def test_channel_profile_is_differentiable_for_calibration():
    with precision("float64"):
        tau, force = jnp.asarray(0.9), jnp.asarray(1e-5)
        loss = jax.jit(jax.value_and_grad(lambda t: jnp.sum(flows.channel_velocity_profile(t, force, width=8, n_steps=200) ** 2)))
        g = loss(tau)[1]  # one compiled program for the gradient and the finite-difference values
        h = 1e-6
        fd = (loss(tau + h)[0] - loss(tau - h)[0]) / (2 * h)
        np.testing.assert_allclose(float(g), float(fd), rtol=1e-6)
        assert float(g) < 0  # more viscous (larger tau) -> slower flow


def test_kick_adds_velocity_and_init_with_params_gives_requested_velocity():
    state, params = flows.cavity(10)
    state = flows.advance_jit(state, params, 50)
    rho0, u0 = lbm.macroscopic(state, params)
    kicked = lbm.kick(state, params, (0.01, -0.02))
    rho1, u1 = lbm.macroscopic(kicked, params)
    fluid = ~np.asarray(state.geometry.solid)
    np.testing.assert_allclose(np.asarray(rho1), np.asarray(rho0), rtol=1e-6)
    np.testing.assert_allclose(np.asarray(u1 - u0)[fluid], np.broadcast_to([0.01, -0.02], (fluid.sum(), 2)), atol=1e-6)
    # Shan-Chen droplet: with params, the Guo velocity at step 0 is the requested one (zero)
    s, p = flows.droplet(24, 6.0)
    rho = np.asarray(lbm.macroscopic(s, p)[0])
    _, u_naive = lbm.macroscopic(lbm.init(s.geometry, rho, shan_chen="single"), p)
    _, u_fixed = lbm.macroscopic(lbm.init(s.geometry, rho, shan_chen="single", params=p), p)
    assert float(jnp.max(jnp.abs(u_naive))) > 1e-3  # the interface force shows up as a spurious velocity
    assert float(jnp.max(jnp.abs(u_fixed))) < 1e-6


def test_solid_mask_from_image(tmp_path):
    import matplotlib.image as mpimg

    img = np.ones((6, 8))
    img[0, :] = 0.0  # dark top row of the picture -> solid top row of the lattice (y up)
    path = tmp_path / "porous.png"
    mpimg.imsave(str(path), img, cmap="gray", vmin=0, vmax=1)
    mask = solid_from_image(path)
    assert mask.shape == (6, 8)
    assert mask[-1].all() and not mask[:-1].any()
    geo = lbm.make_geometry(mask.shape, solid=mask)
    assert geo.has_solid
    with pytest.raises(ParameterError, match="threshold"):
        solid_from_image(img, threshold=2.0)
