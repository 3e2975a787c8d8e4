"""fleet.recording.run_summary on recordings whose answers are known.

The synthetic recordings are written with :class:`~fleet.recording.mcap_sink.McapSink` in the
recorder's layout, at log times chosen here: three robots in ring_config(3)'s
formation, displaced from it by a fixed zero-mean pattern D that shrinks linearly to
nothing over 3 s, from 0.5 s into the recording, while the whole fleet drifts. So the
formation error is 0.3 m * s(t) and the velocity spread |D| / 3 = 0.1 m/s until 3.5 s,
then both are 0: converged 3.5 s into the recording (up to one 20 Hz grid step and one
50 Hz State period). r2 is silent from 1.02 s to 1.30 s: one gap of exactly 320 ms.
One test summarizes a file of the real Recorder.
"""

from __future__ import annotations

import datetime
import json
import time
from collections.abc import Sequence
from pathlib import Path

import msgpack
import pytest
import zenoh
from rich.console import Console

from fleet.analysis.formation import ring_config
from fleet.config import FleetConfig
from fleet.net.bus import isolated_config
from fleet.net.messages import State, diag_key, encode_state, state_key
from fleet.ops.launch import free_port
from fleet.recording.mcap_layout import JSON, MSGPACK, RAW_PREFIX, json_bytes, schema_for_key
from fleet.recording.mcap_read import ReplayError
from fleet.recording.mcap_sink import McapSink
from fleet.recording.recorder import Recorder, fleet_metadata
from fleet.recording.run_summary import GRID_HZ, plot_recording, render_summary, summarize_recording

T0 = 1_800_000_000 * 10**9
MS = 1_000_000
PERIOD = 20 * MS  # 50 Hz, the config's rate_hz
D = ((0.3, 0.0), (-0.15, 0.26), (-0.15, -0.26))  # zero mean, rms 0.3 m
V0 = (0.1, 0.05)
C0 = (2.0, 2.5)
MOVE_AT_S = 0.5
SHRINK_S = 3.0
GAP = ("r2", 51, 65)  # r2's States k = 51..65 are missing: 1.00 s -> 1.32 s


def _cfg() -> FleetConfig:
    return ring_config(3, name="sumtest", rate_hz=50.0)


def _fleet(
    cfg: FleetConfig, seconds: float, *, converge: bool = True
) -> list[tuple[str, int, bytes]]:
    out = []
    for k in range(round(seconds * 50)):
        for j, robot in enumerate(cfg.robots):
            if robot.id == GAP[0] and GAP[1] <= k <= GAP[2]:
                continue
            lt = T0 + k * PERIOD + j * PERIOD // 3 + 1000 * j
            t = (lt - T0) / 1e9
            tm = max(0.0, t - MOVE_AT_S)
            s = max(0.0, 1.0 - tm / SHRINK_S) if converge else 1.0
            ds = -1.0 / SHRINK_S if converge and 0 < tm < SHRINK_S else 0.0
            moving = 1.0 if t > MOVE_AT_S else 0.0
            pos = tuple(C0[a] + robot.offset[a] + s * D[j][a] + V0[a] * tm for a in (0, 1))
            vel = tuple(moving * V0[a] + ds * D[j][a] for a in (0, 1))
            state = State(robot.id, k + 1, lt, (pos[0], pos[1]), (vel[0], vel[1]))
            out.append((state_key(cfg.key_prefix, robot.id), lt, encode_state(state)))
    for k in range(round(seconds)):
        for j, rid in enumerate(cfg.robot_ids):
            lt = T0 + k * 1000 * MS + 7 * MS + 1000 * j
            out.append((diag_key(cfg.key_prefix, rid), lt,
                        msgpack.packb({"id": rid, "seq": k + 1, "t_ns": lt})))
    out.sort(key=lambda m: m[1])
    return out


def _write(
    path: Path,
    cfg: FleetConfig | None,
    msgs: Sequence[tuple[str, int, bytes]],
    *,
    raw: bool = True,
    flush_every: int = 200,
) -> None:
    sink = McapSink(path, metadata=fleet_metadata(cfg) if cfg is not None else None)
    for i, (key, lt, payload) in enumerate(msgs):
        obj = msgpack.unpackb(payload)
        pub, seq = obj.get("t_ns", lt), obj.get("seq", 0)
        sink.write(sink.channel(key, JSON, schema_for_key(key)), lt, pub, seq, json_bytes(obj))
        if raw:
            sink.write(sink.channel(RAW_PREFIX + key, MSGPACK, None), lt, pub, seq, payload)
        if (i + 1) % flush_every == 0:
            sink.flush()
    sink.close({"recorder": {"received": len(msgs), "drops": 7}})


