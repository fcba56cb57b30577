"""PNG figures of a run: the paper's Figs. 2-4 and the topology (Fig. 1) it lacks."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from .design import Design


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")  # files only: no display on CI machines
    import matplotlib.pyplot as plt
    return plt


def plot_all(design: Design, results, thresholds: dict[int, float], out_dir: Path) -> list[Path]:
    return [plot_evaluations(design, results, thresholds, out_dir / "residual_evaluation.png"),
            plot_estimation_errors(design, results, out_dir / "estimation_errors.png"),
            plot_topology(design, out_dir / "topology.png")]


def _save(plt, fig, axes, title: str, path: Path) -> Path:
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _shade_faults(ax, design: Design):
    for f in design.spec.faults:
        ax.axvspan(f.start, f.stop, color="tab:red", alpha=0.12, lw=0)


def plot_evaluations(design: Design, results, thresholds: dict[int, float], path: Path) -> Path:
    """J_r_i(t) of every residual component against J_th,i (Figs. 3 and 4)."""
    plt = _pyplot()
    n = len(design.agents)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.2 * n), sharex=True, squeeze=False)
    for ax, ad in zip(axes[:, 0], design.agents):
        m = ad.model
        for b, j in enumerate(m.neighbors):
            for k in range(m.ny):
                col = b * m.ny + k + 1
                ax.plot(results.time, results.signals[f"agent{m.agent}_observer.J[{col}]"], lw=0.8,
                        label=f"J r{m.agent}{j}[{k + 1}]")
        ax.axhline(thresholds[m.agent], color="k", ls="--", lw=1, label="J_th")
        _shade_faults(ax, design)
        # The initial transient (x̂0 = 0 while x0 != 0) would set the scale; it is excluded from
        # calibration and alarms anyway, so the axis shows what comes after t_skip.
        t_skip = design.spec.evaluation.t_skip
        after = results.time >= t_skip
        peak = max(float(results.block(f"agent{m.agent}_observer", "J", m.nz)[after].max()), thresholds[m.agent])
        ax.set_ylim(0, 1.15 * peak)
        ax.axvspan(0, t_skip, color="0.85", lw=0)
        ax.set_ylabel(f"agent {m.agent}")
        ax.legend(fontsize=6, ncol=4, loc="upper right")
    return _save(plt, fig, axes, f"Residual evaluation J_r, {design.spec.scenario} faults "
                                 f"(red: fault intervals, grey: t < t_skip)", path)


def plot_estimation_errors(design: Design, results, path: Path, agents: tuple[int, ...] = (1, 4)) -> Path:
    """e_Ni = x_Ni - x̂_Ni of the chosen agents (Fig. 2)."""
    plt = _pyplot()
    chosen = [a for a in design.agents if a.model.agent in agents] or list(design.agents[:2])
    fig, axes = plt.subplots(len(chosen), 1, figsize=(9, 2.6 * len(chosen)), sharex=True, squeeze=False)
    for ax, ad in zip(axes[:, 0], chosen):
        m = ad.model
        xhat = results.block(f"agent{m.agent}_observer", "xhat", m.n)
        x = np.hstack([results.block(f"agent{j}_plant", "x", size) for j, size in zip(m.members, m.state_sizes)])
        labels = [f"x{j}[{k + 1}]" for j, size in zip(m.members, m.state_sizes) for k in range(size)]
        for c in range(m.n):
            ax.plot(results.time, x[:, c] - xhat[:, c], lw=0.8, label=f"e {labels[c]}")
        _shade_faults(ax, design)
        ax.set_ylabel(f"e_N{m.agent}")
        ax.legend(fontsize=6, ncol=6, loc="upper right")
    return _save(plt, fig, axes, f"Estimation errors x_Ni - x̂_Ni, {design.spec.scenario} faults", path)


def plot_topology(design: Design, path: Path) -> Path:
    """The communication graph (the paper's Fig. 1 is missing from its source)."""
    plt = _pyplot()
    ids = design.spec.ids
    angle = {i: 2 * np.pi * k / len(ids) + np.pi / 2 for k, i in enumerate(ids)}
    pos = {i: (np.cos(a), np.sin(a)) for i, a in angle.items()}
    fig, ax = plt.subplots(figsize=(4, 4))
    for a in design.spec.agents:
        for j in a.neighbors:
            if a.id < j:
                ax.plot(*zip(pos[a.id], pos[j]), color="0.4", lw=1.5, zorder=1)
    for a in design.spec.agents:
        ax.scatter(*pos[a.id], s=700, color="tab:blue", zorder=2)
        ax.text(*pos[a.id], str(a.id), color="white", ha="center", va="center", fontsize=12, zorder=3)
    ax.set_title("Communication graph")
    ax.set_aspect("equal")
    ax.axis("off")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path
