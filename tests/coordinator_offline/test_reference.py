"""Reference signals: constant, steps, CSV (with errors naming file/line/field), PJM regulation."""

from __future__ import annotations

import numpy as np
import pytest

from coordinator import reference as R


def test_constant_and_steps():
    c = R.Constant(700.0)
    np.testing.assert_array_equal(c([0, 10, 1e6]), 700.0)
    s = R.Steps([(0, 1.0), (10, 2.0), (20, 3.0)])
    np.testing.assert_array_equal(s([0, 9.99, 10, 19, 20, 1e9]), [1, 1, 2, 2, 3, 3])
    assert s.window_mean(5, 15) == pytest.approx(1.5, abs=0.01)
    assert R.Steps.parse("0:700,3600:650").window_mean(3600, 7200) == pytest.approx(650)
    for bad in ([], [(1, 2.0)], [(0, 1.0), (0, 2.0)], [(0, float("nan"))]):
        with pytest.raises(ValueError):
            R.Steps(bad)
    with pytest.raises(ValueError, match="item 2"):
        R.Steps.parse("0:1,oops")


def test_csv_reference(tmp_path):
    f = tmp_path / "ref.csv"
    f.write_text("t_s,p_kW\n# a comment\n0,100\n10,200\n\n20,100\n")
    r = R.CsvReference(f)
    np.testing.assert_allclose(r([0, 5, 10, 15, 30]), [100, 150, 200, 150, 100])
    assert r.duration == 20
    h = R.CsvReference(f, hold=True)
    np.testing.assert_allclose(h([0, 5, 10, 15]), [100, 100, 200, 200])
    f.write_text("0,1\n5,2\n")  # no header
    assert R.CsvReference(f)(5) == 2


@pytest.mark.parametrize("text,line,field,why", [
    ("t_s,p_kW\n0,100\n10,abc\n", 3, "p_kW", "not a number"),
    ("time,power\n0,100\nx,1\n", 3, "time", "not a number"),
    ("t_s,p_kW\n0,100\n10,200\n5,100\n", 4, "t_s", "does not increase"),
    ("t_s,p_kW\n0,100\n10,200,3\n", 3, None, "expected 2 columns"),
    ("t_s,p_kW\n0,nan\n", 2, "p_kW", "finite"),
    ("t_s,p_kW\n5,100\n", 1, "t_s", "first time must be 0"),
    ("t_s,p_kW\n", None, None, "no data rows"),
])
def test_csv_errors_name_file_line_field(tmp_path, text, line, field, why):
    f = tmp_path / "bad.csv"
    f.write_text(text)
    with pytest.raises(R.ReferenceFileError, match=why) as ei:
        R.CsvReference(f)
    e = ei.value
    assert e.file == str(f) and e.line == line and e.field == field
    assert str(f) in str(e) and (line is None or f"line {line}" in str(e))


def test_csv_unreadable(tmp_path):
    with pytest.raises(R.ReferenceFileError, match="cannot read"):
        R.CsvReference(tmp_path / "missing.csv")


def test_pjm_shipped_with_licence_and_loads():
    assert (R.PJM_DIR / "LICENSE").read_text().startswith("MIT License")
    assert "PJM" in (R.PJM_DIR / "README.md").read_text()
    t, cols = R.load_pjm()
    assert list(cols) == ["8/1/2017", "8/2/2017"]
    assert t.size == 14401 and np.all(np.diff(t) == 2.0) and t[-1] == 8 * 3600  # wraps past midnight
    for r in cols.values():
        assert r.min() >= -1 and r.max() <= 1 and r.std() > 0.1
    ref = R.PJMRegulation(p_base=800.0, amplitude=100.0, day="8/2/2017")
    np.testing.assert_allclose(ref(t), 800 + 100 * cols["8/2/2017"])
    assert ref.duration == 8 * 3600
    fast = R.PJMRegulation(p_base=800.0, amplitude=100.0, day=1, time_scale=4.0)
    assert fast.duration == 2 * 3600 and fast(100.0) == pytest.approx(ref(400.0))
    with pytest.raises(ValueError, match="not in"):
        R.PJMRegulation(p_base=1, amplitude=1, day="9/9/2019")


def test_pjm_bad_file(tmp_path):
    f = tmp_path / "pjm.csv"
    f.write_text(",8/1/2017\n16:00:00,0.5\n16:00:02,1.5\n")
    with pytest.raises(R.ReferenceFileError, match="outside") as ei:
        R.load_pjm(f)
    assert ei.value.line == 3 and ei.value.field == "8/1/2017"
    f.write_text(",8/1/2017\n16:00:00,0.5\n25:00:02,0.1\n")
    with pytest.raises(R.ReferenceFileError, match="time of day") as ei:
        R.load_pjm(f)
    assert ei.value.line == 3 and ei.value.field == "time"