@pytest.mark.timeout(30)
@pytest.mark.parametrize("raw", [True, False])
def test_a_converging_run_has_the_known_numbers(tmp_path: Path, raw: bool) -> None:
    cfg = _cfg()
    path = tmp_path / "run.mcap"
    _write(path, cfg, _fleet(cfg, 6.0), raw=raw)
    s = summarize_recording(path)
    assert s["file"] == str(path) and s["truncated"] is False and s["read_error"] is None
    assert s["robots"] == ["r1", "r2", "r3"] and s["robots_from"] == "metadata"
    assert s["fleet"] == "sumtest" and s["prefix"] == "fleet/sumtest"
    last_state = 299 * PERIOD + 2 * PERIOD // 3 + 2000
    assert s["duration_s"] == pytest.approx(last_state / 1e9, abs=1e-3)
    assert s["start_time"] == datetime.datetime.fromtimestamp(
        T0 / 1e9, tz=datetime.UTC).isoformat(timespec="milliseconds")
    assert s["drops"] == 7 and s["recorder"]["received"] == len(_fleet(cfg, 6.0))

    ch = s["channels"]
    kinds = [""] + ([RAW_PREFIX] if raw else [])
    for prefix in kinds:
        r1 = ch[prefix + "fleet/sumtest/r1/state"]
        r2 = ch[prefix + "fleet/sumtest/r2/state"]
        assert r1["messages"] == 300 and r2["messages"] == 300 - 15
        assert r1["rate_hz"] == pytest.approx(50.0, abs=0.01)
        assert r1["max_gap_ms"] == pytest.approx(20.0) and r1["gaps_over_3_periods"] == 0
        assert r2["max_gap_ms"] == pytest.approx(320.0) and r2["gaps_over_3_periods"] == 1
        assert r1["nominal_period_ms"] == pytest.approx(20.0)
        diag = ch[prefix + "fleet/sumtest/r3/diag"]
        assert diag["messages"] == 6 and diag["gaps_over_3_periods"] is None
        assert diag["max_gap_ms"] == pytest.approx(1000.0)
    assert (RAW_PREFIX + "fleet/sumtest/r1/state" in ch) is raw
    assert s["messages"] == sum(c["messages"] for c in ch.values())

    f = s["formation"]
    assert f["robots"] == ["r1", "r2", "r3"] and f["grid_hz"] == GRID_HZ
    assert f["converged"] is True
    converge_at = MOVE_AT_S + SHRINK_S
    assert converge_at <= f["converged_at_s"] <= converge_at + 1 / GRID_HZ + 0.02
    assert MOVE_AT_S <= f["started_at_s"] <= MOVE_AT_S + 2 / GRID_HZ
    assert f["time_to_converge_s"] == pytest.approx(f["converged_at_s"] - f["started_at_s"],
                                                    abs=1e-3)
    assert f["initial_formation_error_m"] == pytest.approx(0.3, abs=1e-3)
    assert f["final_formation_error_m"] < 1e-6
    assert f["final_velocity_spread_mps"] < 1e-6
    json.dumps(s)  # JSON-ready as it is


@pytest.mark.timeout(30)
def test_a_run_that_never_converges_has_no_convergence_time(tmp_path: Path) -> None:
    cfg = _cfg()
    path = tmp_path / "run.mcap"
    _write(path, cfg, _fleet(cfg, 3.0, converge=False))
    f = summarize_recording(path)["formation"]
    assert f["converged"] is False
    assert f["time_to_converge_s"] is None and f["converged_at_s"] is None
    assert f["final_formation_error_m"] == pytest.approx(0.3, abs=1e-3)
    assert f["final_velocity_spread_mps"] < 1e-6


@pytest.mark.timeout(30)
def test_without_fleet_metadata_the_robots_come_from_the_keys(tmp_path: Path) -> None:
    cfg = _cfg()
    path = tmp_path / "run.mcap"
    _write(path, None, _fleet(cfg, 2.0))
    s = summarize_recording(path)
    assert s["robots"] == ["r1", "r2", "r3"] and s["robots_from"] == "keys"
    assert s["channels"]["fleet/sumtest/r2/state"]["gaps_over_3_periods"] is None  # no rate
    assert s["channels"]["fleet/sumtest/r2/state"]["max_gap_ms"] == pytest.approx(320.0)
    assert "no formation offsets" in s["formation"]["note"]


