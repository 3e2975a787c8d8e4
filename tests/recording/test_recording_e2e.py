"""Recording a real `fleet demo` and checking its agents' logs offline.

One demo run (the paper's physical experiment, 4 agent processes on the emulator over
netem links, recorded by default) is shared by the tests of this module: its
`run.mcap` is read back with the `mcap` library's reader and every JSON message is
validated against its channel's jsonschema; `fleet replay --check` re-runs each agent's
controller on its logged inputs.
"""

from __future__ import annotations

import json
import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path
from typing import Any

import jsonschema
import msgpack
import pytest
from mcap.reader import make_reader

import fleet.control.controller
from fleet.recording.mcap_layout import SCHEMAS
from fleet.recording.replay_check import check_log

ROOT = Path(__file__).resolve().parents[2]
DEMO_S = 15.0  # tests/conftest.py's PHYSICAL_DEMO_S: the fixture checks they agree


@pytest.fixture(scope="module")
def demo_run(physical_demo: tuple[Path, dict[str, Any]]) -> tuple[Path, dict[str, Any]]:
    run_dir, summary = physical_demo  # tests/conftest.py: shared with tests/ops/test_demo.py
    assert abs(summary["duration_s"] - DEMO_S) < 1.0, summary["duration_s"]
    # every test here reads the agents' logs: an agent that did not finish its own is
    # this fixture's failure, with its exit code and the end of its log
    for rid, robot in summary["per_robot"].items():
        agent_log = run_dir / "logs" / f"agent-{rid}.log"
        tail = agent_log.read_text(errors="replace")[-1500:] if agent_log.exists() else ""
        assert robot["exit_code"] == 0, (rid, robot["exit_code"], tail)
        assert summary["recording"]["agent_logs"][rid] is not None, (rid, tail)
    return run_dir, summary


def _interrupt(proc: subprocess.Popen[str], what: str, timeout_s: float = 30.0) -> str:
    """Ctrl-C to ``proc`` and its stderr once it ended. One that does not end in
    ``timeout_s`` fails the test with every thread's stack (the CLI prints them on
    SIGUSR1): where it waits is the cause to find, not a timeout to widen."""
    proc.send_signal(signal.SIGINT)
    try:
        return proc.communicate(timeout=timeout_s)[1]
    except subprocess.TimeoutExpired:
        proc.send_signal(signal.SIGUSR1)
        time.sleep(1.0)
        proc.kill()
        err = proc.communicate()[1]
        raise AssertionError(f"{what} did not stop in {timeout_s:g} s after Ctrl-C; its "
                             f"stacks and the end of its stderr:\n{err[-8000:]}") from None


def _read(path: Path) -> tuple[Any, list[tuple[Any, Any, Any]]]:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        messages = list(reader.iter_messages(log_time_order=False))
        metadata = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    return (summary, metadata), messages


