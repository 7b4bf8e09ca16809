"""Analysis: Love-Weber stress of known configurations, fabric anisotropy, coordination, porosity, distributions."""

import math

import matplotlib

matplotlib.use("Agg")

import numpy as np
import pytest

from particlejax import dem
from particlejax.core import ParameterError
from particlejax.dem import analysis
from particlejax.dem.generate import hexagonal_lattice

K = 1e4
R = 0.5


def test_stress_of_a_known_two_contact_configuration():
    """Disc 0 touches disc 1 along x (overlap d1) and disc 2 along y (overlap d2): sigma_xx = k d1 (2R - d1) / V, ...
    Disc 1 slides along y at v: the first step's shear force on it, -k_s dt v (far below mu f_n), enters sigma_xy
    (a stress without the shear forces had passed: all forces were normal)."""
    k_s, dt, v = 5e3, 1e-4, 1.0
    params = dem.LinearContact.create(normal_stiffness=K, shear_stiffness=k_s, friction=0.5, gravity=(0.0, 0.0))
    d1, d2 = 0.02, 0.04
    pos = [[0.0, 0.0], [2 * R - d1, 0.0], [0.0, 2 * R - d2]]
    state = dem.init(pos, R, params, dt=dt, velocity=[[0.0, 0.0], [0.0, v], [0.0, 0.0]])
    volume = 7.0
    sigma = analysis.love_weber_stress(state, params, volume=volume)
    shear = -0.5 * k_s * dt * v * (2 * R - d1)  # sym(f (x) l): f_y = -k_s dt v on disc 1, l_x = 2R - d1
    ref = np.array([[K * d1 * (2 * R - d1), shear], [shear, K * d2 * (2 * R - d2)]]) / volume
    np.testing.assert_allclose(sigma, ref, rtol=1e-4, atol=1e-6 * ref.max())
    np.testing.assert_allclose(np.asarray(analysis.love_weber_stress_jax(state, params, volume)), ref, rtol=1e-4, atol=1e-6 * ref.max())
    c = analysis.contact_list(state, params)
    assert sorted(zip(c["i"].tolist(), c["j"].tolist())) == [(0, 1), (0, 2)]
    np.testing.assert_allclose(np.sort(c["normal_force"]), np.sort([K * d1, K * d2]), rtol=1e-4)
    counts = analysis.contact_counts(state, params)
    assert counts["compressive"] == 2 and counts["tensile"] == 0
    # force on j = f_n n + shear force (float32 round-off of forces ~ k d2 = 400: atol 1e-5 k d2, the shear force is 0.5)
    np.testing.assert_allclose(c["force"] - c["normal_force"][:, None] * c["normal"], c["shear_force"], atol=1e-5 * K * d2)
    z = analysis.coordination_number(state, params)
    # 1 and 2 have one contact each: rattlers; then 0 has no non-rattler partner left: a rattler too
    assert z["coordination"] == pytest.approx(4.0 / 3.0) and z["rattlers"] == 3 and z["mechanical_coordination"] == 0.0


def test_load_bearing_discs_against_walls_are_not_rattlers():
    """A column of 3 discs squeezed between floor and lid carries the same force in every contact; before, wall
    contacts were not counted and the result was 2 rattlers and a mechanical Z of 0.  A fourth, free disc is a
    rattler: Z = 2 N_c / 4 but the mechanical Z averages over the 3 non-rattlers (dividing by all 4 had passed)."""
    params = dem.LinearContact.create(normal_stiffness=1e3, gravity=(0.0, 0.0))
    d = 0.01
    top = 3.0 - 4 * d
    state = dem.init([[1.5, 0.5 - d + i * (1 - d)] for i in range(3)] + [[3.2, 1.5]], 0.5, params, dt=1e-4,
                     walls=dem.box_walls([0.0, 0.0], [4.0, top]), friction=False, rotation=False)
    np.testing.assert_allclose(analysis.wall_contact_list(state, params)["normal_force"], 1e3 * d, rtol=1e-3)
    z = analysis.coordination_number(state, params)
    assert z["rattlers"] == 1 and z["contacts"] == 2
    assert z["mechanical_coordination"] == pytest.approx(4.0 / 3.0) and z["coordination"] == pytest.approx(1.0)


