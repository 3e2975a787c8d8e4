"""`fleet demo --secure` end to end: the default demo (the embedded physical experiment)
with a CA, certificates and the ACL made for the run, real processes, real TLS sessions
through the netem proxies, judged on the emulator's ground truth as tests/ops/test_demo.py
judges the open demo.

While it runs, on the agents' own endpoints: strangers (no certificate; another CA's
certificate named like a robot; plain TCP) cannot connect, and a session holding r2's
real certificate of this run connects but cannot publish as r4. Their forgeries would
leave a trace in the receiving agent's diag (its ``drops``, published once a second and
read here by a session of the run's operator): a State on r4's key carrying another
robot's id is counted as ``key_mismatch``, and a well-formed r4 State with a fresh seq
stamped an hour ahead makes every real one after it ``old``. The positive beside the
negative (security_fleet.py): r2's session also sends, *after* its forgeries on the same
link, a malformed State on its own key, which the ACL lets through and r1 counts as
``msgpack``; once that count shows, the forgeries before it would have arrived.
"""

from __future__ import annotations

import json
import os
import socket
import stat
import subprocess
import sys
import time
from importlib import resources
from io import StringIO
from pathlib import Path
from typing import Any

import pytest
import zenoh
from rich.console import Console
from security_fleet import FORGED, Pki, _peers, _raw, _state, _wait

from fleet.config import FleetConfig, parse_config
from fleet.net.bus import Bus, zenoh_config
from fleet.net.messages import encode_state, pose_key, state_key
from fleet.ops.demo import run_demo
from fleet.ops.launch import LocalFleet

# the link-latency check the open demo's test makes (tests/ops/test_demo.py)
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "ops"))
from test_demo import assert_link_latencies

ROOT = Path(__file__).resolve().parents[2]
DEMO_S = 15.0
HOUR_NS = 3_600 * 10**9
PROBE = b"\xc1"  # a byte msgpack never uses: dropped and counted as "msgpack"


def _physical() -> FleetConfig:
    text = (resources.files("fleet") / "examples" / "paper_physical.toml").read_text()
    return parse_config(text, "paper_physical.toml (embedded)")


class _Diags:
    """The latest diag of every robot, as the run's operator hears them."""

    def __init__(self) -> None:
        self.latest: dict[str, dict[str, Any]] = {}

    def on_diag(self, robot_id: str, diag: dict[str, Any]) -> None:
        self.latest[robot_id] = diag

    def drops(self, robot_id: str) -> dict[str, int]:
        drops = self.latest.get(robot_id, {}).get("drops")
        return dict(drops) if isinstance(drops, dict) else {}


def _forgeries(prefix: str, seq: int) -> list[tuple[str, bytes]]:
    """What an intruder puts into r1 as r4 (one of r1's in-neighbours): a State and a
    pose carrying r3's id (``key_mismatch`` if they arrive), and a well-formed r4 State
    with a seq far above the real one, an hour ahead (accepted, and then every real r4
    State is ``old``, if it arrives)."""
    marker = encode_state(_state("r3", FORGED + seq, pos=-9.0))
    ahead = encode_state(_state("r4", FORGED + seq, t_ns=time.time_ns() + HOUR_NS, pos=-9.0))
    return [(state_key(prefix, "r4"), marker), (pose_key(prefix, "r4"), marker),
            (state_key(prefix, "r4"), ahead)]


def _strangers(fleet: LocalFleet, pki: Pki) -> dict[str, zenoh.Config]:
    """Sessions that try every agent's endpoint without this run's credentials."""
    assert fleet.security is not None
    run_ca = str(fleet.security.ca)
    agents = [fleet.endpoint(r) for r in fleet.cfg.robot_ids]
    common = {"mode": "peer", "connect/endpoints": agents, "listen/endpoints": []}
    other = pki.other  # another CA, which issued its own "r2"
    return {
        # TLS that trusts the run's CA, but shows no certificate
        "no certificate": _raw({**common, "transport/link/tls/root_ca_certificate": run_ca}),
        "other CA": _raw({
            **common,
            "transport/link/tls/root_ca_certificate": run_ca,
            "transport/link/tls/connect_certificate": str(other / "r2.pem"),
            "transport/link/tls/connect_private_key": str(other / "r2.key"),
            "transport/link/tls/enable_mtls": True,
        }),
        "plain tcp": _raw({**common, "connect/endpoints": [
            "tcp/" + e.split("/", 1)[1] for e in agents]}),
    }


