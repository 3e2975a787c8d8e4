"""A whole fleet on this machine, as separate processes: emulator, netem, one agent each.

:class:`LocalFleet` is what ``fleet demo`` (and the end-to-end tests and benchmarks)
start. Its processes, all writing their logs into the run directory::

    fleet emulate --truth truth.jsonl --devices-json devices.json   (boards and tags)
    python -m sim_hw.netem_serve --spec netem_spec.json --ready netem.json
    fleet agent --robot <id> -l tcp/127.0.0.1:<own port> -e <proxy or peer> ...   (x N)
    fleet record -o run.mcap -e <every agent>      (with record=True; the agents then
                                                    also log to agents/<id>.mcap)

With ``secure=True`` (``fleet demo --secure``) the run gets its own fleet CA, a
certificate per robot and one for its operator, and the generated ACL, in ``pki/``
(:mod:`fleet.ops.secure_run`); ``fleet.toml`` then says ``security = "tls"`` and
``acl = true``, and every endpoint above is ``tls/`` instead of ``tcp/``: each agent
listens and connects with its own certificate, the recorder and the demo's own session
(:meth:`LocalFleet.tool_zenoh_config`) with the operator's. The netem proxies stay
byte pipes: a TLS session runs end to end through one (the proxy sees only ciphertext,
the certificates' names are those of 127.0.0.1, where it listens), so the delays are
the same as in the open run.

Process layout (:func:`plan_layout`, :class:`AgentLayout`): up to
:data:`ALONE_PER_CORE` robots per core (and at least :data:`ALONE_AT_LEAST`, the
default four-robot demo), one ``fleet agent`` process per robot. Beyond that the
computer has too few cores for a process per robot, and the agents go
:data:`AGENTS_PER_PROCESS` to a process (``fleet agent --robot r1,r2,r3,r4
--devices-json devices.json -l r1=... -e r2=...``: each agent still has its own
devices, Zenoh session, port and proxies, so every link keeps its delay; their loops
share one thread, each in its slot of the period); where this user may, that loop
thread runs ``SCHED_FIFO`` :data:`AGENT_RT_PRIORITY` and the emulator's serving thread
:data:`EMULATOR_RT_PRIORITY`, below it, so that neither waits behind the other
processes (docs/scaling.md); where not, one line says why. A group's process is named
``agent-r1+r2+r3+r4`` and logs into ``logs/agent-r1+r2+r3+r4.log``, every line tagged
with its robot (``[r2]``), and ``logs/agent-<id>.log`` is a symlink to it; its exit
status is each of its robots' in :meth:`LocalFleet.stop`'s codes (``agent-<id>``), and
``agent-<id>`` names its process for :meth:`LocalFleet.kill` and ``restart``. Robots
with ``extra_agent_args`` get a process of their own.

Zenoh wiring (DESIGN.md pitfalls): every agent listens on its own free loopback port;
multicast and gossip scouting are off so that no agent learns another's real endpoint,
and a peer does not route for two others, so every pair of agents is connected once,
the later one in config order connecting to the earlier. A pair with a link in either
direction connects through its own netem proxy, with the delay of the link carried in
each direction (``links[].delay``; a direction without a link gets the other
direction's delay); a pair without a link connects directly (they only need each
other's position for separation).

Why the unused direction is delayed too: a two-way exchange cannot tell a clock offset
from a difference between the two directions' delays (NTP's blind spot), so each agent's
clock-offset estimate is off by half that difference. A radio link is roughly
symmetric; a proxy that delayed one direction only would put half the link's delay into
the offset estimate and make the controller's matched self-delay wrong by as much.

Clean shutdown (:meth:`LocalFleet.stop`, also on any failure during start): the agents
get SIGTERM, handled as Ctrl-C (they e-stop their boards and close; one still importing
ends silently), then the emulator (it removes its
ptys), then netem and the recorder (which so hears the agents to their end), each
waited for and killed if it does not go. Every child also gets
SIGTERM from the kernel if this process dies first (``PR_SET_PDEATHSIG``), so not even
a ``kill -9`` of the demo leaves processes behind.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable, Collection, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any, Self

from fleet.config import FleetConfig, to_toml
from fleet.errors import ConfigError, FleetError
from fleet.runtime.procs import Interrupt, die_with_parent
from fleet.runtime.realtime import realtime_refusal

if TYPE_CHECKING:
    import zenoh

    from fleet.ops.secure_run import SecureRun

__all__ = [
    "AGENTS_PER_PROCESS",
    "AGENT_RT_PRIORITY",
    "ALONE_AT_LEAST",
    "ALONE_PER_CORE",
    "EMULATOR_RT_PRIORITY",
    "LOCALHOST",
    "AgentLayout",
    "LocalFleet",
    "PairLink",
    "free_port",
    "group_name",
    "listen_port",
    "machine_cores",
    "plan_layout",
    "plan_links",
    "write_json_atomic",
]

log = logging.getLogger(__name__)

LOCALHOST = "127.0.0.1"
_START_TIMEOUT_S = 30.0
STOP_TIMEOUT_S = 8.0

# Fast reconnects: agents start together, so the first connect to a peer that does not
# listen yet fails; Zenoh's default retry waits a second and more.
_ZENOH_FILE = {
    "connect": {
        "retry": {"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 1.5}
    },
    "scouting": {"multicast": {"enabled": False}, "gossip": {"enabled": False}},
}


def free_port() -> int:
    """A TCP port on 127.0.0.1 that was free a moment ago."""
    with socket.socket() as s:
        s.bind((LOCALHOST, 0))
        return int(s.getsockname()[1])


def _ephemeral_low() -> int:
    try:
        text = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text()
        return int(text.split()[0])
    except (OSError, ValueError, IndexError):
        return 32768  # Linux's default


def listen_port(taken: Collection[int] = ()) -> int:
    """A free TCP port on 127.0.0.1 for an agent to listen on later, below the kernel's
    ephemeral range where it can: a port from that range (:func:`free_port`) may be
    taken meanwhile as the local end of any outgoing connection (the proxies', the
    other agents'), and a group's later agents bind theirs a few seconds on (one run of
    16 agents lost a port so)."""
    import random

    low = _ephemeral_low()
    first = max(1024, min(10000, low - 1000))  # unprivileged, and a wide range
    rng = random.Random()
    for _ in range(50 if low - first >= 1000 else 0):
        port = rng.randrange(first, low)
        if port in taken:
            continue
        with socket.socket() as s, contextlib.suppress(OSError):
            s.bind((LOCALHOST, port))
            return port
    return free_port()


@dataclass(frozen=True, slots=True)
class PairLink:
    """How two agents are connected: ``client`` connects to ``server``'s port, through a
    proxy named ``name`` unless ``direct``. ``to_server_s`` delays the client's bytes
    (its States, used by the server), ``to_client_s`` the server's."""

    name: str
    server: str
    client: str
    to_server_s: float
    to_client_s: float
    direct: bool


def plan_links(cfg: FleetConfig) -> list[PairLink]:
    """One :class:`PairLink` per pair of robots (see the module doc)."""
    delay = {(d.source, d.target): d.delay for d in cfg.directed_links()}
    ids = cfg.robot_ids
    out: list[PairLink] = []
    for i, a in enumerate(ids):
        for b in ids[i + 1 :]:
            ba, ab = delay.get((b, a)), delay.get((a, b))
            # A direction that no link uses still carries the other's replies and pings:
            # it gets the same delay, as a radio link would, so that the round trip that
            # fleet ping and the clock sync measure is symmetric.
            out.append(
                PairLink(
                    name=f"{a}-{b}",
                    server=a,
                    client=b,
                    to_server_s=ba if ba is not None else (ab or 0.0),
                    to_client_s=ab if ab is not None else (ba or 0.0),
                    direct=ba is None and ab is None,
                )
            )
    return out


# Measured on 2 cores (docs/scaling.md, "The product's own layout"): 16 robots a process
# each never drove (the emulated world fell behind 71 times in 40 s), 16 grouped by 4
# converged; 8 grouped had the lower jitter. A fleet of ALONE_AT_LEAST robots keeps a
# process each on any computer: one agent's crash then takes no other with it, which
# the fault tests (tests/faults/, four robots) rely on.
ALONE_PER_CORE = 2  # robots per core that still get a process each
ALONE_AT_LEAST = 4  # ... and never fewer than this: the default four-robot demo
AGENTS_PER_PROCESS = 4  # the bench's best grouping: 32 at 50 Hz on 2 cores
AGENT_RT_PRIORITY = 10  # the agents' loop threads (as the bench's agents)
EMULATOR_RT_PRIORITY = 5  # below the agents: the bench's emulator


@dataclass(frozen=True, slots=True)
class AgentLayout:
    """How the agents of a local fleet are spread over processes: ``groups`` (robot ids
    per ``fleet agent`` process, in start order), the agents' loop threads' and the
    emulator's ``SCHED_FIFO`` priorities (0: normal scheduling), and ``note``, why they
    are normal when the layout wanted them real-time (empty otherwise)."""

    groups: tuple[tuple[str, ...], ...]
    agent_rt: int = 0
    emulator_rt: int = 0
    note: str = ""

    @property
    def grouped(self) -> bool:
        """Whether any process runs more than one agent."""
        return any(len(g) > 1 for g in self.groups)

    def describe(self) -> str:
        """One line for the demo's progress: ``16 agents in 4 processes of 4, ...``."""
        n = sum(len(g) for g in self.groups)
        if not self.grouped:
            return f"{n} agents, a process each"
        sizes = sorted({len(g) for g in self.groups}, reverse=True)
        what = f"{n} agents in {len(self.groups)} processes of {'/'.join(map(str, sizes))}"
        if self.agent_rt:
            what += f" (loops SCHED_FIFO {self.agent_rt}, the emulator {self.emulator_rt})"
        return what


def machine_cores() -> int:
    """The cores this process may run on (its affinity; at least 1)."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except (AttributeError, OSError):
        return max(1, os.cpu_count() or 1)


def plan_layout(
    robot_ids: Sequence[str],
    cores: int,
    *,
    alone: Collection[str] = (),
    per_process: int = AGENTS_PER_PROCESS,
    alone_per_core: int = ALONE_PER_CORE,
    rt_refusal: str | None = "",
) -> AgentLayout:
    """The process layout of the module doc for ``robot_ids`` on ``cores`` (pure).

    Up to ``alone_per_core * cores`` robots (and at least :data:`ALONE_AT_LEAST`): a
    process each, normal scheduling. Beyond:
    the robots not in ``alone`` in config order, in as few groups of at most
    ``per_process`` as hold them, the sizes differing by one at most (10 robots: 4, 3,
    3), and every robot of ``alone`` in a process of its own, the groups in the order
    of their first robot; real-time priorities unless ``rt_refusal`` says why not (the
    line of :func:`fleet.runtime.realtime.realtime_refusal`; None: do not use them).
    """
    if per_process < 1 or cores < 1:
        raise ValueError(f"per_process and cores must be >= 1, got {per_process}, {cores}")
    ids = list(robot_ids)
    if len(ids) <= max(ALONE_AT_LEAST, alone_per_core * cores) or per_process == 1:
        return AgentLayout(tuple((rid,) for rid in ids))
    rest = [rid for rid in ids if rid not in alone]
    n_groups = -(-len(rest) // per_process)
    groups: list[tuple[str, ...]] = [(rid,) for rid in ids if rid in alone]
    start = 0
    for g in range(n_groups):
        size = len(rest) // n_groups + (1 if g < len(rest) % n_groups else 0)
        groups.append(tuple(rest[start : start + size]))
        start += size
    order = {rid: k for k, rid in enumerate(ids)}
    groups.sort(key=lambda grp: order[grp[0]])
    if rt_refusal is None:
        return AgentLayout(tuple(groups))
    if rt_refusal:
        return AgentLayout(tuple(groups), note=rt_refusal)
    return AgentLayout(tuple(groups), AGENT_RT_PRIORITY, EMULATOR_RT_PRIORITY)


def group_name(robots: Sequence[str]) -> str:
    """The process name of a group of agents: ``agent-r1``, ``agent-r1+r2+r3+r4``."""
    return "agent-" + "+".join(robots)


def _fleet_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "fleet.cli", *args]


@dataclass
class _Child:
    name: str
    proc: subprocess.Popen[bytes]
    log_path: Path
    log_file: IO[bytes]
    cmd: list[str]


@dataclass
class LocalFleet:
    """The processes of one local run in ``run_dir`` (created if missing).

    ``agent_args`` adds flags to every ``fleet agent``; ``extra_agent_args`` per robot
    (such a robot gets a process of its own). ``record``: run ``fleet record`` into
    ``run.mcap`` and give every agent ``--log agents/<id>.mcap``. ``layout``: the
    agents' processes and priorities; None, :func:`plan_layout` for this computer (its
    cores, and whether this user may use real-time scheduling). ``secure``: TLS with a
    CA, certificates and the ACL made for the run (module doc); :attr:`cfg` is then the
    secured config once :meth:`start` has made them, and :attr:`security` says where.
    """

    cfg: FleetConfig
    run_dir: Path
    seed: int = 0
    agent_args: Sequence[str] = ()
    extra_agent_args: Mapping[str, Sequence[str]] = field(default_factory=dict)
    progress: Callable[[str], None] = lambda message: None
    record: bool = False
    layout: AgentLayout | None = None
    secure: bool = False
    # the command's Ctrl-C, checked before each start and in each wait of start()
    interrupt: Interrupt | None = None

    def __post_init__(self) -> None:
        self.run_dir = Path(self.run_dir)
        if self.cfg.zenoh.security != "none" and not self.secure:
            # the agents would get this run's tcp/ endpoints and refuse them, one by one
            raise ConfigError(
                "zenoh.security", "", f"is {self.cfg.zenoh.security!r}, but a local run makes "
                "its own endpoints on loopback, which the agents would refuse; run it with "
                "--secure (a CA, certificates and the ACL made for the run), or set security "
                "= 'none' for an open one"
            )
        self.security: SecureRun | None = None
        if self.layout is None:
            ids, cores = self.cfg.robot_ids, machine_cores()
            alone = set(self.extra_agent_args)
            layout = plan_layout(ids, cores, alone=alone, rt_refusal=None)
            if layout.grouped:  # only then is real-time scheduling wanted: ask
                refusal = realtime_refusal(AGENT_RT_PRIORITY, "real-time priorities",
                                           "fleet demo")
                layout = plan_layout(ids, cores, alone=alone, rt_refusal=refusal)
            self.layout = layout
        placed = sorted(r for g in self.layout.groups for r in g)
        if placed != sorted(self.cfg.robot_ids):
            raise FleetError(
                f"layout: its groups hold {', '.join(placed)}; give every robot of the "
                f"config ({', '.join(self.cfg.robot_ids)}) once"
            )
        self.config_path = self.run_dir / "fleet.toml"
        self.devices_path = self.run_dir / "devices.json"
        # the emulator's fault hooks (python -m sim_hw.emulator_control --control-file)
        self.emulator_control_path = self.run_dir / "emulator_control.json"
        self.truth_path = self.run_dir / "truth.jsonl"
        self.netem_spec_path = self.run_dir / "netem_spec.json"
        self.netem_path = self.run_dir / "netem.json"
        self.zenoh_path = self.run_dir / "zenoh.json5"
        self.endpoints_path = self.run_dir / "endpoints.json"
        self.log_dir = self.run_dir / "logs"
        self.mcap_path = self.run_dir / "run.mcap"
        self.agent_log_dir = self.run_dir / "agents"
        self.links = plan_links(self.cfg)
        self.ports: dict[str, int] = {}
        self.connect: dict[str, list[str]] = {}
        self.devices: dict[str, dict[str, str]] = {}
        self._children: list[_Child] = []
        self._agents: dict[str, _Child] = {}  # robot id -> its agent's process
        self._stopped = False

    # -- lifecycle ---------------------------------------------------------------------

    def start(self) -> Self:
        """Start everything; on any failure, stop what was started and raise FleetError."""
        try:
            self._start()
        except BaseException:
            self.stop()
            raise
        return self

    def _start(self) -> None:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.log_dir.mkdir(exist_ok=True)
        # A reused run directory: files of the last run must not pass for this one's.
        for stale in (self.devices_path, self.netem_path, self.endpoints_path, self.truth_path,
                      self.mcap_path, *self.agent_log_dir.glob("*.mcap")):
            stale.unlink(missing_ok=True)
        for link in self.log_dir.glob("agent-*.log"):
            if link.is_symlink():  # a grouped run's: this run's own log must not go there
                link.unlink()
        if self.secure:
            from fleet.ops.secure_run import secure_fleet

            self.cfg, self.security = secure_fleet(self.cfg, self.run_dir)
            self.progress(
                f"secured: TLS with a fleet CA made for this run, a certificate for each of "
                f"{len(self.cfg.robot_ids)} robots and operator {self.security.operator!r}, "
                f"and the generated ACL, in {self.security.directory}; while it runs, tools "
                f"join as {self.security.operator!r} with --config {self.config_path} "
                f"--endpoints {self.endpoints_path}"
            )
        self.config_path.write_text(to_toml(self.cfg), encoding="utf-8")
        self.zenoh_path.write_text(json.dumps(_ZENOH_FILE, indent=2) + "\n", encoding="utf-8")
        layout = self.agent_layout
        if layout.note:
            self.progress(f"real-time priorities off, so the loops may run late: {layout.note}")
        self.progress("starting the emulator")
        self._spawn(
            "emulate",
            _fleet_cmd(
                "emulate",
                "--config",
                str(self.config_path),
                "--devices-json",
                str(self.devices_path),
                "--truth",
                str(self.truth_path),
                "--seed",
                str(self.seed),
                "--control-file",
                str(self.emulator_control_path),
                *(("--rt-priority", str(layout.emulator_rt)) if layout.emulator_rt else ()),
            ),
        )
        self.ports = {}
        for rid in self.cfg.robot_ids:
            self.ports[rid] = listen_port(self.ports.values())
        spec = {
            "seed": self.seed,
            "links": {
                p.name: {
                    "target": [LOCALHOST, self.ports[p.server]],
                    "forward": {"delay_ms": p.to_server_s * 1e3},
                    "backward": {"delay_ms": p.to_client_s * 1e3},
                }
                for p in self.links
                if not p.direct
            },
        }
        self.netem_spec_path.write_text(json.dumps(spec, indent=2) + "\n", encoding="utf-8")
        self.progress("starting the netem proxies")
        self._spawn(
            "netem",
            [
                sys.executable,
                "-m",
                "sim_hw.netem_serve",
                "--spec",
                str(self.netem_spec_path),
                "--ready",
                str(self.netem_path),
            ],
        )
        self.devices = self._wait_json(self.devices_path, "emulate")
        proxies: dict[str, str] = self._wait_json(self.netem_path, "netem")["links"]
        self.connect = {rid: [] for rid in self.cfg.robot_ids}
        for p in self.links:
            endpoint = (
                self.endpoint(p.server) if p.direct else self._over_proxy(proxies[p.name])
            )
            self.connect[p.client].append(endpoint)
        self.progress(f"starting {layout.describe()}")
        for group in layout.groups:
            if len(group) == 1:
                self._spawn_agent(group[0])
            else:
                self._spawn_group(group, layout.agent_rt)
        if self.record:
            self.progress(f"recording into {self.mcap_path}")
            args = [
                "record", "--config", str(self.config_path), "-o", str(self.mcap_path),
                "--keep-existing", "-c", str(self.zenoh_path),
                "-l", f"{self.protocol}/{LOCALHOST}:0",
                "--no-multicast-scouting", "--no-gossip-scouting",
            ]
            for rid in self.cfg.robot_ids:
                args += ["-e", self.endpoint(rid)]
            self._spawn("record", _fleet_cmd(*args))

    def _spawn_agent(self, rid: str) -> None:
        """One robot's own ``fleet agent`` process, as it always was."""
        args = [
            "agent",
            "--config",
            str(self.config_path),
            "--robot",
            rid,
            "--motor",
            self.devices[rid]["motor"],
            "--uwb",
            self.devices[rid]["uwb"],
            "-c",
            str(self.zenoh_path),
            "-l",
            self.endpoint(rid),
            "--no-multicast-scouting",
            "--no-gossip-scouting",
            *self.agent_args,
            *self.extra_agent_args.get(rid, ()),
        ]
        if self.record:
            args += ["--log", str(self.agent_log(rid))]
        for endpoint in self.connect[rid]:
            args += ["-e", endpoint]
        self._agents[rid] = self._spawn(group_name((rid,)), _fleet_cmd(*args))

    def _spawn_group(self, group: Sequence[str], rt_priority: int) -> None:
        """One ``fleet agent --robot a,b,c`` process for ``group``: the same devices,
        ports and proxies per robot as a process each would have (``ID=`` flags)."""
        args = [
            "agent",
            "--config",
            str(self.config_path),
            "--robot",
            ",".join(group),
            "--devices-json",
            str(self.devices_path),
            "-c",
            str(self.zenoh_path),
            "--no-multicast-scouting",
            "--no-gossip-scouting",
        ]
        if rt_priority:
            args += ["--rt-priority", str(rt_priority)]  # agent_args may override it
        args += self.agent_args
        for rid in group:
            args += ["-l", f"{rid}={self.endpoint(rid)}"]
            args += [a for endpoint in self.connect[rid] for a in ("-e", f"{rid}={endpoint}")]
            if self.record:
                args += ["--log", f"{rid}={self.agent_log(rid)}"]
        name = group_name(group)
        child = self._spawn(name, _fleet_cmd(*args))
        for rid in group:
            self._agents[rid] = child
            # logs/agent-<id>.log still finds the robot's lines (tagged [<id>])
            link = self.log_dir / f"agent-{rid}.log"
            link.unlink(missing_ok=True)
            link.symlink_to(child.log_path.name)

    @property
    def agent_layout(self) -> AgentLayout:
        """The agents' processes and priorities (the ``layout`` given or planned)."""
        assert self.layout is not None  # set by __post_init__
        return self.layout

    def agent_process(self, robot_id: str) -> str:
        """The name of the process that runs robot ``robot_id``'s agent (``agent-r2``,
        or its group's ``agent-r1+r2+r3+r4``)."""
        for group in self.agent_layout.groups:
            if robot_id in group:
                return group_name(group)
        raise FleetError(f"no robot {robot_id!r} in this fleet; there are "
                         f"{', '.join(self.cfg.robot_ids)}")

    @property
    def started(self) -> bool:
        """Whether any child was started."""
        return bool(self._children)

    def agent_log(self, robot_id: str) -> Path:
        """Where robot ``robot_id``'s agent logs its ticks (with ``record``)."""
        return self.agent_log_dir / f"{robot_id}.mcap"

    @property
    def protocol(self) -> str:
        """The Zenoh protocol of every endpoint of the run: ``tls`` when secured."""
        return "tls" if self.secure else "tcp"

    def endpoint(self, robot_id: str) -> str:
        """The Zenoh endpoint robot ``robot_id``'s agent listens on."""
        return f"{self.protocol}/{LOCALHOST}:{self.ports[robot_id]}"

    def _over_proxy(self, proxy: str) -> str:
        """A netem proxy's endpoint (``tcp/HOST:PORT``, the socket it listens on) in the
        run's protocol: under TLS the session's handshake goes through the proxy to the
        agent behind it, which holds the certificate."""
        proto, _, address = proxy.partition("/")
        if proto != "tcp":
            raise FleetError(f"netem gave {proxy!r}; its proxies forward TCP (tcp/HOST:PORT)")
        return f"{self.protocol}/{address}"

    def tool_zenoh_config(self) -> zenoh.Config:
        """A session for a tool of this run (the demo's observer, a test's probe): a
        peer on loopback that connects to every agent directly, scouting off; when
        secured, over TLS as the run's operator under the ACL. Call after :meth:`start`."""
        from fleet.net.bus import isolated_config, zenoh_config

        listen = f"{self.protocol}/{LOCALHOST}:0"
        agents = [self.endpoint(r) for r in self.cfg.robot_ids]
        if self.security is None:
            return isolated_config([listen], agents)
        return zenoh_config(self.cfg.zenoh, listen=(listen,), connect=tuple(agents),
                            multicast_scouting=False, gossip_scouting=False, fleet=self.cfg,
                            identity=self.security.operator)

    def write_endpoints(self) -> Path:
        """Write ``endpoints.json`` (DESIGN.md: a run's files) and return its path."""
        robots = {r: self.endpoint(r) for r in self.ports}
        write_json_atomic(self.endpoints_path, {"robots": robots})
        return self.endpoints_path

    def dead(self) -> list[str]:
        """Names of children that exited (an agent that crashed, say)."""
        return [c.name for c in self._children if c.proc.poll() is not None]

    def tail(self, name: str, lines: int = 5) -> str:
        """The last lines of a child's log, for error messages."""
        with contextlib.suppress(FleetError, OSError):
            text = self._child(name).log_path.read_text(encoding="utf-8", errors="replace")
            return "\n".join(text.strip().splitlines()[-lines:])
        return ""

    def stop(self) -> dict[str, int | None]:
        """Stop every child (agents, then the emulator, then netem); their exit codes."""
        codes: dict[str, int | None] = {}
        if self._stopped:
            return codes
        self._stopped = True
        agents = [c for c in self._children if c.name.startswith("agent-")]
        others = [c for c in self._children if not c.name.startswith("agent-")]
        emulate = [c for c in others if c.name == "emulate"]
        rest = [c for c in others if c.name != "emulate"]
        for group in (agents, emulate, rest):
            for c in group:
                if c.proc.poll() is None:
                    # SIGTERM, which every child handles as it does Ctrl-C (e-stop,
                    # files finished, exit 0): a child still importing, before its
                    # handler is installed, then ends silently, where SIGINT would leave
                    # a KeyboardInterrupt traceback in its log.
                    with contextlib.suppress(ProcessLookupError):
                        c.proc.send_signal(signal.SIGTERM)
            deadline = time.monotonic() + STOP_TIMEOUT_S
            for c in group:
                try:
                    c.proc.wait(max(0.1, deadline - time.monotonic()))
                except subprocess.TimeoutExpired:
                    log.warning("%s did not stop in %.0f s: killed", c.name, STOP_TIMEOUT_S)
                    c.proc.kill()
                    c.proc.wait()
                codes[c.name] = c.proc.returncode
                c.log_file.close()
        # A group's status is each of its robots' (the demo's summary reads agent-<id>).
        for rid, child in self._agents.items():
            if child.name in codes:
                codes.setdefault(f"agent-{rid}", codes[child.name])
        return codes

    def __enter__(self) -> Self:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()

    @property
    def pids(self) -> list[int]:
        return [c.proc.pid for c in self._children]

    def names(self) -> list[str]:
        """The children's names: ``emulate``, ``netem``, ``agent-<id>`` (a group's
        ``agent-<id>+<id>...``), ``record``."""
        return [c.name for c in self._children]

    def kill(self, name: str, sig: int = signal.SIGKILL, timeout_s: float = STOP_TIMEOUT_S,
             ) -> int | None:
        """Send ``sig`` to child ``name`` (a fault: SIGKILL by default) and wait for it
        to exit; its exit status (negative: the signal), None if it did not exit."""
        c = self._child(name)
        with contextlib.suppress(ProcessLookupError):
            c.proc.send_signal(sig)
        try:
            return c.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            return None

    def restart(self, name: str, extra_args: Sequence[str] = ()) -> None:
        """Start child ``name`` again with its command line (plus ``extra_args``), as a
        supervisor would after a crash; it must have exited. Its log goes on in the same
        file. Call it from a thread that lives as long as the fleet (the main thread):
        the child's ``PR_SET_PDEATHSIG`` fires when the *thread* that started it ends.
        ``agent-<id>`` of a grouped robot names its group's process (all its robots)."""
        c = self._child(name)
        if c.proc.poll() is None:
            raise FleetError(f"{c.name} is still running; kill it first")
        c.log_file.close()
        self._children.remove(c)
        child = self._spawn(c.name, [*c.cmd, *extra_args], append=True)
        for rid, old in list(self._agents.items()):
            if old is c:
                self._agents[rid] = child

    def pid(self, name: str) -> int:
        return self._child(name).proc.pid

    def _child(self, name: str) -> _Child:
        for c in self._children:
            if c.name == name:
                return c
        # agent-<id> of a robot whose agent runs in a group: the group's process
        grouped = self._agents.get(name.removeprefix("agent-"))
        if name.startswith("agent-") and grouped is not None and grouped in self._children:
            return grouped
        raise FleetError(f"no process {name!r} in this fleet; there are {', '.join(self.names())}")

    # -- helpers -----------------------------------------------------------------------

    def _check_interrupt(self) -> None:
        if self.interrupt is not None and not self._stopped:
            self.interrupt.check()

    def _spawn(self, name: str, cmd: list[str], *, append: bool = False) -> _Child:
        self._check_interrupt()
        log_path = self.log_dir / f"{name}.log"
        log_file = open(log_path, "ab" if append else "wb")  # noqa: SIM115  # closed in stop()
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        proc = subprocess.Popen(
            cmd,
            stdin=subprocess.DEVNULL,
            stdout=log_file,
            stderr=subprocess.STDOUT,
            env=env,
            # Own session: a Ctrl-C in the terminal reaches the demo alone, which then
            # stops the children in order.
            start_new_session=True,
            preexec_fn=die_with_parent,  # only a prctl call, no locks taken
        )
        child = _Child(name, proc, log_path, log_file, cmd)
        self._children.append(child)
        return child

    def _wait_json(self, path: Path, name: str) -> Any:
        deadline = time.monotonic() + _START_TIMEOUT_S
        while time.monotonic() < deadline:
            self._check_interrupt()
            if path.exists():
                with contextlib.suppress(ValueError, OSError):
                    return json.loads(path.read_text(encoding="utf-8"))
            for c in self._children:
                if c.name == name and c.proc.poll() is not None:
                    raise FleetError(
                        f"{name} exited with status {c.proc.returncode} while starting: "
                        f"{self.tail(name, 1) or 'see ' + str(c.log_path)}"
                    )
            time.sleep(0.05)
        raise FleetError(
            f"{name} did not start within {_START_TIMEOUT_S:.0f} s; see {self.log_dir}"
        )


def write_json_atomic(path: Path, obj: Mapping[str, Any]) -> None:
    """Write ``obj`` as JSON so that readers see no file or all of it (temp file, rename)."""
    tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
    try:
        tmp.write_text(json.dumps(obj, indent=2) + "\n", encoding="utf-8")
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