@pytest.mark.timeout(180)
def test_demo_recording_has_every_channel_count_and_sequence(
    demo_run: tuple[Path, dict[str, Any]],
) -> None:
    run_dir, summary = demo_run
    assert summary["mcap"] == str(run_dir / "run.mcap")
    assert summary["recording"]["drops"] == 0
    for rid in ("r1", "r2", "r3", "r4"):
        assert summary["agent_logs"][rid] == str(run_dir / "agents" / f"{rid}.mcap")
        assert summary["recording"]["agent_logs"][rid]["drops"] == 0
    (mc_summary, metadata), messages = _read(run_dir / "run.mcap")
    prefix = "fleet/paper-physical"
    topics = {ch.topic: ch for ch in mc_summary.channels.values()}
    schemas = {s.id: s for s in mc_summary.schemas.values()}
    for rid in ("r1", "r2", "r3", "r4"):
        for kind, schema in (("state", "omnifleet.State"), ("pose", "omnifleet.State"),
                             ("diag", "omnifleet.Diag")):
            key = f"{prefix}/{rid}/{kind}"
            assert topics[key].message_encoding == "json"
            assert schemas[topics[key].schema_id].name == schema
            assert schemas[topics[key].schema_id].encoding == "jsonschema"
            assert topics["raw/" + key].message_encoding == "msgpack"
    assert schemas[topics["/poses"].schema_id].name == "foxglove.PosesInFrame"
    assert schemas[topics["/tf"].schema_id].name == "foxglove.FrameTransforms"
    assert {"fleet", "gains", "laplacian", "measured_delays", "recorder"} <= set(metadata)
    assert json.loads(metadata["gains"]["k1"]) == 1.0
    laplacian = json.loads(metadata["laplacian"]["laplacian"])
    assert len(laplacian) == 4 and all(abs(sum(row)) < 1e-12 for row in laplacian)
    delays = {k: json.loads(v) for k, v in metadata["measured_delays"].items()}
    configured = json.loads(metadata["laplacian"]["configured_delays_s"])
    ids = json.loads(metadata["laplacian"]["ids"])
    links = {f"{ids[j]}->{ids[i]}": configured[i][j] for i in range(4) for j in range(4)
             if laplacian[i][j] != 0 and i != j}
    assert set(delays) == set(links)
    for link, d in delays.items():
        # the age at use is the netem delay plus up to a period and the clock error
        assert links[link] * 1e3 - 5 < d["age_ms_mean"] < links[link] * 1e3 + 40, (link, d)
        assert d["tau_ms_max"] >= d["age_ms_mean"]
    assert json.loads(metadata["recorder"]["drops"]) == 0

    by_topic: dict[str, list[Any]] = defaultdict(list)
    for _, channel, message in messages:
        by_topic[channel.topic].append(message)
    rate = 50.0
    for rid in ("r1", "r2", "r3", "r4"):
        key = f"{prefix}/{rid}/state"
        msgs = by_topic[key]
        span_s = (msgs[-1].log_time - msgs[0].log_time) / 1e9
        expected = rate * span_s + 1
        print(f"{rid}: {len(msgs)} states over {span_s:.2f} s, {expected:.0f} expected")
        assert span_s > DEMO_S * 0.8
        # every State the agent published while recorded: one number each, none missing
        seqs = [m.sequence for m in msgs]
        assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))
        # and the agent kept roughly its rate: 48.3 Hz (752 States in 15.6 s) was
        # measured with a second fleet's tests on the other core, 50 Hz on its own
        assert len(msgs) >= 0.9 * expected
        raws = by_topic["raw/" + key]
        assert len(raws) == len(msgs)
        for m, raw in zip(msgs, raws, strict=True):
            wire = msgpack.unpackb(raw.data)
            assert json.loads(m.data) == wire  # the json is the wire message, as decoded
            assert m.publish_time == wire["t_ns"] and m.sequence == wire["seq"]
            assert m.log_time == raw.log_time
        # diag once a second
        assert abs(len(by_topic[f"{prefix}/{rid}/diag"]) - span_s) <= 2
    log_times = [m.log_time for m in by_topic["/poses"]]
    assert log_times == sorted(log_times)
    assert len(log_times) >= 10 * DEMO_S * 0.8
    poses = json.loads(by_topic["/poses"][-1].data)
    assert len(poses["poses"]) == 4 and poses["frame_id"] == "world"
    alive = [json.loads(m.data) for m in by_topic["/alive"]]
    assert {a["id"] for a in alive if a["alive"]} == {"r1", "r2", "r3", "r4"}


@pytest.mark.timeout(180)
def test_every_json_message_fits_its_channels_jsonschema(
    demo_run: tuple[Path, dict[str, Any]],
) -> None:
    run_dir, _ = demo_run
    checked: dict[str, int] = defaultdict(int)
    for path in [run_dir / "run.mcap", *sorted((run_dir / "agents").glob("*.mcap"))]:
        (mc_summary, _), messages = _read(path)
        validators = {
            sid: jsonschema.Draft202012Validator(json.loads(s.data))
            for sid, s in mc_summary.schemas.items()
        }
        for s in mc_summary.schemas.values():
            assert json.loads(s.data) == SCHEMAS[s.name]
            jsonschema.Draft202012Validator.check_schema(json.loads(s.data))
        for schema, channel, message in messages:
            if channel.message_encoding != "json":
                assert channel.schema_id == 0
                continue
            assert schema is not None
            validators[schema.id].validate(json.loads(message.data))
            checked[schema.name] += 1
    print(dict(checked))
    for name in ("omnifleet.State", "omnifleet.Diag", "omnifleet.Liveliness",
                 "foxglove.PosesInFrame", "foxglove.FrameTransforms", "omnifleet.TickInput",
                 "omnifleet.TickOutput"):
        assert checked[name] > 0, name


