"""The world: simulated motion, odometry and detections, or real logs."""
