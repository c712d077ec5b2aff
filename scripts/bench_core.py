#!/usr/bin/env python3
"""Benchmark of the estimation core: one EKF predict and one update, and
one fusion of a teammate's belief by each fusion rule.

Prints the median time per call over many repeats, for the unrolled
plain-float kernels and, side by side in the same run, for the same maths in
numpy, with their ratio. Then each rule's fusion (``agent.fusion``; the
pairwise rule's pair update, ``agent.pairwise``, is numpy) and the bytes on
the wire per detection: a BeliefRequest and its Belief, as the rule fills
it, between the simulated swarm's agents; a Seen and its Answer between
time-stamped agents. The last line is JSON for scripts.

Targets: predict <= 3 us, update <= 8 us.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import timeit

import numpy as np

from agent.ekf import predict, update_range_bearing
from agent.fusion import make_rule
from agent.filter import RobotFilter
from agent.pairwise import PairwiseFactors, pair_fuse
from protocol.messages import Answer, Belief, BeliefRequest, Seen
from agent.joint import cov3_to_matrix, joseph_update, motion_jacobians, observer_jacobian, target_jacobian
from agent.models import Pose, motion_step, range_bearing, wrap_angle_rad

TARGET_PREDICT_US = 3.0
TARGET_UPDATE_US = 8.0

POSE = Pose(1.0, -2.0, 0.7)
COV = (0.01, 0.001, 0.0005, 0.012, -0.0003, 0.004)
PARTNER = Pose(3.0, 1.0, 0.0)
PARTNER_XY = (0.02, 0.001, 0.015)
Z = (3.62, 0.28)


def plain_predict() -> None:
    predict(POSE, COV, 0.2, 0.4, 0.05, 1e-4, 2.5e-3)


def plain_update() -> None:
    update_range_bearing(POSE, COV, PARTNER.x_m, PARTNER.y_m, PARTNER_XY, Z[0], Z[1], 1e-4, 1e-4, 1e9)


P_NP = cov3_to_matrix(COV)
PJ_NP = np.array([[PARTNER_XY[0], PARTNER_XY[1], 0.0], [PARTNER_XY[1], PARTNER_XY[2], 0.0], [0.0, 0.0, 0.0]])
M_NP = np.diag([1e-4, 2.5e-3])
Q_NP = np.diag([1e-4, 1e-4])


def numpy_predict() -> None:
    step = motion_step(POSE, 0.2, 0.4, 0.05)
    g, v = motion_jacobians(step)
    _ = g @ P_NP @ g.T + v @ M_NP @ v.T


def numpy_update() -> None:
    rb = range_bearing(POSE, PARTNER.x_m, PARTNER.y_m)
    hj = target_jacobian(rb)
    x = np.array(POSE)
    p = P_NP.copy()
    nu = np.array([Z[0] - rb.range_m, wrap_angle_rad(Z[1] - rb.bearing_rad)])
    joseph_update(x, p, observer_jacobian(rb), nu, hj @ PJ_NP @ hj.T + Q_NP, 1e9, [2])


PARTNER_COV = (PARTNER_XY[0], PARTNER_XY[1], 0.0, PARTNER_XY[2], 0.0, 0.003)
INDEPENDENT = tuple(0.5 * c for c in COV)
RULES = {name: make_rule(name, INDEPENDENT) for name in ("ekf", "ci", "split-ci")}


def rule_fuse(name: str):  # type: ignore[no-untyped-def]
    rule, shared = RULES[name], RULES[name].shared()

    def fuse() -> None:
        rule.fuse(POSE, COV, PARTNER, PARTNER_COV, shared, Z[0], Z[1], 1e-4, 1e-4, 1e9)
        if name == "split-ci":
            rule.restore(INDEPENDENT, COV)  # the same input every call
    return fuse


TEAM = ("r1", "r2", "r3", "r4", "r5")


def pairwise_fuse() -> None:
    a = RobotFilter("r1", POSE, COV, fusion=PairwiseFactors("r1", TEAM))
    b = RobotFilter("r2", PARTNER, PARTNER_COV, fusion=PairwiseFactors("r2", TEAM))
    pair_fuse(a, b, Z[0], Z[1], 1e-4, 1e-4, 1e9)


def bytes_per_detection(rule: str, reply_numbers: int) -> int:
    """A BeliefRequest and its Belief under ``rule``, the Belief's ``shared`` carrying ``reply_numbers`` numbers."""
    cov = (0.01, 0.001, 0.0005, 0.001, 0.012, -0.0003, 0.0005, -0.0003, 0.004)
    request = BeliefRequest("robot3", 12.35, 247, "robot2", 1.234567)
    reply = Belief("robot2", 12.35, 247, "robot3", 0.987654, 1.234567, -2.345678, 0.456789, cov,
                   tuple(0.001 * (k + 1) for k in range(reply_numbers)), rule)
    return len(request.encode()) + len(reply.encode())


