"""Trajectories in TUM format: one line per pose, ``stamp x y z qx qy qz qw``.

A planar pose is written with z = 0 and the yaw as a rotation about z
(qz = sin(yaw/2), qw = cos(yaw/2)). Rows with no pose (NaN: before a robot
starts, or where truth is unknown) are left out. evo and most SLAM tools
read this format.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np


def tum_lines(stamps_s: np.ndarray, poses: np.ndarray) -> list[str]:
    """Lines for (samples,) stamps and (samples, 3) poses (x, y, yaw)."""
    lines = []
    for t, (x, y, yaw) in zip(stamps_s.tolist(), poses.tolist()):
        if not (math.isfinite(x) and math.isfinite(y) and math.isfinite(yaw)):
            continue
        lines.append(f"{t:.6f} {x:.9f} {y:.9f} 0 0 0 {math.sin(0.5 * yaw):.12f} {math.cos(0.5 * yaw):.12f}")
    return lines


def write_tum(path: Path, stamps_s: np.ndarray, poses: np.ndarray) -> None:
    path.write_text("".join(line + "\n" for line in tum_lines(stamps_s, poses)))


def read_tum(path: Path) -> tuple[np.ndarray, np.ndarray]:
    """(stamps, poses x y yaw) of a planar TUM file."""
    rows = np.loadtxt(path, ndmin=2)
    if rows.size == 0:
        return np.empty(0), np.empty((0, 3))
    yaw = 2.0 * np.arctan2(rows[:, 6], rows[:, 7])
    return rows[:, 0], np.column_stack([rows[:, 1], rows[:, 2], yaw])
