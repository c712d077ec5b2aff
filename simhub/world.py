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

    Inside the margin and heading away from the centre, the robot turns
    toward the centre at up to ``max_turn_radps``; elsewhere it keeps its
    nominal turn rate. The command, not the pose, changes: the steering shows
    in the odometry.
    """
    near_wall = (
        abs(pose.x_m) > half_width_m - margin_m or abs(pose.y_m) > half_height_m - margin_m
    )
    if not near_wall:
        return nominal_omega_radps
    to_centre_rad = math.atan2(-pose.y_m, -pose.x_m)
    heading_error_rad = wrap_angle_rad(to_centre_rad - pose.yaw_rad)
    if abs(heading_error_rad) < 0.5 * math.pi:
        return nominal_omega_radps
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
