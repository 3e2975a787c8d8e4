"""Benchmark ``fleet.analysis.sim`` against jitcdde and ddeint on the fleet's delay model.

The model (paper eq. 14, matched self-delay), per axis::

    x_i' = v_i
    v_i' = -zeta * sum_j a_ij [k1 (x_i(t-tau_ij) - x_j(t-tau_ij))
                               + k2 (v_i(t-tau_ij) - v_j(t-tau_ij))]

with a constant history equal to the initial state for ``t <= 0``. All competitors
run in one process, one after another, on the same output grid; errors are the max
position error (over robots and output times) against a fine reference. See
``tools/bench/README.md`` for what each column means.

Run ``python tools/bench/bench_sim.py --help``.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import os
import platform
import sys
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import asdict, dataclass, field
from importlib import metadata
from typing import Any

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

ACCURACY_TARGET_M = 1e-5  # max position error a competitor should reach
OUT_DT = 0.02  # output spacing (s) shared by every method
# fleet.analysis.sim step ladder, loosest first: like jitcdde's tolerance, the step is the
# loosest that meets ACCURACY_TARGET_M (what a user who asks for that accuracy runs)
FLEET_DTS = (1e-2, 5e-3, 2e-3, 1e-3, 5e-4)
FLEET_REF_DT = 1.25e-4  # fleet.analysis.sim reference step
JIT_REF_TOL = 1e-11  # jitcdde reference: atol = rtol
JIT_REF_MAX_STEP = 0.01
JIT_TOLS = (1e-5, 1e-6, 1e-7, 1e-8, 1e-9)  # calibration ladder, loosest first
DDEINT_H = 1e-3  # ddeint time grid (its history is linear in this grid)


# --------------------------------------------------------------------------- cases


@dataclass(frozen=True)
class Case:
    """One benchmark problem: graph, delays, gains, initial positions, horizon."""

    key: str
    title: str
    adjacency: FloatArray  # (n, n): a_ij, robot i uses robot j
    delays: FloatArray  # (n, n): tau_ij in seconds (0 where no link)
    x0: FloatArray  # (n,): initial positions along x (y = 0, v = 0)
    duration: float
    k1: float = 1.0
    k2: float = 1.4
    zeta: float = 1.0

    @property
    def n(self) -> int:
        return int(self.x0.shape[0])

    @property
    def ids(self) -> tuple[str, ...]:
        return tuple(f"r{i + 1}" for i in range(self.n))

    def delay_values(self) -> list[float]:
        return sorted({round(float(d), 12) for d in self.delays[self.adjacency != 0]})

    def delay_classes(self) -> list[tuple[float, FloatArray]]:
        """``(tau, L_tau)`` with ``L_tau = D_tau - A_tau`` for the links with delay tau."""
        out: list[tuple[float, FloatArray]] = []
        for d in self.delay_values():
            mask = (self.adjacency != 0) & np.isclose(self.delays, d, rtol=0.0, atol=1e-12)
            a_d = np.where(mask, self.adjacency, 0.0)
            out.append((d, np.diag(a_d.sum(axis=1)) - a_d))
        return out

    def state0(self) -> FloatArray:
        """Initial state for the 1-D competitors: ``[x_1..x_n, v_1..v_n]``."""
        return np.concatenate([self.x0, np.zeros(self.n)])


def paper4(duration: float, key: str) -> Case:
    """The paper's 4 robots: directed ring 1->2->3->4->1."""
    n = 4
    adjacency = np.zeros((n, n))
    delays = np.zeros((n, n))
    # (i, j, tau): robot i uses robot j (0-based): a_21, a_32, a_43, a_14
    for i, j, tau in ((1, 0, 0.077), (2, 1, 0.063), (3, 2, 0.068), (0, 3, 0.082)):
        adjacency[i, j] = 1.0
        delays[i, j] = tau
    x0 = np.array([0.83, 0.35, 0.67, 0.56])
    return Case(key, f"paper 4 robots, {duration:g} s", adjacency, delays, x0, duration)


