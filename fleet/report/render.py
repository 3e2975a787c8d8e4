"""Readable terminal reports (rich) for the reports the CLI prints.

Kept apart from the computations so that ``--json`` and the tables show the same
numbers: every renderer takes the JSON-shaped dict.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

from rich.console import Console
from rich.markup import escape
from rich.table import Table

if TYPE_CHECKING:
    # An annotation only: importing gain_design would put it on `fleet analyze`'s path,
    # which renders without ever searching gains.
    from fleet.analysis.gain_design import Suggestion


def _num(x: Any, fmt: str = ".4g", unit: str = "") -> str:
    if x is None:
        return "—"
    if isinstance(x, bool):
        return "yes" if x else "no"
    return f"{x:{fmt}}{unit}"


def _eig(re: float, im: float) -> str:
    if abs(im) < 1e-12:
        return f"{re:.4g}"
    return f"{re:.4g} {'+' if im >= 0 else '-'} {abs(im):.4g}j"


def render_analysis(r: dict[str, Any], out: Console, source: str) -> None:
    kind = "directed" if r["directed"] else "undirected"
    out.print(
        f"[bold]{source}[/]: {len(r['robots'])} robots, {r['links']} links ({kind}), "
        f"k1 = {r['gains']['k1']:g}, k2 = {r['gains']['k2']:g}, "
        f"zeta in [{r['zeta_range'][0]:g}, {r['zeta_range'][1]:g}], "
        f"self_delay = {r['self_delay']}"
    )
    eig = ", ".join(_eig(a, b) for a, b in r["eigenvalues"])
    out.print(f"Laplacian eigenvalues: {eig}")
    if not r["spanning_tree"]:
        out.print(f"[bold red]NO CONSENSUS[/]: {r['reason']}")
        return

    t = Table(title="Stability", show_lines=False)
    t.add_column("quantity")
    t.add_column("value", justify="right")
    t.add_column("paper as printed", justify="right")
    t.add_column("note")
    if r["k0"] is not None:
        t.add_row(
            "Lemma 2 k0", _num(r["k0"]), _num(r["k0_paper"]), "|λ|²Re/Im² (paper: Im unsquared)"
        )
        t.add_row(
            "k1 limit",
            _num(r["k1_limit"]),
            _num(r["k1_limit_paper"]),
            f"ζ_min·k0·k2²; k1 = {r['gains']['k1']:g} "
            + ("[green]ok[/]" if r["gains_ok"] else "[red]too large[/]"),
        )
    else:
        t.add_row("Lemma 1/2", "any k1, k2 > 0", "", "no complex eigenvalue: no bound on k1")
    t.add_row(
        "τmax, uniform delay",
        _num(r["exact_tau_max"], ".4f", " s"),
        _num(r["paper_tau_max"], ".4f", " s"),
        f"exact, worst at ζ = {r['exact_tau_max_zeta']:g} (paper: ζ = noise_bound)",
    )
    t.add_row("largest link delay", _num(r["max_delay"], ".4f", " s"), "", "")
    for primary, d in _verdicts(r):
        if d.get("rightmost_real") is None:
            continue
        model = "as built" if d.get("model") == "as_built" else "continuous model"
        t.add_row(
            "rightmost root (worst ζ)" if primary else "  continuous model",
            _num(d["rightmost_real"], ".4g", " 1/s"),
            "",
            f"{model}, ζ = {d['worst_zeta']:.3g}; < 0 means the disagreement decays",
        )
        bound = "≥ " if d.get("capped") else ""
        t.add_row(
            "delay scale margin" if primary else "  continuous model",
            bound + _num(d["delay_scale_margin"], ".4f"),
            "",
            f"{model}: "
            + ("all delays may grow by this factor" if d["stable"]
               else "delays must shrink by this factor") + _spread(d),
        )
    out.print(t)
    d = r["delays"]
    verdict = "[bold green]STABLE[/]" if d["stable"] else "[bold red]UNSTABLE[/]"
    paper = "stable" if r["paper_verdict"] else "unstable"
    agree = (
        "" if r.get("paper_agrees", True) else "  [yellow](the paper's theorem says otherwise)[/]"
    )
    model = "the loop as built" if d.get("model") == "as_built" else "the continuous model"
    out.print(f"Configured delays ({model}): {verdict}; the paper's bound would say "
              f"{paper}.{agree}")
    ideal = r.get("ideal", {})
    if d.get("model") == "as_built" and ideal.get("stable") and not d["stable"]:
        out.print("[yellow]The paper's continuous model calls these delays stable; the "
                  "sampled loop with its lags does not.[/]")
    plant = r.get("plant", {})
    if plant.get("model") == "as_built":
        out.print(f"Plant (\\[plant]): {plant_line(plant)}; tick phases: "
                  f"worst of {d.get('timing_draws', 0)} draws.")


def plant_line(plant: dict[str, Any]) -> str:
    """The report's ``plant`` map in a line: the rate and each kind of robot's loop."""
    kinds = {tuple(sorted(p.items())) for p in plant["robots"].values()}
    desc = "; ".join(_plant_text(dict(k)) for k in sorted(kinds))
    return f"{plant['rate_hz']:g} Hz ticks, {desc}"


def _verdicts(r: dict[str, Any]) -> list[tuple[bool, dict[str, Any]]]:
    """(is the verdict, the model's map): the as-built one first, the continuous beside."""
    d, ideal = r["delays"], r.get("ideal", {})
    if d.get("model") == "as_built":
        return [(True, d), (False, ideal)]
    return [(True, d)]


def _spread(d: dict[str, Any]) -> str:
    spread = d.get("margin_spread")
    if not spread or spread[1] is None or spread[1] - spread[0] < 5e-4:
        return ""
    return f"; over tick phases ×{spread[0]:.3f}..×{spread[1]:.3f}"


def _plant_text(p: dict[str, Any]) -> str:
    est = "the agent's Kalman filter" if p["estimator"] == "kalman" else "exact state"
    dead = f" + {p['dead_time_s'] * 1e3:g} ms dead time" if p["dead_time_s"] else ""
    return (f"wheels lag {p['actuator_tau_s'] * 1e3:g} ms{dead}, {est}, UWB every "
            f"{p['uwb_period_s']:g} s")


def render_suggestion(s: Suggestion, out: Console) -> None:
    model = "as built" if s.plant == "as_built" else "continuous model"
    t = Table(title=f"Gain design (maximise the delay margin, {model})")
    cols = ["", "k1", "k2", f"margin ({model})"]
    if s.plant == "as_built":
        cols.append("margin (continuous)")
    cols += ["decay rate 1/s", "peak speed m/s"]
    for col in cols:
        t.add_column(col, justify="right")

    def row(name: str, c: Any) -> None:
        cells = [name, f"{c.k1:.3g}", f"{c.k2:.3g}", _num(c.margin, ".3f")]
        if s.plant == "as_built":
            cells.append(_num(c.ideal_margin, ".3f"))
        cells += [_num(c.decay, ".3g"), _num(c.peak_speed, ".3g")]
        t.add_row(*cells)

    row("configured", s.current)
    if s.best is not None:
        row("suggested", s.best)
    out.print(t)
    gain = s.margin_gain
    growth = f" — margin x{gain:.2f}" if gain is not None else ""
    out.print(
        f"{s.reason}{growth} (decay rate of the continuous model >= {s.min_decay:.3g} 1/s, "
        f"peak speed <= {s.max_speed:g} m/s, {s.evaluated} gain pairs evaluated)"
    )
    if s.best is not None and s.best.margin > s.current.margin:
        out.print(f"To use them, set in the fleet file: [gains] k1 = {s.best.k1:.4g}, "
                  f"k2 = {s.best.k2:.4g}; then run fleet analyze again.", markup=False)


def render_sim(r: dict[str, Any], out: Console, source: str) -> None:
    verdict = "[bold green]converged[/]" if r["converged"] else "[bold red]did not converge[/]"
    out.print(f"[bold]{source}[/]: {verdict}")
    model = r.get("model")
    if model == "as_built":
        out.print(escape(f"model: the loop as built, {r['method']} (--ideal: the paper's "
                         "system (14))"))
    elif model == "ideal":
        out.print(escape(f"model: the paper's system (14), {r['method']} (without --ideal: "
                         "the loop as built)"))
    t = Table()
    t.add_column("robot")
    t.add_column("final position (m)", justify="right")
    t.add_column("final velocity (m/s)", justify="right")
    for rid, st in r["final"].items():
        x, y = st["pos"]
        vx, vy = st["vel"]
        t.add_row(rid, f"({x:.3f}, {y:.3f})", f"({vx:.4f}, {vy:.4f})")
    out.print(t)
    out.print(
        f"position spread {r['position_spread']:.3g} m "
        f"(initial {r['initial_position_spread']:.3g} m), "
        f"velocity spread {r['velocity_spread']:.3g} m/s, max |state| {r['max_abs_state']:.3g}"
    )
    zeta = r.get("zeta")
    if zeta:
        out.print(escape(_zeta_line(zeta)))
    if r.get("spanning_tree") is False:
        out.print(
            "[bold red]the links have no spanning tree[/]: "
            + escape(
                "no robot's state reaches every other robot, so the fleet cannot agree on "
                "one formation; add [[links]] until one robot reaches all the others"
            )
        )
    if r.get("runs_summary"):
        rs = r["runs_summary"]
        out.print(f"{r['runs']} runs: {rs}")
    if r.get("plot"):
        out.print(f"plot: {r['plot']}")


def _zeta_line(zeta: dict[str, Any]) -> str:
    lo, hi = zeta["min"], zeta["max"]
    used = f"zeta = {lo:g}" if lo == hi else f"zeta(t) {zeta['noise']} in [{lo:g}, {hi:g}]"
    a_lo, a_hi = zeta["analyzed"]
    line = f"{used} (--noise {zeta['noise']})"
    if (lo, hi) != (a_lo, a_hi):
        line += (
            f"; fleet analyze judges every zeta in [{a_lo:g}, {a_hi:g}] "
            "([fleet] noise_floor, noise_bound), so its verdict can differ: "
            f"--noise constant simulates zeta = {a_hi:g}"
        )
    return line


_ESTIMATE_NOTE = {
    "rtt": "one-way delay taken as the whole RTT (conservative: covers any asymmetry)",
    "half_rtt": "one-way delay taken as RTT/2 (right on symmetric links only; an "
    "asymmetric link hides its asymmetry in the clock offset)",
    "clock": "one-way delay t4 - t3 on the robots' own clocks (needs clocks synchronised "
    "externally)",
}


def render_ping(r: dict[str, Any], out: Console, source: str) -> None:
    """``fleet ping``: the per-link table, then the verdicts."""
    req = r.get("request", {})
    out.print(
        f"[bold]{source}[/]: {len(r['links'])} links surveyed, {req.get('samples', '?')} "
        f"pings each in {r.get('duration_s', 0):.2f} s; k1 = {r['gains']['k1']:g}, "
        f"k2 = {r['gains']['k2']:g}"
    )
    t = Table(caption=f"tau = one-way ({r['delay_estimate']}) + sampling + step, ms")
    for col in (
        "link",
        "rtt min/med/max",
        "offset",
        "one-way",
        "sampling",
        "step",
        "tau s",
        "paper s",
        "config s",
    ):
        t.add_column(col, justify="right")
    for row in r["links"]:
        rtt = row["rtt_ms"]
        lost = f" ({row['lost']} lost)" if row["lost"] else ""
        t.add_row(
            f"{row['from']}->{row['to']}{lost}",
            f"{rtt['min']:.1f}/{rtt['median']:.1f}/{rtt['max']:.1f}",
            f"{row['offset_ms']:+.2f}",
            f"{row['one_way_ms']:.1f}",
            f"{row['sampling_ms']:.1f}",
            f"{row['processing_ms']:.1f}",
            f"{row['tau_s']:.3f}",
            f"{row['paper_tau_s']:.3f}",
            _num(row["configured_delay_s"], ".3f"),
        )
    out.print(t)
    mode = r["delay_estimate"]
    out.print(f"delay estimate [bold]{mode}[/]: {_ESTIMATE_NOTE[mode]}")
    out.print(
        "one-way: the samples' mean; sampling: the sender's period; step: the receiver's "
        "step time (p99); paper: max ping + processing, as the paper did"
    )
    for w in r.get("warnings", []):
        out.print(f"[yellow]warning:[/] {w}")
    paper = r["paper_tau_max"]
    if paper is not None:
        verdict = "safe" if r["paper_verdict"] else "unsafe"
        out.print(
            f"paper (Theorem 1/2 as printed): tau_max = {paper:.4f} s; its own reading of "
            f"these measurements: {verdict}"
        )
    exact = _num(r["exact_tau_max"], ".4f", " s")
    out.print(f"exact margin, every link with the same delay: {exact}")
    margin = r["delay_scale_margin"]
    used = (f"the loop as built ({plant_line(r['plant'])}) on the one-way delays ({mode}; "
            "the model adds the wait for the receiver's tick)" if "plant" in r
            else "the measured delays")
    if r["stable"]:
        out.print(
            f"[bold green]stable[/] by {used}: they may all grow x{margin:.2f} "
            "before the fleet loses stability"
        )
    elif r["stable"] is False:
        shrink = "" if not margin else f"; they must shrink to x{margin:.2f}"
        out.print(f"[bold red]NOT stable[/] by {used}{shrink} (exit 3)")
    else:
        out.print(r.get("reason", "no verdict"))
    ideal = r.get("ideal") or {}
    if ideal.get("delay_scale_margin") is not None:
        out.print(f"  the paper's continuous model on the same delays: "
                  f"{'stable' if ideal['stable'] else 'NOT stable'}, "
                  f"x{ideal['delay_scale_margin']:.2f}")