def test_porosity_needs_a_volume_in_free_space():
    """Without box walls or a periodic box the default volume was config.box, the neighbour grid's extent: two discs
    gave 0.2146 from a grid box of 2 x 1.  Now refused, as love_weber_stress refuses it; a given volume works."""
    params = dem.LinearContact.create(normal_stiffness=K, gravity=(0.0, 0.0))
    state = dem.init([[0.0, 0.0], [1.0, 0.0]], 0.5, params, dt=1e-4)
    with pytest.raises(ParameterError, match="volume is required without box walls or a periodic box"):
        analysis.porosity(state)
    assert analysis.porosity(state, volume=4.0) == pytest.approx(1 - 2 * math.pi * 0.25 / 4.0, rel=1e-6)
    with pytest.raises(ParameterError, match=r"volume must be in \(0, inf\)"):
        analysis.porosity(state, volume=0.0)
    # 3D: spheres' volume 4/3 pi r^3 (the 2D pi r^2 = 0.785 would give 0.607, not 0.738)
    sphere = dem.init([[0.0, 0.0, 0.0]], 0.5, dem.LinearContact.create(normal_stiffness=K), dt=1e-4)
    assert analysis.porosity(sphere, volume=2.0) == pytest.approx(1 - 4.0 / 3.0 * math.pi * 0.125 / 2.0, rel=1e-6)


def test_wall_contacts_enter_the_stress_with_their_arms():
    """A disc squeezed between two walls: sigma_yy = F (2R - u) / V with F = k u from each wall... counted once per wall arm."""
    params = dem.LinearContact.create(normal_stiffness=K, gravity=(0.0, 0.0))
    u = 0.01
    walls = dem.box_walls([-1.0, -R + u / 2], [1.0, R - u / 2])
    state = dem.init([[0.0, 0.0]], R, params, dt=1e-4, walls=walls)
    volume = 2.0 * (2 * R - u)
    sigma = analysis.love_weber_stress(state, params)
    # two wall contacts, force K u/2 each, arms R - u/4: sum of arm * force = 2 (R - u/4) K u / 2
    np.testing.assert_allclose(sigma[1, 1], K * (u / 2) * 2 * (R - u / 4) / volume, rtol=1e-4)
    assert analysis.box_volume(walls) == pytest.approx(volume)
    assert analysis.porosity(state) == pytest.approx(1 - math.pi * R**2 / volume, rel=1e-6)


def test_fabric_of_an_isotropic_lattice_and_a_chain():
    # compressed periodic hexagonal lattice: six contacts at 60 degrees, F = I / 2 exactly
    params = dem.LinearContact.create(normal_stiffness=K, gravity=(0.0, 0.0))
    spacing = 0.99
    pos = hexagonal_lattice((6, 6), spacing)
    box = [6 * spacing, 6 * spacing * math.sqrt(3) / 2]
    state = dem.init(pos, R, params, dt=1e-4, periodic=True, box=box)
    c = analysis.contact_list(state, params)
    assert len(c["i"]) == 3 * 36
    f = analysis.fabric(c["normal"])
    np.testing.assert_allclose(f["tensor"], np.eye(2) / 2, atol=1e-6)
    assert f["anisotropy"] < 1e-5
    # a chain along x: F = diag(1, 0), a = 2 (the largest possible in 2D)
    chain = analysis.fabric(np.array([[1.0, 0.0], [-1.0, 0.0]]))
    assert chain["anisotropy"] == pytest.approx(2.0)
    assert chain["principal_angle"] == pytest.approx(0.0, abs=1e-12)  # the major direction, not the minor (pi/2)
    # E(theta) ~ 1 + a cos 2 theta sampled densely: the anisotropy is a
    theta = np.linspace(0, 2 * np.pi, 20000, endpoint=False)
    weight = 1 + 0.3 * np.cos(2 * theta)
    a = analysis.fabric(np.stack([np.cos(theta), np.sin(theta)], 1), weight)["anisotropy"]
    assert a == pytest.approx(0.3, rel=1e-6)
    # rotated to theta_a = 2.5 (> pi/2: folded into [0, pi)), weights of mean 2: the same a, the major direction theta_a
    tilted = analysis.fabric(np.stack([np.cos(theta), np.sin(theta)], 1), 2 + 0.6 * np.cos(2 * (theta - 2.5)))
    assert tilted["anisotropy"] == pytest.approx(0.3, rel=1e-6)
    assert tilted["principal_angle"] == pytest.approx(2.5, abs=1e-6)
    # 3D: isotropic normals (Fibonacci sphere) give a ~ 0; a chain: a_ij = 15/2 diag(-1/3, -1/3, 2/3), sqrt(3/2 a:a) = 7.5
    k = np.arange(4000) + 0.5
    z = 1 - 2 * k / 4000
    phi = np.pi * (1 + 5**0.5) * k
    normals = np.stack([np.sqrt(1 - z * z) * np.cos(phi), np.sqrt(1 - z * z) * np.sin(phi), z], 1)
    assert analysis.fabric(normals)["anisotropy"] < 1e-3
    assert analysis.fabric(np.array([[0.0, 0.0, 1.0]]))["anisotropy"] == pytest.approx(7.5)