def _intrude(fleet: LocalFleet, pki: Pki, found: dict[str, Any]) -> None:
    """The attacks of the module doc, on the running fleet; results into ``found``."""
    cfg = fleet.cfg  # the secured config: tls, acl, the run's pki
    prefix = cfg.key_prefix
    r1 = fleet.endpoint("r1")
    # r2's own certificate, with settings the intruder picks (no ACL of its own)
    as_r2 = zenoh_config(cfg.zenoh.model_copy(update={"acl": False}), identity="r2",
                         fleet=cfg, listen=("tls/127.0.0.1:0",), connect=(r1,),
                         multicast_scouting=False, gossip_scouting=False)
    diags = _Diags()
    heard: dict[str, list[str]] = {}
    sessions: dict[str, zenoh.Session] = {}
    watch: Bus | None = None
    try:
        watch = Bus(prefix, None, fleet.tool_zenoh_config()).open()
        watch.subscribe_diag(diags.on_diag)
        for label, conf in {**_strangers(fleet, pki), "r2's certificate": as_r2}.items():
            sessions[label] = zenoh.open(conf)
            heard[label] = []
            # a robot may subscribe to the fleet's States (the ACL), a stranger tries all
            keys = f"{prefix}/*/state" if label == "r2's certificate" else f"{prefix}/**"
            sessions[label].declare_subscriber(
                keys, lambda s, got=heard[label]: got.append(str(s.key_expr)),
                allowed_origin=zenoh.Locality.REMOTE)
        intruder = sessions["r2's certificate"]
        assert _wait(lambda: _peers(intruder) > 0, 15.0), "r2's certificate did not connect"
        before = diags.drops("r1")
        assert "msgpack" not in before, before
        seqs = iter(range(1_000_000))

        def attack() -> None:
            seq = next(seqs)
            for session in sessions.values():
                for key, payload in _forgeries(prefix, seq):
                    session.put(key, payload)
            # allowed: r2 publishes under its own keys (the ACL cannot judge payloads)
            intruder.put(state_key(prefix, "r2"), PROBE)

        # once r1 counts a probe, every forgery sent before it on that link is in too
        assert _wait(lambda: diags.drops("r1").get("msgpack", 0) > 0, 20.0, tick=attack), (
            diags.drops("r1"))
        found["attacks"] = next(seqs)
        found["drops"] = {r: diags.drops(r) for r in cfg.robot_ids}
        found["peers"] = {label: _peers(s) for label, s in sessions.items()}
        found["heard"] = {label: len(keys) for label, keys in heard.items()}
    finally:
        for session in sessions.values():
            session.close()
        if watch is not None:
            watch.close()


def _leftovers(run_dir: Path) -> list[str]:
    needle = str(run_dir).encode()
    found = []
    for pid in filter(str.isdigit, os.listdir("/proc")):
        try:
            cmdline = Path(f"/proc/{pid}/cmdline").read_bytes()
        except OSError:
            continue
        if needle in cmdline and int(pid) != os.getpid():
            found.append(cmdline.replace(b"\0", b" ").decode(errors="replace"))
    return found


def _listening(endpoint: str) -> bool:
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with socket.socket() as s:
        s.settimeout(0.5)
        return s.connect_ex((host, int(port))) == 0


