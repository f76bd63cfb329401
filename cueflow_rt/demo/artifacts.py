"""The demo's pictures: the trajectory (commanded vs measured joints), the latency histogram and
a frame strip. Matplotlib with the Agg backend, imported when called."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import numpy.typing as npt

from cueflow_rt.bridge.observation_loop import Exchange

__all__ = ["frame_strip", "latency_histogram", "trajectory_plot", "write_png"]

NAMES = ("joint1", "joint2", "joint3", "joint4", "joint5", "joint6", "gripper")


def _pyplot() -> Any:
    import matplotlib  # here, not at the top: only the plots need it (and it is slow to load)

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def trajectory_plot(
    path: Path,
    t: npt.NDArray[np.float64],
    commanded: npt.NDArray[np.float64],
    measured: npt.NDArray[np.float64],
    held: npt.NDArray[np.float64],
    task_end_s: float | None = None,
) -> None:
    plt = _pyplot()
    fig, axes = plt.subplots(7, 1, figsize=(8.0, 11.0), sharex=True)
    for j, ax in enumerate(axes):
        scale, unit = (1e3, "mm") if j == 6 else (1.0, "rad")
        ax.plot(t, commanded[:, j] * scale, lw=1.2, label="commanded (on the bus)")
        ax.plot(t, measured[:, j] * scale, lw=1.0, ls="--", label="measured (feedback)")
        if held.size and held.any():
            ax.fill_between(t, 0, 1, where=held > 0, color="orange", alpha=0.2,
                            transform=ax.get_xaxis_transform(), label="stall hold")  # fmt: skip
        if task_end_s is not None:
            ax.axvline(task_end_s, color="grey", lw=0.8, ls=":")
        ax.set_ylabel(f"{NAMES[j]}\n{unit}", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0].legend(fontsize=7, loc="upper right")
    axes[-1].set_xlabel("time since activation (s); dotted: task end, then the return")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def latency_histogram(path: Path, exchanges: Sequence[Exchange]) -> None:
    plt = _pyplot()
    rtt = np.array([e.round_trip_ms for e in exchanges])
    infer = np.array([e.server_infer_ms for e in exchanges if e.server_infer_ms is not None])
    fig, ax = plt.subplots(figsize=(6.4, 3.6))
    if rtt.size:
        bins = np.linspace(0.0, max(float(rtt.max()), 1.0) * 1.05, 40)
        ax.hist(rtt, bins=bins, alpha=0.7, label=f"observation -> chunk (n={rtt.size})")
        if infer.size:
            ax.hist(infer, bins=bins, alpha=0.7, label="server inference")
        ax.axvline(1e3 / 15.0, color="k", ls=":", lw=1, label="action period (66.7 ms)")
        ax.legend(fontsize=8)
    else:
        ax.text(0.5, 0.5, "no replies", ha="center", va="center", transform=ax.transAxes)
    ax.set_xlabel("ms")
    ax.set_ylabel("requests")
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def frame_strip(
    frames: Sequence[tuple[float, npt.NDArray[np.uint8], npt.NDArray[np.uint8]]], count: int = 6
) -> npt.NDArray[np.uint8]:
    """Top: reduced third-person frames at evenly spaced times; bottom: the policy's views of
    both cameras at the same times, enlarged. ``frames``: (time s, snapshot, views)."""
    if not frames:
        raise ValueError("no frames to put in a strip")
    picks = np.linspace(0, len(frames) - 1, min(count, len(frames))).round().astype(int)
    top, bottom = [], []
    for i in picks:
        t, shot, views = frames[int(i)]
        small = np.ascontiguousarray(shot.copy())
        cv2.putText(small, f"t={t:.1f}s", (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.5,
                    (255, 255, 255), 1, cv2.LINE_AA)  # fmt: skip
        top.append(small)
        side = small.shape[1] // len(views)
        pair = [cv2.resize(v, (side, side), interpolation=cv2.INTER_NEAREST) for v in views]
        row = np.concatenate(pair, axis=1)
        pad = small.shape[1] - row.shape[1]
        bottom.append(np.pad(row, ((0, 0), (0, pad), (0, 0))))
    return np.concatenate([np.concatenate(top, axis=1), np.concatenate(bottom, axis=1)], axis=0)


def write_png(path: Path, rgb: npt.NDArray[np.uint8]) -> None:
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write {path}")
