"""particlejax.calibrate.targets: edge cases of the target CSV files and of resampling/interpolation."""

import re

import jax.numpy as jnp
import numpy as np
import pytest

from particlejax.calibrate import targets
from particlejax.core import ParameterError


def test_csv_with_a_utf8_bom_reads_the_first_column_name_clean(tmp_path):
    # Excel's "CSV UTF-8" writes a byte-order mark before the header.
    path = tmp_path / "excel.csv"
    path.write_bytes("\ufefftime [s],height [m]\n0.0,0.5\n1.0,0.25\n".encode("utf-8"))
    curve = targets.load_csv(path)
    assert (curve.x_name, curve.x_unit, curve.y_name, curve.y_unit) == ("time", "s", "height", "m")
    np.testing.assert_allclose(curve.y, [0.5, 0.25])
    # a BOM before a leading comment line as well
    path.write_bytes("\ufeff# source: lab\ntime [s],height [m]\n0.0,0.5\n1.0,0.25\n".encode("utf-8"))
    curves = targets.load_curves(path)
    assert list(curves) == ["height"] and curves["height"].x_name == "time"
    assert curves["height"].comments == ("source: lab",)


def test_save_csv_writes_plain_utf8_without_a_bom(tmp_path):
    path = tmp_path / "t.csv"
    targets.save_csv(path, [0.0, 1.0], {"temperature": [20.0, 21.0]}, x_name="time", x_unit="s",
                     units={"temperature": "\u00b0C"}, comments=["\u00b5-scale sample"])
    raw = path.read_bytes()
    assert not raw.startswith(b"\xef\xbb\xbf")
    assert "temperature [\u00b0C]".encode("utf-8") in raw
    curve = targets.load_csv(path)
    assert (curve.x_name, curve.y_unit, curve.comments) == ("time", "\u00b0C", ("\u00b5-scale sample",))


def test_a_directory_or_a_missing_file_is_a_parameter_error_naming_the_path(tmp_path):
    d = tmp_path / "curves"
    d.mkdir()
    for load in (targets.load_csv, targets.load_curves):
        with pytest.raises(ParameterError, match=re.escape(repr(str(d))) + r".*is a directory, not a CSV file"):
            load(d)
        with pytest.raises(ParameterError, match=re.escape(repr(str(d / "missing.csv"))) + " does not exist"):
            load(d / "missing.csv")


@pytest.mark.parametrize("x_new", [[], np.zeros(0), np.zeros((0, 3))])
def test_resample_refuses_empty_points_naming_x_new(x_new):
    curve = targets.TargetCurve([0.0, 1.0, 2.0], [0.0, 1.0, 4.0])
    with pytest.raises(ParameterError, match=r"x_new must hold at least one point inside the target's x range \[0, 2\]"):
        curve.resample(x_new)
    np.testing.assert_allclose(curve.resample([0.5, 1.5]), [0.5, 2.5])  # the ordinary cases still work
    np.testing.assert_allclose(curve.resample(0.5), 0.5)
    np.testing.assert_allclose(curve.resample([[0.5, 1.5]]), [[0.5, 2.5]])


def test_interpolate_refuses_an_empty_simulated_x_naming_x_sim():
    empty = jnp.zeros((0,))
    with pytest.raises(ParameterError, match=r"simulated x \(x_sim\) must be non-empty"):
        targets.interpolate(empty, empty, jnp.array([0.5]))
    with pytest.raises(ParameterError, match=r"simulated x \(x_sim\) must be non-empty"):
        targets.interpolate(empty, empty, empty)
    # no target points: nothing to interpolate, an empty result (not an error)
    out = targets.interpolate(jnp.array([0.0, 1.0]), jnp.array([0.0, 1.0]), empty)
    assert out.shape == (0,)


def test_a_non_utf8_file_and_nan_resampling_points_are_refused(tmp_path):
    latin1 = tmp_path / "latin1.csv"
    latin1.write_bytes("temperature [\u00b0C],y\n0,1\n1,2\n".encode("latin-1"))  # a spreadsheet's default export
    with pytest.raises(ParameterError, match=r"latin1.csv' is not UTF-8 text .* save it as UTF-8"):
        targets.load_csv(latin1)  # was a raw UnicodeDecodeError
    curve = targets.TargetCurve([0.0, 1.0, 2.0], [0.0, 1.0, 4.0])
    with pytest.raises(ParameterError, match=r"x_new must be finite; got \[nan\]"):
        curve.resample([0.5, np.nan])  # NaN passed the range check and came back as NaN


def test_target_curve_refuses_bad_weights_and_non_numeric_data():
    x, y = [0.0, 1.0, 2.0], [1.0, 2.0, 3.0]
    with pytest.raises(ParameterError, match=r"target weight must have at least one point > 0"):
        targets.TargetCurve(x, y, weight=[0.0, 0.0, 0.0])  # the curve loss was 0/0 = NaN
    with pytest.raises(ParameterError, match=r"target weight must be a scalar or of the shape of x \(3,\); got shape \(2,\)"):
        targets.TargetCurve(x, y, weight=[1.0, 2.0])  # was numpy's raw broadcast error
    with pytest.raises(ParameterError, match=r"target weights must be finite and >= 0"):
        targets.TargetCurve(x, y, weight=[1.0, -1.0, 1.0])  # a negative weight makes the weighted loss negative
    for kw, match in [(dict(x=["a", "b"], y=[1.0, 2.0]), r"target curve x must be numbers; got \['a', 'b'\]"),
                      (dict(x=x, y=["a", 1.0, 2.0]), r"target curve y must be numbers"),
                      (dict(x=x, y=y, weight="w"), r"target weight must be numbers; got 'w'")]:
        with pytest.raises(ParameterError, match=match):
            targets.TargetCurve(**kw)
    np.testing.assert_array_equal(targets.TargetCurve(x, y, weight=2.0).weight, [2.0, 2.0, 2.0])  # a scalar broadcasts
    np.testing.assert_array_equal(targets.TargetCurve(x, y, weight=[0.0, 1.0, 0.0]).weight, [0.0, 1.0, 0.0])


