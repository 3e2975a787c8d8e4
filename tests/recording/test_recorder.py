"""fleet.recording.recorder against real Zenoh sessions on loopback: what it keeps, what it
drops and counts, split files, and the files a killed or failing recorder leaves.

A publisher is a real `Bus` (or a bare Zenoh session for hostile payloads) listening on
a free loopback port; the recorder connects to it with scouting off."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from mcap.reader import make_reader

from fleet.config import FleetConfig, load_config
from fleet.net.bus import Bus, isolated_config
from fleet.net.messages import State
from fleet.ops.launch import free_port
from fleet.recording.mcap_read import McapScan
from fleet.recording.mcap_sink import McapSink, RecordError
from fleet.recording.recorder import Recorder, split_path

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"


@pytest.fixture
def cfg() -> FleetConfig:
    return load_config(PHYSICAL)


@pytest.fixture
def publisher(cfg: FleetConfig) -> Iterator[tuple[Bus, str]]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    bus = Bus(cfg.key_prefix, "r1", isolated_config([endpoint], [])).open()
    try:
        yield bus, endpoint
    finally:
        bus.close()


def _wait(cond: Callable[[], bool], timeout_s: float = 10.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def _connected(bus: Bus, rec: Recorder, cfg: FleetConfig) -> None:
    """Publish warm-up States until the recorder hears one (the session connects
    asynchronously); returns with the recorder's counters at a known state."""

    def heard() -> bool:
        bus.publish_state(State("r1", 1, time.time_ns(), (0.0, 0.0), (0.0, 0.0)))
        time.sleep(0.05)
        return rec.stats.received > 0

    _wait(heard)


def _state(seq: int) -> State:
    return State("r1", seq, time.time_ns(), (0.001 * seq, -0.5), (0.1, 0.0))


def _messages(path: Path) -> list[tuple[str, Any]]:
    with open(path, "rb") as f:
        return [(ch.topic, m) for _, ch, m in make_reader(f).iter_messages(log_time_order=False)]


@pytest.mark.timeout(60)
def test_everything_sent_is_recorded_once_in_order(
    cfg: FleetConfig, publisher: tuple[Bus, str], tmp_path: Path
) -> None:
    bus, endpoint = publisher
    out = tmp_path / "run.mcap"
    rec = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [endpoint]), out).start()
    _connected(bus, rec, cfg)
    for seq in range(100, 1100):
        bus.publish_state(_state(seq))
    time.sleep(0.5)
    stats = rec.stop()
    assert stats.drops == 0
    states = [m for topic, m in _messages(out) if topic == "fleet/paper-physical/r1/state"]
    seqs = [m.sequence for m in states if m.sequence >= 100]
    assert seqs == list(range(100, 1100))


@pytest.mark.timeout(60)
def test_a_full_queue_drops_and_counts_every_message(
    cfg: FleetConfig, publisher: tuple[Bus, str], tmp_path: Path
) -> None:
    bus, endpoint = publisher
    out = tmp_path / "run.mcap"
    rec = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [endpoint]), out, max_queue=0)
    rec.start()
    _wait(lambda: (bus.publish_state(_state(1)), time.sleep(0.05), rec.stats.drops > 0)[-1])
    before = rec.stats.drops
    for seq in range(2, 202):
        bus.publish_state(_state(seq))
    _wait(lambda: rec.stats.drops >= before + 200)
    stats = rec.stop()
    assert stats.drops == before + 200 and stats.received == 0
    meta = McapScan(out)
    assert not [m for m in meta.messages() if m[0].topic.endswith("/state")]
    assert meta.metadata["recorder"]["drops"] == stats.drops


@pytest.mark.timeout(60)
def test_split_files_each_stand_alone(
    cfg: FleetConfig, publisher: tuple[Bus, str], tmp_path: Path
) -> None:
    bus, endpoint = publisher
    out = tmp_path / "run.mcap"
    rec = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [endpoint]), out,
                   max_bytes=8_000, compression="none")
    rec.start()
    _connected(bus, rec, cfg)
    for seq in range(100, 1100):
        bus.publish_state(_state(seq))
        if seq % 100 == 0:
            time.sleep(0.15)  # let the writer close a chunk and see the size
    time.sleep(0.5)
    stats = rec.stop()
    assert len(stats.files) >= 3
    assert stats.files[:2] == [str(out), str(split_path(out, 1))]
    seqs: list[int] = []
    for path in stats.files:
        with open(path, "rb") as f:
            reader = make_reader(f)
            summary = reader.get_summary()
            assert summary is not None
            for ch in summary.channels.values():  # every channel's schema is in this file
                assert ch.schema_id == 0 or ch.schema_id in summary.schemas
            assert {m.name for m in reader.iter_metadata()} >= {"fleet", "gains", "recorder"}
        seqs += [m.sequence for topic, m in _messages(Path(path))
                 if topic == "fleet/paper-physical/r1/state" and m.sequence >= 100]
    assert seqs == list(range(100, 1100))


