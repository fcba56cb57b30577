"""Figures of a run: the paper's Figs. 2-4, the decisions over time, and the topology (Fig. 1) it lacks."""
from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:  # annotations only: the figures need no design machinery (cvxpy) at import
    from masfdi.design.synthesis import Design

FIGURES = ("residual_evaluation", "decisions", "estimation_errors", "topology")
FORMATS = ("png", "pdf", "svg")
_FONT = 8  # pt: legends and tick labels stay readable when the figure is scaled into a page


def _pyplot():
    import matplotlib
    matplotlib.use("Agg")  # files only: no display on CI machines
    import matplotlib.pyplot as plt
    return plt


def plot_all(design: Design, results, thresholds: dict[int, float], out_dir: Path,
             formats: tuple[str, ...] = ("png",)) -> list[Path]:
    """Every figure of :data:`FIGURES`, once per format; returns the files written."""
    out_dir = Path(out_dir)
    paths = []
    for fmt in formats:
        paths += [plot_evaluations(design, results, thresholds, out_dir / f"residual_evaluation.{fmt}"),
                  plot_decisions(design, results, out_dir / f"decisions.{fmt}"),
                  plot_estimation_errors(design, results, out_dir / f"estimation_errors.{fmt}"),
                  plot_topology(design, out_dir / f"topology.{fmt}")]
    return [p for p in paths if p is not None]


def _write(plt, fig, path: Path) -> Path:
    """Lay out, save and close a figure (every masfdi figure goes through here)."""
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def _save(plt, fig, axes, title: str, path: Path) -> Path:
    axes[-1, 0].set_xlabel("time [s]")
    fig.suptitle(title, fontsize=_FONT + 2)
    return _write(plt, fig, path)


def _shade_faults(ax, design: Design, label: bool = True):
    """Fault intervals in red, each labelled with its agent (f1, f4, ...) at the top of the axes."""
    for f in design.spec.faults:
        ax.axvspan(f.start, f.stop, color="tab:red", alpha=0.12, lw=0)
        if label:
            ax.text((f.start + f.stop) / 2, 0.97, f"f{f.agent}", transform=ax.get_xaxis_transform(),
                    ha="center", va="top", fontsize=_FONT, color="tab:red")


def plot_evaluations(design: Design, results, thresholds: dict[int, float], path: Path) -> Path:
    """J_r,i(t) of every residual component against J_th,i (Figs. 3 and 4)."""
    plt = _pyplot()
    n = len(design.agents)
    fig, axes = plt.subplots(n, 1, figsize=(9, 2.3 * n), sharex=True, squeeze=False)
    for ax, ad in zip(axes[:, 0], design.agents):
        m = ad.model
        i = m.agent
        for b, j in enumerate(m.neighbors):
            for k in range(m.ny):
                col = b * m.ny + k + 1
                ax.plot(results.time, results.signals[f"agent{i}_observer.J[{col}]"], lw=0.8,
                        label=rf"$J(r_{{{i}{j}}}[{k + 1}])$")
        ax.axhline(thresholds[i], color="k", ls="--", lw=1, label=rf"$J_{{th,{i}}}$")
        # The initial transient (x̂0 = 0 while x0 != 0) would set the scale; it is excluded from
        # calibration and alarms anyway, so the axis shows what comes after t_skip.
        t_skip = design.spec.evaluation.t_skip
        after = results.time >= t_skip
        peak = max(float(results.block(f"agent{i}_observer", "J", m.nz)[after].max()), thresholds[i])
        ax.set_ylim(0, 1.2 * peak)
        ax.axvspan(0, t_skip, color="0.85", lw=0)
        _shade_faults(ax, design)
        ax.set_ylabel(rf"$J_{{r,{i}}}$, $J_{{th,{i}}}$", fontsize=_FONT + 1)
        ax.tick_params(labelsize=_FONT)
        ax.legend(fontsize=_FONT, ncol=min(4, m.nz + 1), loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(plt, fig, axes, f"Residual evaluation of every agent, {design.spec.scenario} faults "
                                 f"(red: fault intervals; grey: t < t_skip, no alarms)", path)


def plot_decisions(design: Design, results, path: Path) -> Path:
    """Whom every agent names faulty over time (0: nobody), faults shaded: Algorithm 1 at a glance."""
    plt = _pyplot()
    ids = list(design.spec.ids)
    n = len(design.agents)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.3 * n + 0.8), sharex=True, squeeze=False)
    level = {0: 0, **{a: k + 1 for k, a in enumerate(ids)}}  # agent ids need not be 1..N
    for ax, ad in zip(axes[:, 0], design.agents):
        i = ad.model.agent
        named = results.signals[f"agent{i}_observer.decision"].astype(int)
        ax.step(results.time, [level.get(int(v), 0) for v in named], where="post", lw=1.2, color="tab:blue")
        _shade_faults(ax, design)
        ax.set_yticks(range(len(ids) + 1), ["none"] + [str(a) for a in ids], fontsize=_FONT)
        ax.set_ylim(-0.4, len(ids) + 0.6)
        ax.set_ylabel(f"agent {i}\nnames", fontsize=_FONT + 1)
        ax.tick_params(axis="x", labelsize=_FONT)
        ax.grid(axis="y", color="0.9", lw=0.6)
    return _save(plt, fig, axes, f"Isolation decisions (Algorithm 1), {design.spec.scenario} faults", path)


