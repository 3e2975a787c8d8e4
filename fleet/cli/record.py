"""``fleet record`` and ``fleet replay``: recording a running fleet into MCAP and playing,
summarizing or checking a recording, with many flags of their own (in the manner of
``ros2 bag record`` / ``ros2 bag play``); the work is in
:mod:`fleet.recording.recorder`, :mod:`fleet.recording.replay`,
:mod:`fleet.recording.replay_check` and :mod:`fleet.recording.run_summary`.
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import threading
import time
from pathlib import Path
from typing import Any

from fleet.cli.common import (
    EXIT_OK,
    EXIT_UNSTABLE,
    add_zenoh_flags,
    check_output,
    console,
    load,
    non_negative,
    positive,
    read_endpoints,
    stop_on_signals,
    zenoh_from_args,
)
from fleet.errors import ConfigError, FleetError

__all__ = ["add_parsers", "cmd_record", "cmd_replay", "parse_size"]

_SIZE = re.compile(r"^\s*(\d+(?:\.\d+)?)\s*([kmgt]?)i?b?\s*$", re.IGNORECASE)
_UNITS = {"": 1, "k": 1 << 10, "m": 1 << 20, "g": 1 << 30, "t": 1 << 40}


def parse_size(text: str) -> int:
    """Bytes from ``4096``, ``512K``, ``100M``, ``2G`` (powers of 1024)."""
    m = _SIZE.match(text)
    if not m:
        raise argparse.ArgumentTypeError(f"{text!r} is not a size; give bytes, e.g. 100M or 2G")
    value = int(float(m.group(1)) * _UNITS[m.group(2).lower()])
    if value <= 0:
        raise argparse.ArgumentTypeError(f"{text!r} must be more than 0 bytes")
    return value


def add_parsers(sub: Any) -> None:
    rec = sub.add_parser(
        "record",
        help="record everything the fleet says into MCAP (Foxglove opens it)",
        description="Join a running fleet (the [zenoh] section, the Zenoh flags, or "
        "--endpoints) and record every message under the fleet prefix, or the key "
        "expressions given, into MCAP: per key a json channel with a jsonschema schema "
        "(for Foxglove's plots) and a msgpack channel of the exact wire bytes (for "
        "fleet replay), /poses (foxglove.PosesInFrame) and /tf (foxglove.FrameTransforms) "
        "of every robot at 10 Hz, /alive for liveliness; the fleet config, gains, "
        "Laplacian and the measured delays as metadata. Chunks are closed every second, "
        "so a killed recorder loses at most the last second. Runs until Ctrl-C or "
        "SIGTERM (exit 0) or for --duration seconds; prints what it wrote and the "
        "messages it dropped. The fleet.toml is optional: a recorder joins a fleet, and "
        "with --endpoints (a demo's endpoints.json: the robots and their agents) and/or "
        "--prefix it records without one, leaving out the metadata only the file has "
        "(config, gains, Laplacian, offsets). The output is checked before anything "
        "starts (exit 2 if it cannot be created; 1 if writing fails later, e.g. a full "
        "disk).",
    )
    fleet_from = rec.add_mutually_exclusive_group()
    fleet_from.add_argument("--config", "-C", metavar="F",
                            help="fleet.toml: its prefix, [zenoh] section and metadata "
                            "(optional with --endpoints or --prefix)")
    fleet_from.add_argument("--prefix", metavar="PREFIX",
                            help="without a fleet.toml: the fleet's key prefix ([fleet] "
                            "prefix, or fleet/<name>); with --endpoints alone, every key "
                            "the agents carry is recorded")
    rec.add_argument("keys", nargs="*", metavar="KEYEXPR",
                     help="Zenoh key expressions to record, under the fleet prefix "
                     "(default: <prefix>/**, or ** with --endpoints and no prefix)")
    rec.add_argument("-o", "--output", metavar="FILE",
                     help="the MCAP file (default: run-<date-time>.mcap); split files "
                     "are FILE_1.mcap, FILE_2.mcap, ...")
    rec.add_argument("--regex", metavar="RE", help="record only keys matching RE")
    rec.add_argument("--exclude-regex", metavar="RE", help="do not record keys matching RE")
    rec.add_argument("--duration", type=positive(float), metavar="SECONDS",
                     help="stop after this long (default: until Ctrl-C)")
    rec.add_argument("--max-duration", type=positive(float), metavar="SECONDS",
                     help="start a new file every SECONDS (ros2 bag's --max-bag-duration)")
    rec.add_argument("--max-size", type=parse_size, metavar="BYTES",
                     help="start a new file when one reaches BYTES, e.g. 500M "
                     "(ros2 bag's --max-bag-size)")
    rec.add_argument("--compression", choices=["zstd", "lz4", "none"], default="zstd",
                     help="chunk compression (default zstd)")
    exists = rec.add_mutually_exclusive_group()
    exists.add_argument("--overwrite", action="store_true", help="replace an existing FILE")
    exists.add_argument("--keep-existing", action="store_true",
                        help="if FILE exists, record into the first free FILE_N.mcap instead "
                        "(a recorder restarted by a supervisor goes on in a new file)")
    rec.add_argument("--json", action="store_true",
                     help="print what was recorded as one JSON object on stdout")
    add_zenoh_flags(rec, tool=True)
    rec.set_defaults(func=cmd_record)

    rp = sub.add_parser(
        "replay",
        help="publish a recording again with its timing, summarize it, or --check a "
        "controller against an agent log",
        description="Three uses. (1) fleet replay run.mcap: publish the recorded messages "
        "(the exact wire bytes) again on their Zenoh keys with their original timing, so "
        "fleet monitor, fleet record or an agent consume them as if live. (2) fleet replay "
        "--summary run.mcap [--plot out.png]: duration, robots, message counts, rates and "
        "gaps per channel, convergence time and final formation error. (3) fleet replay "
        "--check agents/r1.mcap: re-run the robot's controller on the inputs its agent "
        "logged (fleet agent --log) and compare every output with the logged one, bit for "
        "bit; exit 3 with the first divergent tick when they differ. Flags that ros2 bag "
        "play spells -e/-l/-m are long-only here, since Zenoh's flags use them.",
    )
    rp.add_argument("file", metavar="FILE", help="an MCAP file from fleet record, fleet demo "
                    "or fleet agent --log")
    mode = rp.add_mutually_exclusive_group()
    mode.add_argument("--check", action="store_true",
                      help="re-run the controller of an agent log and compare its outputs")
    mode.add_argument("--summary", action="store_true",
                      help="print what the recording holds instead of publishing it")
    rp.add_argument("--config", "-C", metavar="F",
                    help="--check: run with this fleet.toml's gains and limits instead of "
                    "the logged ones; publishing: its [zenoh] section")
    rp.add_argument("--plot", metavar="PNG", help="draw the recorded run (paths, x(t), v(t))")
    rp.add_argument("-r", "--rate", type=positive(float), default=1.0, metavar="FACTOR",
                    help="time scale, e.g. 10 for ten times faster (default 1)")
    rp.add_argument("--loop", action="store_true", help="start again at the end")
    rp.add_argument("--start-offset", type=non_negative, default=0.0, metavar="SECONDS",
                    help="skip the first SECONDS of the recording")
    rp.add_argument("-p", "--start-paused", action="store_true",
                    help="start paused; Enter on the terminal toggles pause")
    rp.add_argument("--topics", nargs="+", default=[], metavar="KEY",
                    help="publish only these keys")
    rp.add_argument("--regex", metavar="RE", help="publish only keys matching RE")
    rp.add_argument("--exclude-regex", metavar="RE", help="do not publish keys matching RE")
    rp.add_argument("--wait-for-subscribers", type=non_negative, default=2.0,
                    metavar="SECONDS",
                    help="before starting, wait up to SECONDS until every key has a "
                    "subscriber (default 2; 0 starts at once)")
    rp.add_argument("--json", action="store_true",
                    help="print the result (check report, summary, replay counts) as JSON")
    add_zenoh_flags(rp)
    rp.set_defaults(func=cmd_replay)


def cmd_record(args: argparse.Namespace) -> int:
    import datetime

    from fleet.recording.recorder import Recorder

    cfg = load(args) if args.config else None
    prefix, robots = _fleet_without_config(args) if cfg is None else (None, ())
    if args.output is None:
        stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
        args.output = f"run-{stamp}.mcap"
    out = Path(args.output)
    if out.is_dir():
        raise ConfigError("-o/--output", str(out), "is a directory; give a file name ending "
                          "in .mcap")
    if out.exists() and args.keep_existing:
        from fleet.recording.recorder import free_split

        out = free_split(out)
    elif out.exists() and not args.overwrite:
        raise ConfigError("-o/--output", str(out), "exists; choose another name, or add "
                          "--overwrite or --keep-existing")
    # before the Zenoh session: an unwritable path is a typo to fix now, not a recorder
    # that joins the fleet and then fails
    check_output(out, "-o/--output")
    zconf = zenoh_from_args(args, cfg)
    recorder = Recorder(
        cfg,
        zconf,
        out,
        prefix=prefix,
        robots=robots,
        keys=args.keys,
        regex=args.regex,
        exclude=args.exclude_regex,
        compression=args.compression,
        max_bytes=args.max_size,
        max_duration_s=args.max_duration,
    )
    err = console(stderr=True)
    started = time.monotonic()
    with stop_on_signals() as stop:
        recorder.start()
        err.print(f"[dim]fleet record:[/] recording {', '.join(recorder.keys)} into {out}",
                  highlight=False)
        status = err.status("recording", spinner="dots") if err.is_terminal else None
        if status is not None:
            status.start()
        try:
            while not stop.is_set() and not recorder.failed:
                elapsed = time.monotonic() - started
                if args.duration is not None and elapsed >= args.duration:
                    break
                if status is not None:
                    st = recorder.stats
                    status.update(f"recording {elapsed:6.1f} s: {st.received} messages, "
                                  f"{st.drops} dropped, file {len(st.files)}")
                stop.wait(0.25)
        finally:
            if status is not None:
                status.stop()
        stats = recorder.stop()
    summary = {**stats.as_dict(), "duration_s": round(time.monotonic() - started, 2),
               "per_key": dict(sorted(stats.per_key.items()))}
    err.print(
        f"fleet record: {stats.received} messages from {len(stats.per_key)} keys in "
        f"{summary['duration_s']:.1f} s into {', '.join(stats.files)}; "
        f"{stats.drops} dropped" + (f", {stats.undecoded} not msgpack (kept raw)"
                                    if stats.undecoded else ""),
        highlight=False,
    )
    if args.json:
        print(json.dumps(summary))
    return EXIT_OK


def _fleet_without_config(args: argparse.Namespace) -> tuple[str | None, tuple[str, ...]]:
    """The prefix (``--prefix``, else None: every key) and the robot ids (from
    ``--endpoints``) of a recording without a fleet.toml; ConfigError if neither flag
    says which fleet to join."""
    if not args.prefix and not args.endpoints:
        raise ConfigError(
            "--config/-C", "", "missing; give the fleet.toml, or record without one with "
            "--endpoints FILE (a demo's endpoints.json) or --prefix PREFIX (and the Zenoh flags)"
        )
    prefix: str | None = None
    if args.prefix:
        from fleet.config import FleetSection
        from fleet.config.translate import validate

        try:
            prefix = validate(FleetSection, {"prefix": args.prefix}, "--prefix").key_prefix
        except ConfigError as exc:
            raise ConfigError("--prefix", "", exc.reason) from None
    robots = tuple(read_endpoints(args.endpoints)) if args.endpoints else ()
    return prefix, robots


def cmd_replay(args: argparse.Namespace) -> int:
    if args.check:
        return _replay_check(args)
    if args.summary or args.plot:
        return _replay_summary(args)
    return _replay_publish(args)


def _fmt(value: object) -> str:
    if isinstance(value, float):
        return repr(value)
    if isinstance(value, list):
        return "[" + ", ".join(_fmt(v) for v in value) + "]"
    return json.dumps(value)


def _replay_check(args: argparse.Namespace) -> int:
    from fleet.recording.replay_check import check_log

    cfg = load(args) if args.config else None
    report = check_log(args.file, cfg, config_name=args.config or "")
    if args.json:
        print(json.dumps(report.as_dict()))
    err = console(stderr=True)
    if report.ticks == 0:
        raise FleetError(f"{args.file}: no complete tick to check")
    where = f"{report.robot}, {report.ticks} ticks, config: {report.config}"
    if report.identical:
        err.print(f"fleet replay --check: [green]identical[/]: every output of {where} "
                  "is the logged one, bit for bit", highlight=False)
    else:
        first = report.first or {}
        err.print(f"fleet replay --check: [red]diverged[/] ({where}): {report.divergent} "
                  f"ticks differ; the first is tick {first.get('tick')} at "
                  f"{first.get('t_s', 0.0):.3f} s", highlight=False)
        from rich.table import Table

        t = Table(title=f"tick {first.get('tick')}: logged against replayed")
        for col in ("field", "logged", "replayed", "max deviation over the run"):
            t.add_column(col, overflow="fold")
        for name, (logged, replayed) in (first.get("fields") or {}).items():
            dev = report.max_deviation.get(name)
            t.add_row(name, _fmt(logged), _fmt(replayed), "" if dev is None else f"{dev:.3g}")
        err.print(t)
    if not report.complete:
        err.print(f"[yellow]note:[/] {report.note}", highlight=False)
    return EXIT_OK if report.identical else EXIT_UNSTABLE


def _replay_summary(args: argparse.Namespace) -> int:
    from fleet.recording.run_summary import plot_recording, render_summary, scan_recording

    scan = scan_recording(args.file)
    summary = scan.summary()
    if args.plot:
        plot_recording(scan, args.plot)
        summary["plot"] = str(args.plot)
    if args.json:
        print(json.dumps(summary))
    elif args.summary:
        console().print(render_summary(summary))
    if args.plot:
        console(stderr=True).print(f"fleet replay: plot written to {args.plot}",
                                   highlight=False)
    return EXIT_OK


def _replay_zenoh(args: argparse.Namespace, metadata: dict[str, dict[str, str]]) -> Any:
    """The session config: --config's [zenoh], else the recording's own fleet.toml's,
    else Zenoh's defaults; then the Zenoh flags."""
    from fleet.config import FleetConfig, parse_config

    cfg: FleetConfig | None = None
    if args.config:
        cfg = load(args)
    else:
        toml = metadata.get("fleet", {}).get("config_toml")
        if toml:
            try:
                cfg = parse_config(toml, f"{args.file} (its fleet metadata)")
            except ConfigError:
                cfg = None
    if cfg is None:
        cfg = parse_config('[[robots]]\nid = "replay"\n', "fleet replay")
    return zenoh_from_args(args, cfg)


