"""The localization methods, by name: the one list that the command line,
the tables and the runners share. It imports nothing heavy, so that the
command line can name the methods without loading numpy."""

from __future__ import annotations

from typing import NamedTuple


class Method(NamedTuple):
    label: str  # in tables and plots
    summary: str  # in --help
    runner: str  # its function in swarmloc.eval.methods


METHODS: dict[str, Method] = {
    "dr": Method("DR", "dead reckoning, odometry only", "run_dr"),
    "l-ekf": Method("L-EKF", "each robot alone, with the known landmarks", "run_l_ekf"),
    "de-ekf": Method("DE-EKF", "the paper's decentralized EKF", "run_de_ekf"),
    "c-ekf": Method("C-EKF", "a centralized joint EKF, the accuracy reference", "run_c_ekf"),
}


def label_of(method: str) -> str:
    return METHODS[method].label if method in METHODS else method


def parse_methods(text: str) -> tuple[str, ...]:
    """'all' or a comma-separated list of method names, each once."""
    if text == "all":
        return tuple(METHODS)
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in METHODS]
    if bad or not names:
        raise ValueError(f"unknown method(s) {bad or text!r}; choose from {', '.join(METHODS)} or 'all'")
    if len(set(names)) != len(names):
        raise ValueError(f"method listed twice in {text!r}")
    return names
