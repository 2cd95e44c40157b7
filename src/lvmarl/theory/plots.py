"""Figures for the theory commands. matplotlib is imported on first use, with the Agg backend."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np


def _pyplot():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _positive(values: Any) -> np.ndarray:
    """Values as float with non-positive or missing entries masked, so log axes can draw them."""
    array = np.array([np.nan if v is None else v for v in values], dtype=np.float64)
    return np.where(array > 0.0, array, np.nan)


def plot_prop1(data: dict[str, Any], path: str | Path) -> None:
    """Per-position curves of prop1.json (lists of length 2N) on a log y axis, saved to `path`."""
    plt = _pyplot()
    m = np.asarray(data["position"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    curves = [
        ("expected_ratio", "P(E) R on E (raw)", "C0", "-o"),
        ("expected_ratio_product", "E_new[R] exact (raw)", "C0", ":s"),
        ("bound", "paper bound 1.5^(m-1)/2", "k", "--"),
        ("variance", "Var[R A] (raw)", "C3", "-^"),
        ("expected_ratio_clipped", "P(E) min(R,1) (clip)", "C2", "-o"),
        ("variance_clipped", "Var[min(R,1) A] (clip)", "C1", "-^"),
    ]
    for key, label, color, style in curves:
        ax.plot(m, _positive(data[key]), style, color=color, label=label, markersize=4)
    ax.set_yscale("log")
    ax.set_xlabel("position m in the update order")
    ax.set_ylabel("value")
    ax.set_title(f"Proposition 1, 2N = {len(m)}, C = {data['C']}")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_converge(data: dict[str, Any], path: str | Path) -> None:
    """NE gap of Algorithm 1 against K on log-log axes with a c / sqrt(K) guide, saved to `path`."""
    plt = _pyplot()
    K = np.asarray(data["K"], dtype=np.float64)
    mean = _positive(data["nash_gap_mean"])
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    slope = data["fitted_slope"]
    label = "gap averaged over pi_0..pi_{K-1}"
    if slope is not None:
        label += f" (slope {slope:.2f})"
    ax.plot(K, mean, "-o", label=label)
    ax.plot(K, _positive(data["nash_gap_last"]), "-s", label="gap of pi_K", alpha=0.7)
    anchor = np.nanmax(mean * np.sqrt(K)) if np.isfinite(mean).any() else 1.0
    ax.plot(K, anchor / np.sqrt(K), "k--", label="O(1/sqrt(K)) reference")
    ax.set_xscale("log")
    ax.set_yscale("log")
    ax.set_xlabel("iterations K")
    ax.set_ylabel("NE gap")
    ax.set_title(f"Algorithm 1 on {data['game']} ({data['weight']} weight, beta = {data['beta']})")
    ax.grid(True, which="both", alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