def seen_answer_bytes(rule: str) -> int:
    """A time-stamped detection's Seen and Answer under ``rule``, encoded: the paper's
    corrects the target here, ci and split-ci the observer, pairwise both."""
    cov = (0.01, 0.001, 0.0005, 0.001, 0.012, -0.0003, 0.0005, -0.0003, 0.004)
    factor = tuple(0.001 * (k + 1) for k in range(9)) if rule == "pairwise" else ()
    shared = tuple(0.001 * (k + 1) for k in range(6)) if rule == "split-ci" else ()
    corrects, outcome = {"ekf": ("target", "fused"), "pairwise": ("both", "fused")}.get(rule, ("observer", "none"))
    seen = Seen("robot3", 1288631420.123, "robot2", 2.345678, 0.345678, 0.987654, 1.234567, -2.345678, cov, False,
                factor, rule)
    answer = Answer("robot2", 1288631420.123, "robot3", corrects, outcome, 1.5, -0.5, 0.25, cov, factor, shared,
                    rule)
    return len(seen.encode()) + len(answer.encode())


def median_us(fn, number: int, repeat: int) -> float:
    fn()
    times = timeit.repeat(fn, number=number, repeat=repeat)
    return statistics.median(times) / number * 1e6


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--number", type=int, default=20000, help="calls per repeat (default: 20000)")
    parser.add_argument("--repeat", type=int, default=15, help="repeats; the median is reported (default: 15)")
    args = parser.parse_args()
    rows = []
    for name, plain, ref, target in (
        ("predict", plain_predict, numpy_predict, TARGET_PREDICT_US),
        ("update", plain_update, numpy_update, TARGET_UPDATE_US),
    ):
        plain_us = median_us(plain, args.number, args.repeat)
        numpy_us = median_us(ref, max(1, args.number // 5), args.repeat)
        rows.append({"kernel": name, "plain_us": plain_us, "numpy_us": numpy_us,
                     "numpy_over_plain": numpy_us / plain_us, "target_us": target, "meets_target": plain_us <= target})
    print(f"python {platform.python_version()} on {platform.machine()}, median of {args.repeat} repeats")
    print(f"{'kernel':<8} {'plain [us]':>11} {'numpy [us]':>11} {'numpy/plain':>12} {'target [us]':>12}  ok")
    for r in rows:
        print(f"{r['kernel']:<8} {r['plain_us']:>11.2f} {r['numpy_us']:>11.2f} {r['numpy_over_plain']:>12.1f} "
              f"{r['target_us']:>12.1f}  {'yes' if r['meets_target'] else 'NO'}")
    # Bytes per detection: the simulated swarm's BeliefRequest and Belief; the
    # time-stamped agents' Seen and Answer (the pairwise rule's carry a factor each).
    shared = {"ekf": 0, "ci": 0, "split-ci": 6}
    fusion = [{"rule": name, "path": "stepped", "fuse_us": median_us(
                   rule_fuse(name), max(1, args.number // (1 if name == "ekf" else 20)), args.repeat),
               "bytes_per_detection": bytes_per_detection(name, n)} for name, n in shared.items()]
    fuse_us = {r["rule"]: r["fuse_us"] for r in fusion}
    fuse_us["pairwise"] = median_us(pairwise_fuse, max(1, args.number // 50), args.repeat)
    fusion += [{"rule": name, "path": "time-stamped", "fuse_us": fuse_us[name],
                "bytes_per_detection": seen_answer_bytes(name)} for name in ("ekf", "ci", "split-ci", "pairwise")]
    print(f"{'rule':<9} {'agents':<13} {'fuse [us]':>10} {'bytes per detection':>20}")
    for r in fusion:
        print(f"{r['rule']:<9} {r['path']:<13} {r['fuse_us']:>10.1f} {r['bytes_per_detection']:>20}")
    print(json.dumps({"bench": "core", "results": rows, "fusion": fusion}))
    return 0 if all(r["meets_target"] for r in rows) else 1


if __name__ == "__main__":
    sys.exit(main())
