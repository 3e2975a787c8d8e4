"""``fleet analyze`` and ``fleet sim``: a fleet.toml judged offline, by the stability
analysis (:mod:`fleet.analysis.analyze`, gains from :mod:`fleet.analysis.gain_design`)
and by simulation (:mod:`fleet.analysis.sim`); the reports are drawn by
:mod:`fleet.report.render`.

The gain search's helpers (:func:`peak_speed_sim`, :func:`suggestion_json`) are here
and ``fleet ping`` (:mod:`fleet.cli.ops`) uses them too.
"""

from __future__ import annotations

import argparse
from contextlib import nullcontext
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

from fleet.cli.common import (
    EXIT_OK,
    EXIT_UNSTABLE,
    add_config,
    check_output,
    console,
    emit_json,
    load,
    non_negative,
    positive,
)
from fleet.errors import ConfigError

if TYPE_CHECKING:
    from fleet.analysis.gain_design import Suggestion
    from fleet.config import FleetConfig

__all__ = ["add_parsers", "cmd_analyze", "cmd_sim", "peak_speed_sim", "suggestion_json"]


def add_parsers(sub: Any) -> None:
    """Register ``analyze`` and ``sim`` on ``sub``, the ``fleet`` parser's subparsers."""
    _add_analyze(sub)
    _add_sim(sub)


def _add_analyze(sub: Any) -> None:
    an = sub.add_parser(
        "analyze",
        help="eigenvalues, Lemma 2, the paper's bound, exact margins, verdict for the delays",
        description="Stability analysis of a fleet.toml: Laplacian eigenvalues, Lemma 2 "
        "(paper and corrected), Theorem 1/2 as printed, the exact uniform-delay margin "
        "and the exact verdict for the configured per-link delays, worst case over "
        "zeta in [noise_floor, noise_bound]: for the loop as built ([plant]: the sampled "
        "controller, the velocity command, the wheels' lag, the estimator, the wait for "
        "each tick; worst over tick phases), with the paper's continuous model beside it. "
        "Exit 3 when the delays are not stable.",
    )
    add_config(an)
    an.add_argument("--self-delay", choices=["matched", "none"], help="override [fleet] self_delay")
    an.add_argument(
        "--plant",
        choices=["as-built", "ideal"],
        default="as-built",
        help="the model the verdict and the exit status follow: the loop as built "
        "(default) or the paper's continuous double integrator",
    )
    an.add_argument(
        "--suggest",
        action="store_true",
        help="also search gains (k1, k2) with a larger margin, on the model --plant names",
    )
    an.add_argument(
        "--write",
        metavar="F",
        help="--suggest: write the fleet file with the suggested gains to F (a new file: "
        "the --config file itself is refused); nothing is written when no gains are "
        "better",
    )
    an.add_argument(
        "--min-decay",
        type=positive(float),
        metavar="RATE",
        help="--suggest: slowest acceptable convergence rate (1/s); default: the "
        "configured gains' own rate",
    )
    an.add_argument(
        "--max-speed",
        type=positive(float),
        metavar="V",
        help="--suggest: peak robot speed allowed in the transient (m/s; default: "
        "[safety] max_speed, the agents' own limit)",
    )
    an.set_defaults(func=cmd_analyze)


def _add_sim(sub: Any) -> None:
    sm = sub.add_parser(
        "sim",
        help="simulate the loop as built (or, --ideal, the paper's system (14))",
        description="Simulate the fleet's consensus with per-link delays, formation "
        "offsets and noise. By default the loop as built, the one fleet analyze judges: "
        "each robot's controller ticking at [fleet] rate_hz at its own phase, the States "
        "used at the receiver's next tick, the agents' own controller with its "
        "velocity command and [safety] max_speed/max_accel, the wheels' dead time and "
        "lag, the Kalman filter on encoder velocity and 10 Hz UWB ([plant]). --ideal: "
        "the paper's continuous system (14) (method of steps). Exit 3 when it does not "
        "converge.",
    )
    add_config(sm)
    sm.add_argument("--duration", type=positive(float), default=30.0, help="seconds (default 30)")
    sm.add_argument(
        "--ideal",
        action="store_true",
        help="simulate the paper's continuous system (14) instead of the loop as built",
    )
    sm.add_argument(
        "--phases",
        choices=["staggered", "synchronous", "random"],
        default="staggered",
        help="as built: the robots' tick phases: evenly staggered over the period (as the "
        "agents of one process run; default), all together, or random (seeded by --seed: "
        "agents in processes of their own)",
    )
    sm.add_argument(
        "--estimator",
        choices=["config", "exact"],
        default="config",
        help="as built: each robot's estimate: its [plant] estimator (the agent's Kalman "
        "filter unless \"exact\"; default) or its true state for every robot",
    )
    sm.add_argument(
        "--dt", type=positive(float), default=1e-3,
        help="--ideal: integration step, s (default 0.001); the loop as built is exact "
        "between its events",
    )
    sm.add_argument(
        "--noise",
        choices=["none", "constant", "uniform", "gaussian"],
        default="none",
        help="none: zeta = 1; constant: zeta = noise_bound; uniform/gaussian: random "
        "zeta(t) within [noise_floor, noise_bound]",
    )
    sm.add_argument(
        "--measurement-noise",
        type=_sigma,
        default=0.0,
        metavar="SIGMA",
        help="Gaussian position-measurement noise, metres (as built: on each UWB fix, per "
        "axis; 'uwb': the tags' own, the sigma the agent's filter assumes, 0.07)",
    )
    sm.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    sm.add_argument("--runs", type=positive(int), default=1, help="Monte-Carlo runs")
    sm.add_argument("--self-delay", choices=["matched", "none"], help="override [fleet] self_delay")
    sm.add_argument(
        "--sampled",
        action="store_true",
        help="--ideal: the digital controller at [fleet] rate_hz with zero-order hold "
        "(the loop as built always ticks at that rate)",
    )
    sm.add_argument(
        "--delay-scale",
        type=non_negative,
        default=1.0,
        metavar="S",
        help="multiply every link delay by S (explore the margin)",
    )
    sm.add_argument("--plot", metavar="PNG", help="draw x(t), v(t) per robot to this file")
    sm.set_defaults(func=cmd_sim)


