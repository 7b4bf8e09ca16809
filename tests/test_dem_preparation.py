"""Sample preparation: the biaxial example's genesis (radius expansion + radius servo) converges at rock stiffness."""

import importlib.util
import pathlib

import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError, precision
from particlejax.dem import analysis
from particlejax.dem.preparation import compact, expand_to_porosity, install_stress, mean_stress_and_modulus, unbalanced_force_ratio

EXAMPLE = pathlib.Path(__file__).resolve().parents[1] / "examples" / "biaxial_bonded.py"


def _example():
    spec = importlib.util.spec_from_file_location("biaxial_bonded_example", EXAMPLE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


@pytest.fixture(scope="module")
def prepared():
    example = _example()
    # the quick example's recipe and material (E_c = 20 GPa, seating 1 MPa, sigma/E = 5e-5), fewer discs
    args = example.parser().parse_args(["--n", "80"])
    with precision("float64"):
        state, params, steps, history, wall_stress = example.prepare(args)
        ufr = unbalanced_force_ratio(state, params)
        p = float(mean_stress_and_modulus(state, params.contact)[0])
        # float64 arrays used outside the precision scope would be truncated: evaluate inside it
        critical_dt = float(dem.critical_time_step(state, params))
    return args, state, params, steps, history, wall_stress, ufr, p, critical_dt


def test_quick_example_preparation_converges_to_the_seating_stress(prepared):
    args, state, params, steps, history, wall_stress, ufr, p, critical_dt = prepared
    assert abs(p - args.seating) <= 0.01 * args.seating  # the install_stress tolerance
    # the wall stresses are the boundary tractions of the same equilibrium: each within 3 % of the target
    # (80 discs: ~8 wall contacts per side, so single contacts weigh ~10 %; isotropic on average)
    np.testing.assert_allclose(wall_stress, args.seating, rtol=3e-2)
    np.testing.assert_allclose(wall_stress.mean(), args.seating, rtol=1.5e-2)
    assert ufr <= 1e-2
    # history is the mean stress per chunk: the radius servo's last chunk met the 1 % tolerance, then the wall
    # servo's result is appended (history[-3] is a chunk before phase 2 converged: 2.03 % off on one core)
    assert abs(history[-2] - args.seating) <= 0.01 * args.seating
    assert history[-1] == pytest.approx(p, rel=1e-9)
    # the sample is handed back at rest and without the servo (its walls kept the servo's last speeds)
    assert state.servo is None and np.all(np.asarray(state.walls.velocity) == 0.0)
    # the expansion scaled masses (r^dim) and inertias (r^(dim+2)) with the radii at the example's density
    rho = 2650.0 * args.density_scale
    np.testing.assert_allclose(np.asarray(state.mass), rho * np.pi * np.asarray(state.radius) ** 2, rtol=1e-9)
    np.testing.assert_allclose(np.asarray(state.inertia), 0.5 * np.asarray(state.mass) * np.asarray(state.radius) ** 2,
                               rtol=1e-9)
    assert 0.12 < analysis.porosity(state) < 0.25  # dense random disc packing
    assert state.bonds.count >= state.n_particles  # coordination of bonds >= 2
    assert float(state.dt) < critical_dt


def test_install_stress_refuses_bad_settings():
    contact = dem.LinearContact.create(normal_stiffness=1e4, friction=0.5, gravity=(0.0, 0.0))
    state = dem.init([[1.0, 1.0], [3.0, 1.0], [1.0, 3.0], [3.0, 3.0]], 0.5, contact, dt=1e-3,
                     walls=dem.box_walls([0.0, 0.0], [4.0, 4.0]))
    with pytest.raises(ParameterError, match=r"relaxation \(alpha, 0 < alpha <= 1\) must be in"):
        install_stress(state, contact, 1e6, relaxation=2.0)
    with pytest.raises(ParameterError, match=r"quasi_static \(beta, 0 < beta <= 1\) must be in"):
        install_stress(state, contact, 1e6, quasi_static=0.0)
    with pytest.raises(ParameterError, match="target_stress must be"):
        install_stress(state, contact, -1.0)
    with pytest.raises(ParameterError, match="genesis_porosity must be in"):
        install_stress(state, contact, 1e6, genesis_porosity=1.5)
    # genesis_friction bypassed LinearContact.create: -0.5 reversed the tangential force (unbalanced ratio 1.3);
    # the counts and tolerances gave raw errors, a misnamed one, or ran to max_steps first
    for kwargs, match in ((dict(genesis_friction=-0.5), r"genesis_friction must be in \[0, inf\)"),
                          (dict(chunk=0), r"chunk must be an integer >= 1"),
                          (dict(relax_steps=-5), r"relax_steps must be an integer >= 0"),
                          (dict(max_steps=-5), r"max_steps must be an integer >= 1"),
                          (dict(balance_tolerance=-1.0), r"balance_tolerance must be in \(0, inf\)"),
                          (dict(wall_tolerance=0.0), r"wall_tolerance must be in \(0, inf\)")):
        with pytest.raises(ParameterError, match=match):
            install_stress(state, contact, 1e6, **kwargs)
    frictionless = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0))
    smooth = dem.init([[1.0, 1.0], [3.0, 1.0]], 0.5, frictionless, dt=1e-3, walls=dem.box_walls([0.0, 0.0], [4.0, 4.0]))
    with pytest.raises(ParameterError, match=r"genesis_friction = 0.5 but the state was built without friction"):
        install_stress(smooth, frictionless, 1e6, genesis_friction=0.5)
    with pytest.raises(ParameterError, match=r"chunk must be an integer >= 1"):
        compact(state, contact, 10.0, chunk=0)
    with pytest.raises(ParameterError, match=r"balance_tolerance must be in \(0, inf\)"):
        compact(state, contact, 10.0, balance_tolerance=-1.0)
    for kwargs, match in ((dict(stages=0), r"stages must be an integer >= 1"), (dict(stages=1.5), r"stages must be an integer"),
                          (dict(steps_per_stage=0), r"steps_per_stage must be an integer >= 1")):
        with pytest.raises(ParameterError, match=match):
            expand_to_porosity([[1.0, 1.0], [3.0, 1.0]], 0.5, contact, walls=dem.box_walls([0.0, 0.0], [4.0, 4.0]),
                               volume=16.0, target_porosity=0.8, dt=1e-3, **kwargs)


