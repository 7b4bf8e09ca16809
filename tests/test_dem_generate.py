import numpy as np
import pytest

from particlejax.core import ParameterError
from particlejax.dem import generate


def test_cubic_lattice_counts_spacing_and_jitter():
    pos = generate.cubic_lattice([3, 4, 5], 1.5, jitter=0.1, jitter_axes=[0, 1], seed=1)
    assert pos.shape == (60, 3)
    np.testing.assert_allclose(np.unique(pos[:, 2]), 0.75 + 1.5 * np.arange(5))  # z not jittered
    grid = generate.cubic_lattice([3, 4, 5], 1.5)
    assert np.abs(pos - grid).max() <= 0.1 and np.abs(pos - grid).max() > 0.05


def test_random_packing_has_no_overlaps_and_stays_inside():
    radii = generate.radii_uniform(150, 0.1, 0.2, seed=2)
    pos = generate.random_packing(radii, [0, 0, 0], [3, 3, 3], seed=3)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 10
    assert np.all(d >= radii[:, None] + radii[None] - 1e-12)
    assert np.all(pos - radii[:, None] >= 0) and np.all(pos + radii[:, None] <= 3)


def test_periodic_random_packing_has_no_overlaps_across_the_boundary():
    """Periodic: distances by the minimum image (without it 7 pairs of these overlap across the boundary)."""
    radii = generate.radii_uniform(60, 0.1, 0.2, seed=2)
    pos = generate.random_packing(radii, [0, 0], [3, 3], seed=3, periodic=True)
    assert np.all(pos >= 0) and np.all(pos <= 3)
    d = pos[:, None] - pos[None]
    d -= 3.0 * np.round(d / 3.0)
    d = np.linalg.norm(d, axis=-1) + np.eye(len(pos)) * 10
    overlaps = np.sum(np.triu(d < radii[:, None] + radii[None] - 1e-12))
    assert overlaps == 0, f"{overlaps} overlapping pairs"


def test_hexagonal_lattice_has_six_neighbours_at_the_spacing():
    spacing = 1.3
    pos = generate.hexagonal_lattice([6, 5], spacing, origin=[0.0, 0.0])
    assert pos.shape == (30, 2)
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1) + np.eye(len(pos)) * 10 * spacing
    assert d.min() == pytest.approx(spacing, rel=1e-12)
    neighbours = np.sum(np.abs(d - spacing) < 1e-9, axis=1).reshape(6, 5)  # site (i, j) is row i * 5 + j
    # interior sites (not in the first or last column or row) are fully surrounded
    assert np.all(neighbours[1:-1, 1:-1] == 6), neighbours
    assert neighbours.max() == 6


def test_random_packing_refuses_an_impossible_box():
    with pytest.raises(ParameterError, match="could not place particle"):
        generate.random_packing(np.full(100, 0.5), [0, 0], [4, 4])


def test_lognormal_median_and_truncation():
    r = generate.radii_lognormal(20000, median=0.01, sigma=0.3, r_max=0.02, seed=0)
    assert r.max() <= 0.02
    assert abs(np.median(r) / 0.01 - 1) < 0.03
    # both ends of the window are cut: the lower bound too (23 % of this lognormal lies below 0.008)
    r = generate.radii_lognormal(5000, median=0.01, sigma=0.3, r_min=0.008, r_max=0.02, seed=1)
    assert r.min() >= 0.008 and r.max() <= 0.02, (r.min(), r.max())


def test_lognormal_spread_is_sigma():
    """Untruncated, log r is normal(log median, sigma): exp(sigma^2 N) instead of exp(sigma N) kept the median."""
    n, sigma = 20000, 0.3
    log_r = np.log(generate.radii_lognormal(n, median=0.01, sigma=sigma, seed=2))
    # standard errors: sigma / sqrt(2 n) = 0.0015 for the std, sigma / sqrt(n) = 0.0021 for the mean; 5 of them
    assert abs(np.std(log_r, ddof=1) - sigma) < 5 * sigma / np.sqrt(2 * n), np.std(log_r, ddof=1)
    assert abs(np.mean(log_r) - np.log(0.01)) < 5 * sigma / np.sqrt(n), np.mean(log_r)


