"""Rerun entity paths and timeline names: the one place that defines them.

This module does not import rerun, so tests and tools can use the names.
"""

from __future__ import annotations

import colorsys
import re
import zlib

APPLICATION_ID = "swarmloc"

# Timelines.
STEP = "step"  # sequence: the simulation step
SIM_TIME = "sim_time"  # duration: the step's stamp in seconds

WORLD = "world"
LANDMARKS = "world/landmarks"


def robot(robot_id: str) -> str:
    return f"world/robots/{robot_id}"


def estimate(robot_id: str) -> str:
    """The estimated position (Points2D) of a robot."""
    return f"{robot(robot_id)}/estimate"


def estimate_heading(robot_id: str) -> str:
    return f"{robot(robot_id)}/estimate/heading"


def estimate_ellipse(robot_id: str) -> str:
    """The 95 % covariance ellipse of the estimated position, at its true size."""
    return f"{robot(robot_id)}/estimate/ellipse"


# The ellipse a person sees at full view: the 3-sigma contour, magnified.
MAGNIFIED_SIGMA = 3.0
MAGNIFICATION = 10.0


def estimate_ellipse_magnified(robot_id: str) -> str:
    """The 3-sigma ellipse magnified MAGNIFICATION times, about the estimate."""
    return f"{robot(robot_id)}/estimate/ellipse_3sigma_x10"


def truth(robot_id: str) -> str:
    return f"{robot(robot_id)}/truth"


def truth_heading(robot_id: str) -> str:
    return f"{robot(robot_id)}/truth/heading"


def position_error(robot_id: str) -> str:
    return f"metrics/{robot_id}/pos_err_m"


def yaw_error(robot_id: str) -> str:
    return f"metrics/{robot_id}/yaw_err_rad"


def trace_cov(robot_id: str) -> str:
    return f"metrics/{robot_id}/trace_cov"


TEAM_MEAN_ERROR = "metrics/team/mean_pos_err_m"


def nees(robot_id: str) -> str:
    return f"metrics/{robot_id}/nees"


# Lines between the robots that exchanged in a step, one per pair, in the colour
# of what came of the detection.
LINK_KINDS = {
    "detected": (175, 175, 175),  # light grey: the observer asked for the target's belief, no answer yet
    "fused": (60, 160, 60),  # green: the belief was granted
    "refused": (90, 90, 90),  # dark grey: the target ranks after the observer, or the step was stale
    "gated": (160, 200, 0),  # lime: granted, and rejected by the observer's gate (seen in replays only)
}


def links(kind: str) -> str:
    return f"world/links/{kind}"


EVENTS = "events"  # a TextLog: anchor changes, refusals, gating, agents lost and back

ANCHOR = "world/anchor"  # the stationary robot, highlighted
ANCHOR_COLOR = (230, 60, 60)
INTER_AGENT_MESSAGES = "metrics/transport/inter_agent_messages"
INTER_AGENT_BYTES = "metrics/transport/belief_reply_bytes"  # the bytes of replies (the answers)
# How far back the world view shows points, as trails.
TRAIL_S = 10.0


def estimate_trail(robot_id: str) -> str:
    return f"{robot(robot_id)}/estimate_trail"


def truth_trail(robot_id: str) -> str:
    return f"{robot(robot_id)}/truth_trail"


TRAIL_EVERY_STEPS = 10  # trails are re-logged this often


# Robots' hues: oranges and yellows, then cyans, blues, purples and pinks;
# never the anchor's red, nor the links' greens and greys.
_HUE_BANDS = ((0.07, 0.17), (0.47, 0.93))
_GOLDEN = 0.6180339887498949


def robot_color(robot_id: str) -> tuple[int, int, int]:
    """The robot's colour, from its id alone: the same in every run, in the world
    view and in every plot. Ids ending in a number (``r7``, ``robot3``) step
    through the hues by the golden ratio, so neighbours differ; others hash."""
    m = re.search(r"(\d+)$", robot_id)
    n = int(m.group(1)) if m else zlib.crc32(robot_id.encode())
    u = (n * _GOLDEN) % 1.0
    widths = [b - a for a, b in _HUE_BANDS]
    u *= sum(widths)
    for (a, _), w in zip(_HUE_BANDS, widths):
        if u < w:
            hue = a + u
            break
        u -= w
    else:
        hue = _HUE_BANDS[-1][1]
    r, g, b = colorsys.hsv_to_rgb(hue, 0.8, 0.85 if n % 2 else 0.7)
    return round(r * 255), round(g * 255), round(b * 255)
