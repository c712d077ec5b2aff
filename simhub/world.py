"""Pure pieces of the simulated world: the border steering and sensor limits."""

from __future__ import annotations

import math

from agent.models import Pose, wrap_angle_rad

STEER_GAIN_PER_S = 2.0


def steer_turn_rate_radps(
    pose: Pose,
    nominal_omega_radps: float,
    half_width_m: float,
    half_height_m: float,
    margin_m: float,
    max_turn_radps: float,
) -> float:
    """The commanded turn rate after the border policy.

    Inside the margin of a wall and moving toward that wall, the robot turns
    toward the centre of the area at up to ``max_turn_radps``; elsewhere it
    keeps its nominal turn rate. The command changes, not the pose: the
    steering shows in the odometry. With a turn radius v / max_turn under the
    margin, a robot never reaches the wall.
    """
    cos_yaw = math.cos(pose.yaw_rad)
    sin_yaw = math.sin(pose.yaw_rad)
    toward_wall = (
        (pose.x_m > half_width_m - margin_m and cos_yaw > 0.0)
        or (pose.x_m < margin_m - half_width_m and cos_yaw < 0.0)
        or (pose.y_m > half_height_m - margin_m and sin_yaw > 0.0)
        or (pose.y_m < margin_m - half_height_m and sin_yaw < 0.0)
    )
    if not toward_wall:
        return nominal_omega_radps
    to_centre_rad = math.atan2(-pose.y_m, -pose.x_m)
    heading_error_rad = wrap_angle_rad(to_centre_rad - pose.yaw_rad)
    turn = STEER_GAIN_PER_S * heading_error_rad
    return max(-max_turn_radps, min(max_turn_radps, turn))


def sensor_sees(range_m: float, bearing_rad: float, max_range_m: float, fov_deg: float) -> bool:
    """Whether a target at (range, bearing) is inside the sensor's limits.

    ``max_range_m == 0`` means unlimited; ``fov_deg == 360`` sees all round.
    """
    if max_range_m > 0.0 and range_m > max_range_m:
        return False
    if fov_deg < 360.0 and abs(bearing_rad) > math.radians(0.5 * fov_deg):
        return False
    return True
