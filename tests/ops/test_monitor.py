"""`fleet monitor`: the FleetMonitor fed through real Zenoh sessions on loopback, and the
command run as a user runs it into a running `fleet demo`."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
from rich.console import Console

from fleet.analysis.analyze import analyze
from fleet.analysis.margin import analyze_measured
from fleet.config import FleetConfig, load_config
from fleet.net.bus import Bus, isolated_config
from fleet.net.diag import encode_diag
from fleet.net.messages import State
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet, free_port
from fleet.ops.monitor import FleetMonitor, colour_of, one_line, render

ROOT = Path(__file__).resolve().parents[2]
PHYSICAL = ROOT / "fleet" / "examples" / "paper_physical.toml"
STALE_OK = 5.0

sys.path.insert(0, str(Path(__file__).resolve().parent))
from test_demo import _assert_cleaned_up  # noqa: E402


def _wait(cond: Callable[[], bool], timeout_s: float = 15.0) -> None:
    deadline = time.monotonic() + timeout_s
    while not cond():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.05)


def _diag(rid: str, taus_ms: dict[str, float | None], *, driving: bool = True) -> dict[str, Any]:
    return {
        "id": rid,
        "t_ns": time.time_ns(),
        "seq": 1,
        "rate_hz": 50.0,
        "loop": {"jitter_ms": {"p50": 0.1, "p99": 0.8, "max": 1.5}},
        # the mean age at use half a period (10 ms) over the delay: the transport delay
        # the monitor judges is then the delay itself (fleet.analysis.margin)
        "neighbours": {
            j: {"tau_ms": t, "age_ms": t + 10.0 if isinstance(t, float | int) and t >= 0 else t,
                "age_max_ms": None, "latency_ms": {}}
            for j, t in taus_ms.items()
        },
        "processing_ms": {"p50": 0.4, "p99": 1.2, "max": 3.0, "n": 100},
        "margin": {"arming": "warn", "stable": True, "delay_scale_margin": 2.2,
                   "reason": "", "verdicts": 1},
        "safety": {"driving": driving, "reason": "" if driving else "clock_sync",
                   "stops": 0, "reasons": {}, "actions": {}},
    }


class _Fleet:
    """A monitor listening on loopback and one robot Bus per robot connected to it."""

    def __init__(self, cfg: FleetConfig) -> None:
        self.cfg = cfg
        ep = f"tcp/127.0.0.1:{free_port()}"
        self.monitor = FleetMonitor(cfg, isolated_config([ep], []))
        self.buses = {r: Bus(cfg.key_prefix, r, isolated_config([], [ep])) for r in cfg.robot_ids}

    def __enter__(self) -> _Fleet:
        self.monitor.start()
        for b in self.buses.values():
            b.open()
        return self

    def __exit__(self, *exc: object) -> None:
        for b in self.buses.values():
            b.close()
        self.monitor.stop()

    def taus(self, scale: float) -> dict[str, dict[str, float | None]]:
        out: dict[str, dict[str, float | None]] = {r: {} for r in self.cfg.robot_ids}
        for d in self.cfg.directed_links():
            out[d.target][d.source] = d.delay * 1e3 * scale
        return out

    def publish(self, taus: dict[str, dict[str, float | None]]) -> None:
        for rid, t in taus.items():
            self.buses[rid].publish_diag(encode_diag(_diag(rid, t)))

    def publish_poses(self, shift: tuple[float, float]) -> None:
        for r in self.cfg.robots:
            pos = (r.offset[0] + shift[0], r.offset[1] + shift[1])
            self.buses[r.id].publish_state(
                State(r.id, 1, time.time_ns(), pos, (0.01, 0.0)), pose=True
            )

    def until(self, cond: Callable[[dict[str, Any]], bool], what: Callable[[], None]) -> None:
        """Publish with ``what`` until the monitor's snapshot satisfies ``cond`` (the
        sessions connect asynchronously: the first messages may find no subscriber)."""
        deadline = time.monotonic() + 15.0
        while True:
            what()
            time.sleep(0.1)
            if cond(self.monitor.snapshot()):
                return
            assert time.monotonic() < deadline, self.monitor.snapshot()


@pytest.fixture
def fleet4() -> Iterator[_Fleet]:
    with _Fleet(load_config(PHYSICAL)) as f:
        yield f


def _tau(snap: dict[str, Any], src: str, dst: str) -> float | None:
    for lk in snap["links"]:
        if (lk["from"], lk["to"]) == (src, dst):
            t: float | None = lk["tau_ms"]
            return t
    raise AssertionError(f"no link {src}->{dst}")


def test_colour_thresholds() -> None:
    assert colour_of(None) == "unknown"
    assert colour_of(0.69) == "green"
    assert colour_of(0.7) == "yellow"
    assert colour_of(0.999) == "yellow"
    assert colour_of(1.0) == "red"


@pytest.mark.timeout(60)
def test_monitor_computes_shares_and_the_verdict(fleet4: _Fleet) -> None:
    cfg, mon = fleet4.cfg, fleet4.monitor
    snap = mon.snapshot()
    assert snap["verdict"]["stable"] is None
    assert snap["silent"] == list(cfg.robot_ids)
    assert all(lk["colour"] == "unknown" and lk["tau_ms"] is None for lk in snap["links"])

    # Every link at its configured delay: the verdict is fleet analyze's, the loop as
    # built (x1.309 over zeta in [1, 2] with the default k3 = 1; the continuous model says
    # x2.417)
    taus = fleet4.taus(1.0)
    fleet4.until(lambda s: not s["unmeasured"] and not s["formation"]["missing"],
                 lambda: (fleet4.publish(taus), fleet4.publish_poses((1.0, 2.0))))
    mon.update_verdict()
    snap = mon.snapshot()
    json.dumps(snap, allow_nan=False)  # JSON-able, no NaN/inf
    v = snap["verdict"]
    margin = analyze(cfg)["delays"]["delay_scale_margin"]
    assert margin == pytest.approx(1.309, abs=0.01)
    ages = {(d.source, d.target): d.delay + 0.01 for d in cfg.directed_links()}
    assert analyze_measured(cfg, ages, "age_at_use")["delays"]["delay_scale_margin"] == \
        pytest.approx(margin, rel=1e-9)
    assert v["stable"] is True and (v["delay_input"], v["plant"]) == ("age_at_use", "as_built")
    assert v["delay_scale_margin"] == pytest.approx(margin, rel=1e-3)
    assert v["exact_tau_max"] == pytest.approx(0.18517, rel=1e-3)  # k3 = 1
    assert v["share"] == pytest.approx(1 / margin, rel=1e-3)
    assert v["colour"] == "yellow"  # 1 / 1.309 = 0.76 of the margin
    assert len(snap["links"]) == len(cfg.directed_links())
    for lk in snap["links"]:
        assert lk["tau_ms"] == pytest.approx(lk["configured_s"] * 1e3)
        assert lk["delay_ms"] == pytest.approx(lk["configured_s"] * 1e3)
        assert lk["age_ms"] == pytest.approx(lk["configured_s"] * 1e3 + 10.0)
        assert lk["share"] == v["share"]
        assert lk["uniform_share"] == pytest.approx(lk["configured_s"] / 0.18517, rel=1e-3)
        assert lk["colour_share"] == max(lk["share"], lk["uniform_share"])
        assert lk["colour"] == "yellow"  # the fleet's share; at most 82 / 185 ms uniform
    for rid, r in snap["robots"].items():
        assert r["state"] == "driving"
        assert r["jitter_p99_ms"] == 0.8 and r["processing_p99_ms"] == 1.2
        assert r["arming"] == {"mode": "warn", "stable": True, "delay_scale_margin": 2.2,
                               "reason": ""}
        assert r["diag_age_s"] is not None and r["diag_age_s"] < STALE_OK
        offset = cfg.robots[cfg.index[rid]].offset
        assert r["pos"] == pytest.approx([offset[0] + 1.0, offset[1] + 2.0])
    assert snap["formation"]["error_m"] == pytest.approx(0.0, abs=1e-9)
    assert snap["formation"]["velocity_spread_mps"] == pytest.approx(0.0, abs=1e-9)
    assert snap["silent"] == [] and snap["unmeasured"] == []
    # the drawings take the same snapshot
    text = StringIO()
    Console(file=text, width=160).print(render(snap))
    assert "r4 -> r1" in text.getvalue() and "stable" in text.getvalue()
    assert "stable" in one_line(snap)

    # Every delay x0.5: the margin doubles (the walk runs along the same ray), the share
    # 0.44: every link green (82 ms x 0.5 is 0.26 of the uniform margin).
    fleet4.until(lambda s: _tau(s, "r4", "r1") == pytest.approx(41.0),
                 lambda: fleet4.publish(fleet4.taus(0.5)))
    mon.update_verdict()
    snap = mon.snapshot()
    assert snap["verdict"]["stable"] is True
    assert snap["verdict"]["delay_scale_margin"] == pytest.approx(margin / 0.5, rel=1e-3)
    assert all(lk["colour"] == "green" for lk in snap["links"])
    # the ages that verdict judged, every link's, as the links show them now
    judged = {(j["from"], j["to"]): j["age_ms"] for j in snap["verdict"]["judged"]}
    assert judged == {(lk["from"], lk["to"]): lk["age_ms"] for lk in snap["links"]}

    # x1.5: over the margin (1.309 / 1.5 = 0.87), the fleet's share 1.15: every link red.
    fleet4.until(lambda s: _tau(s, "r4", "r1") == pytest.approx(123.0),
                 lambda: fleet4.publish(fleet4.taus(1.5)))
    mon.update_verdict()
    snap = mon.snapshot()
    assert snap["verdict"]["stable"] is False
    assert snap["verdict"]["share"] == pytest.approx(1.5 / margin, rel=1e-3)
    assert snap["verdict"]["colour"] == "red"
    assert all(lk["colour"] == "red" for lk in snap["links"])
    assert "NOT STABLE" in one_line(snap)

    # The thread judges on its own, about once a second (on new delays only).
    fleet4.until(
        lambda s: s["verdict"]["delay_scale_margin"] == pytest.approx(margin / 0.8, rel=1e-3),
        lambda: fleet4.publish(fleet4.taus(0.8)),
    )
    assert mon.snapshot()["verdict"]["stable"] is True


@pytest.mark.timeout(60)
def test_monitor_ignores_hostile_diags(fleet4: _Fleet) -> None:
    cfg, mon = fleet4.cfg, fleet4.monitor
    taus = fleet4.taus(1.0)
    fleet4.until(lambda s: not s["unmeasured"], lambda: fleet4.publish(taus))
    mon.update_verdict()
    assert mon.snapshot()["verdict"]["stable"] is True

    r1 = fleet4.buses["r1"]
    # not a map (a msgpack array), not msgpack at all: the bus drops them
    r1.publish_diag(b"\x93\x01\x02\x03")
    r1.publish_diag(b"\xc1garbage")
    # r1's key, r2's id
    r1.publish_diag(encode_diag(_diag("r2", {"r1": 1e6, "r4": 1e6})))
    # a map whose parts are the wrong types
    r1.publish_diag(encode_diag({"id": "r1", "neighbours": [1, 2], "safety": "x",
                                 "margin": 3, "loop": None}))
    _wait(lambda: mon.snapshot()["drops"].get("bad_diag", 0) >= 2
          and mon.snapshot()["drops"].get("key_mismatch", 0) >= 1)
    # the wrong-typed diag: r1 measured nothing
    _wait(lambda: mon.snapshot()["unmeasured"] == ["r4->r1", "r2->r1"])
    snap = mon.snapshot()
    assert snap["robots"]["r1"]["state"] == "hold"  # "driving" was not a bool
    assert snap["robots"]["r1"]["arming"]["mode"] is None
    assert _tau(snap, "r1", "r2") == pytest.approx(77.0)  # r2's links untouched
    mon.update_verdict()
    assert mon.snapshot()["verdict"]["stable"] is None
    assert mon.snapshot()["verdict"]["unmeasured"] == ["r4->r1", "r2->r1"]

    # NaN, negative, absurd and non-numeric taus: ignored (the link is unmeasured), counted
    bad: dict[str, dict[str, Any]] = {r: dict(t) for r, t in taus.items()}
    bad["r1"]["r2"] = math.nan
    bad["r3"]["r2"] = -5.0
    bad["r2"]["r1"] = 1e12
    bad["r4"]["r3"] = "fast"  # type: ignore[assignment]
    fleet4.until(lambda s: len(s["unmeasured"]) == 4, lambda: fleet4.publish(bad))
    snap = mon.snapshot()
    assert set(snap["unmeasured"]) == {"r2->r1", "r2->r3", "r1->r2", "r3->r4"}
    assert snap["drops"]["bad_tau"] >= 4
    json.dumps(snap, allow_nan=False)
    mon.update_verdict()
    assert mon.snapshot()["verdict"]["stable"] is None
    # a diag from a robot outside the fleet, on its own key
    with Bus(cfg.key_prefix, "intruder", isolated_config([], [_endpoint_of(fleet4)])) as b:
        deadline = time.monotonic() + 15.0
        while mon.snapshot()["drops"].get("not_in_fleet", 0) < 1:
            assert time.monotonic() < deadline
            b.publish_diag(encode_diag(_diag("intruder", {"r1": 1.0})))
            time.sleep(0.1)
    assert "intruder" not in mon.snapshot()["robots"]
    # and the good diags still count
    fleet4.until(lambda s: not s["unmeasured"], lambda: fleet4.publish(taus))
    mon.update_verdict()
    assert mon.snapshot()["verdict"]["stable"] is True


def _endpoint_of(f: _Fleet) -> str:
    conf = f.monitor._zconf
    assert conf is not None
    eps: list[str] = json.loads(conf.get_json("listen/endpoints"))
    return eps[0]


@pytest.mark.timeout(30)
def test_monitor_once_names_the_silent_robots(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "monitor", "--config", str(PHYSICAL), "--once",
         "--timeout", "1", "-l", f"tcp/127.0.0.1:{free_port()}", "--no-multicast-scouting",
         "--json"],
        capture_output=True, text=True, timeout=25, cwd=tmp_path,
    )
    assert proc.returncode == 1, proc.stderr
    assert proc.stdout == ""
    assert "no diag within 1 s from r1, r2, r3, r4" in proc.stderr
    assert len(proc.stderr.strip().splitlines()) == 1


def test_monitor_usage() -> None:
    run = [sys.executable, "-m", "fleet.cli", "monitor"]
    r = subprocess.run([*run, "--help"], capture_output=True, text=True, timeout=20)
    assert r.returncode == 0 and "--once" in r.stdout and "share" in r.stdout
    r = subprocess.run([*run, "--config", str(PHYSICAL), "--once", "--duration", "3"],
                       capture_output=True, text=True, timeout=20)
    assert r.returncode == 2 and "not allowed with" in r.stderr


def _within_bounds(snap: dict[str, Any]) -> bool:
    return all(
        lk["tau_ms"] is not None
        and lk["configured_s"] * 1e3 <= lk["tau_ms"] < lk["configured_s"] * 1e3 + 60.0
        for lk in snap["links"]
    )


@pytest.mark.timeout(200)
def test_monitor_once_on_the_running_physical_experiment(tmp_path: Path) -> None:
    """`fleet monitor --once --json` into `fleet demo`'s fleet (77, 63, 68, 82 ms): every
    link's effective delay is its netem delay + up to a control period of waiting +
    the step time (measured: 9-47 ms over on an idle machine), and the as-built verdict
    on the mean ages is near the configured delays' one.

    tau is the largest age at use over a second: on a starved CPU (a load of 50 on two
    cores: 288 ms on the 77 ms link) one late step shows in it, truly. So the hook asks
    up to three times for a snapshot within configured + 60 ms; every snapshot must be
    complete, at least the configured delays, its verdict near the configured one.
    """
    cfg = load_config(PHYSICAL)
    runs: list[subprocess.CompletedProcess[str]] = []

    def on_ready(fleet: LocalFleet) -> None:
        time.sleep(3.0)  # past the agents' own start-up (their first steps are slow)
        for _ in range(3):
            started = time.monotonic()
            runs.append(subprocess.run(
                [sys.executable, "-m", "fleet.cli", "monitor", "--config",
                 str(fleet.config_path), "--endpoints", str(fleet.endpoints_path), "--once",
                 "--json", "--timeout", "40"],
                capture_output=True, text=True, timeout=90,
            ))
            print(f"monitor --once took {time.monotonic() - started:.1f} s")
            proc = runs[-1]
            if proc.returncode not in (0, 3) or _within_bounds(json.loads(proc.stdout)):
                return

    run_dir = tmp_path / "run"
    run_demo(cfg, run_dir=run_dir, duration_s=10.0, console=Console(file=StringIO(), width=120),
             on_ready=on_ready)
    configured = analyze(cfg)["delays"]["delay_scale_margin"]
    for proc in runs:
        assert proc.returncode in (0, 3), (proc.stderr, proc.stdout)
        snap = json.loads(proc.stdout)
        assert set(snap["robots"]) == set(cfg.robot_ids)
        assert snap["silent"] == [] and snap["unmeasured"] == []
        assert len(snap["links"]) == len(cfg.directed_links())
        for lk in snap["links"]:
            want = lk["configured_s"] * 1e3
            print(f"{lk['from']}->{lk['to']}: configured {want:.0f} ms, tau {lk['tau_ms']:.1f}"
                  f" ms, share {lk['share']}, uniform {lk['uniform_share']}, {lk['colour']}")
            assert lk["tau_ms"] >= want, lk
            # the age less half a period: the wait for the tick is up to a period
            assert want - 10.5 <= lk["delay_ms"] == pytest.approx(lk["age_ms"] - 10.0), lk
        v = snap["verdict"]
        print(f"verdict {v}")
        # the as-built verdict on those delays: near the configured delays' x1.309, so a
        # loaded machine's extra milliseconds may tip it (exit 3), never far
        assert (v["stable"] is True) == (proc.returncode == 0)
        assert 0.85 * configured <= v["delay_scale_margin"] <= 1.1 * configured, v
        for r in snap["robots"].values():
            assert r["state"] in ("driving", "hold") and r["pos"] is not None
    assert _within_bounds(json.loads(runs[-1].stdout)), "three snapshots over configured + 60 ms"
    _assert_cleaned_up(run_dir)
