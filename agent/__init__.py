"""The EKF agent of one robot: pure models, filter steps and agent logic."""
