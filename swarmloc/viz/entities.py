"""Rerun entity paths and timeline names: the one place that defines them.

This module does not import rerun, so tests and tools can use the names.
"""

from __future__ import annotations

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
    """The 95 % covariance ellipse of the estimated position."""
    return f"{robot(robot_id)}/estimate/ellipse"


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


def fused_link(robot_id: str) -> str:
    """A line from a partner to this robot, at each belief it was granted."""
    return f"{robot(robot_id)}/fused"


ANCHOR = "world/anchor"  # the stationary robot, highlighted
INTER_AGENT_MESSAGES = "metrics/transport/inter_agent_messages"
INTER_AGENT_BYTES = "metrics/transport/belief_reply_bytes"  # the viewer taps replies only
# How far back the world view shows points, as trails.
TRAIL_S = 10.0


def estimate_trail(robot_id: str) -> str:
    return f"{robot(robot_id)}/estimate_trail"


def truth_trail(robot_id: str) -> str:
    return f"{robot(robot_id)}/truth_trail"


TRAIL_EVERY_STEPS = 5  # trails are re-logged this often
