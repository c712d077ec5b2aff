"""swarmloc: decentralized cooperative localization of robot teams."""

__version__ = "0.1.0"

# The localization methods, by name (implemented in swarmloc.methods).
METHODS = ("dr", "l-ekf", "de-ekf", "c-ekf")