@pytest.mark.timeout(180)
def test_replay_check_is_bit_identical_and_catches_a_changed_gain(
    demo_run: tuple[Path, dict[str, Any]], tmp_path: Path,
) -> None:
    run_dir, _ = demo_run
    for rid in ("r1", "r2", "r3", "r4"):
        proc = subprocess.run(
            [sys.executable, "-m", "fleet.cli", "replay", "--check",
             str(run_dir / "agents" / f"{rid}.mcap"), "--json"],
            capture_output=True, text=True, timeout=60,
        )
        assert proc.returncode == 0, proc.stderr
        report = json.loads(proc.stdout)
        assert report["identical"] is True and report["complete"] is True
        assert report["ticks"] > 0.8 * DEMO_S * 50
        assert "bit for bit" in proc.stderr
    toml = (run_dir / "fleet.toml").read_text()
    assert "k1 = 1.0\n" in toml
    changed = tmp_path / "k1.toml"
    changed.write_text(toml.replace("k1 = 1.0\n", "k1 = 1.01\n"))
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "replay", "--check",
         str(run_dir / "agents" / "r1.mcap"), "--config", str(changed), "--json"],
        capture_output=True, text=True, timeout=60,
    )
    assert proc.returncode == 3, proc.stderr
    report = json.loads(proc.stdout)
    first = report["first_divergence"]
    assert report["identical"] is False and first["tick"] > 0
    assert "u_law" in first["fields"]
    assert report["max_deviation"]["u_law"] > 0
    assert f"tick {first['tick']}" in proc.stderr


@pytest.mark.timeout(180)
def test_replay_check_catches_a_code_change_in_the_law(
    demo_run: tuple[Path, dict[str, Any]], monkeypatch: pytest.MonkeyPatch,
) -> None:
    """A controller code change, not a config one: the law computed in another order of
    floating-point operations is off by an ulp or so, and the check still says so."""
    run_dir, _ = demo_run
    original = fleet.control.controller.ConsensusController._law_xy

    def reordered(self: Any, *args: Any) -> Any:
        u0, u1, used, clamped = original(self, *args)
        return u0 * (1.0 + 2**-50), u1, used, clamped

    monkeypatch.setattr(fleet.control.controller.ConsensusController, "_law_xy", reordered)
    report = check_log(run_dir / "agents" / "r2.mcap")
    assert not report.identical
    assert report.first is not None
    assert 0 < report.max_deviation["u_law"] < 1e-9