def ring(n: int, duration: float, key: str) -> Case:
    """Bidirectional ring, weights 1, link k=(k, k+1) delay 0.05 s (k even) / 0.06 s."""
    adjacency = np.zeros((n, n))
    delays = np.zeros((n, n))
    for k in range(n):
        i, j = k, (k + 1) % n
        tau = 0.05 if k % 2 == 0 else 0.06
        adjacency[i, j] = adjacency[j, i] = 1.0
        delays[i, j] = delays[j, i] = tau
    x0 = np.random.default_rng(0).uniform(0.0, 4.0, size=n)
    return Case(key, f"ring {n} robots, {duration:g} s", adjacency, delays, x0, duration)


FULL_CASES: dict[str, Callable[[], Case]] = {
    "1": lambda: paper4(30.0, "1"),
    "2": lambda: ring(100, 60.0, "2"),
    "3": lambda: ring(1000, 60.0, "3"),
    "4a": lambda: paper4(300.0, "4a"),
    "4b": lambda: ring(100, 300.0, "4b"),
}
QUICK_CASES: dict[str, Callable[[], Case]] = {
    "1": lambda: paper4(5.0, "1"),
    "2": lambda: ring(100, 5.0, "2"),
    "3": lambda: ring(1000, 1.0, "3"),
    "4a": lambda: paper4(20.0, "4a"),
    "4b": lambda: ring(100, 10.0, "4b"),
}


def dt_ladder(text: str) -> tuple[float, ...]:
    try:
        steps = tuple(float(part) for part in text.split(",") if part.strip())
    except ValueError:
        msg = f"--fleet-dt: not a comma list of steps: {text!r}"
        raise argparse.ArgumentTypeError(msg) from None
    if not steps or any(not (0.0 < d <= 0.01) for d in steps):
        raise argparse.ArgumentTypeError(f"--fleet-dt: steps must be in (0, 0.01] s: {text!r}")
    return steps


def parse_cases(text: str) -> list[str]:
    keys: list[str] = []
    for part in text.split(","):
        p = part.strip().lower()
        if not p:
            continue
        expanded = ["4a", "4b"] if p == "4" else [p]
        for k in expanded:
            if k not in FULL_CASES:
                raise argparse.ArgumentTypeError(
                    f"unknown case {part!r}; choose from 1, 2, 3, 4 (= 4a,4b), 4a, 4b"
                )
            if k not in keys:
                keys.append(k)
    if not keys:
        raise argparse.ArgumentTypeError("no case given")
    return keys


# --------------------------------------------------------------------------- results


@dataclass
class Row:
    case: str
    method: str
    compile_s: float | None
    integrate_s: float | None
    total_s: float | None
    max_err_m: float | None
    ratio: float | None = None  # total_s / fleet.analysis.sim total_s
    note: str = ""
    extrapolated: bool = False
    details: dict[str, Any] = field(default_factory=dict)


TIMINGS: dict[int, list[float]] = {}  # id(result) -> every timing of best_of


def best_of(fn: Callable[[], Any], repeats: int, cheap_s: float = 5.0) -> tuple[Any, float]:
    """Run ``fn`` up to ``repeats`` times (only once if a run exceeds ``cheap_s``)."""
    best = math.inf
    result: Any = None
    seen: list[float] = []
    for k in range(max(1, repeats)):
        t0 = time.perf_counter()
        out = fn()
        el = time.perf_counter() - t0
        seen.append(el)
        if el < best:
            best, result = el, out
        if k == 0 and el > cheap_s:
            break
    TIMINGS[id(result)] = seen
    return result, best


def pos_error(pos: FloatArray, ref_x: FloatArray) -> float:
    """Max over output times and robots of |p - p_ref| (ref has y = 0).

    ``pos`` is (T, n) for 1-D methods or (T, n, 2) for fleet.analysis.sim.
    """
    if pos.ndim == 3:
        ex = pos[..., 0] - ref_x
        return float(np.sqrt(ex**2 + pos[..., 1] ** 2).max())
    return float(np.abs(pos - ref_x).max())


# --------------------------------------------------------------------------- fleet.analysis.sim