@pytest.mark.timeout(150)
def test_secure_demo_converges_and_keeps_strangers_and_impostors_out(
    tmp_path: Path, pki: Pki,
) -> None:
    run_dir = tmp_path / "run"
    found: dict[str, Any] = {}
    errors: list[BaseException] = []

    def on_ready(fleet: LocalFleet) -> None:
        try:
            _intrude(fleet, pki, found)
        except BaseException as exc:  # re-raised below, once the demo has stopped
            errors.append(exc)

    summary = run_demo(_physical(), run_dir=run_dir, duration_s=DEMO_S, secure=True,
                       console=Console(file=StringIO(), width=120), on_ready=on_ready)
    if errors:
        raise errors[0]
    print("intrusion:", found)
    # the demo, secured, judged as the open one is
    assert summary["converged"] is True, {
        k: summary[k] for k in ("formation_error_m", "velocity_spread_mps", "machine")}
    assert summary["formation_error_m"] < 0.05
    assert summary["velocity_spread_mps"] < 0.02
    for robot in summary["per_robot"].values():
        assert robot["exit_code"] == 0 and robot["state"] == "driving"
    # every link still has its configured delay: the TLS sessions run through the proxies
    # (a quiet VM on a busy host: one link 4.4 ms over its 79.5 ms, as every link was)
    assert_link_latencies(summary["links"], 3.0)
    assert summary["recording"]["messages"] > 1000  # the recorder, over TLS as "ops"
    # nobody without this run's credentials connected or heard a thing
    for label in ("no certificate", "other CA", "plain tcp"):
        assert found["peers"][label] == 0, f"{label}: connected"
        assert found["heard"][label] == 0, f"{label}: heard the fleet"
    # r2's certificate is in (it hears the fleet, its own-key probe reached r1) but its
    # States and poses as r4 reached nobody: no key_mismatch, no old, at r1 or anywhere
    assert found["peers"]["r2's certificate"] > 0 and found["heard"]["r2's certificate"] > 0
    assert set(found["drops"]["r1"]) == {"msgpack"}, found["drops"]
    assert all(found["drops"][r] == {} for r in ("r2", "r3", "r4")), found["drops"]
    final = {r: p["drops"] for r, p in summary["per_robot"].items()}
    assert set(final["r1"]) == {"msgpack"} and all(final[r] == {} for r in ("r2", "r3", "r4"))
    # where the run's PKI is, and its modes
    sec = summary["security"]
    pki_dir = run_dir.resolve() / "pki"
    assert (sec["mode"], sec["acl"], sec["operator"]) == ("tls", True, "ops")
    assert (sec["ca"], sec["certs"]) == (str(pki_dir / "ca.pem"), str(pki_dir))
    assert stat.S_IMODE(pki_dir.stat().st_mode) == 0o700
    for name in ("r1", "r2", "r3", "r4", "ops"):
        assert stat.S_IMODE((pki_dir / f"{name}.key").stat().st_mode) == 0o600
    assert not (pki_dir / "ca.key").exists()  # no further identity for this run
    acl_text = (pki_dir / "acl.json5").read_text().splitlines()
    acl = json.loads("\n".join(ln for ln in acl_text if not ln.startswith("//")))
    assert acl["access_control"]["default_permission"] == "deny"
    endpoints = json.loads((run_dir / "endpoints.json").read_text())["robots"]
    assert all(e.startswith("tls/127.0.0.1:") for e in endpoints.values()), endpoints
    # and nothing of it is left
    deadline = time.monotonic() + 5.0
    while _leftovers(run_dir) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert _leftovers(run_dir) == []
    assert not any(_listening(e) for e in endpoints.values())


@pytest.mark.timeout(60)
def test_a_secured_config_without_secure_is_refused_in_one_line(
    tmp_path: Path, pki: Pki,
) -> None:
    """A fleet.toml with [zenoh] security = "tls": the demo's own loopback endpoints
    would be refused by its agents one by one, so it says what to do before starting."""
    d = pki.ca
    text = (resources.files("fleet") / "examples" / "paper_physical.toml").read_text()
    toml = tmp_path / "tls.toml"
    toml.write_text(text + f'\n[zenoh]\nsecurity = "tls"\nca = "{d}/ca.pem"\n'
                    f'cert = "{d}/{{id}}.pem"\nkey = "{d}/{{id}}.key"\n')
    proc = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", "--config", str(toml), "--out",
         str(tmp_path / "run")],
        capture_output=True, text=True, timeout=50, cwd=ROOT,
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and "--secure" in lines[0] and "zenoh.security" in lines[0], lines
    assert not (tmp_path / "run" / "logs").exists()  # nothing was started
    help_text = subprocess.run(
        [sys.executable, "-m", "fleet.cli", "demo", "--help"],
        capture_output=True, text=True, timeout=50, cwd=ROOT,
    ).stdout
    assert "--secure" in help_text and "TLS" in help_text
