"""`--foxglove`: the live view, checked from outside by a plain WebSocket client of the
Foxglove protocol (the `websockets` package, written here; the SDK's server speaks the
protocol's messages under its subprotocol `foxglove.sdk.v1`), its payloads validated
against the schemas it advertises and against the official Foxglove JSON schemas of the
`@foxglove/schemas` npm package (2.1.0: `npm pack` into a cache, its
`dist/jsonschema` module read with node; skipped where npm or node is missing).

`test_live_view_serves_a_fleet` feeds a monitor through real Zenoh sessions on loopback
(fast, every value known); `test_demo_with_clients` runs `fleet demo --foxglove` as a
user runs it, with two readers, a client that never reads and clients that connect and
vanish, and checks that the fleet does not notice.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import socket
import struct
import subprocess
import sys
import tarfile
import threading
import time
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import jsonschema
import numpy as np
import pytest
from mcap.reader import make_reader
from websockets.exceptions import ConnectionClosedOK
from websockets.sync.client import ClientConnection, connect
from websockets.typing import Subprotocol

from fleet.analysis.margin import analyze_measured
from fleet.config import FleetConfig, load_config
from fleet.net.bus import Bus, isolated_config
from fleet.net.diag import encode_diag
from fleet.net.messages import State
from fleet.ops.launch import free_port
from fleet.ops.live_view import (
    MONITOR_TOPIC,
    SCENE_TOPIC,
    LiveView,
    backlog_for,
    exposure_note,
    is_loopback,
)
from fleet.ops.monitor import FleetMonitor

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"
LAYOUT = ROOT / "examples" / "foxglove_layout.json"
SUBPROTOCOLS = [Subprotocol("foxglove.sdk.v1"), Subprotocol("foxglove.websocket.v1")]
SCHEMAS_VERSION = "2.1.0"
YELLOW = {"r": 0.95, "g": 0.75, "b": 0.1, "a": 1.0}  # fleet.ops.live_view's colours
GREEN = {"r": 0.18, "g": 0.75, "b": 0.25, "a": 1.0}

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_demo import _assert_cleaned_up  # noqa: E402

# -- a Foxglove WebSocket client (the protocol's spec, not the project's code) ------------


@dataclass
class Received:
    topic: str
    log_ns: int
    data: bytes
    rx_mono: float

    def json(self) -> Any:
        return json.loads(self.data)


class FoxgloveClient:
    """Connects, reads the server's info and advertisements, subscribes, and keeps every
    message data frame it reads (on a thread, once :meth:`read` is called)."""

    def __init__(self, url: str, *, rcvbuf: int | None = None, timeout_s: float = 30.0) -> None:
        host, port = url.removeprefix("ws://").rsplit(":", 1)
        deadline = time.monotonic() + timeout_s
        while True:  # the server may not listen yet
            sock = socket.socket()
            if rcvbuf is not None:  # before connecting: the window is agreed then
                sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, rcvbuf)
            try:
                sock.connect((host, int(port)))
                break
            except OSError:
                sock.close()
                assert time.monotonic() < deadline, f"nothing listens on {url}"
                time.sleep(0.2)
        # max_queue=1: the library reads at most one message ahead of us, so a client
        # that stops calling recv stops reading its socket
        self._stack = contextlib.ExitStack()
        self.ws: ClientConnection = self._stack.enter_context(connect(
            url, sock=sock, subprotocols=SUBPROTOCOLS, max_queue=1, open_timeout=10,
            ping_interval=None, close_timeout=2))
        self.server_info = json.loads(self.ws.recv(timeout=10))
        self.channels: dict[int, dict[str, Any]] = {}
        self.subs: dict[int, dict[str, Any]] = {}
        self.received: list[Received] = []
        self._lock = threading.Lock()
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.error: Exception | None = None

    def wait_channels(self, n: int, timeout_s: float = 10.0) -> dict[str, dict[str, Any]]:
        """Read advertisements until ``n`` channels are known; topic -> channel."""
        deadline = time.monotonic() + timeout_s
        while len(self.channels) < n:
            m = self.ws.recv(timeout=max(0.01, deadline - time.monotonic()))
            if isinstance(m, str):
                msg = json.loads(m)
                if msg["op"] == "advertise":
                    self.channels.update({ch["id"]: ch for ch in msg["channels"]})
        return {ch["topic"]: ch for ch in self.channels.values()}

    def subscribe(self, topics: list[str] | None = None) -> None:
        chosen = [ch for ch in self.channels.values() if topics is None or ch["topic"] in topics]
        base = len(self.subs)
        subs = [{"id": base + i, "channelId": ch["id"]} for i, ch in enumerate(chosen)]
        self.subs.update({s["id"]: ch for s, ch in zip(subs, chosen, strict=True)})
        self.ws.send(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def read(self) -> FoxgloveClient:
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                m = self.ws.recv(timeout=0.2)
            except TimeoutError:
                continue
            except Exception as exc:  # closed: kept for the assertion that needs it
                if not self._stop.is_set() and not isinstance(exc, ConnectionClosedOK):
                    self.error = exc
                return
            if isinstance(m, bytes) and m[:1] == b"\x01":  # Message Data
                sub, log_ns = struct.unpack_from("<IQ", m, 1)
                with self._lock:
                    self.received.append(Received(self.subs[sub]["topic"], log_ns, m[13:],
                                                  time.monotonic()))

    def messages(self, topic: str | None = None) -> list[Received]:
        with self._lock:
            return [r for r in self.received if topic is None or r.topic == topic]

    def close(self) -> None:
        """The closing handshake, while the reader still reads (the server's close frame
        comes behind the data), then the reader ends."""
        self._stack.close()
        self._stop.set()
        if self._thread is not None:
            self._thread.join(5.0)

    def reset(self) -> None:
        """Vanish: a TCP reset, no closing handshake."""
        self.ws.socket.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
        self.ws.socket.close()


# -- the official schemas -----------------------------------------------------------------


@pytest.fixture(scope="session")
def official_schemas() -> dict[str, dict[str, Any]] | None:
    """@foxglove/schemas' JSON schemas by title (``foxglove.PosesInFrame`` ...), or None
    where npm or node is missing."""
    npm, node = shutil.which("npm"), shutil.which("node")
    if npm is None or node is None:
        return None
    cache = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "omnifleet-tests"
    module = cache / f"foxglove-schemas-{SCHEMAS_VERSION}" / "package" / "dist" / "jsonschema"
    if not (module / "index.js").exists():
        cache.mkdir(parents=True, exist_ok=True)
        proc = subprocess.run(
            [npm, "pack", f"@foxglove/schemas@{SCHEMAS_VERSION}", "--pack-destination",
             str(cache), "--silent"], capture_output=True, text=True, timeout=120)
        assert proc.returncode == 0, proc.stderr
        with tarfile.open(cache / f"foxglove-schemas-{SCHEMAS_VERSION}.tgz") as tar:
            tar.extractall(module.parents[2], filter="data")
    out = subprocess.run(
        [node, "-e", "process.stdout.write(JSON.stringify(require(process.argv[1])))",
         str(module / "index.js")], capture_output=True, text=True, timeout=60, check=True)
    return {s["title"]: s for s in json.loads(out.stdout).values()}


def _validate(schema: dict[str, Any], obj: Any) -> None:
    cls = jsonschema.validators.validator_for(schema)
    cls(schema).validate(obj)


def _check_payloads(client: FoxgloveClient, official: dict[str, dict[str, Any]] | None,
                    ) -> set[str]:
    """Every message read validates against its channel's advertised schema, and a
    foxglove.* one against the official schema too; returns the schema names checked
    against the official ones."""
    by_topic = {ch["topic"]: ch for ch in client.subs.values()}
    checked = set()
    for topic, ch in by_topic.items():
        advertised = json.loads(ch["schema"])
        msgs = client.messages(topic)
        # all of a low-rate channel, a sample of the others (the same code made them)
        for m in msgs[:: max(1, len(msgs) // 20)]:
            obj = m.json()
            _validate(advertised, obj)
            name = ch["schemaName"]
            if official is not None and name.startswith("foxglove."):
                _validate(official[name], obj)
                checked.add(name)
    return checked


# -- a fleet fed by hand ------------------------------------------------------------------


def _diag(rid: str, taus_ms: dict[str, float], *, reason: str = "") -> dict[str, Any]:
    return {
        "id": rid, "t_ns": time.time_ns(), "seq": 1, "rate_hz": 50.0,
        "loop": {"jitter_ms": {"p50": 0.1, "p99": 0.8, "max": 1.5}},
        "neighbours": {j: {"tau_ms": t, "age_ms": t + 10.0} for j, t in taus_ms.items()},
        "processing_ms": {"p50": 0.4, "p99": 1.2, "max": 3.0, "n": 100},
        "margin": {"arming": "off", "stable": None, "delay_scale_margin": None, "reason": ""},
        "safety": {"driving": not reason, "reason": reason, "stops": 0},
        "sent": {"states": 0, "poses": 0},
    }


class _Fleet:
    """A monitor on loopback, a bus per robot connected to it, a view on the monitor."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        ep = f"tcp/127.0.0.1:{free_port()}"
        self.monitor = FleetMonitor(cfg, isolated_config([ep], []))
        self.buses = {r: Bus(cfg.key_prefix, r, isolated_config([], [ep])) for r in cfg.robot_ids}
        self.view = LiveView(self.monitor, "127.0.0.1", free_port())
        self.seq = 0
        self.sent: dict[str, list[int]] = {r: [] for r in cfg.robot_ids}

    def __enter__(self) -> _Fleet:
        self.monitor.start()
        for b in self.buses.values():
            b.open()
        self.view.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.view.stop()
        for b in self.buses.values():
            b.close()
        self.monitor.stop()

    def position(self, rid: str) -> tuple[float, float]:
        off = self.cfg.robots[self.cfg.index[rid]].offset
        return off[0] + 1.0 + 0.001 * self.seq, off[1] + 2.0

    def publish_poses(self) -> None:
        self.seq += 1
        for rid in self.cfg.robot_ids:
            self.buses[rid].publish_state(
                State(rid, self.seq, time.time_ns(), self.position(rid), (0.05, 0.0)), pose=True)
            self.sent[rid].append(self.seq)

    def publish_diags(self, hold: dict[str, str]) -> None:
        taus: dict[str, dict[str, float]] = {r: {} for r in self.cfg.robot_ids}
        for d in self.cfg.directed_links():
            taus[d.target][d.source] = d.delay * 1e3
        for rid, t in taus.items():
            self.buses[rid].publish_diag(encode_diag(_diag(rid, t, reason=hold.get(rid, ""))))