def fleet_import_error() -> str | None:
    try:
        from fleet.analysis.sim import NoiseSpec, SimProblem, simulate  # noqa: F401
    except Exception as exc:
        return f"{type(exc).__name__}: {exc}"
    return None


def run_fleet(case: Case, dt: float, n_out: int) -> tuple[FloatArray, FloatArray]:
    """Build the problem and simulate; returns ``(t (T,), positions (T, n, 2))``."""
    from fleet.analysis.sim import NoiseSpec, SimProblem, simulate

    n = case.n
    x0 = np.zeros((n, 2))
    x0[:, 0] = case.x0
    problem = SimProblem(
        ids=case.ids,
        adjacency=case.zeta * case.adjacency,  # zeta folded into the weights
        delays=case.delays,
        k1=case.k1,
        k2=case.k2,
        x0=x0,
        v0=np.zeros((n, 2)),
        offsets=np.zeros((n, 2)),
        self_delay="matched",
    )
    res = simulate(
        problem, duration=case.duration, dt=dt, noise=NoiseSpec(mode="none"), n_out=n_out
    )
    t = np.asarray(res.t, dtype=np.float64)
    x = np.asarray(res.x, dtype=np.float64)
    return t, x[0]


# --------------------------------------------------------------------------- jitcdde


class JitModel:
    """jitcdde model of a case, compiled once; integrations reuse the module."""

    def __init__(self, case: Case, chunk_size: int) -> None:
        from jitcdde import jitcdde, t, y

        self.case = case
        n = case.n
        k1, k2, zeta = case.k1, case.k2, case.zeta
        nbrs = [
            [
                (int(j), float(case.adjacency[i, j]), float(case.delays[i, j]))
                for j in np.nonzero(case.adjacency[i])[0]
            ]
            for i in range(n)
        ]

        def f() -> Iterator[Any]:
            for i in range(n):
                yield y(n + i)
            for i in range(n):
                expr: Any = 0
                for j, a, tau in nbrs[i]:
                    expr += (-zeta * a) * (
                        k1 * (y(i, t - tau) - y(j, t - tau))
                        + k2 * (y(n + i, t - tau) - y(n + j, t - tau))
                    )
                yield expr

        t0 = time.perf_counter()
        # Options for big systems: explicit n / delays / max_delay (no symbolic search),
        # one anchor lookup per delay (automatic_anchor_helpers), chunked C code.
        self.dde = jitcdde(
            f,
            n=2 * n,
            delays=case.delay_values(),
            max_delay=max(case.delay_values()),
            automatic_anchor_helpers=True,
            verbose=False,
        )
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.dde.compile_C(simplify=False, chunk_size=chunk_size)
        self.compile_s = time.perf_counter() - t0

    def integrate(self, times: FloatArray, tol: float, max_step: float | None = None) -> FloatArray:
        """Positions (T, n) at ``times`` (``times[0] == 0``)."""
        n = self.case.n
        kw: dict[str, float] = {"atol": tol, "rtol": tol}
        if max_step is not None:
            kw["max_step"] = max_step
        out = np.empty((times.shape[0], n))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            self.dde.set_integration_parameters(**kw)
            self.dde.constant_past(self.case.state0(), time=0.0)
            # The DDE's v' at t = 0+ differs from the (zero) slope of the constant past:
            # adjust_diff smooths this over 1e-4 s of the past (effect on x ~ 1e-9 m);
            # the adaptive steps then resolve the kinks it propagates at t = tau, 2 tau...
            self.dde.adjust_diff()
            out[0] = self.case.x0
            for k in range(1, times.shape[0]):
                out[k] = self.dde.integrate(float(times[k]))[:n]
        return out


# --------------------------------------------------------------------------- ddeint