def cmd_analyze(args: argparse.Namespace) -> int:
    from fleet.analysis.analyze import analyze, configured_delays_stable
    from fleet.report.render import render_analysis, render_suggestion

    cfg = load(args)
    if args.write is not None:
        _check_write(args)
    if args.self_delay:
        cfg = cfg.model_copy(
            update={"fleet": cfg.fleet.model_copy(update={"self_delay": args.self_delay})}
        )
    err = console(stderr=True)
    # The spinner only on a terminal: elsewhere it would draw nothing, and rich's Live
    # machinery is not worth importing for that.
    show = not args.json and err.is_terminal
    plant: Literal["as_built", "ideal"] = "ideal" if args.plant == "ideal" else "as_built"
    from fleet.ops.launch import machine_cores

    with err.status("analysing", spinner="dots") if show else nullcontext():
        # every core: nothing else of the fleet's runs in this command
        report = analyze(cfg, plant=plant, workers=machine_cores())
    suggestion = None
    if args.suggest and report["spanning_tree"]:
        from fleet.analysis.gain_design import suggest_gains

        with err.status("searching gains", spinner="dots") if show else nullcontext():
            suggestion = suggest_gains(
                cfg,
                min_decay=args.min_decay,
                max_speed=args.max_speed if args.max_speed is not None
                else cfg.safety.max_speed,
                peak_speed=peak_speed_sim,
                plant=plant,
                workers=machine_cores(),
            )
        report["suggested_gains"] = suggestion_json(suggestion)
        if args.write is not None:
            report["suggested_gains"]["written"] = _write_suggestion(cfg, suggestion, args.write)
    if args.json:
        emit_json(report, units=True)
    else:
        out = console()
        render_analysis(report, out, source=str(args.config))
        if suggestion is not None:
            render_suggestion(suggestion, out)
            if args.write is not None:
                written = report["suggested_gains"]["written"]
                out.print(f"wrote {written}" if written else
                          f"no better gains: {args.write} not written")
    return EXIT_OK if configured_delays_stable(report) else EXIT_UNSTABLE


def _check_write(args: argparse.Namespace) -> None:
    """``--write F``: only with --suggest, a writable new file, not the fleet file."""
    if not args.suggest:
        raise ConfigError("--write", str(args.write), "goes with --suggest; add --suggest")
    if Path(args.write).resolve() == Path(args.config).resolve():
        raise ConfigError("--write", str(args.write),
                          "is the --config file itself; give a new file name")
    check_output(args.write, "--write")


def _write_suggestion(cfg: FleetConfig, s: Suggestion, path: str) -> str | None:
    """The fleet file with the suggested gains (k3 and everything else as configured)
    written to ``path``; its path, or None when no gains were better."""
    from fleet.config import to_toml

    if s.best is None:
        return None
    Path(path).write_text(to_toml(cfg.with_gains(s.best.k1, s.best.k2)), encoding="utf-8")
    return str(path)


def peak_speed_sim(cfg: FleetConfig) -> float:
    """Largest robot speed in a 30 s transient at zeta = noise_bound (gain design)."""
    import numpy as np

    from fleet.analysis.sim import NoiseSpec, SimProblem, simulate

    noise = NoiseSpec(mode="constant", constant=cfg.fleet.noise_bound)
    res = simulate(SimProblem.from_config(cfg), duration=30.0, dt=2e-3, noise=noise, n_out=1500)
    speed = np.sqrt((res.v * res.v).sum(axis=-1))
    return float(np.nanmax(speed))


