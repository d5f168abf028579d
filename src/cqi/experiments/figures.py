"""The paper's figures, from finished trials: reward against tree size, and the two
sensitivity studies."""

from __future__ import annotations

import statistics
from collections import defaultdict
from collections.abc import Sequence
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from matplotlib.figure import Figure

FLOOR = -150.0  # rewards below are drawn on the floor line, and counted in the legend


def _clip(values: Sequence[float]) -> tuple[list[float], int]:
    return [max(v, FLOOR) for v in values], sum(v < FLOOR for v in values)


def size_reward_points(results: list[dict[str, Any]]) -> list[list[tuple[int, float]]]:
    """Per run: (nodes, reward) of each pre-split tree, then of the final tree."""
    runs = []
    for r in results:
        points = [
            (s["n_nodes"], s["mean_episode_reward"]) for s in r["snapshots"] if s["mean_episode_reward"] is not None
        ]
        if r["metrics"]["mean_episode_reward"] is not None:
            points.append((r["metrics"]["n_nodes"], r["metrics"]["mean_episode_reward"]))
        runs.append(points)
    return runs


def reward_vs_size(series: dict[str, list[dict[str, Any]]], title: str) -> Figure:
    """Each tree evaluated as it stood just before its next split: reward against size."""
    fig, ax = plt.subplots(figsize=(7.5, 4.8), constrained_layout=True)
    colours = ["#d62728", "#ff9896", "#1f77b4", "#2ca02c", "#9467bd"]
    for (label, results), colour in zip(series.items(), colours, strict=False):
        runs = size_reward_points(results)
        by_size: dict[int, list[float]] = defaultdict(list)
        clipped = 0
        for points in runs:
            if not points:
                continue
            xs, ys = zip(*points, strict=True)
            ys_clipped, n = _clip(ys)
            clipped += n
            ax.plot(xs, ys_clipped, color=colour, alpha=0.15, linewidth=0.8)
            for x, y in points:
                by_size[x].append(y)
        sizes = sorted(by_size)
        medians, _ = _clip([statistics.median(by_size[s]) for s in sizes])
        note = f", {clipped} points below {FLOOR:g}" if clipped else ""
        ax.plot(sizes, medians, color=colour, linewidth=2.2, marker="o", markersize=3,
                label=f"{label}: median over {len(runs)} runs{note}")  # fmt: skip
    ax.axhline(FLOOR, color="grey", linewidth=0.5, linestyle=":")
    ax.set_xscale("log")
    ax.set_xlabel("tree size (nodes), log scale")
    ax.set_ylabel("mean reward per episode (evaluation, epsilon 0.05)")
    ax.set_title(title)
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    return fig


def sensitivity(results: list[dict[str, Any]], parameter: str, title: str, log_x: bool) -> Figure:
    """Mean reward and tree size (mean +/- standard deviation over trials) against one
    hyperparameter."""
    by_value: dict[float, list[dict[str, Any]]] = defaultdict(list)
    for r in results:
        by_value[r["spec"]["params"][parameter]].append(r["metrics"])
    values = sorted(by_value)
    fig, (top, bottom) = plt.subplots(2, 1, figsize=(7.0, 6.0), sharex=True, constrained_layout=True)
    for ax, metric, label in (
        (top, "mean_episode_reward", "mean reward per episode"),
        (bottom, "n_nodes", "tree size (nodes)"),
    ):
        means, spreads = [], []
        for v in values:
            xs = [m[metric] for m in by_value[v] if m[metric] is not None]
            means.append(statistics.mean(xs) if xs else float("nan"))
            spreads.append(statistics.stdev(xs) if len(xs) > 1 else 0.0)
        ax.errorbar(values, means, yerr=spreads, marker="o", capsize=3, linewidth=1.5)
        if metric == "mean_episode_reward":
            medians = [statistics.median(m[metric] for m in by_value[v]) for v in values]
            ax.plot(values, medians, linestyle="--", marker="x", label="median over trials")
            ax.legend(fontsize=8)
        ax.set_ylabel(label)
        ax.grid(True, which="both", alpha=0.3)
    if log_x:
        bottom.set_xscale("log")
    bottom.set_xlabel(parameter + (" (log scale)" if log_x else ""))
    n = len(next(iter(by_value.values()))) if by_value else 0
    top.set_title(f"{title} (mean +/- std over {n} trials)")
    return fig