@pytest.mark.timeout(60)
def test_key_filters_and_hostile_payloads(
    cfg: FleetConfig, tmp_path: Path
) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    session = zenoh.open(isolated_config([endpoint], []))
    try:
        out = tmp_path / "run.mcap"
        rec = Recorder(cfg, isolated_config(["tcp/127.0.0.1:0"], [endpoint]), out,
                       exclude=r"/diag$")
        rec.start()
        prefix = cfg.key_prefix

        def heard() -> bool:
            session.put(f"{prefix}/r2/state", msgpack.packb({"id": "r2", "seq": 1}))
            time.sleep(0.05)
            return rec.stats.received > 0

        _wait(heard)
        session.put(f"{prefix}/r2/state", b"\xc1 not msgpack")
        session.put(f"{prefix}/r2/state", msgpack.packb({"id": "r2", "pos": [float("nan"), 1.0],
                                                         "pad": b"\x00\x01"}))
        session.put(f"{prefix}/r2/diag", msgpack.packb({"id": "r2"}))
        session.put(f"{prefix}/r2/state", b"x" * 5000)
        time.sleep(0.5)
        stats = rec.stop()
    finally:
        session.close()  # type: ignore[no-untyped-call]
    assert stats.undecoded == 1 and stats.oversized == 1
    got = _messages(out)
    topics = {t for t, _ in got}
    assert f"{prefix}/r2/diag" not in topics and f"raw/{prefix}/r2/diag" not in topics
    raw = [m.data for t, m in got if t == f"raw/{prefix}/r2/state"]
    assert b"\xc1 not msgpack" in raw and b"x" * 5000 in raw  # kept as received
    js = [json.loads(m.data) for t, m in got if t == f"{prefix}/r2/state"]
    assert {"id": "r2", "pos": [None, 1.0], "pad": "0001"} in js
    assert len(js) == len(raw) - 2  # the undecodable and the oversized: raw only


def _spawn_record(cfg_path: Path, endpoint: str, out: Path, *extra: str) -> subprocess.Popen[str]:
    return subprocess.Popen(
        [sys.executable, "-m", "fleet.cli", "record", "--config", str(cfg_path), "-o", str(out),
         "-l", "tcp/127.0.0.1:0", "-e", endpoint, "--no-multicast-scouting",
         "--no-gossip-scouting", *extra],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )


@pytest.mark.timeout(90)
def test_a_recorder_killed_with_sigkill_leaves_all_but_the_last_second(
    cfg: FleetConfig, publisher: tuple[Bus, str], tmp_path: Path
) -> None:
    bus, endpoint = publisher
    out = tmp_path / "killed.mcap"
    proc = _spawn_record(PHYSICAL, endpoint, out)
    try:
        seq = 0
        first_heard: float | None = None
        deadline = time.monotonic() + 30
        # 100 Hz until the file has data, then 3 s more
        while time.monotonic() < deadline:
            seq += 1
            bus.publish_state(_state(seq))
            if first_heard is None and out.exists() and out.stat().st_size > 2000:
                first_heard = time.monotonic()
            if first_heard is not None and time.monotonic() - first_heard > 3.0:
                break
            time.sleep(0.01)
        assert first_heard is not None, "the recorder never wrote"
        killed_ns = time.time_ns()
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(10)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        assert proc.stdout is not None and proc.stderr is not None
        proc.stdout.close()
        proc.stderr.close()
    scan = McapScan(out)
    states = [m for ch, m in scan.messages() if ch.topic == "fleet/paper-physical/r1/state"]
    assert scan.truncated  # no summary, no footer: the kill cut it
    assert {"fleet", "gains", "laplacian"} <= set(scan.metadata)
    last = states[-1]
    lost_s = (killed_ns - last.log_time) / 1e9
    print(f"{len(states)} states readable; the last is {lost_s:.2f} s before the kill")
    assert lost_s < 1.6  # chunks close every second (plus a batch and scheduling)
    seqs = [m.sequence for m in states]
    assert seqs == list(range(seqs[0], seqs[0] + len(seqs)))  # nothing missing before it


@pytest.mark.timeout(60)
@pytest.mark.parametrize(
    ("target", "expect", "code"),
    [("/dev/full", "disk is full", 1), ("afile/run.mcap", "cannot create its directory", 2)],
)
def test_an_unwritable_output_is_one_clear_line(
    tmp_path: Path, target: str, expect: str, code: int
) -> None:
    """A full disk shows when the recorder writes (exit 1); a path that cannot be
    created is refused before the recorder joins the fleet (bad usage, exit 2)."""
    (tmp_path / "afile").write_text("a file, not a directory")
    out = target if target.startswith("/") else str(tmp_path / target)
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "record", "--config", str(PHYSICAL), "-o", out,
         "--overwrite", "-l", "tcp/127.0.0.1:0", "--no-multicast-scouting", "--duration", "2"],
        capture_output=True, text=True, timeout=50,
    )
    assert proc.returncode == code
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and expect in lines[0] and out in lines[0], proc.stderr


@pytest.mark.timeout(60)
def test_an_existing_output_is_kept_unless_overwrite(tmp_path: Path) -> None:
    out = tmp_path / "run.mcap"
    out.write_bytes(b"precious")
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "record", "--config", str(PHYSICAL), "-o", str(out),
         "-l", "tcp/127.0.0.1:0", "--no-multicast-scouting", "--duration", "1"],
        capture_output=True, text=True, timeout=50,
    )
    assert proc.returncode == 2 and "--overwrite" in proc.stderr
    assert out.read_bytes() == b"precious"


def test_a_sink_on_a_full_disk_raises_record_error_naming_the_file() -> None:
    with pytest.raises(RecordError, match=r"/dev/full: .*disk is full"):
        sink = McapSink("/dev/full", metadata={"m": {"k": "v" * 10_000}})
        cid = sink.channel("t", "json", "omnifleet.Any")
        for _ in range(1000):
            sink.write(cid, 1, 1, 0, b"{}" * 1000)
        sink.close()