def test_interpolate_refuses_non_finite_and_mismatched_simulated_curves():
    # NaN never compared as decreasing or out of range: the result was [nan, nan]
    with pytest.raises(ParameterError, match=r"simulated x \(x_sim\) must be finite; got nan at index 1"):
        targets.interpolate(np.array([0.0, np.nan, 2.0]), np.array([0.0, 1.0, 2.0]), np.array([0.5, 1.5]))
    with pytest.raises(ParameterError, match=r"simulated x \(x_sim\) must be finite"):
        targets.interpolate(jnp.array([np.nan, np.nan]), jnp.array([0.0, 1.0]), jnp.array([0.5]))
    with pytest.raises(ParameterError, match=r"target x must be finite; got nan"):
        targets.interpolate(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 2.0]), np.array([0.5, np.nan]))
    with pytest.raises(ParameterError, match=r"x_sim and y_sim must be 1-D of equal length; got shapes \(3,\) and \(2,\)"):
        targets.interpolate(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0]), np.array([0.5]))
    with pytest.raises(ParameterError, match=r"x_sim and y_sim must be 1-D of equal length; got shapes \(2, 2\) and \(2, 2\)"):
        targets.interpolate(np.ones((2, 2)), np.ones((2, 2)), np.array([0.5]))
    np.testing.assert_allclose(targets.interpolate(np.array([0.0, 1.0, 2.0]), np.array([0.0, 1.0, 4.0]), [0.5, 1.5]), [0.5, 2.5])


@pytest.mark.parametrize("kwargs, match", [
    (dict(x=[0.0, 2.0, 1.0]), r"x must be strictly increasing; got 2.0 -> 1.0 at index 2"),
    (dict(columns={"h": [1.0, np.nan, 3.0]}), r"column 'h' must be finite"),
    (dict(x=[0.0, np.inf, 2.0]), r"x must be finite"),
    (dict(columns={"h,1": [1.0, 2.0, 3.0]}), r"column name 'h,1' cannot hold ',', '\[', '\]'"),
    (dict(columns={"h[1]": [1.0, 2.0, 3.0]}), r"column name 'h\[1\]' cannot hold"),
    (dict(columns={"": [1.0, 2.0, 3.0]}), r"column name '' must be non-empty"),
    (dict(columns={"#h": [1.0, 2.0, 3.0]}, x_name="#t"), r"x_name '#t' cannot start with '#'"),
    (dict(units={"h": "m]"}), r"unit of column 'h' 'm\]' cannot hold"),
    (dict(x_name="h"), r"duplicate column names \['h'\]"),
    (dict(columns={}), r"needs at least one y column"),
    (dict(x=[0.0], columns={"h": [1.0]}), r"needs at least 2 points"),
    (dict(comments=["a\nb,c"]), r"comments\[0\] cannot hold a line break"),
    (dict(columns={"h": [1.0, 2.0]}), r"column 'h' has shape \(2,\), x has \(3,\)"),
])
def test_save_csv_refuses_what_load_csv_would_refuse_or_misread_and_keeps_the_old_file(tmp_path, kwargs, match):
    path = tmp_path / "t.csv"
    targets.save_csv(path, [0.0, 1.0], {"old": [5.0, 6.0]})
    before = path.read_text()
    args = dict(x=[0.0, 1.0, 2.0], columns={"h": [1.0, 2.0, 3.0]})
    args.update(kwargs)
    with pytest.raises(ParameterError, match=match):
        targets.save_csv(path, **args)
    assert path.read_text() == before  # refused before the file was opened (and truncated)


def test_save_csv_round_trips_numbers_exactly(tmp_path):
    x = np.array([1.0, 1.0 + 1e-10, 1.0 + 2e-10, 0.1 + 0.2 + 1.0])  # lost to the old .9g format: x no longer increasing
    y = np.array([np.pi, -1e-300, 1.2345678901234567e300, 1.0 / 3.0])
    path = tmp_path / "t.csv"
    g = np.array([np.pi, -1e-3, 1e30, 1.0 / 3.0], np.float32)  # a float32 column reads back as its exact float64 value
    targets.save_csv(path, x, {"h": y, "g": g}, x_name="t", x_unit="s", units={"h": "m"})
    curves = targets.load_curves(path)
    np.testing.assert_array_equal(curves["h"].x, x)
    np.testing.assert_array_equal(curves["h"].y, y)
    np.testing.assert_array_equal(curves["g"].y, g.astype(float))
    assert (curves["h"].x_label, curves["h"].y_label, curves["g"].y_label) == ("t [s]", "h [m]", "g")