def ddeint_solve(case: Case, duration: float, h: float) -> tuple[FloatArray, FloatArray]:
    """ddeint's documented API on a grid of step ``h``; returns ``(tt, positions (m, n))``."""
    from ddeint import ddeint

    n = case.n
    k1, k2, zeta = case.k1, case.k2, case.zeta
    classes: list[tuple[float, Any]] = []
    for d, lap in case.delay_classes():
        if n > 32:
            from scipy import sparse

            classes.append((d, sparse.csr_matrix(lap)))
        else:
            classes.append((d, lap))
    s0 = case.state0()

    def model(Y: Callable[[float], FloatArray], t: float) -> FloatArray:
        s = Y(t)
        dv = np.zeros(n)
        for d, lap in classes:
            p = Y(t - d)
            dv -= lap @ (k1 * p[:n] + k2 * p[n:])
        return np.concatenate([s[n:], zeta * dv])

    def history(t: float) -> FloatArray:
        return s0

    steps = round(duration / h)
    tt = np.linspace(0.0, steps * h, steps + 1)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        yy = np.asarray(ddeint(model, history, tt), dtype=np.float64)
    return tt, yy[:, :n]


def on_grid(tt: FloatArray, yy: FloatArray, times: FloatArray) -> FloatArray:
    """Values of a solution sampled at ``tt`` on the output ``times`` (exact if aligned)."""
    idx = np.rint(times / (tt[1] - tt[0])).astype(np.int64)
    if idx.max() < tt.shape[0] and np.allclose(tt[idx], times, rtol=0.0, atol=1e-9):
        return np.asarray(yy[idx], dtype=np.float64)
    return np.stack([np.interp(times, tt, yy[:, i]) for i in range(yy.shape[1])], axis=1)


def fit_cost(probes: list[tuple[float, float]]) -> tuple[float, float]:
    """Least-squares ``seconds = a D + b D^2`` (history copy per step grows with D)."""
    d = np.array([p[0] for p in probes])
    s = np.array([p[1] for p in probes])
    if len(probes) == 1:
        return float(s[0] / d[0]), 0.0
    w = 1.0 / s  # fit relative error
    m = np.stack([d, d**2], axis=1) * w[:, None]
    coef, *_ = np.linalg.lstsq(m, s * w, rcond=None)
    a, b = float(coef[0]), float(coef[1])
    if a >= 0.0 and b >= 0.0:
        return a, b
    # non-negative fallback: the better of a pure linear and a pure quadratic fit
    best: tuple[float, float, float] | None = None
    for col in (0, 1):
        c = float(np.dot(m[:, col], s * w) / np.dot(m[:, col], m[:, col]))
        resid = float(np.sum((m[:, col] * c - s * w) ** 2))
        if best is None or resid < best[0]:
            best = (resid, c if col == 0 else 0.0, c if col == 1 else 0.0)
    assert best is not None
    return best[1], best[2]


# --------------------------------------------------------------------------- one case


