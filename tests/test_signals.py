"""Tests of districtfr.cosim.market.pjm: the shared RegD files load with the properties their README states,
malformed files fail with the file and line named, and preview / hold behave as documented."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from districtfr.core.paths import shared_data_dir
from districtfr.cosim.market.pjm import load_regd
from districtfr.cosim.market.signal import MarketSignal, SignalError, require_duration

DATA = shared_data_dir()

needs_data = pytest.mark.skipif(not DATA.is_dir(), reason=f"shared data not found at {DATA}")

# Sample counts and ranges as stated in shared/data/README.md. The README rounds to 3 decimals, so the
# comparisons use half a unit of the last printed digit (plus float slack).
README = {
    "regd_paper_40min_2s.csv": dict(n=1201, t_end=2400.0, lo=-1.0, hi=0.998, mean=0.068, std=0.657),
    "regd_alt_40min_2s.csv": dict(n=1201, t_end=2400.0, lo=-0.927, hi=1.0, mean=0.069, std=0.469),
    "regd_pjm_2020-07-16_2s.csv": dict(n=43200, t_end=86398.0, lo=-1.0, hi=1.0),
    "regd_pjm_2020-07-17_2s.csv": dict(n=43200, t_end=86398.0, lo=-1.0, hi=1.0),
}
README_ROUNDING = 5e-4 + 1e-12


def test_a_scenario_finds_its_signal_in_the_shared_data_directory(monkeypatch, tmp_path):
    """A signal file named by its bare name is found in $DISTRICTFR_SHARED_DATA (an installed
    package's only way to the data), and without the variable in the checkout's sibling
    ``shared/data`` (the repository's layout)."""
    from districtfr.cosim.scenario import load_scenario

    data = tmp_path / "data"
    data.mkdir()
    (data / "only_here.csv").write_text("t_s,regd\n0,0.0\n2,0.5\n")
    sc = tmp_path / "s.toml"
    sc.write_text('[signal]\nfile = "only_here.csv"\n[controller]\ntype = "feedforward"\n')
    monkeypatch.setenv("DISTRICTFR_SHARED_DATA", str(data))
    assert load_scenario(sc).signal.file == (data / "only_here.csv").resolve()
    monkeypatch.delenv("DISTRICTFR_SHARED_DATA")
    with pytest.raises(Exception, match="only_here.csv"):
        load_scenario(sc)
    if DATA.is_dir():
        (tmp_path / "t.toml").write_text('[signal]\nfile = "regd_paper_40min_2s.csv"\n'
                                         '[controller]\ntype = "feedforward"\n')
        assert load_scenario(tmp_path / "t.toml").signal.file.parent.name == "data"


@needs_data
@pytest.mark.parametrize("name", sorted(README))
def test_shared_files_match_readme(name):
    spec = README[name]
    sig = load_regd(DATA / name)
    assert sig.n_samples == spec["n"]
    assert sig.dt_s == 2.0
    assert sig.t_s[0] == 0.0
    assert sig.t_s[-1] == spec["t_end"]
    assert sig.duration_s == spec["t_end"]
    assert abs(sig.values.min() - spec["lo"]) <= README_ROUNDING
    assert abs(sig.values.max() - spec["hi"]) <= README_ROUNDING
    if "mean" in spec:
        assert abs(sig.values.mean() - spec["mean"]) <= README_ROUNDING
        assert abs(sig.values.std() - spec["std"]) <= README_ROUNDING
    assert sig.source == str(DATA / name)
    assert not sig.values.flags.writeable


@needs_data
def test_paper_signal_step_statistics_match_readme():
    """README: 2-s step changes have mean absolute size 0.009–0.016; a loader that shuffled or
    mis-aligned rows would break this long before the range checks."""
    sig = load_regd(DATA / "regd_paper_40min_2s.csv")
    mean_step = np.mean(np.abs(np.diff(sig.values)))
    assert 0.009 - 5e-4 <= mean_step <= 0.016 + 5e-4


def _write(tmp_path: Path, text: str, name: str = "sig.csv") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


GOOD_ROWS = "".join(f"{2 * k},{0.1 * (k % 5):.3f}\n" for k in range(10))  # lines 2..11


@pytest.mark.parametrize(
    "text, line, fragment",
    [
        ("t_s,regd\n0,0.1\n2,abc\n4,0.3\n", 3, "not a number"),
        ("t_s,regd\n0,0.1\n2,0.2\n4,0.3,9\n", 4, "fields"),
        ("t_s,regd\n0,0.1\n2\n4,0.3\n", 3, "fields"),
        ("t_s,regd\n0,0.1\n\n4,0.3\n", 3, "empty"),
        ("t_s,regd\n0,0.1\n2,nan\n4,0.3\n", 3, "finite"),
        ("t_s,regd\n0,0.1\n2,0.2\n4,inf\n", 4, "finite"),
        ("t_s,regd\n0,0.1\n2,0.2\n2,0.3\n", 4, "strictly increasing"),
        ("t_s,regd\n0,0.1\n2,0.2\n4,0.3\n8,0.3\n10,0.3\n", 5, "gap or non-uniform"),
        ("t_s,regd\n0,0.1\n2,0.2\n4,0.3\n6.01,0.3\n8,0.3\n", 5, "gap or non-uniform"),
        ("t_s,regd,x\n0,0.1,a\n2,0.2\n4,0.3,c\n", 3, "fields"),
        ("time,regd\n0,0.1\n2,0.2\n", 1, "t_s"),
        ("t_s,signal\n0,0.1\n2,0.2\n", 1, "regd"),
        (GOOD_ROWS.join(["t_s,regd\n", ""]) + "20,x\n", 12, "not a number"),
    ],
)
def test_malformed_file_names_file_and_line(tmp_path, text, line, fragment):
    p = _write(tmp_path, text)
    with pytest.raises(SignalError) as err:
        load_regd(p)
    msg = str(err.value)
    assert str(p) in msg
    assert f"line {line}:" in msg
    assert fragment in msg


def test_out_of_range_names_first_line_and_count(tmp_path):
    p = _write(tmp_path, "t_s,regd\n0,0.1\n2,0.2\n4,1.5\n6,0.3\n8,-1.01\n10,-2\n")
    with pytest.raises(SignalError) as err:
        load_regd(p)
    msg = str(err.value)
    assert "line 4:" in msg and "[-1, 1]" in msg and "3 value(s)" in msg


def test_missing_file_and_too_short(tmp_path):
    with pytest.raises(SignalError, match="not found"):
        load_regd(tmp_path / "nope.csv")
    with pytest.raises(SignalError, match="at least 2 samples"):
        load_regd(_write(tmp_path, "t_s,regd\n0,0.1\n"))
    with pytest.raises(SignalError, match="line 1"):
        load_regd(_write(tmp_path, "", "empty.csv"))


def test_extra_columns_other_column_and_trailing_blank_lines(tmp_path):
    p = _write(tmp_path, "t_s,regd,alt\n0,0.1,-0.5\n2,0.2,-0.25\n4,0.3,0.0\n\n")
    sig = load_regd(p)
    np.testing.assert_array_equal(sig.values, [0.1, 0.2, 0.3])
    np.testing.assert_array_equal(load_regd(p, column="alt").values, [-0.5, -0.25, 0.0])


def test_non_integer_step_within_tolerance(tmp_path):
    """0.1-s steps written as decimals are not exactly uniform in binary; the 1e-6·dt tolerance must
    accept them."""
    rows = "".join(f"{0.1 * k:.1f},0.0\n" for k in range(50))
    sig = load_regd(_write(tmp_path, "t_s,regd\n" + rows))
    assert sig.dt_s == pytest.approx(0.1, rel=1e-12)


def _signal(values, dt=2.0) -> MarketSignal:
    values = np.asarray(values, float)
    return MarketSignal(t_s=dt * np.arange(values.size), values=values, dt_s=dt, source="test")


def test_value_at_sample_and_hold():
    sig = _signal([0.1, 0.2, 0.3, 0.4])
    assert sig.value_at(0.0) == 0.1
    assert sig.value_at(1.999) == 0.1
    assert sig.value_at(2.0) == 0.2
    assert sig.value_at(5.0) == 0.3
    assert sig.value_at(6.0) == 0.4  # last sample
    assert sig.value_at(1e6) == 0.4  # held past the end
    assert sig.value_at(-0.001) == 0.0  # nominal before the start
    np.testing.assert_array_equal(sig.value_at(np.array([-2.0, 0.0, 3.0, 100.0])), [0.0, 0.1, 0.2, 0.4])


def test_value_at_on_grid_points_despite_rounding():
    """A grid time written as a decimal is not exactly k·dt in binary: 0.3 / 0.1 evaluates to
    2.9999999999999996, so a bare floor() would return sample 2 at t = 0.3. It must be sample 3."""
    assert 0.3 / 0.1 < 3.0  # the premise of this test
    sig = _signal(np.arange(10) / 10.0, dt=0.1)
    for k in range(10):
        t_decimal = float(f"{0.1 * k:.1f}")
        assert sig.value_at(t_decimal) == sig.values[k]
        assert sig.value_at(t_decimal + 0.05) == sig.values[k]


def test_preview_before_inside_and_past_end():
    sig = _signal([0.1, 0.2, 0.3, 0.4])
    np.testing.assert_array_equal(sig.preview(-4.0, 4), [0.0, 0.0, 0.1, 0.2])
    np.testing.assert_array_equal(sig.preview(2.0, 2), [0.2, 0.3])
    np.testing.assert_array_equal(sig.preview(4.0, 5), [0.3, 0.4, 0.4, 0.4, 0.4])
    assert sig.preview(0.0, 0).shape == (0,)


@needs_data
def test_preview_matches_file_rows():
    sig = load_regd(DATA / "regd_paper_40min_2s.csv")
    np.testing.assert_array_equal(sig.preview(100.0, 6), sig.values[50:56])


def test_signal_arrays_are_immutable_copies():
    src = np.array([0.1, 0.2, 0.3])
    sig = _signal(src)
    src[0] = 0.9
    assert sig.values[0] == 0.1
    with pytest.raises(ValueError):
        sig.values[0] = 0.5


def test_require_duration():
    sig = _signal(np.zeros(1201))
    require_duration(sig, 2400.0)
    with pytest.raises(SignalError) as err:
        require_duration(sig, 3000.0)
    assert "signal covers 0–2400 s, run needs 0–3000 s" in str(err.value)
    assert "test" in str(err.value)


def test_the_regulation_reference_follows_nominal_plus_amplitude_times_the_signal():
    """README: y1_ref = 5 + 2·regd MW, i.e. 1 + 0.4·regd in p.u. of 5 MW, held at nominal before run
    time 0; the set-point outputs are constants; past the signal's end its last sample holds."""
    from districtfr.cosim.market.base import RegulationReference

    regd = np.array([-1.0, 0.0, 0.5, 1.0])
    sig = _signal(regd)
    ref = RegulationReference(sig, "y1_mw", nominal_mw=5.0, amplitude_mw=2.0, setpoints={"y2_mjps": 1.7})
    assert ref.names == ("y1_mw", "y2_mjps")
    s, r = ref.sample(np.array([-4.0, 0.0, 2.0, 4.0, 6.0, 60.0]))
    np.testing.assert_array_equal(s, [0.0, -1.0, 0.0, 0.5, 1.0, 1.0])
    np.testing.assert_allclose(r["y1_mw"], [5.0, 3.0, 5.0, 6.0, 7.0, 7.0], rtol=0, atol=1e-15)
    np.testing.assert_allclose(r["y1_mw"] / 5.0, 1.0 + 0.4 * s, rtol=0, atol=1e-15)
    np.testing.assert_array_equal(r["y2_mjps"], np.full(6, 1.7))
    shifted = RegulationReference(sig, "y1_mw", 10.0, 4.0, start_offset_s=4.0)
    assert shifted.sample(np.array([0.0]))[1]["y1_mw"][0] == 12.0    # signal time 4 s: 0.5