def _wait(cond: Callable[[], bool], timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, f"timed out: {what}"
        time.sleep(0.05)


def _layout_topics() -> set[str]:
    """The topics examples/foxglove_layout.json's panels read."""
    layout = json.loads(LAYOUT.read_text())
    topics: set[str] = set()

    def path_topic(path: str) -> str:
        if path.startswith('"'):
            return path[1:path.index('"', 1)]
        return path.split(".", 1)[0]

    for config in layout["configById"].values():
        topics.update(config.get("topics", {}))
        for series in config.get("paths", []):
            topics.add(path_topic(series["value"]))
        if "topicPath" in config:
            topics.add(path_topic(config["topicPath"]))
    return topics


@pytest.mark.timeout(60)
def test_live_view_serves_a_fleet(official_schemas: dict[str, dict[str, Any]] | None) -> None:
    cfg = load_config(PHYSICAL)
    prefix = cfg.key_prefix
    with _Fleet(cfg) as fleet:
        url = fleet.view.url
        a = FoxgloveClient(url)
        assert a.server_info["op"] == "serverInfo"
        topics = a.wait_channels(4 + 2 * len(cfg.robots))
        schema_of = {t: (ch["schemaName"], ch["encoding"], ch.get("schemaEncoding"))
                     for t, ch in topics.items()}
        assert schema_of["/poses"] == ("foxglove.PosesInFrame", "json", "jsonschema")
        assert schema_of["/tf"] == ("foxglove.FrameTransforms", "json", "jsonschema")
        assert schema_of[SCENE_TOPIC] == ("foxglove.SceneUpdate", "json", "jsonschema")
        assert schema_of[MONITOR_TOPIC][0] == "omnifleet.MonitorSnapshot"
        for rid in cfg.robot_ids:
            assert schema_of[f"{prefix}/{rid}/pose"][0] == "omnifleet.State"
            assert schema_of[f"{prefix}/{rid}/diag"][0] == "omnifleet.Diag"
        # one Foxglove layout for the live view and the recordings: every topic it reads
        # is one the view serves (the recordings' layout: tests/recording)
        assert _layout_topics() <= set(topics), _layout_topics() - set(topics)

        a.subscribe()
        a.read()
        b = FoxgloveClient(url)  # a second client at once, on one channel
        b.wait_channels(len(topics))
        b.subscribe(["/poses"])
        b.read()
        _wait(lambda: fleet.view.stats()["subscriptions"].get("/poses") == 2, 10,
              "both clients subscribed")
        first = fleet.seq + 1
        started = time.monotonic()
        hold = {"r3": "clock_sync"}

        def judged() -> bool:  # a snapshot with r3's hold and the verdict on the delays
            return any(m.json()["robots"]["r3"]["state"] == "hold"
                       and m.json()["verdict"].get("stable") is not None
                       for m in a.messages(MONITOR_TOPIC))

        # 10 Hz poses, diags once a second, for 2.5 s and until the monitor has judged
        # (the as-built verdict takes seconds of CPU on a busy machine)
        while time.monotonic() - started < 2.5 or not judged():
            assert time.monotonic() - started < 40, "no verdict in 40 s"
            fleet.publish_poses()
            if fleet.seq % 10 == first % 10:
                fleet.publish_diags(hold)
            time.sleep(0.1)
        ran_s = time.monotonic() - started
        _wait(lambda: all(
            any(m.json()["seq"] == fleet.seq for m in a.messages(f"{prefix}/{r}/pose"))
            for r in cfg.robot_ids), 5, "the last poses")
        last_scene = len(a.messages(SCENE_TOPIC))
        _wait(lambda: len(a.messages(SCENE_TOPIC)) >= last_scene + 2, 5, "scenes after it")
        a.close()
        b.close()
        stats = fleet.view.stats()

    # every pose of every robot, in order, at the rate it was sent
    for rid in cfg.robot_ids:
        seqs = [m.json()["seq"] for m in a.messages(f"{prefix}/{rid}/pose")]
        assert [s for s in seqs if s >= first] == list(range(first, fleet.seq + 1)), rid
    poses = a.messages("/poses")
    n_fast = len(poses)
    assert 0.6 * 10 * ran_s <= n_fast <= 10 * (ran_s + 6), (n_fast, ran_s)  # 10 Hz
    assert len(b.messages("/poses")) >= 0.8 * n_fast  # the second client got them too
    last = poses[-1].json()
    assert last["frame_id"] == "world"
    got = sorted((p["position"]["x"], p["position"]["y"]) for p in last["poses"])
    want_xy = sorted(fleet.position(r) for r in cfg.robot_ids)
    assert np.allclose(got, want_xy), (got, want_xy)
    tf = a.messages("/tf")[-1].json()
    assert sorted(t["child_frame_id"] for t in tf["transforms"]) == list(cfg.robot_ids)
    assert {t["parent_frame_id"] for t in tf["transforms"]} == {"world"}

    # the scene: room, fence, every robot (r3 yellow, its hold reason on it), targets,
    # every link coloured as the monitor colours it (the configured delays: yellow)
    scene = a.messages(SCENE_TOPIC)[-1].json()
    ents = {e["id"]: e for e in scene["entities"]}
    want = {"room", "fence", *(f"robot/{r}" for r in cfg.robot_ids),
            *(f"target/{r}" for r in cfg.robot_ids),
            *(f"link/{d.source}->{d.target}" for d in cfg.directed_links())}
    assert set(ents) == want
    assert ents["robot/r3"]["cylinders"][0]["color"] == YELLOW
    assert "hold: clock_sync" in ents["robot/r3"]["texts"][0]["text"]
    assert ents["robot/r1"]["cylinders"][0]["color"] == GREEN
    snap = [m.json() for m in a.messages(MONITOR_TOPIC)
            if m.json()["verdict"].get("stable") is not None][-1]
    colours = {(lk["from"], lk["to"]): lk["colour"] for lk in snap["links"]}
    rgba = {"yellow": YELLOW, "green": GREEN}
    for (src, dst), colour in colours.items():
        assert colour in rgba, (src, dst, colour)  # the configured delays are stable
        assert ents[f"link/{src}->{dst}"]["lines"][0]["color"] == rgba[colour], (src, dst)
    # the formation as it stands: every robot on its target (they were placed there)
    for rid in cfg.robot_ids:
        target = ents[f"target/{rid}"]["cylinders"][0]["pose"]["position"]
        robot = ents[f"robot/{rid}"]["cylinders"][0]["pose"]["position"]
        assert (target["x"], target["y"]) == pytest.approx((robot["x"], robot["y"]), abs=0.02)
    (x0, y0), (x1, y1) = cfg.room
    assert {(p["x"], p["y"]) for p in ents["room"]["lines"][0]["points"]} == {
        (x0, y0), (x1, y0), (x1, y1), (x0, y1)}

    # the monitor's snapshot once a second: the verdict, every link's delays
    ages = {(d.source, d.target): d.delay + 0.01 for d in cfg.directed_links()}
    margin = analyze_measured(cfg, ages, "age_at_use")["delays"]["delay_scale_margin"]
    assert snap["verdict"]["stable"] is True
    assert snap["verdict"]["delay_scale_margin"] == pytest.approx(margin, rel=1e-3)
    assert {(lk["from"], lk["to"]) for lk in snap["links"]} == set(colours)
    for lk in snap["links"]:
        assert lk["age_ms"] == pytest.approx(lk["configured_s"] * 1e3 + 10.0)
    assert snap["robots"]["r3"]["reason"] == "clock_sync"
    # the same robots as rows, for the layout's table (a row per list element)
    rows = {r["id"]: r for r in snap["robot_rows"]}
    assert list(rows) == list(cfg.robot_ids)
    assert rows["r3"]["state"] == "hold" and rows["r3"]["reason"] == "clock_sync"
    diag = a.messages(f"{prefix}/r3/diag")[-1].json()
    assert diag["safety"]["reason"] == "clock_sync"

    checked = _check_payloads(a, official_schemas)
    if official_schemas is not None:
        assert checked == {"foxglove.PosesInFrame", "foxglove.FrameTransforms",
                           "foxglove.SceneUpdate"}
    assert stats["tap_drops"] == 0


def test_a_client_that_stops_reading_is_behind_by_the_backlog_not_the_kernels_buffer() -> None:
    """A client with a 4 KiB receive buffer subscribes to everything and reads nothing for
    6 s of a four-robot fleet. When it reads again, what waited for it is at most the
    SDK's backlog (a second of the view) and what the sockets may hold unsent (16 KiB,
    a few dozen messages): the rest was dropped. Without the limit on the server's
    unsent bytes the kernel's send buffer, grown to megabytes, held all 6 s."""
    cfg = load_config(PHYSICAL)
    with _Fleet(cfg) as fleet:
        url = fleet.view.url
        stuck = FoxgloveClient(url, rcvbuf=4096)
        stuck.subscribe(list(stuck.wait_channels(4 + 2 * len(cfg.robots))))
        _wait(lambda: fleet.view.stats()["subscriptions"].get("/poses") == 1, 10, "subscribed")
        before = fleet.view.stats()["published"]
        started = time.monotonic()
        while time.monotonic() - started < 6.0:
            fleet.publish_poses()
            if fleet.seq % 10 == 0:
                fleet.publish_diags({})
            time.sleep(0.1)
        after = fleet.view.stats()
        resumed_ns = time.time_ns()
        stuck.read()
        _wait(lambda: any(m.log_ns > resumed_ns for m in stuck.messages()), 10, "live again")
        stuck.close()
    published = sum(after["published"].values()) - sum(before.values())
    waited = [m for m in stuck.messages() if m.log_ns <= resumed_ns]
    print(f"published {published} in the stall; {len(waited)} waited "
          f"(backlog {fleet.view.backlog}); unsent limit {after['unsent_limit']}")
    assert after["unsent_limit"]["sockets"] >= 2  # the listener and the connection
    assert published > 5 * fleet.view.backlog  # six seconds of the view were published
    assert len(waited) <= fleet.view.backlog + 60, (len(waited), published)
    # and what waited is mostly the last second: the middle of the stall was dropped
    recent = sum(m.log_ns > resumed_ns - 2_000_000_000 for m in waited)
    assert recent >= 0.5 * len(waited), (recent, len(waited))


def test_addresses_and_the_loopback_note() -> None:
    from fleet.cli.ops import FOXGLOVE_DEFAULT, foxglove_address

    assert FOXGLOVE_DEFAULT == ("127.0.0.1", 8765)
    assert foxglove_address("9000") == ("127.0.0.1", 9000)
    assert foxglove_address("0.0.0.0:8765") == ("0.0.0.0", 8765)
    assert foxglove_address("[::1]:8765") == ("::1", 8765)
    assert foxglove_address("localhost:0") == ("localhost", 0)
    for bad in ("", "x", ":8765", "::1:8765", "1.2.3.4:70000", "host:-1"):
        with pytest.raises(Exception, match="HOST:"):
            foxglove_address(bad)
    assert is_loopback("127.0.0.1") and is_loopback("::1") and is_loopback("localhost")
    assert not is_loopback("0.0.0.0") and not is_loopback("192.0.2.1")
    assert exposure_note("127.0.0.1", 8765) is None
    note = exposure_note("0.0.0.0", 8765)
    assert note is not None and "ws://0.0.0.0:8765" in note and "no authentication" in note
    assert backlog_for(4) == 75


@pytest.mark.timeout(60)
def test_cli_flag(tmp_path: Path) -> None:
    run = [sys.executable, "-m", "fleet.cli"]
    for cmd in ("demo", "monitor"):
        r = subprocess.run([*run, cmd, "--help"], capture_output=True, text=True, timeout=20)
        assert r.returncode == 0 and "--foxglove" in r.stdout and "127.0.0.1:8765" in r.stdout
    r = subprocess.run([*run, "demo", "--foxglove", "nowhere:port"], capture_output=True,
                       text=True, timeout=20)
    assert r.returncode == 2 and "is not [HOST:]PORT" in r.stderr, r.stderr
    # a port in use: one line, before any fleet is started
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        r = subprocess.run([*run, "demo", "--foxglove", str(port), "--out", str(tmp_path / "d")],
                           capture_output=True, text=True, timeout=20)
    assert r.returncode == 1, r.stderr
    assert r.stderr.strip().splitlines() == [
        f"fleet demo: --foxglove 127.0.0.1:{port}: cannot listen (Address already in use); "
        "give a free port, e.g. --foxglove 8766"], r.stderr
    assert not (tmp_path / "d" / "devices.json").exists()
    # beyond loopback: said in one line; the view's address in another
    port = free_port()
    r = subprocess.run(
        [*run, "monitor", "--config", str(PHYSICAL), "--duration", "1", "--foxglove",
         f"0.0.0.0:{port}", "-l", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting"],
        capture_output=True, text=True, timeout=30, cwd=tmp_path)
    assert r.returncode == 3, r.stderr  # no fleet there: the verdict is unknown
    lines = r.stderr.splitlines()
    assert [ln for ln in lines if "beyond this machine" in ln] == [
        f"fleet monitor: the Foxglove view listens on ws://0.0.0.0:{port}, beyond this "
        "machine: anyone who reaches that address can watch the fleet (no authentication, "
        "no TLS)"]
    assert any(f"Foxglove live view on ws://0.0.0.0:{port}" in ln for ln in lines), lines


# -- the demo, with clients that behave and clients that do not ----------------------------


def _ticks(run_dir: Path) -> dict[str, np.ndarray]:
    """Every agent's tick times (its tick log: s on the machine's monotonic clock)."""
    out = {}
    for path in sorted((run_dir / "agents").glob("*.mcap")):
        with open(path, "rb") as f:
            out[path.stem] = np.array([
                json.loads(msg.data)["t"]
                for _, _, msg in make_reader(f).iter_messages(topics=[f"agent/{path.stem}/input"])
            ])
    return out


def _jitter_ms(ticks: dict[str, np.ndarray], windows: list[tuple[float, float]],
               period_s: float) -> np.ndarray:
    parts = []
    for t in ticks.values():
        for t0, t1 in windows:
            sel = t[(t >= t0) & (t < t1)]
            parts.append(np.abs(np.diff(sel) - period_s) * 1e3)
    return np.concatenate(parts)


@pytest.fixture
def demo_with_view(tmp_path: Path) -> Iterator[tuple[subprocess.Popen[str], str, Path]]:
    port = free_port()
    run_dir = tmp_path / "run"
    with open(tmp_path / "demo.err", "w") as err:
        proc = subprocess.Popen(
            [sys.executable, "-m", "fleet.cli", "demo", "--out", str(run_dir), "--duration",
             "12", "--json", "--foxglove", f"127.0.0.1:{port}"],
            stdout=subprocess.PIPE, stderr=err, text=True, cwd=tmp_path)
    try:
        yield proc, f"ws://127.0.0.1:{port}", run_dir
    finally:
        if proc.poll() is None:
            proc.terminate()
            try:
                proc.wait(60)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(10)
        if proc.stdout is not None:
            proc.stdout.close()


PHASE_S = 2.2


@pytest.mark.timeout(180)
def test_demo_with_clients(
    demo_with_view: tuple[subprocess.Popen[str], str, Path],
    official_schemas: dict[str, dict[str, Any]] | None,
) -> None:
    """`fleet demo --foxglove` with one client reading throughout; in the second and the
    fourth of four windows of 2.2 s a second reader, clients that connect, subscribe and
    vanish (a TCP reset) every 0.3 s, and, over both and the quiet window between, a
    client with a 4 KiB receive buffer that subscribes to everything and does not read
    until the end.

    Not disturbed: the fleet converges (ground truth), no robot holds or drops, the
    reader gets every robot's poses as fast as the agents send them, the monitor's
    snapshot keeps coming once a second, and the agents' loops keep their timing in the
    busy windows as in the quiet ones (their tick logs, pooled over the agents; the
    bounds are wide against the window-to-window spread measured on the shared 2-core
    machine, tools/bench/RESULTS.md). The stuck client is served again once it reads.
    """
    proc, url, run_dir = demo_with_view
    cfg = load_config(PHYSICAL)
    prefix = cfg.key_prefix
    a = FoxgloveClient(url, timeout_s=90)
    n_channels = len(a.wait_channels(4 + 2 * len(cfg.robots)))
    a.subscribe()
    a.read()
    # the agents are up when every robot's pose arrives
    _wait(lambda: all(a.messages(f"{prefix}/{r}/pose") for r in cfg.robot_ids), 90,
          "every robot's pose")
    windows: dict[str, list[tuple[float, float]]] = {"quiet": [], "busy": []}
    stuck: FoxgloveClient | None = None
    vanished = 0
    for i in range(4):
        t0 = time.monotonic()
        if i % 2 == 0:
            time.sleep(PHASE_S)
            windows["quiet"].append((t0, time.monotonic()))
            continue
        b = FoxgloveClient(url)
        b.wait_channels(n_channels)
        b.subscribe()
        b.read()
        if stuck is None:
            stuck = FoxgloveClient(url, rcvbuf=4096)
            stuck.wait_channels(n_channels)
            stuck.subscribe()
        while time.monotonic() - t0 < PHASE_S:
            v = FoxgloveClient(url)
            v.wait_channels(n_channels)
            v.subscribe()
            v.reset()
            vanished += 1
            time.sleep(0.3)
        b.close()
        windows["busy"].append((t0, time.monotonic()))
        assert len(b.messages(f"{prefix}/r1/pose")) >= 3  # it was served alongside
    assert stuck is not None and vanished >= 6
    resumed_ns = time.time_ns()
    stuck.read()  # now it reads what waited for it, then live data
    _wait(lambda: any(m.log_ns > resumed_ns for m in stuck.messages()) or stuck.error,
          10, "live again")
    assert stuck.error is None, repr(stuck.error)
    stuck.close()
    # what waited for it is about a second of the view, not the whole stall
    waited = sum(m.log_ns <= resumed_ns for m in stuck.messages())
    assert waited <= backlog_for(len(cfg.robots)) + 60, waited
    assert any(m.log_ns > resumed_ns for m in a.messages()), "the demo ended too soon"
    out, _ = proc.communicate(timeout=120)
    a.close()
    summary = json.loads(out)

    # the fleet did its job, undisturbed (judged when this machine kept the emulated
    # world on time: other jobs on it can starve even the real-time emulator)
    machine = summary.get("machine") or {}
    if machine.get("too_slow"):
        print(f"convergence not judged: {machine.get('note')}")
    else:
        assert summary["converged"] is True, summary
    for rid, robot in summary["per_robot"].items():
        assert robot["exit_code"] == 0 and robot["state"] == "driving", (rid, robot)
        assert robot["drops"] == {}, (rid, robot)

    # every robot's poses at the agents' rate: what each agent says it sent (its diag's
    # sent.poses) between two of its diags is what the reader got in between
    for rid in cfg.robot_ids:
        diags = [m.json() for m in a.messages(f"{prefix}/{rid}/diag")]
        assert len(diags) >= 8, rid
        first, last = diags[1], diags[-1]
        sent = last["sent"]["poses"] - first["sent"]["poses"]
        got = [m.json()["t_ns"] for m in a.messages(f"{prefix}/{rid}/pose")]
        got_between = sum(first["t_ns"] < t <= last["t_ns"] for t in got)
        assert sent > 3 * (last["t_ns"] - first["t_ns"]) / 1e9, (rid, sent)  # >= 4 Hz
        assert abs(got_between - sent) <= 2, (rid, got_between, sent)
    # the snapshot, once a second, with no gap, busy or not
    snaps = [m.rx_mono for m in a.messages(MONITOR_TOPIC)]
    print(f"monitor snapshots: {len(snaps)}, longest gap {max(np.diff(snaps)):.2f} s")
    assert max(np.diff(snaps)) < 2.5, np.diff(snaps)

    # the agents' loops: the busy windows against the quiet ones, pooled over the agents
    ticks = _ticks(run_dir)
    period = 1.0 / cfg.fleet.rate_hz
    quiet = _jitter_ms(ticks, windows["quiet"], period)
    busy = _jitter_ms(ticks, windows["busy"], period)
    q50, q99 = np.percentile(quiet, [50, 99])
    b50, b99 = np.percentile(busy, [50, 99])
    print(f"jitter ms: quiet p50 {q50:.3f} p99 {q99:.2f} late {np.mean(quiet > 2):.3f}; "
          f"busy p50 {b50:.3f} p99 {b99:.2f} late {np.mean(busy > 2):.3f}")
    assert quiet.size > 400 and busy.size > 400
    # windows of one kind, without any view, spread by up to x3.8 in p50 and x2.3 in
    # the share over 1 ms on this machine under load (RESULTS.md, 2026-12-20 22:41)
    assert b50 <= 4 * q50 + 0.2
    assert np.mean(busy > 2.0) <= 4 * np.mean(quiet > 2.0) + 0.05

    checked = _check_payloads(a, official_schemas)
    if official_schemas is not None:
        assert "foxglove.SceneUpdate" in checked and "foxglove.PosesInFrame" in checked
    # the layout opens the run's recording too: all it reads is there, but for the two
    # topics only the live view publishes
    with open(run_dir / "run.mcap", "rb") as f:
        summary_ = make_reader(f).get_summary()
    assert summary_ is not None
    recorded = {ch.topic for ch in summary_.channels.values()}
    assert _layout_topics() - {SCENE_TOPIC, MONITOR_TOPIC} <= recorded, recorded
    _assert_cleaned_up(run_dir)


def test_scene_without_positions_is_the_room() -> None:
    from fleet.ops.live_view import SceneGeometry, scene_update

    cfg = load_config(PHYSICAL)
    scene = scene_update(0, SceneGeometry.of(cfg), {}, None)
    assert [e["id"] for e in scene["entities"]] == ["room", "fence"]
    fence = scene["entities"][1]["lines"][0]["points"]
    m = cfg.safety.fence_margin
    (x0, y0), _ = cfg.room
    assert (fence[0]["x"], fence[0]["y"]) == pytest.approx((x0 + m, y0 + m))
