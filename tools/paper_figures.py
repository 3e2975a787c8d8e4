"""Regenerate the paper's Figures 2, 3, 5 and 6, and a margin comparison figure.

    python tools/paper_figures.py --out docs/figures

Figures 2/3 (Experiment 1, groups 1 and 2) and 5/6 (Experiment 2, groups 1 and 2)
are simulations of system (14) from ``examples/paper_exp1.toml`` and
``examples/paper_exp2.toml`` with the paper's delays and the coupling gain at the
paper's "maximum amplitude" zeta = noise_bound = 2 (the constant-zeta case its
theorems treat; ``--noise uniform`` draws a random zeta(t) in [noise_floor,
noise_bound] instead). Each title gives the simulated outcome and the verdict of
``fleet analyze`` for the same delays. ``margins.png`` compares, as k2 varies at
k1 = 1, the paper's printed bound (Theorem 1 or 2 at zeta = noise_bound), the exact
uniform-delay margin (worst over the zeta range) and the boundary found by simulation
alone (bisection on the delay, each point a converge / diverge verdict of
``fleet.analysis.sim``).
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from fleet.analysis.analyze import analyze
from fleet.analysis.sim import NoiseMode, NoiseSpec, SimProblem, noise_from_config, simulate
from fleet.analysis.stability import char_system, exact_tau_max, paper_tau_max
from fleet.analysis.topology import Topology
from fleet.config import FleetConfig, Link, load_config
from fleet.report.plotting import plot_run

ROOT = Path(__file__).resolve().parents[1]

# (figure, example, per-link delays in the order of the file's [[links]], caption)
FIGURES = [
    (
        "fig2_exp1_group1",
        "paper_exp1.toml",
        None,
        "Experiment 1, group 1 (tau1 = 0.21, tau2 = 0.22)",
    ),
    (
        "fig3_exp1_group2",
        "paper_exp1.toml",
        {0.21: 0.23, 0.22: 0.24},
        "Experiment 1, group 2 (tau1 = 0.23, tau2 = 0.24)",
    ),
    (
        "fig5_exp2_group1",
        "paper_exp2.toml",
        None,
        "Experiment 2, group 1 (tau = 0.13, 0.12, 0.11, 0.10)",
    ),
    (
        "fig6_exp2_group2",
        "paper_exp2.toml",
        {0.13: 0.14, 0.12: 0.141, 0.11: 0.142, 0.10: 0.143},
        "Experiment 2, group 2 (tau = 0.14, 0.141, 0.142, 0.143)",
    ),
]


def with_delay_map(cfg: FleetConfig, mapping: dict[float, float]) -> FleetConfig:
    """Replace each link delay found in ``mapping`` (group 1 -> group 2 of the paper)."""
    links: list[Link] = []
    for link in cfg.links:
        new = next((v for k, v in mapping.items() if abs(link.delay - k) < 1e-9), link.delay)
        links.append(link.model_copy(update={"delay": new}))
    return cfg.model_copy(update={"links": tuple(links)})


def paper_figures(out: Path, duration: float, seed: int, noise: NoiseMode) -> list[Path]:
    written = []
    for name, example, mapping, caption in FIGURES:
        cfg = load_config(ROOT / "examples" / example)
        if mapping:
            cfg = with_delay_map(cfg, mapping)
        res = simulate(
            SimProblem.from_config(cfg),
            duration=duration,
            noise=noise_from_config(cfg, noise),
            seed=seed,
        )
        path = out / f"{name}.png"
        verdict = "converges" if res.summary()["converged"] else "diverges"
        analysis = "stable" if analyze(cfg)["delays"]["stable"] else "unstable"
        plot_run(
            res, path, title=f"{caption}\nzeta {noise}: simulation {verdict}, analysis {analysis}"
        )
        written.append(path)
        print(f"{path}: {verdict}", file=sys.stderr)
    return written


def simulated_boundary(
    adjacency: np.ndarray, k1: float, k2: float, zeta: float, hi: float, seed: int
) -> float:
    """Largest uniform delay that the simulation alone finds convergent (bisection)."""
    rng = np.random.default_rng(seed)
    n = adjacency.shape[0]
    x0 = rng.uniform(0.0, 4.0, size=(n, 2))
    v0 = rng.uniform(-0.2, 0.2, size=(n, 2))

    def converges(tau: float) -> bool:
        topo = Topology.from_matrices(adjacency, tau)
        rate = abs(char_system(topo, k1, k2, zeta).rightmost().real)
        duration = float(min(400.0, max(40.0, 8.0 / max(rate, 1e-9))))
        problem = SimProblem(
            ids=topo.ids,
            adjacency=adjacency,
            delays=topo.delays,
            k1=k1,
            k2=k2,
            x0=x0,
            v0=v0,
            offsets=np.zeros((n, 2)),
        )
        res = simulate(
            problem,
            duration=duration,
            dt=2e-3,
            noise=NoiseSpec(mode="constant", constant=zeta),
            n_out=200,
        )
        return bool(res.summary()["converged"])

    lo = 0.0
    for _ in range(12):
        mid = 0.5 * (lo + hi)
        if converges(mid):
            lo = mid
        else:
            hi = mid
    return 0.5 * (lo + hi)


def margin_figure(out: Path, points: int, seed: int) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(11, 4.2))
    k1 = 1.0
    for ax, example in zip(axes, ("paper_exp1.toml", "paper_exp2.toml"), strict=True):
        cfg = load_config(ROOT / "examples" / example)
        topo = Topology.from_config(cfg)
        eigs = topo.eigenvalues()
        z_lo, z_hi = cfg.fleet.noise_floor, cfg.fleet.noise_bound
        k2s = np.linspace(0.4, 3.0, points)
        paper = [paper_tau_max(eigs, topo.directed, k1, float(k2), z_hi) for k2 in k2s]
        exact = [exact_tau_max(eigs, k1, float(k2), z_lo, z_hi) for k2 in k2s]
        simulated = [
            simulated_boundary(topo.adjacency, k1, float(k2), e.zeta, 2.0 * max(e.tau, 0.05), seed)
            for k2, e in zip(k2s, exact, strict=True)
        ]
        ax.plot(
            k2s, paper, "--", label=f"paper, Theorem {'2' if topo.directed else '1'} (ζ = {z_hi:g})"
        )
        ax.plot(k2s, [e.tau for e in exact], "-", label=f"exact, worst ζ in [{z_lo:g}, {z_hi:g}]")
        ax.plot(k2s, simulated, "o", label="simulation: converge/diverge boundary")
        ax.set_xlabel("k2 (k1 = 1)")
        ax.set_ylabel("largest uniform delay τ (s)")
        ax.set_title(f"{example}: {'directed' if topo.directed else 'undirected'}")
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=8)
    fig.tight_layout()
    path = out / "margins.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    print(f"{path}", file=sys.stderr)
    return path


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--out", type=Path, default=ROOT / "docs" / "figures", help="output folder")
    p.add_argument("--duration", type=float, default=30.0, help="seconds per paper figure")
    p.add_argument("--points", type=int, default=13, help="k2 values in margins.png")
    p.add_argument(
        "--noise",
        choices=["constant", "uniform", "gaussian"],
        default="constant",
        help="zeta in the paper figures (default: constant noise_bound)",
    )
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--skip-margins", action="store_true", help="only the paper's four figures")
    args = p.parse_args(argv)
    args.out.mkdir(parents=True, exist_ok=True)
    paper_figures(args.out, args.duration, args.seed, args.noise)
    if not args.skip_margins:
        margin_figure(args.out, args.points, args.seed)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
