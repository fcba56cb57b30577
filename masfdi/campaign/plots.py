"""PNG figures of a campaign, drawn from campaign.json's dict alone (so they can be redrawn from the file)."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from masfdi.report.plots import _pyplot, _write


def plot_campaign(summary: dict, out_dir: Path) -> list[Path]:
    return [plot_missed_detection(summary, out_dir / "missed_detection.png"),
            plot_delays(summary, out_dir / "delays.png"),
            plot_confusion(summary, out_dir / "confusion.png")]


def plot_missed_detection(summary: dict, path: Path) -> Path:
    """Missed-detection rate (network: no agent flags) against the amplitude factor, one line per fault,
    with the 95 % Clopper-Pearson interval as error bars."""
    plt = _pyplot()
    fig, ax = plt.subplots(figsize=(6, 4))
    for label, m in summary["missed_detection"].items():
        pts = [(float(a), r["network"]) for a, r in m["by_factor"].items() if r["network"]["rate"] is not None]
        if not pts:
            continue
        x = np.array([p[0] for p in pts])
        y = np.array([p[1]["rate"] for p in pts])
        err = np.array([[y[k] - p[1]["ci95"][0], p[1]["ci95"][1] - y[k]] for k, p in enumerate(pts)]).T
        ax.errorbar(x, y, yerr=err, marker="o", capsize=3, label=f"{label} (agent {m['agent']})")
    ax.set_xscale("log")
    ax.set_xlabel("fault amplitude factor (x the spec's amplitude)")
    ax.set_ylabel("missed-detection rate")
    ax.set_ylim(-0.05, 1.05)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=8)
    ax.set_title(f"missed detections, scenario {summary['scenario']}")
    return _write(plt, fig, path)


def plot_delays(summary: dict, path: Path) -> Path:
    """Detection (first agent) and isolation (all agents) delay quantiles per fault."""
    plt = _pyplot()
    fig, axes = plt.subplots(1, 2, figsize=(9, 4), sharey=True)
    labels = list(summary["detection_delay"])
    for ax, key, sub, title in ((axes[0], "detection_delay", "network", "detection (first agent)"),
                                (axes[1], "isolation_delay", "all_agents", "isolation (every agent)")):
        for k, label in enumerate(labels):
            q = summary[key][label][sub]
            if q["n"] == 0:
                continue
            ax.plot([q["p10"], q["p90"]], [k, k], color="tab:blue", lw=4, alpha=0.5)
            ax.plot([q["p50"]], [k], "o", color="tab:blue")
            ax.plot([q["max"]], [k], "x", color="tab:red")
        ax.set_yticks(range(len(labels)), labels)
        ax.set_xlabel("delay after the fault's start [s]")
        ax.set_title(title + ": p10-p90, median o, max x", fontsize=9)
        ax.grid(True, alpha=0.3)
    fig.suptitle(f"delays, scenario {summary['scenario']}")
    return _write(plt, fig, path)


def plot_confusion(summary: dict, path: Path) -> Path:
    """Heat map of the isolation confusion matrix, rows normalised, counts written in the cells."""
    plt = _pyplot()
    counts = summary["confusion"]["counts"]
    rows = list(counts)
    cols = list(counts[rows[0]])
    m = np.array([[counts[r][c] for c in cols] for r in rows], dtype=float)
    share = m / np.maximum(m.sum(axis=1, keepdims=True), 1)
    fig, ax = plt.subplots(figsize=(1.2 + 0.8 * len(cols), 1.2 + 0.6 * len(rows)))
    ax.imshow(share, cmap="Blues", vmin=0, vmax=1)
    for r in range(len(rows)):
        for c in range(len(cols)):
            ax.text(c, r, str(int(m[r, c])), ha="center", va="center",
                    color="white" if share[r, c] > 0.6 else "black", fontsize=8)
    ax.set_xticks(range(len(cols)), cols)
    ax.set_yticks(range(len(rows)), rows)
    ax.set_xlabel("agent named")
    ax.set_ylabel("true faulty agent")
    ax.set_title("isolation confusion, (case, agent) pairs", fontsize=9)
    return _write(plt, fig, path)