def _replay_publish(args: argparse.Namespace) -> int:
    from fleet.recording.replay import Replayer, inspect_recording

    info = inspect_recording(args.file)
    zconf = _replay_zenoh(args, info.metadata)
    replayer = Replayer(
        args.file, zconf, rate=args.rate, loop=args.loop, start_offset_s=args.start_offset,
        start_paused=args.start_paused, topics=args.topics, regex=args.regex,
        exclude=args.exclude_regex, wait_for_subscribers_s=args.wait_for_subscribers,
        info=info,
    )
    err = console(stderr=True)
    if args.start_paused or sys.stdin.isatty():
        def keys() -> None:
            # Enter toggles pause (ros2 bag play uses the space bar; a line is what a
            # terminal in its normal mode hands over)
            for _ in sys.stdin:
                paused = replayer.toggle_pause()
                err.print("paused" if paused else "playing", highlight=False)
        threading.Thread(target=keys, name="replay-keys", daemon=True).start()
    status = err.status("replaying", spinner="dots") if err.is_terminal else None
    if status is not None:
        status.start()

    def progress(pos: float, total: float) -> None:
        if status is not None:
            status.update(f"replaying {pos:7.1f} / {total:.1f} s"
                          + (" (paused, Enter to play)" if replayer.paused else ""))

    with stop_on_signals() as stop:
        try:
            if args.start_paused:
                err.print("fleet replay: paused; press Enter to play", highlight=False)
            stats = replayer.run(stop, progress=progress)
        finally:
            if status is not None:
                status.stop()
    err.print(
        f"fleet replay: {stats.messages} messages on {len(stats.per_key)} keys in "
        f"{stats.duration_s:.1f} s"
        + ("" if stats.error_p99_ms is None else
           f"; timing error p99 {stats.error_p99_ms:.2f} ms, max {stats.error_max_ms:.2f} ms")
        + (" (the file ends early: replayed its readable part)" if stats.truncated else ""),
        highlight=False,
    )
    if args.json:
        print(json.dumps(stats.as_dict()))
    return EXIT_OK
