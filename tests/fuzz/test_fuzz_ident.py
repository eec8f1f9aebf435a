"""Flight logs into identification under hostile content: only LogError / IdentError, never a hang.

* ULogs: a small synthetic ULog written by flight_logs.ulog_bytes (every topic the reader uses,
  a flight the fits can identify) and copies of the real PX4 logs in ../shared/ulogs (cut to a
  few hundred kB, except the 1.5 MB SITL log), truncated anywhere, bit-flipped, with messages
  given wrong sizes and types, stretches deleted, duplicated or inserted.
* Flight records: a synthetic record made like tests/ident's, with garbage, NaN, inf and huge
  cells, missing, duplicated and renamed columns, time going back, blank and ragged rows, a cell
  past the csv module's field limit, CRLF, invalid UTF-8.

``read_flight`` must return a consistent FlightData or raise one line of ``LogError``; then
``identify_axis`` on both axes (velocity stage included) must give finite fits or one line of
``IdentError``. ``flightctl identify --json --out`` on the same files exits 0 (a loadable gains
file written) or 2 with one error line, never a traceback. Each example runs under the deadline
and the hang guard of conftest.py (a slow example fails).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import typer
from hypothesis import event as _event
from hypothesis import given
from hypothesis.control import currently_in_test_context
from hypothesis import strategies as st
from typer.testing import CliRunner

from flightctl.gains import load_gains
from flightctl.ident.identify import IdentError, combined_model, identify_axis
from flightctl.ident.logs import LogError, read_flight

from .conftest import SHARED, fuzz_settings, fuzz_target, guard, one_line_error
from .flight_logs import record_csv, record_input, synthetic_flight, ulog_bytes, ulog_input

ULOG_DIR = SHARED / "ulogs"
GAINS = Path(__file__).resolve().parents[2] / "gains" / "hexa960.toml"
MASS_KG, G = 5.96, 9.81

FLIGHT = synthetic_flight()
SEEDS = {"synthetic": ulog_bytes(FLIGHT)}
REAL_LOGS = sorted(ULOG_DIR.glob("*.ulg")) if ULOG_DIR.is_dir() else []
for _p in REAL_LOGS:
    SEEDS[_p.name] = _p.read_bytes()  # a copy in memory: the shared files are never touched
SMALL_ENOUGH_WHOLE = 2_000_000  # the SITL log is fuzzed whole; the larger ones are cut


@pytest.fixture(scope="module")
def scratch(tmp_path_factory):
    return tmp_path_factory.mktemp("fuzz-ident")


@pytest.fixture(scope="module")
def record_text(scratch):
    return record_csv(FLIGHT, scratch / "seed.csv")


def event(text: str) -> None:
    """hypothesis' event() (the statistics), also callable from the plain tests."""
    if currently_in_test_context():
        _event(text)


def test_real_ulogs_are_among_the_seeds():
    """Say so, visibly, when ../shared/ulogs is missing: the ULog property then fuzzes the
    synthetic log only."""
    if not REAL_LOGS:
        pytest.skip(f"no real ULogs in {ULOG_DIR}: the ULog fuzz test uses the synthetic log only")
    assert len(SEEDS) == len(REAL_LOGS) + 1


def test_a_ulog_that_loops_pyulog_is_refused(scratch):
    """Found by the fuzzer: a message of type 0 claiming more bytes than the file has makes
    pyulog 1.3.0 seek back onto itself and read the same bytes for ever. The smallest such file
    is a ULog header and three bytes; read_flight must refuse it at once."""
    path = scratch / "loop.ulg"
    path.write_bytes(b"ULog\x01\x12\x35\x01" + bytes(8) + b"\x01\x00\x00")
    with guard(10.0, "read_flight on the looping ULog"), pytest.raises(LogError) as err:
        read_flight(path)
    one_line_error(err.value, LogError)


