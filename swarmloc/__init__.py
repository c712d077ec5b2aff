"""swarmloc: decentralized cooperative localization of robot teams."""

__version__ = "0.1.0"