@pytest.mark.timeout(120)
def test_a_replayed_recording_recorded_again_is_the_same_bytes(
    demo_run: tuple[Path, dict[str, Any]], tmp_path: Path,
) -> None:
    """`fleet replay -r 10` publishes the demo's recording on Zenoh and a second `fleet
    record` takes it down: per key, the same wire bytes in the same order, and the run's
    timing kept at a tenth."""
    from fleet.ops.launch import free_port

    run_dir, _ = demo_run
    port = free_port()
    again = tmp_path / "again.mcap"
    # the recorder connects to the replay's port before it listens: retry fast (Zenoh's
    # default backs off to 4 s between attempts), as the demo's own zenoh.json5 does
    fast = tmp_path / "zenoh.json5"
    fast.write_text(json.dumps({"connect": {"retry": {
        "period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}}}))
    rec = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "record", "--config", str(run_dir / "fleet.toml"),
         "-o", str(again), "-c", str(fast), "-l", "tcp/127.0.0.1:0", "-e",
         f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--no-gossip-scouting",
         "--exclude-regex", "/alive$"],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )
    try:
        time.sleep(3.0)  # its imports and session; the replay waits for its subscriber
        play = subprocess.run(
            [sys.executable, "-m", "fleet.cli", "replay", str(run_dir / "run.mcap"), "-r", "10",
             "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--json",
             "--wait-for-subscribers", "10"],
            capture_output=True, text=True, timeout=60,
        )
        assert play.returncode == 0, play.stderr
        stats = json.loads(play.stdout)
        time.sleep(1.0)
    finally:
        rec_err = _interrupt(rec, "fleet record")
    assert rec.returncode == 0, rec_err
    print(play.stderr.strip(), "|", rec_err.strip())
    (_, _), original = _read(run_dir / "run.mcap")
    (_, _), replayed = _read(again)

    def raw_by_key(messages: list[tuple[Any, Any, Any]]) -> dict[str, list[bytes]]:
        out: dict[str, list[bytes]] = defaultdict(list)
        for _, ch, m in sorted(messages, key=lambda x: x[2].log_time):
            if ch.topic.startswith("raw/"):
                out[ch.topic].append(m.data)
        return out

    want, got = raw_by_key(original), raw_by_key(replayed)
    assert set(got) == set(want)
    for key in want:
        assert got[key] == want[key], key
    span = [m.log_time for _, ch, m in original if ch.topic.startswith("raw/")]
    respan = [m.log_time for _, ch, m in replayed if ch.topic.startswith("raw/")]
    recorded_s = (max(span) - min(span)) / 1e9
    replayed_s = (max(respan) - min(respan)) / 1e9
    print(f"{stats['messages']} messages; recorded over {recorded_s:.2f} s, replayed over "
          f"{replayed_s:.2f} s; replayer timing error p99 {stats['error_p99_ms']} ms")
    assert stats["messages"] == sum(len(v) for v in want.values())
    assert abs(replayed_s - recorded_s / 10) < 0.2 * recorded_s / 10 + 0.05


@pytest.mark.timeout(120)
def test_fleet_monitor_watches_a_replay_as_if_live(
    demo_run: tuple[Path, dict[str, Any]], tmp_path: Path,
) -> None:
    """`fleet replay --loop` into `fleet monitor --once`: the monitor finds every robot,
    every link's delay (from the recorded diags) and a verdict, from the replay alone."""
    from fleet.ops.launch import free_port

    run_dir, _ = demo_run
    port = free_port()
    fast = tmp_path / "zenoh.json5"
    fast.write_text(json.dumps({"connect": {"retry": {
        "period_init_ms": 100, "period_max_ms": 500, "period_increase_factor": 1.5}}}))
    play = subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "replay", str(run_dir / "run.mcap"), "--loop",
         "-r", "2", "-l", f"tcp/127.0.0.1:{port}", "--no-multicast-scouting",
         "--wait-for-subscribers", "0"],
        stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )
    try:
        mon = subprocess.run(
            [sys.executable, "-m", "fleet.cli", "monitor", "--config",
             str(run_dir / "fleet.toml"), "-c", str(fast), "-l", "tcp/127.0.0.1:0", "-e",
             f"tcp/127.0.0.1:{port}", "--no-multicast-scouting", "--no-gossip-scouting",
             "--once", "--json", "--timeout", "40"],
            capture_output=True, text=True, timeout=90,
        )
    finally:
        play_err = _interrupt(play, "fleet replay --loop")
    assert mon.returncode in (0, 3), mon.stderr
    snap = json.loads(mon.stdout)
    assert set(snap["robots"]) == {"r1", "r2", "r3", "r4"}
    assert snap["silent"] == [] and snap["unmeasured"] == []
    taus = {f"{lk['from']}->{lk['to']}": lk["tau_ms"] for lk in snap["links"]}
    print(f"monitor on the replay: verdict {snap['verdict']}; tau {taus}")
    for lk in snap["links"]:
        assert lk["tau_ms"] >= lk["configured_s"] * 1e3 - 5  # the recorded runs' delays
    assert play.returncode == 0, play_err