def log(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def bench_case(case: Case, args: argparse.Namespace, fleet_err: str | None) -> list[Row]:
    rows: list[Row] = []
    n_out = round(case.duration / args.out_dt) + 1
    times = np.linspace(0.0, case.duration, n_out)
    log(f"== case {case.key}: {case.title} (n={case.n}, {n_out} outputs)")

    # ---- fleet.analysis.sim runs (memoised per step); the loosest step defines the output grid
    fleet_runs: dict[float, tuple[FloatArray, float, list[float]]] = {}

    def fleet_at(dt: float) -> tuple[FloatArray, float, list[float]]:
        if dt not in fleet_runs:
            out, secs = best_of(lambda: run_fleet(case, dt, n_out), args.repeats)
            fleet_runs[dt] = (out[1], secs, TIMINGS.get(id(out), [secs]))
            log(f"   fleet dt={dt:g}: {secs:.3f} s (all runs: {fleet_runs[dt][2]})")
        return fleet_runs[dt]

    if fleet_err is None:
        t_f, _ = run_fleet(case, args.fleet_dt[0], n_out)
        if t_f.shape != times.shape or not np.allclose(t_f, times, rtol=0.0, atol=1e-9):
            log(f"   fleet sim output grid differs from linspace; using its t ({t_f.shape})")
            times = t_f

    # ---- jitcdde: compile once (timed), reference at tight tolerance
    jit: JitModel | None = None
    jit_note = ""
    if "jitcdde" in args.methods:
        if case.n > args.jit_max_n:
            jit_note = f"skipped: n={case.n} > --jit-max-n {args.jit_max_n}"
        else:
            try:
                jit = JitModel(case, args.jit_chunk)
                compiles = [jit.compile_s]
                while len(compiles) < args.repeats and jit.compile_s < 5.0:
                    again = JitModel(case, args.jit_chunk)  # best of k where cheap
                    compiles.append(again.compile_s)
                    if again.compile_s < jit.compile_s:
                        jit = again
                log(f"   jitcdde compile: {jit.compile_s:.2f} s (all: {compiles})")
            except Exception as exc:  # compiler missing, out of memory, ...
                jit_note = f"compile failed: {type(exc).__name__}: {exc}"[:200]

    refs: dict[str, FloatArray] = {}
    ref_times: dict[str, float] = {}
    if jit is not None and case.n <= args.jit_ref_max_n:
        t0 = time.perf_counter()
        refs["jitcdde"] = jit.integrate(times, JIT_REF_TOL, max_step=JIT_REF_MAX_STEP)
        ref_times["jitcdde"] = time.perf_counter() - t0
        log(f"   ref jitcdde tol={JIT_REF_TOL:g}: {ref_times['jitcdde']:.2f} s")
    if fleet_err is None and (args.fleet_ref or "jitcdde" not in refs):
        dt_ref = FLEET_REF_DT
        t0 = time.perf_counter()
        _, x_ref = run_fleet(case, dt_ref, n_out)
        ref_times["fleet"] = time.perf_counter() - t0
        refs["fleet"] = x_ref[..., 0]
        log(f"   ref fleet dt={dt_ref:g}: {ref_times['fleet']:.2f} s")
    ref_name = "jitcdde" if "jitcdde" in refs else ("fleet" if "fleet" in refs else "")
    ref = refs.get(ref_name)
    if ref is None:
        log("   no reference available: errors not reported")
    if len(refs) == 2:
        cross = float(np.abs(refs["jitcdde"] - refs["fleet"]).max())
        rows.append(
            Row(
                case.key,
                "reference cross-check",
                None,
                None,
                None,
                cross,
                note=f"max |jitcdde tol {JIT_REF_TOL:g} - fleet dt {FLEET_REF_DT:g}|",
                details={"ref_seconds": ref_times},
            )
        )
    ref_label = {
        "jitcdde": f"ref: jitcdde tol {JIT_REF_TOL:g}",
        "fleet": f"ref: fleet dt {FLEET_REF_DT:g}",
    }.get(ref_name, "no ref")

    # ---- fleet.analysis.sim rows: the step ladder, loosest first, up to the first that
    # meets the accuracy target (the headline)
    if fleet_err is not None:
        rows.append(Row(case.key, "fleet.analysis.sim", None, None, None, None, note=fleet_err))
    else:
        headline: Row | None = None
        for dt in args.fleet_dt:
            x_f, s, timings = fleet_at(dt)
            err = pos_error(x_f, ref) if ref is not None else None
            row = Row(case.key, f"fleet.analysis.sim dt={dt:g}", 0.0, s, s, err)
            row.details["timings"] = timings
            row.details["dt"] = dt
            rows.append(row)
            headline = row
            if err is None or err <= ACCURACY_TARGET_M:
                break
        assert headline is not None
        headline.details["headline"] = True
        headline.note = (headline.note + " [headline] " + ref_label).strip()

    # ---- jitcdde competitor: loosest tolerance on the ladder meeting the accuracy target
    if "jitcdde" in args.methods:
        if jit is None:
            rows.append(Row(case.key, "jitcdde", None, None, None, None, note=jit_note))
        else:
            model = jit
            chosen_tol = JIT_TOLS[-1]
            x_j: FloatArray | None = None
            s_j = math.inf
            for tol in JIT_TOLS:
                t0 = time.perf_counter()
                x_try = model.integrate(times, tol)
                s_try = time.perf_counter() - t0
                e_try = pos_error(x_try, ref) if ref is not None else None
                log(f"   jitcdde tol={tol:g}: {s_try:.2f} s err {e_try}")
                chosen_tol, x_j, s_j = tol, x_try, s_try
                if e_try is None or e_try <= ACCURACY_TARGET_M:
                    break
            if args.repeats > 1 and s_j < 5.0:
                tol_c = chosen_tol
                _, s_rep = best_of(lambda: model.integrate(times, tol_c), args.repeats - 1)
                s_j = min(s_j, s_rep)
            assert x_j is not None
            err_j = pos_error(x_j, ref) if ref is not None else None
            note = f"atol=rtol={chosen_tol:g}"
            if ref_name == "jitcdde":
                note += " (ref is jitcdde itself, tighter)"
            rows.append(
                Row(
                    case.key,
                    "jitcdde",
                    model.compile_s,
                    s_j,
                    model.compile_s + s_j,
                    err_j,
                    note=note,
                    details={"tol": chosen_tol},
                )
            )

    # ---- ddeint: full run if it fits the budget, else extrapolate from shorter runs
    if "ddeint" in args.methods:
        rows.append(run_ddeint_case(case, times, ref, args))
    return rows


def run_ddeint_case(
    case: Case, times: FloatArray, ref: FloatArray | None, args: argparse.Namespace
) -> Row:
    h = args.ddeint_h
    budget = args.ddeint_budget
    probes: list[tuple[float, float]] = []
    d = min(case.duration, 1.0 if case.n <= 100 else 0.25)
    spent = 0.0
    last: tuple[float, FloatArray, FloatArray] | None = None
    while True:
        t0 = time.perf_counter()
        tt, yy = ddeint_solve(case, d, h)
        s = time.perf_counter() - t0
        spent += s
        probes.append((d, s))
        last = (d, tt, yy)
        log(f"   ddeint {d:g} s of {case.duration:g}: {s:.2f} s")
        if d >= case.duration - 1e-12:
            break
        a, b = fit_cost(probes)
        nxt = min(case.duration, 2.0 * d)
        if nxt < case.duration and case.duration - nxt < 0.25 * case.duration:
            nxt = case.duration
        pred_next = a * nxt + b * nxt**2
        if spent + pred_next > budget:
            break
        d = nxt
    d_done, tt, yy = last
    a, b = fit_cost(probes)
    extrap = d_done < case.duration - 1e-12
    total = a * case.duration + b * case.duration**2 if extrap else probes[-1][1]
    err: float | None = None
    m = times <= d_done + 1e-9
    if ref is not None:
        err = pos_error(on_grid(tt, yy, times[m]), ref[m])
    note = f"grid h={h:g}, scipy ode (vode) defaults"
    if extrap:
        note = (
            f"EXTRAPOLATED from runs of {', '.join(f'{p[0]:g}' for p in probes)} s "
            f"(fit a*D+b*D^2, a={a:.3g}, b={b:.3g}); error over first {d_done:g} s; " + note
        )
    return Row(
        case.key,
        "ddeint",
        0.0,
        total,
        total,
        err,
        note=note,
        extrapolated=extrap,
        details={"probes": probes, "h": h},
    )


def warm_up(methods: set[str]) -> None:
    """Pay one-time import costs outside the timers (a user pays them once per session)."""
    with contextlib.suppress(ImportError):
        import scipy.integrate
        import scipy.interpolate
        import scipy.sparse  # noqa: F401
    if "jitcdde" in methods:
        with contextlib.suppress(ImportError):
            import jitcdde  # noqa: F401
    if "ddeint" in methods:
        with contextlib.suppress(ImportError):
            ddeint_solve(ring(4, 0.01, "warm-up"), 0.01, DDEINT_H)


# --------------------------------------------------------------------------- report


def fmt(v: float | None, spec: str) -> str:
    width = int(spec.split(".")[0])
    return "-".rjust(width) if v is None else format(v, spec)


def add_ratios(rows: list[Row]) -> None:
    by_case: dict[str, float] = {}
    for r in rows:
        if r.details.get("headline") and r.total_s:
            by_case[r.case] = r.total_s
    for r in rows:
        base = by_case.get(r.case)
        if base and r.total_s is not None:
            r.ratio = r.total_s / base


def check_targets(rows: list[Row], cases: dict[str, Case]) -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for key, case in cases.items():
        cr = [r for r in rows if r.case == key]
        fl = next((r for r in cr if r.details.get("headline")), None)
        if fl is None or fl.total_s is None:
            continue
        for r in cr:
            if r.method == "jitcdde" and r.ratio is not None:
                out.append(
                    {
                        "case": key,
                        "target": "time to answer >= 10x faster than jitcdde",
                        "value": r.ratio,
                        "met": r.ratio >= 10.0,
                    }
                )
            if r.method == "ddeint" and r.ratio is not None:
                out.append(
                    {
                        "case": key,
                        "target": "time to answer >= 50x faster than ddeint"
                        + (" (extrapolated)" if r.extrapolated else ""),
                        "value": r.ratio,
                        "met": r.ratio >= 50.0,
                    }
                )
            if r.method == "jitcdde" and case.duration >= 300.0 and r.integrate_s:
                v = r.integrate_s / fl.total_s
                out.append(
                    {
                        "case": key,
                        "target": "300 s run no slower than jitcdde integration alone",
                        "value": v,
                        "met": v >= 1.0,
                    }
                )
        if case.n >= 1000 and case.duration >= 60.0:
            out.append(
                {
                    "case": key,
                    "target": "1000 robots 60 s under 2 s (seconds)",
                    "value": fl.total_s,
                    "met": fl.total_s < 2.0,
                }
            )
        if fl.max_err_m is not None:
            out.append(
                {
                    "case": key,
                    "target": f"fleet.analysis.sim max error <= {ACCURACY_TARGET_M:g} m (m)",
                    "value": fl.max_err_m,
                    "met": fl.max_err_m <= ACCURACY_TARGET_M,
                }
            )
    return out


def print_table(rows: list[Row], targets: list[dict[str, Any]]) -> None:
    head = (
        f"{'case':<5} {'method':<22} {'compile s':>10} {'integrate s':>12} {'total s':>10} "
        f"{'max err m':>10} {'ratio':>9}  note"
    )
    print(head)
    print("-" * len(head))
    for r in rows:
        mark = "~" if r.extrapolated else " "
        print(
            f"{r.case:<5} {r.method:<22} {fmt(r.compile_s, '10.3f')} "
            f"{fmt(r.integrate_s, '12.3f')} {mark}{fmt(r.total_s, '9.3f')} "
            f"{fmt(r.max_err_m, '10.2e')} {fmt(r.ratio, '8.1f')}{'x' if r.ratio else ' '}  {r.note}"
        )
    print("ratio = total s / fleet sim headline total s (higher = fleet sim faster);")
    print("~ = extrapolated, not measured.")
    if targets:
        print()
        print("targets:")
        for t in targets:
            status = "MET   " if t["met"] else "MISSED"
            print(f"  [{status}] case {t['case']:<3} {t['target']}: {t['value']:.4g}")


def environment() -> dict[str, Any]:
    def version(pkg: str) -> str:
        try:
            return metadata.version(pkg)
        except metadata.PackageNotFoundError:
            return "not installed"

    cpu = platform.processor()
    with contextlib.suppress(OSError), open("/proc/cpuinfo") as fh:
        for line in fh:
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    sim: dict[str, Any] = {}
    with contextlib.suppress(ImportError, OSError):
        import hashlib

        import fleet.analysis.sim

        # the simulator is a package: one digest over its sources, the newest mtime
        folder = os.path.dirname(fleet.analysis.sim.__file__)
        paths = sorted(os.path.join(folder, f) for f in os.listdir(folder) if f.endswith(".py"))
        digest = hashlib.sha256()
        for path in paths:
            with open(path, "rb") as src:
                digest.update(os.path.basename(path).encode() + b"\0" + src.read())
        sim["sha256"] = digest.hexdigest()[:16]
        newest = max(os.path.getmtime(path) for path in paths)
        sim["mtime"] = time.strftime("%Y-%m-%d %H:%M:%S", time.gmtime(newest))
    return {
        "fleet_simulate": sim,
        "python": platform.python_version(),
        "platform": platform.platform(),
        "cpu": cpu,
        "cpus": os.cpu_count(),
        "numpy": np.__version__,
        "scipy": version("scipy"),
        "jitcdde": version("jitcdde"),
        "ddeint": version("ddeint"),
        "symengine": version("symengine"),
        "OPENBLAS_CORETYPE": os.environ.get("OPENBLAS_CORETYPE"),
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    p.add_argument(
        "--cases",
        type=parse_cases,
        default=None,
        help="comma list of 1,2,3,4 (=4a,4b),4a,4b (default: all; --quick: 1,2)",
    )
    p.add_argument("--quick", action="store_true", help="short smoke run (< 60 s)")
    p.add_argument("--json", metavar="OUT", help="write rows, targets and environment here")
    p.add_argument(
        "--methods",
        default="fleet,jitcdde,ddeint",
        help="comma list of competitors (fleet.analysis.sim always runs if importable)",
    )
    p.add_argument("--repeats", type=int, default=3, help="best of k for runs under 5 s")
    p.add_argument("--out-dt", type=float, default=OUT_DT, help="output spacing, s")
    p.add_argument(
        "--fleet-dt",
        type=dt_ladder,
        default=FLEET_DTS,
        help="fleet.analysis.sim steps to try, loosest first, comma list (default %(default)s)",
    )
    p.add_argument(
        "--fleet-ref",
        action=argparse.BooleanOptionalAction,
        default=True,
        help="also compute the fleet.analysis.sim dt/8 reference (for the cross-check)",
    )
    p.add_argument("--jit-max-n", type=int, default=1000, help="skip jitcdde above this n")
    p.add_argument(
        "--jit-ref-max-n",
        type=int,
        default=200,
        help="tight-tolerance jitcdde reference only up to this n (it is O(n^2) per step)",
    )
    p.add_argument("--jit-chunk", type=int, default=100, help="jitcdde compile_C chunk_size")
    p.add_argument("--ddeint-h", type=float, default=DDEINT_H, help="ddeint time grid step")
    p.add_argument(
        "--ddeint-budget",
        type=float,
        default=150.0,
        help="seconds of ddeint per case before extrapolating",
    )
    args = p.parse_args(argv)
    args.methods = {m.strip() for m in args.methods.split(",") if m.strip()}
    if args.quick:
        args.repeats = min(args.repeats, 2)
        args.ddeint_budget = min(args.ddeint_budget, 8.0)
    keys = args.cases or (["1", "2"] if args.quick else list(FULL_CASES))
    table = QUICK_CASES if args.quick else FULL_CASES
    cases = {k: table[k]() for k in keys}

    warm_up(args.methods)
    fleet_err = fleet_import_error()
    if fleet_err is not None:
        log(f"fleet.analysis.sim unavailable ({fleet_err}); running the others only")

    env = environment()  # before the runs: the fleet/analysis/sim/ sources that were imported
    t_start = time.perf_counter()
    rows: list[Row] = []
    for case in cases.values():
        rows.extend(bench_case(case, args, fleet_err))
    add_ratios(rows)
    targets = check_targets(rows, cases)
    print()
    print_table(rows, targets)
    wall = time.perf_counter() - t_start
    print(f"\nwall time {wall:.1f} s; fleet/analysis/sim/ {env['fleet_simulate']}")
    if args.json:
        payload = {
            "environment": env,
            "settings": {
                "quick": args.quick,
                "out_dt": args.out_dt,
                "fleet_dt": args.fleet_dt,
                "accuracy_target_m": ACCURACY_TARGET_M,
                "jit_ref_tol": JIT_REF_TOL,
                "ddeint_h": args.ddeint_h,
                "repeats": args.repeats,
            },
            "cases": {
                k: {"title": c.title, "n": c.n, "duration": c.duration} for k, c in cases.items()
            },
            "rows": [asdict(r) for r in rows],
            "targets": targets,
            "wall_s": wall,
        }
        with open(args.json, "w") as fh:
            json.dump(payload, fh, indent=2)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
