"""Evaluation in one process: the localization methods, their metrics, run folders and plots."""