def plot_estimation_errors(design: Design, results, path: Path, agents: tuple[int, ...] = (1, 4)) -> Path:
    """e_Ni = x_Ni - x̂_Ni of the chosen agents (Fig. 2); None when every agent's neighbourhood has a plant
    FMU of the user's (their states are not outputs)."""
    external = set(design.spec.external)
    candidates = [a for a in design.agents if not external & set(a.model.members)]
    chosen = [a for a in candidates if a.model.agent in agents] or candidates[:2]
    if not chosen:
        return None
    plt = _pyplot()
    fig, axes = plt.subplots(len(chosen), 1, figsize=(9, 2.6 * len(chosen)), sharex=True, squeeze=False)
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    styles = ("-", "--", ":", "-.")  # once the colours repeat, the line style tells the states apart
    for ax, ad in zip(axes[:, 0], chosen):
        m = ad.model
        xhat = results.block(f"agent{m.agent}_observer", "xhat", m.n)
        x = np.hstack([results.block(f"agent{j}_plant", "x", size) for j, size in zip(m.members, m.state_sizes)])
        labels = [rf"$x_{{{j},{k + 1}}}$" for j, size in zip(m.members, m.state_sizes) for k in range(size)]
        for c in range(m.n):
            ax.plot(results.time, x[:, c] - xhat[:, c], lw=0.8, color=colours[c % len(colours)],
                    ls=styles[(c // len(colours)) % len(styles)], label=labels[c])
        _shade_faults(ax, design)
        ax.set_ylabel(rf"$x_{{N{m.agent}}} - \hat x_{{N{m.agent}}}$", fontsize=_FONT + 1)
        ax.tick_params(labelsize=_FONT)
        ax.legend(fontsize=_FONT, ncol=2, loc="upper left", bbox_to_anchor=(1.0, 1.0))
    return _save(plt, fig, axes, f"Estimation errors, {design.spec.scenario} faults", path)


def plot_topology(design: Design, path: Path) -> Path:
    """The communication graph (the paper's Fig. 1 is missing from its source). Each edge end is
    labelled with the neighbour's block number in that agent's residual (its order in N_i)."""
    plt = _pyplot()
    ids = design.spec.ids
    angle = {i: 2 * np.pi * k / len(ids) + np.pi / 2 for k, i in enumerate(ids)}
    pos = {i: np.array([np.cos(a), np.sin(a)]) for i, a in angle.items()}
    fig, ax = plt.subplots(figsize=(4.5, 4.5))
    for a in design.spec.agents:
        for j in a.neighbors:
            if a.id < j:
                ax.plot(*zip(pos[a.id], pos[j]), color="0.5", lw=1.5, zorder=1)
    for a in design.spec.agents:
        for b, j in enumerate(a.neighbors):
            at = pos[a.id] + 0.3 * (pos[j] - pos[a.id])  # near agent a's end of the edge
            ax.text(*at, str(b + 1), fontsize=_FONT, ha="center", va="center", zorder=3,
                    bbox={"boxstyle": "circle,pad=0.15", "fc": "white", "ec": "0.6", "lw": 0.6})
    for a in design.spec.agents:
        ax.scatter(*pos[a.id], s=700, color="tab:blue", zorder=2)
        ax.text(*pos[a.id], str(a.id), color="white", ha="center", va="center", fontsize=12, zorder=4)
    ax.set_xlim(-1.35, 1.35)
    ax.set_ylim(-1.35, 1.35)
    ax.set_title("Communication graph\n(at each edge end: the neighbour's block\nin that agent's residual r_i)",
                 fontsize=_FONT + 1)
    ax.set_aspect("equal")
    ax.axis("off")
    return _write(plt, fig, path)