def test_a_record_cell_past_the_csv_field_limit_is_refused(scratch):
    """Found by the fuzzer: csv.Error (a cell over 131072 characters) escaped read_flight."""
    path = scratch / "big-cell.csv"
    path.write_text(record_csv(FLIGHT, scratch / "big-seed.csv").replace("100.0,", "9" * 200_000 + ",", 1))
    with pytest.raises(LogError) as err:
        read_flight(path)
    one_line_error(err.value, LogError)


def test_a_ulog_topic_without_a_timestamp_field_is_refused(scratch):
    """Found by the fuzzer: a bit flip in a format's field name left the attitude topic without
    ``timestamp``, and read_flight raised KeyError."""
    path = scratch / "no-timestamp.ulg"
    path.write_bytes(SEEDS["synthetic"].replace(b"vehicle_attitude:uint64_t timestamp;",
                                                b"vehicle_attitude:uint64_t timestamq;", 1))
    with pytest.raises(LogError) as err:
        read_flight(path)
    one_line_error(err.value, LogError)


@pytest.mark.parametrize("old, new, velocity", [
    (b"bool armed;", b"bool armec;", "local"),
    (b"float vel_e_m_s;", b"float vel_e_m_x;", "gps"),
    (b"float vy;", b"float vz;", "local"),
])
def test_a_ulog_topic_without_a_field_the_reader_uses(scratch, old, new, velocity):
    """Found by the bench: a corrupt format without ``armed`` or ``vel_e_m_s`` raised KeyError.
    Such a topic counts as missing (here the flight is still read from the other topics)."""
    path = scratch / "missing-field.ulg"
    data = SEEDS["synthetic"].replace(old, new, 1)
    assert data != SEEDS["synthetic"]
    path.write_bytes(data)
    _read_and_identify(path, velocity)


def test_a_ulog_whose_timestamps_span_years_is_refused(scratch):
    """Found by the bench: a bit flip in a timestamp's high bytes made the resampling grid 14e9
    samples (MemoryError: 105 GiB) or, smaller, an example that ran for a minute."""
    cols = synthetic_flight()
    cols["t_s"] = cols["t_s"].copy()
    cols["t_s"][-1] = cols["t_s"][0] + 30 * 24 * 3600.0
    path = scratch / "years.ulg"
    path.write_bytes(ulog_bytes(cols))
    with pytest.raises(LogError, match="more than 86400 s") as err:
        read_flight(path, 50.0, "local")
    one_line_error(err.value, LogError)


def test_absurd_record_cells_and_time_spans(scratch):
    """Found by the fuzzer: a velocity cell of 1e200 m/s made the fit's least squares raise
    ValueError (its residuals overflow), and a t_s column from -1e308 to 1e308 OverflowError
    (a grid of infinite length). The first is an invalid cell now, the second a LogError."""
    cols = {k: v.copy() for k, v in FLIGHT.items()}
    cols["vn_mps"][300:310] = 1e200
    path = scratch / "absurd-velocity.csv"
    record_csv(cols, path)
    _read_and_identify(path, "local")
    data = read_flight(path)
    assert np.isnan(data.vn_mps[300:310]).all()
    cols = {k: v.copy() for k, v in FLIGHT.items()}
    cols["t_s"][0], cols["t_s"][-1] = -1e308, 1e308
    path = scratch / "absurd-time.csv"
    record_csv(cols, path)
    with pytest.raises(LogError) as err:
        read_flight(path)
    one_line_error(err.value, LogError)


def _check_flight(data) -> None:
    n = data.t_s.size
    assert n >= 2 and data.rate_hz == 50.0
    assert np.all(np.isfinite(data.t_s)) and np.all(np.diff(data.t_s) > 0)
    for name in ("roll_rad", "pitch_rad", "yaw_rad", "roll_sp_rad", "pitch_sp_rad", "vn_mps", "ve_mps", "airborne"):
        arr = getattr(data, name)
        assert arr.shape == (n,), (name, arr.shape, n)
    assert data.airborne.dtype == bool and data.airborne.any()
    assert all(isinstance(s, str) and "\n" not in s for s in (data.velocity_source, *data.notes))


