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