@pytest.mark.timeout(30)
def test_a_torn_file_is_summarized_as_far_as_it_reads(tmp_path: Path) -> None:
    cfg = _cfg()
    full = tmp_path / "full.mcap"
    _write(full, cfg, _fleet(cfg, 6.0))
    whole = summarize_recording(full)
    cut = tmp_path / "cut.mcap"
    data = full.read_bytes()
    cut.write_bytes(data[: len(data) // 2])
    s = summarize_recording(cut)
    assert s["truncated"] is True
    assert s["drops"] is None and s["recorder"] is None  # written when the recorder ends
    assert 0 < s["messages"] < whole["messages"]
    assert 1.0 < s["duration_s"] < whole["duration_s"]
    assert s["channels"]["fleet/sumtest/r2/state"]["max_gap_ms"] == pytest.approx(320.0)
    assert s["formation"]["converged"] is False  # it was cut before 3.5 s


@pytest.mark.timeout(60)
def test_a_recorder_file_is_counted_as_the_recorder_counted(tmp_path: Path) -> None:
    cfg = ring_config(2, name="sumreal", rate_hz=50.0)
    path = tmp_path / "real.mcap"
    ep = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(isolated_config([ep], []))
    rec: Recorder | None = None
    pubs: list[zenoh.Publisher] = []
    try:
        pubs = [session.declare_publisher(state_key(cfg.key_prefix, r)) for r in cfg.robot_ids]
        rec = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [ep]), path).start()
        deadline = time.monotonic() + 10
        while not all(p.matching_status for p in pubs):
            assert time.monotonic() < deadline, "the recorder never subscribed"
            time.sleep(0.01)
        start = time.monotonic()
        for k in range(50):
            for rid, pub in zip(cfg.robot_ids, pubs, strict=True):
                pub.put(encode_state(State(rid, k + 1, time.time_ns(), (0.01 * k, 1.0),
                                           (0.5, 0.0))))
            time.sleep(max(0.0, start + (k + 1) * 0.02 - time.monotonic()))
        deadline = time.monotonic() + 10
        while rec.stats.received < 100 and time.monotonic() < deadline:
            time.sleep(0.01)
    finally:
        stats = rec.stop() if rec is not None else None
        for p in pubs:
            p.undeclare()  # type: ignore[no-untyped-call]
        session.close()  # type: ignore[no-untyped-call]
    assert stats is not None
    s = summarize_recording(path)
    assert s["truncated"] is False and s["drops"] == stats.drops == 0
    for key, n in stats.per_key.items():
        assert s["channels"][key]["messages"] == n
        assert s["channels"][RAW_PREFIX + key]["messages"] == n
    assert s["robots"] == ["r1", "r2"]
    # Both robots move together at 0.5 m/s in formation: no spread at all.
    assert s["formation"]["final_velocity_spread_mps"] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.timeout(30)
def test_the_rendered_summary_shows_the_numbers(tmp_path: Path) -> None:
    cfg = _cfg()
    path = tmp_path / "run.mcap"
    _write(path, cfg, _fleet(cfg, 6.0))
    console = Console(record=True, width=140, color_system=None)
    console.print(render_summary(summarize_recording(path)))
    text = console.export_text()
    # the shared prefix in the header, the rest of the key in its row
    assert "(fleet/sumtest/...)" in text and "r2/state" in text and "320.0" in text
    assert "recorder drops: 7" in text and "converged after" in text
    assert "raw/fleet" not in text  # raw counts sit in their key's row


@pytest.mark.timeout(60)
def test_plot_recording_draws_a_png(tmp_path: Path) -> None:
    cfg = _cfg()
    path = tmp_path / "run.mcap"
    _write(path, cfg, _fleet(cfg, 4.0))
    out = tmp_path / "plot.png"
    plot_recording(path, out)
    assert out.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and out.stat().st_size > 20_000


@pytest.mark.timeout(30)
def test_no_states_or_no_mcap_give_one_line_errors(tmp_path: Path) -> None:
    cfg = _cfg()
    diags = tmp_path / "diags.mcap"
    _write(diags, cfg, [m for m in _fleet(cfg, 2.0) if m[0].endswith("/diag")])
    assert summarize_recording(diags)["formation"] is None
    with pytest.raises(ReplayError, match="no robot States") as err:
        plot_recording(diags, tmp_path / "plot.png")
    assert str(diags) in str(err.value) and "\n" not in str(err.value)
    text = tmp_path / "notes.txt"
    text.write_text("not a recording\n")
    with pytest.raises(ReplayError, match="not an MCAP file"):
        summarize_recording(text)