def test_install_stress_refuses_what_the_prepared_state_would_drop():
    """install_stress rebuilds the state with dem.init from positions, radii and walls: a mesh floor (or bonds) in the
    state was silently dropped. It is refused now, naming it."""
    from particlejax.dem import mesh

    contact = dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0, 0.0))
    pos = [[1.0, 1.0, 1.0], [3.0, 1.0, 1.0], [1.0, 3.0, 1.0], [3.0, 3.0, 1.0]]
    state = dem.init(pos, 0.5, contact, dt=1e-3, walls=dem.box_walls([0.0, 0.0, 0.0], [4.0, 4.0, 4.0]),
                     meshes=mesh.grid_mesh([0.0, 0.0, 0.2], [4.0, 4.0, 0.2], (2, 2)))
    with pytest.raises(ParameterError, match="install_stress prepares a sample in a box of plane walls: this state has meshes"):
        install_stress(state, contact, 1e6)
    bonded = dem.DEMParams(dem.LinearContact.create(normal_stiffness=1e4, gravity=(0.0, 0.0)),
                           bond=dem.ParallelBond.create(1e3, 1e3))
    pairs = dem.init([[1.0, 1.0], [2.0, 1.0]], 0.5, bonded, dt=1e-3, rotation=True, walls=dem.box_walls([0.0, 0.0], [4.0, 4.0]))
    with pytest.raises(ParameterError, match="this state has bonds"):
        install_stress(dem.bond_contacts(pairs, bonded, gap=0.01), bonded, 1e6)


def test_the_prepared_state_keeps_the_callers_backend_and_skin():
    """install_stress rebuilt the state with dem.init's defaults: a native state with skin 0.07 came back as "xla"
    with skin 0.04.  The preparation itself runs on XLA (the servos are not in the kernel); _on_backend puts the
    caller's backend back (checked), _from_state keeps the skin."""
    from particlejax.dem.preparation import _from_state, _on_backend

    contact = dem.LinearContact.create(normal_stiffness=1e6, shear_stiffness=3e5, friction=0.5, gravity=(0.0, 0.0))
    state = dem.init([[1.0, 1.0], [2.0, 1.0]], 0.4, contact, dt=1e-4, walls=dem.box_walls([0.5, 0.5], [2.5, 1.5]),
                     backend="native", skin=0.07)
    fresh = _from_state(state, contact)
    assert fresh.config.backend == "xla" and fresh.config.skin == pytest.approx(0.07)
    assert _on_backend(fresh, "native").config.backend == "native"
    with pytest.raises(ParameterError, match=r"backend='native' .* does not support: local damping"):
        _on_backend(_from_state(state, contact, local_damping=True), "native")
