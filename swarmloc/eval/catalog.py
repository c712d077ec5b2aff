"""The localization methods, by name: the one list that the command line,
the tables and the runners share. It imports nothing heavy, so that the
command line can name the methods without loading numpy."""

from __future__ import annotations

from typing import NamedTuple


class Method(NamedTuple):
    label: str  # in tables and plots
    summary: str  # in --help
    runner: str  # its function in swarmloc.eval.methods
    fusion: str = ""  # a decentralized method: its fusion rule (agent.fusion.FUSION_RULES)
    ordered: bool = True  # a decentralized method: with the near-to-far order


# The fusion rules (agent.fusion.FUSION_RULES), each with its label.
RULE_LABELS = {"ekf": "EKF", "ci": "CI", "split-ci": "SCI"}


def decentralized(fusion: str, ordered: bool = True) -> str:
    """The name of the decentralized method fusing by rule ``fusion``."""
    return f"de-{fusion}" + ("" if ordered else "-unordered")


METHODS: dict[str, Method] = {
    "dr": Method("DR", "dead reckoning, odometry only", "run_dr"),
    "l-ekf": Method("L-EKF", "each robot alone, with the known landmarks", "run_l_ekf"),
    **{decentralized(rule, ordered): Method(
        f"DE-{label}" + ("" if ordered else " unordered"),
        ("the paper's decentralized EKF" if rule == "ekf" else f"the decentralized scheme, fusing by rule {rule}")
        + ("" if ordered else ", every detection fused with the target's predicted belief, no order"),
        "run_de_ekf", rule, ordered)
       for ordered in (True, False) for rule, label in RULE_LABELS.items()},
    "de-pairwise": Method("DE-PW", "each detection fused into both robots, with pairwise cross-covariance factors "
                          "(Luft et al. 2018; in process, and on time-stamped agents with --fusion pairwise)",
                          "run_de_pairwise"),
    "de-pairwise-ordered": Method("DE-PW ordered", "the pairwise rule, fusing only what the near-to-far order allows "
                                  "(in process only)", "run_de_pairwise_ordered"),
    "de-relay": Method("DE-RL", "each robot runs the centralized filter on the inputs it holds, which a detection's "
                       "pair exchange (Leung et al. 2010; in process, and on time-stamped agents with --fusion relay)",
                       "run_de_relay"),
    "c-ekf": Method("C-EKF", "a centralized joint EKF, the accuracy reference", "run_c_ekf"),
}
# What 'all' runs: these, and the decentralized method of the chosen rule.
_ALL = ("dr", "l-ekf", "c-ekf")


def label_of(method: str) -> str:
    return METHODS[method].label if method in METHODS else method


def parse_methods(text: str, fusion: str = "ekf") -> tuple[str, ...]:
    """'all' (the references and the decentralized method of rule ``fusion``) or a
    comma-separated list of method names, each once."""
    if text == "all":
        return _ALL[:2] + (decentralized(fusion),) + _ALL[2:]
    names = tuple(n.strip() for n in text.split(",") if n.strip())
    bad = [n for n in names if n not in METHODS]
    if bad or not names:
        raise ValueError(f"unknown method(s) {bad or text!r}; choose from {', '.join(METHODS)} or 'all'")
    if len(set(names)) != len(names):
        raise ValueError(f"method listed twice in {text!r}")
    return names