@pytest.mark.parametrize("sizes, passing", [
    ([1.0, 2.0, 4.0, 8.0], [0.0, 0.2, 0.6, 1.0]),
    # intervals of different size ratios: weighting by the mean of d^-3 gave 0.212 for 0.5, and 0.113 / 0.401
    ([1.0, 2.0, 10.0], [0.0, 0.5, 1.0]),
    ([0.1, 0.2, 0.5, 2.0], [0.0, 0.2, 0.6, 1.0]),
])
def test_sieve_curve_is_reproduced_by_mass(sizes, passing):
    r = generate.radii_from_sieve(200000, sizes, passing, seed=0)
    d = 2 * r
    mass = d**3
    # the mass fractions are carried by the few largest particles: their spread over seeds is up to 0.007 (sizes
    # [1, 2, 10]); 0.025 is 3.5 of those, far below the 0.09-0.29 of the d^-3 weighting
    for s, p in zip(sizes[1:-1], passing[1:-1]):
        assert abs(mass[d <= s].sum() / mass.sum() - p) < 0.025


def test_bad_generator_input():
    with pytest.raises(ParameterError, match="spacing must be in"):
        generate.cubic_lattice([2, 2], -1.0)
    with pytest.raises(ParameterError, match="sizes must be strictly increasing"):
        generate.radii_from_sieve(10, [2, 1], [0, 1])
    with pytest.raises(ParameterError, match="r_max must be >= r_min"):
        generate.radii_uniform(10, 0.2, 0.1)


@pytest.mark.parametrize(
    "make, match",
    [
        (lambda: generate.radii_uniform(3, 0.1, float("nan")), r"r_max must be finite"),
        (lambda: generate.radii_uniform(3, 0.1, float("inf")), r"r_max must be finite"),
        (lambda: generate.radii_uniform(-1, 0.1, 0.2), r"n must be an integer >= 1; got -1"),
        (lambda: generate.radii_uniform(2.7, 0.1, 0.2), r"n must be an integer >= 1; got 2.7"),
        (lambda: generate.radii_lognormal(0, 0.1, 0.2), r"n must be an integer >= 1; got 0"),
        (lambda: generate.radii_lognormal(3, 0.1, 0.2, r_min=-1.0), r"r_min must be in \(0, inf\); got -1"),
        (lambda: generate.radii_from_sieve(2.5, [1.0, 2.0], [0.0, 1.0]), r"n must be an integer >= 1"),
        (lambda: generate.random_packing(np.array([]), [0, 0], [1, 1]), r"radii must hold at least one radius"),
        (lambda: generate.random_packing(np.array([0.1]), [0, 0], [1, 1, 1]),
         r"lower and upper must be corners of 2 or 3 coordinates each; got shapes \(2,\) and \(3,\)"),
        (lambda: generate.random_packing(np.array([0.1]), [0, 0], [1, np.nan]), r"upper must be finite"),
        (lambda: generate.cubic_lattice([2, 2], 1.0, origin=[0, 0, 0]), r"origin must have 2 coordinates \(one per axis\); got shape \(3,\)"),
        (lambda: generate.cubic_lattice([2.5, 2], 1.0), r"counts must be 2 or 3 integers >= 1; got \[2.5, 2"),
        (lambda: generate.hexagonal_lattice([2, 2, 2], 1.0), r"counts must be 2 integers >= 1"),
        (lambda: generate.hexagonal_lattice([0, 3], 1.0), r"counts must be 2 integers >= 1; got \[0"),
        (lambda: generate.hexagonal_lattice([-1, 3], 1.0), r"counts must be 2 integers >= 1"),
        (lambda: generate.hexagonal_lattice([2, 2], 1.0, origin=[0.0]), r"origin must have 2 coordinates"),
        (lambda: generate.cubic_lattice([2, 2], 1.0, jitter=0.1, jitter_axes=[5]), r"jitter_axes must be distinct axis indices in \[0, 1\]"),
        (lambda: generate.cubic_lattice([2, 2], 1.0, jitter=0.1, jitter_axes=[0.5]), r"jitter_axes must be distinct axis indices"),
        (lambda: generate.radii_uniform(3, 0.1, 0.2, seed=-1), r"seed must be an integer >= 0; got -1"),
        (lambda: generate.radii_from_sieve(3, [1.0, 2.0], [0.0, 1.0], seed=1.5), r"seed must be an integer >= 0; got 1.5"),
        (lambda: generate.random_packing(np.array([0.1]), [0, 0], [1, 1], seed=-3), r"seed must be an integer >= 0"),
    ],
)
def test_malformed_generator_input_is_refused_naming_it(make, match):
    """Each raised a raw numpy error (OverflowError, broadcasting, unpacking) or silently returned an empty or
    truncated result (n = 2.7 drew 2 radii, counts = [2.5, 2] made 4 sites, hexagonal counts [0, 3] none)."""
    with pytest.raises(ParameterError, match=match):
        make()
    assert generate.cubic_lattice([2.0, 2], 1.0).shape == (4, 2)  # whole numbers as floats are fine
    assert generate.radii_uniform(np.int64(3), 0.1, 0.1).shape == (3,)
