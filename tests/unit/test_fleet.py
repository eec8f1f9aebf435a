"""``flightctl watch``'s fleet view (flightctl/service/fleet.py): rows from raw payloads, stale
marking on the watcher's clock, sorting, filtering and paging."""

from __future__ import annotations

import json

import pytest

from flightctl.service.fleet import FleetSeen, counts, rows, select


def _seen() -> FleetSeen:
    seen = FleetSeen()
    for i, (state, p99, arrived) in enumerate((("mission", 0.2, 99.5), ("waiting", 1.5, 90.0), ("mission", None, 99.9),
                                               ("hover", 0.4, None))):
        vid = f"v{i}"
        seen.take(f"flightctl/{vid}/status", json.dumps({"online": i != 3, "version": "1"}).encode(), 0.0)
        if arrived is not None:
            seen.take(f"flightctl/{vid}/telemetry", json.dumps(
                {"state": state, "t_unix_s": 1000.0 - i, "loop": {"lateness_p99_ms": p99}}).encode(), arrived)
    seen.take("flightctl/v9/telemetry", b"{not json", 99.0)  # garbage, and no status: stale (not online)
    seen.take("other/v1/telemetry", b"{}", 99.0)  # not ours
    seen.take("flightctl/v1/extra/deep", b"{}", 99.0)
    return seen


def test_rows_mark_the_stale_on_the_watchers_clock():
    all_rows = {r["vehicle_id"]: r for r in rows(_seen(), now_unix_s=1000.0, now_s=100.0, stale_s=3.0)}
    assert set(all_rows) == {"v0", "v1", "v2", "v3", "v9"}
    assert [all_rows[v]["stale"] for v in ("v0", "v1", "v2", "v3", "v9")] == [False, True, False, True, True]
    assert all_rows["v0"]["received_age_s"] == pytest.approx(0.5) and all_rows["v1"]["telemetry_age_s"] == 1.0
    assert all_rows["v9"]["state"] is None and not all_rows["v9"]["online"]
    assert counts(list(all_rows.values())) == {"mission": 2, "offline": 2, "waiting": 1}


def test_sorted_filtered_and_paged():
    all_rows = rows(_seen(), 1000.0, 100.0)
    ids = lambda shown: [r["vehicle_id"] for r in shown]  # noqa: E731
    assert ids(select(all_rows)[0]) == ["v0", "v1", "v2", "v3", "v9"]
    assert ids(select(all_rows, sort="lateness")[0]) == ["v1", "v0", "v2", "v3", "v9"]  # unknown last
    assert ids(select(all_rows, sort="age")[0]) == ["v3", "v1", "v9", "v0", "v2"]  # never heard first
    assert ids(select(all_rows, sort="state")[0]) == ["v0", "v2", "v1", "v3", "v9"]  # no state last
    assert ids(select(all_rows, state="mission")[0]) == ["v0", "v2"]
    assert ids(select(all_rows, state="offline")[0]) == ["v3", "v9"]
    assert ids(select(all_rows, stale=True)[0]) == ["v1", "v3", "v9"]
    shown, info = select(all_rows, page=3, page_size=2)
    assert ids(shown) == ["v9"] and info == {"total": 5, "matching": 5, "page": 3, "pages": 3, "stale": 3,
                                             "by_state": {"mission": 2, "offline": 2, "waiting": 1}}
    assert select(all_rows, page=99, page_size=2)[1]["page"] == 3  # past the end: the last page
    with pytest.raises(ValueError):
        select(all_rows, sort="colour")