def suggestion_json(s: Suggestion) -> dict[str, Any]:
    """A gain suggestion as the ``suggested_gains`` object of the --json reports."""
    from fleet.analysis.analyze import finite_or_none

    def cand(c: Any) -> dict[str, Any] | None:
        if c is None:
            return None
        return {
            "k1": c.k1,
            "k2": c.k2,
            "delay_scale_margin": finite_or_none(c.margin),
            "ideal_delay_scale_margin": finite_or_none(c.ideal_margin)
            if c.ideal_margin is not None else finite_or_none(c.margin),
            "decay_rate": c.decay,
            "peak_speed": c.peak_speed,
        }

    return {
        "plant": s.plant,
        "current": cand(s.current),
        "best": cand(s.best),
        "margin_gain": s.margin_gain,
        "min_decay": s.min_decay,
        "max_speed": s.max_speed,
        "reason": s.reason,
    }


def cmd_sim(args: argparse.Namespace) -> int:
    from rich.progress import BarColumn, Progress, TextColumn, TimeRemainingColumn

    from fleet.analysis.sim import SimProblem, noise_from_config, simulate
    from fleet.analysis.sim.ticks import LoopSpec, robot_timings, simulate_ticks
    from fleet.analysis.topology import Topology
    from fleet.control.estimator import EstimatorParams
    from fleet.report.render import render_sim

    cfg = load(args)
    if args.sampled and not args.ideal:
        raise ConfigError("--sampled", "", "the loop as built always ticks at [fleet] "
                          "rate_hz; --sampled is the digital controller of --ideal")
    if args.plot:
        # before the simulation, which may take minutes: a typo in the path fails now
        check_output(args.plot, "--plot")
    if args.delay_scale != 1.0:
        cfg = cfg.scaled_delays(args.delay_scale)
    problem = SimProblem.from_config(cfg, self_delay=args.self_delay)
    sigma = EstimatorParams().sigma_uwb if args.measurement_noise == "uwb" \
        else float(args.measurement_noise)
    noise = noise_from_config(cfg, args.noise, sigma if args.ideal else 0.0)
    rate = cfg.fleet.rate_hz if args.sampled else None
    err = console(stderr=True)
    show = not args.json and err.is_terminal
    with Progress(
        TextColumn("simulating"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeRemainingColumn(),
        console=err,
        disable=not show,
        transient=True,
    ) as bar:
        task = bar.add_task("sim", total=1.0)
        if args.ideal:
            result = simulate(
                problem,
                duration=args.duration,
                dt=args.dt,
                noise=noise,
                runs=args.runs,
                seed=args.seed,
                sampled_rate_hz=rate,
                progress=lambda f: bar.update(task, completed=f),
            )
        else:
            result, _ = simulate_ticks(
                problem,
                LoopSpec.from_config(cfg),
                duration=args.duration,
                timing=robot_timings(problem.n, cfg.fleet.rate_hz, args.phases, args.seed),
                estimator=args.estimator,
                noise=noise,
                uwb_sigma=sigma,
                runs=args.runs,
                seed=args.seed,
                output_dt=args.duration / SIM_OUTPUTS,
                progress=lambda f: bar.update(task, completed=f),
            )
    summary = result.summary()
    summary["model"] = "ideal" if args.ideal else "as_built"
    if not args.ideal:
        # the sensors' noise is on the fixes here (the ideal model's is on every state)
        summary["measurement_sigma"] = sigma
    summary["zeta"] = _zeta_used(cfg, args.noise)
    summary["spanning_tree"] = Topology.from_config(cfg).has_spanning_tree()
    if args.plot:
        from fleet.report.plotting import plot_run

        plot_run(result, args.plot, title=f"{Path(args.config).name}: {_sim_title(args)}")
        summary["plot"] = str(args.plot)
    if args.json:
        emit_json(summary, units=True)
    else:
        render_sim(summary, console(), source=str(args.config))
    return EXIT_OK if summary["converged"] else EXIT_UNSTABLE


def _zeta_used(cfg: FleetConfig, mode: str) -> dict[str, Any]:
    """What ``--noise`` made of zeta, beside the range ``fleet analyze`` judges."""
    lo, hi = float(cfg.fleet.noise_floor), float(cfg.fleet.noise_bound)
    used = {"none": [1.0, 1.0], "constant": [hi, hi]}.get(mode, [lo, hi])
    return {"noise": mode, "min": used[0], "max": used[1], "analyzed": [lo, hi]}


# Output samples of an as-built run (what the ideal model's n_out gives it).
SIM_OUTPUTS = 2000


def _sigma(text: str) -> float | str:
    """``--measurement-noise``: metres, or ``uwb`` for the tags' own sigma."""
    return "uwb" if text.strip().lower() == "uwb" else non_negative(text)


def _sim_title(args: argparse.Namespace) -> str:
    bits = ["ideal (14)" if args.ideal else "as built", f"noise {args.noise}"]
    if args.delay_scale != 1.0:
        bits.append(f"delays x{args.delay_scale:g}")
    if args.sampled:
        bits.append("sampled")
    return ", ".join(bits)
