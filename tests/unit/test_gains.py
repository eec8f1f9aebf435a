"""Gains files: the checked-in file loads; every malformed field is refused, by name."""

import copy
from pathlib import Path
import tomllib

import pytest
import tomli_w
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from flightctl.gains import GainsError, dump_gains, gains_to_dict, load_gains

PAPER_GAINS = Path(__file__).resolve().parents[2] / "gains" / "hexa960.toml"

DOC = tomllib.loads(PAPER_GAINS.read_text())


def _write(tmp_path, doc, name="g.toml"):
    p = tmp_path / name
    p.write_text(tomli_w.dumps(doc))
    return p


def test_paper_file_loads_with_table_values(paper_gains):
    m = paper_gains.model
    assert (m.mass_kg, m.gravity_mps2, m.k_att, m.t_att_s, m.c_v, m.t_d_s) == (5.96, 9.81, 0.93, 0.27, 0.01, 0.2)
    assert paper_gains.ismc.s == (-0.5268, 0.3255, 0.9954, 0.5511)
    assert paper_gains.kalman.r == (0.1, 10.0)
    assert paper_gains.dt_s == pytest.approx(0.02)


def test_round_trip(tmp_path, paper_gains):
    p = tmp_path / "rt.toml"
    dump_gains(paper_gains, p, header="written by a test")
    assert p.read_text().startswith("# written by a test\n")
    assert load_gains(p) == paper_gains


BAD_CASES = [
    (("model", "t_att_s"), -0.27, "[model] t_att_s must be > 0"),
    (("model", "mass_kg"), "heavy", "[model] mass_kg must be a number"),
    (("model", "k_att"), True, "[model] k_att must be a number"),
    (("model", "mass_kg"), float("nan"), "[model] mass_kg must be finite"),
    (("model", "mass_kg"), 5000.0, "[model] mass_kg must be in"),
    (("model", "c_v"), -0.01, "[model] c_v must be >= 0"),
    (("reference_model", "k_m"), [15.0, 40.0, 3.0, 2.0], "[reference_model] k_m[0] must be < 0"),
    (("reference_model", "k_m"), [-15.0, -40.0, -3.0], "[reference_model] k_m must be a list of 4 numbers"),
    (("ismc", "s"), [0.1, 0.2, 0.3, 0.0], "[ismc] s[3] must be non-zero"),
    (("ismc", "c"), 0.0, "[ismc] c must be > 0"),
    (("ismc", "u_max_rad"), 2.0, "[ismc] u_max_rad must be in"),
    (("kalman", "r"), [0.1, -10.0], "[kalman] r[1] must be > 0"),
    (("kalman", "hover_r_v"), -1.0, "[kalman] hover_r_v must be >= 0"),
    (("kalman", "hover_r_v"), 1e6, "[kalman] hover_r_v must be in"),
    (("pid", "derivative_on_measurement"), "yes", "[pid] derivative_on_measurement must be true or false"),
    (("meta", "loop_rate_hz"), 0.0, "[meta] loop_rate_hz must be > 0"),
    (("envelope", "mass_range_kg"), [10.0, 5.0], "[envelope] mass_range_kg must be [low, high]"),
]


@pytest.mark.parametrize("where,value,message", BAD_CASES)
def test_bad_field_is_named(tmp_path, where, value, message):
    doc = copy.deepcopy(DOC)
    doc[where[0]][where[1]] = value
    with pytest.raises(GainsError) as exc:
        load_gains(_write(tmp_path, doc))
    text = str(exc.value)
    assert message in text and "\n" not in text and "g.toml" in text


def test_unstable_reference_model_refused(tmp_path):
    doc = copy.deepcopy(DOC)
    doc["reference_model"]["k_m"] = [-15.0, -40.0, -3.0, 2.0]  # k3 > 0 would be refused by sign first
    with pytest.raises(GainsError, match=r"k_m\[3\] must be < 0"):
        load_gains(_write(tmp_path, doc))


def test_missing_and_unknown(tmp_path):
    doc = copy.deepcopy(DOC)
    del doc["model"]["t_d_s"]
    with pytest.raises(GainsError, match=r"\[model\] t_d_s is missing"):
        load_gains(_write(tmp_path, doc))
    doc = copy.deepcopy(DOC)
    doc["ismc"]["gain"] = 1.0
    with pytest.raises(GainsError, match=r"\[ismc\] gain is not a known field"):
        load_gains(_write(tmp_path, doc))
    doc = copy.deepcopy(DOC)
    del doc["kalman"]
    with pytest.raises(GainsError, match=r"missing section \[kalman\]"):
        load_gains(_write(tmp_path, doc))


def test_not_toml_not_utf8_not_there(tmp_path):
    p = tmp_path / "x.toml"
    p.write_text("[model\nmass = ")
    with pytest.raises(GainsError, match="not valid TOML"):
        load_gains(p)
    p.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(GainsError, match="cannot read"):
        load_gains(p)
    with pytest.raises(GainsError, match="no such file"):
        load_gains(tmp_path / "nope.toml")


_SECTIONS = [(s, f) for s, t in DOC.items() for f in t if s != "meta" or f == "loop_rate_hz"]
_JUNK = st.one_of(st.text(max_size=5), st.booleans(), st.none().map(lambda _: []), st.just(float("inf")),
                  st.floats(max_value=-1e-9, allow_nan=False), st.dictionaries(st.text(max_size=3), st.integers(), max_size=2))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(where=st.sampled_from(_SECTIONS), junk=_JUNK)
def test_property_malformed_field_rejected_with_field_named(tmp_path, where, junk):
    doc = copy.deepcopy(DOC)
    section, field = where
    doc[section][field] = junk
    try:
        g = load_gains(_write(tmp_path, doc))
    except GainsError as exc:
        assert f"[{section}] {field}" in str(exc)
        assert "\n" not in str(exc)
    else:
        # only junk that happens to be valid for that field may load (e.g. negative PID gains)
        assert gains_to_dict(g)[section][field] == (list(junk) if isinstance(junk, tuple) else junk)
