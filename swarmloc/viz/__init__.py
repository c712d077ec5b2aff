"""Rerun: the live viewer process, its entity paths, and serving recordings to a browser."""
