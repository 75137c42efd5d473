"""Figures like the paper's: joint angles with ±2σ bands (Fig. 2), a sliding sensor's position (Fig. 3)."""

from __future__ import annotations

from pathlib import Path

import numpy as np


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def joint_angles_figure(path: str | Path, time: np.ndarray, names: list[str], truth: np.ndarray,
                        est: np.ndarray, std: np.ndarray, title: str = "") -> Path:
    """One panel per coordinate: true (solid), estimated (dashed), ±2σ band. Angles in degrees."""
    plt = _plt()
    n = len(names)
    fig, axes = plt.subplots(n, 1, figsize=(9, 1.5 * n + 0.8), sharex=True, squeeze=False)
    for i, ax in enumerate(axes[:, 0]):
        d = np.degrees
        ax.fill_between(time, d(est[:, i] - 2 * std[:, i]), d(est[:, i] + 2 * std[:, i]), color="C1", alpha=0.3,
                        lw=0, label="±2σ")
        ax.plot(time, d(truth[:, i]), "k-", lw=1.0, label="true")
        ax.plot(time, d(est[:, i]), "C1--", lw=1.0, label="estimated")
        ax.set_ylabel(f"{names[i]}\n(deg)", fontsize=8)
    axes[0, 0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[-1, 0].set_xlabel("time (s)")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)


def sensor_position_figure(path: str | Path, time: np.ndarray, label: str, truth: np.ndarray, est: np.ndarray,
                           std: np.ndarray) -> Path:
    """A sensor's position in its segment frame (x, y, z in mm): true and estimated with ±2σ."""
    plt = _plt()
    fig, axes = plt.subplots(3, 1, figsize=(9, 6), sharex=True)
    for i, ax in enumerate(axes):
        mm = 1000.0
        ax.fill_between(time, mm * (est[:, i] - 2 * std[:, i]), mm * (est[:, i] + 2 * std[:, i]), color="C0",
                        alpha=0.3, lw=0, label="±2σ")
        ax.plot(time, mm * truth[:, i], "k-", lw=1.0, label="true")
        ax.plot(time, mm * est[:, i], "C0--", lw=1.0, label="estimated")
        ax.set_ylabel(f"{'xyz'[i]} (mm)")
    axes[0].legend(loc="upper right", fontsize=7, ncol=3)
    axes[0].set_title(f"{label}: position in the segment frame (sliding on the skin)")
    axes[-1].set_xlabel("time (s)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return Path(path)