def _read_and_identify(path: Path, velocity: str) -> None:
    try:
        data = read_flight(path, 50.0, velocity)
    except LogError as exc:
        one_line_error(exc, LogError)
        event("ident: LogError")
        return
    _check_flight(data)
    results = []
    for axis in ("x", "y"):
        try:
            r = identify_axis(data, axis, MASS_KG, G)
        except IdentError as exc:
            one_line_error(exc, IdentError)
            event("ident: IdentError")
            continue
        a = r.attitude
        assert math.isfinite(a.k_att) and math.isfinite(a.t_att_s) and a.t_att_s > 0, a
        assert r.velocity is not None or (r.velocity_error and "\n" not in r.velocity_error)
        if r.velocity is not None:
            assert math.isfinite(r.velocity.c_v) and math.isfinite(r.velocity.t_d_s), r.velocity
        assert all(isinstance(w, str) and "\n" not in w for w in r.warnings)
        results.append(r)
        event("ident: fitted" + (" with velocity" if r.velocity is not None else " attitude only"))
    if results:
        assert all(math.isfinite(v) for v in combined_model(results).values())


@fuzz_settings("ident_ulog")
@given(data=ulog_input(SEEDS), velocity=st.sampled_from(["local", "local", "gps"]))
@fuzz_target("ident_ulog")
def test_ulog_reader_and_fits_raise_only_their_errors(scratch, data, velocity):
    path = scratch / "log.ulg"
    path.write_bytes(data)
    _read_and_identify(path, velocity)


@fuzz_settings("ident_record")
@given(data=st.data(), velocity=st.sampled_from(["local", "local", "local", "gps"]))
@fuzz_target("ident_record")
def test_record_reader_and_fits_raise_only_their_errors(scratch, record_text, data, velocity):
    path = scratch / "record.csv"
    path.write_bytes(data.draw(record_input(record_text)))
    _read_and_identify(path, velocity)


# ------------------------------------------------------------------------------ the CLI


def _identify_app() -> typer.Typer:
    from flightctl.ident.command import register

    app = typer.Typer(pretty_exceptions_enable=False)

    @app.callback()
    def _main() -> None:  # a callback keeps `identify` a named subcommand
        pass

    register(app)
    return app


APP = _identify_app()


@fuzz_settings("identify_cli")
@given(data=st.data(), is_ulog=st.booleans(), n=st.integers(0, 10**9))
@fuzz_target("identify_cli")
def test_identify_command_exits_0_or_2_with_one_error_line(scratch, record_text, data, is_ulog, n):
    path = scratch / ("cli.ulg" if is_ulog else "cli.csv")
    path.write_bytes(data.draw(ulog_input(SEEDS) if is_ulog else record_input(record_text)))
    out = scratch / f"gains-{n}.toml"
    if out.exists():
        out.unlink()
    res = CliRunner().invoke(APP, ["identify", str(path), "--gains", str(GAINS), "--json", "--out", str(out)])
    if res.exception is not None and not isinstance(res.exception, SystemExit):
        raise res.exception
    assert res.exit_code in (0, 2), (res.exit_code, res.stderr[-2000:])
    errors = [line for line in res.stderr.splitlines() if not line.startswith("warning: ")]
    if res.exit_code == 2:
        event("identify: exit 2")
        assert len(errors) == 1 and errors[0].startswith("flightctl: error: "), res.stderr[-2000:]
        assert not out.exists()
    else:
        event("identify: exit 0")
        assert errors == [], res.stderr[-2000:]
        doc = json.loads(res.stdout)
        assert doc["error"] is None and doc["model"]
        load_gains(out)  # what identify writes, load_gains takes
        out.unlink()