def test_random_packing_is_nearly_isotropic():
    """Random polydisperse discs, inflated into contact: a ~ O(1/sqrt(N_c)); we require a < 4 / sqrt(N_c)."""
    from particlejax.dem.generate import random_packing

    rng = np.random.default_rng(4)
    radii = rng.uniform(0.4, 0.6, 300)
    side = math.sqrt(np.sum(np.pi * radii**2) / 0.4)
    pos = random_packing(radii, [0.0, 0.0], [side, side], seed=1, periodic=True)
    # scale the box down so that the packing reaches ~ 0.8 area fraction: many random contacts
    scale = math.sqrt(0.4 / 0.8)
    params = dem.LinearContact.create(normal_stiffness=K, gravity=(0.0, 0.0))
    state = dem.init(pos * scale, radii, params, dt=1e-4, periodic=True, box=[side * scale] * 2, max_initial_overlap=1.0,
                     capacity_multiplier=3.0)
    c = analysis.contact_list(state, params)
    assert len(c["i"]) > 300
    assert analysis.fabric(c["normal"])["anisotropy"] < 4.0 / math.sqrt(len(c["i"]))
    pdf = analysis.force_pdf(c["normal_force"])
    width = pdf["edges"][1] - pdf["edges"][0]
    assert np.sum(pdf["density"]) * width == pytest.approx(np.mean(c["normal_force"] / c["normal_force"].mean() < 5.0), rel=1e-6)
    polar = analysis.polar_distribution(c["normal"], c["normal_force"])
    assert polar["count"].sum() == 2 * len(c["i"])
    stats = analysis.frame_statistics(state, params)
    assert stats["stress"][0, 0] > 0 and stats["stress"][1, 1] > 0  # compressed: compression-positive
    assert 0.0 < analysis.porosity(state) < 0.25
    for plot, data in ((analysis.plot_polar, polar), (analysis.plot_pdf, pdf)):
        assert plot(data) is not None
    assert analysis.plot_series([0, 1], {"a": [0, 1]}, "strain", "anisotropy") is not None


def test_bad_analysis_input_is_refused():
    with pytest.raises(ParameterError, match="at least one contact normal"):
        analysis.fabric(np.zeros((0, 2)))
    with pytest.raises(ParameterError, match="positive normal force"):
        analysis.force_pdf(np.zeros(3))
    params = dem.LinearContact.create(normal_stiffness=K, gravity=(0.0, 0.0))
    state = dem.init([[0.0, 0.0]], R, params, dt=1e-4)
    with pytest.raises(ParameterError, match="volume is required"):
        analysis.love_weber_stress(state, params)
    for volume in (0.0, -1.0):  # a zero volume gave an infinite stress, a negative one flipped its sign
        with pytest.raises(ParameterError, match=rf"volume must be > 0; got {volume}"):
            analysis.love_weber_stress(state, params, volume=volume)


def test_fabric_refuses_weights_it_cannot_average_and_normalises_the_normals():
    """All-zero weights returned a NaN tensor, (2, 2) normals of length 2 a trace of 4 (the docstring says unit
    normals: a direction, so they are normalised; zero or non-finite ones are refused)."""
    normals = np.array([[1.0, 0.0], [0.0, 1.0]])
    with pytest.raises(ParameterError, match=r"fabric weights must be >= 0 with a positive sum"):
        analysis.fabric(normals, np.zeros(2))
    with pytest.raises(ParameterError, match=r"fabric weights must be >= 0"):
        analysis.fabric(normals, [1.0, -0.5])
    with pytest.raises(ParameterError, match=r"fabric weights must have shape \(2,\) \(one per normal\); got shape \(3,\)"):
        analysis.fabric(normals, np.ones(3))
    with pytest.raises(ParameterError, match=r"fabric normals must be finite, non-zero vectors"):
        analysis.fabric(np.array([[1.0, 0.0], [0.0, 0.0]]))
    np.testing.assert_allclose(analysis.fabric(2.0 * normals)["tensor"], np.eye(2) / 2)
    # weighted: sum w n n / sum w (weights of mean 1 hid a division by the count instead)
    np.testing.assert_allclose(analysis.fabric(normals, [3.0, 1.0])["tensor"], np.diag([0.75, 0.25]))


def test_polar_distribution_needs_at_least_one_bin():
    # bins=0 returned empty arrays (a rose diagram of nothing) instead of saying why
    with pytest.raises(ParameterError, match=r"bins must be an integer >= 1; got 0"):
        analysis.polar_distribution(np.array([[1.0, 0.0]]), np.array([1.0]), bins=0)
