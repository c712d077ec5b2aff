"""Relayed inputs: the centralized filter, run by each robot on what it knows.

After Leung, Barfoot and Liu, "Decentralized localization of sparsely-
communicating robot networks: a centralized-equivalent approach", IEEE
Transactions on Robotics 26(1), 2010.

Each robot holds, of every teammate, the inputs of a run of steps from the
first (its odometry and its detections of teammates): a prefix, ``known(l)``
its last step. When a robot detects another, the pair exchange what the other
lacks (two messages: each side's prefixes that are longer than the other's),
so what a robot sensed spreads along the chain of meetings, and no robot
hears every update. From what it holds, each robot runs the joint EKF of the
whole team, as the centralized filter runs it on everything, step by step in
the same order:

- a teammate's odometry of a step predicts it, if held; past the end of its
  prefix a teammate stays where the robot last knew it, with its
  correlations, and is predicted on once its odometry comes;
- a detection of step s is taken once both robots' inputs of step s are held.

So a robot's estimate is the centralized filter's on a subset of the data,
with the cross-correlations exact: no information is counted twice, and
nothing is approximated but by the EKF's linearization. Once the team's
inputs up to a step are all held, nothing about the steps before it can
come: the filter's state there is final, kept as a checkpoint. The states
after it are kept too, and an estimate runs the filter on from the last one
whose step's inputs have not grown since. In a team of two, and when every robot
sees every other at every step, it is the centralized filter exactly.

What it costs: each robot keeps the team's 3N-state filter and the inputs
since its checkpoint, and re-runs the filter over them at each estimate; a
message carries the inputs its receiver lacks (``missing``).
"""

from __future__ import annotations

from collections import Counter
from dataclasses import dataclass
from typing import Sequence

import numpy as np

from agent import joint
from agent.ekf import Outcome
from agent.filter import ControlNoise, MeasurementNoise
from agent.joint import Mat, Vec
from agent.models import motion_step


@dataclass(frozen=True)
class StepInputs:
    """What one robot sensed in one step."""

    odometry: tuple[float, float, float] | None  # v_mps, omega_radps, dt_s; None: it stood still
    detections: tuple[tuple[str, float, float], ...]  # of teammates: (target, range_m, bearing_rad)


class RelayEstimator:
    """One robot's relayed inputs and the joint filter it runs on them."""

    def __init__(self, robot_id: str, team: Sequence[str], x0: Vec, p0: Mat, control: ControlNoise,
                 measurement: MeasurementNoise, gate_nis: float) -> None:
        self.robot_id = robot_id
        self.team = tuple(team)
        self._index = {r: i for i, r in enumerate(self.team)}
        self.inputs: dict[str, list[StepInputs]] = {r: [] for r in self.team}
        self._control, self._measurement, self._gate_nis = control, measurement, gate_nis
        self._checkpoint: tuple[int, Vec, Mat] = (-1, x0.copy(), p0.copy())  # (last final step, x, P)
        # The filter after each step past the checkpoint, as far as computed, with what became of this
        # robot's own detections in it; and the first of those steps whose inputs have grown since: the
        # states before it still hold.
        self._after: list[tuple[Vec, Mat, Counter[Outcome]]] = []
        self._stale_from = 0
        self._final_outcomes: Counter[Outcome] = Counter()  # of its detections in the steps up to the checkpoint

    def known(self, robot_id: str) -> int:
        """The last step of ``robot_id``'s inputs held (-1: none)."""
        return len(self.inputs[robot_id]) - 1

    def sensed(self, step_inputs: StepInputs) -> None:
        """This robot's own inputs of its next step."""
        self._grew(self.robot_id)
        self.inputs[self.robot_id].append(step_inputs)

    def missing(self, other: RelayEstimator) -> dict[str, list[StepInputs]]:
        """What this robot holds that ``other`` lacks: what a message to it carries."""
        return {r: held[other.known(r) + 1:] for r, held in self.inputs.items() if len(held) > len(other.inputs[r])}

    def take(self, sent: dict[str, list[StepInputs]]) -> None:
        """Inputs a teammate sent: each robot's, continuing the prefix held."""
        for r, more in sent.items():
            if more:
                self._grew(r)
                self.inputs[r].extend(more)

    def _grew(self, robot_id: str) -> None:
        """``robot_id``'s inputs are to grow from their next step: the filter's states from there are stale."""
        self._stale_from = min(self._stale_from, self.known(robot_id) + 1)

    @property
    def checkpoint_step(self) -> int:
        return self._checkpoint[0]

    def estimate(self, step: int) -> tuple[Vec, Mat]:
        """The joint filter's state after ``step``, on the inputs held: from the last state that still holds,
        computed on; the checkpoint moves on to the last step whose inputs are all held."""
        base = self._checkpoint[0]
        valid = min(len(self._after), self._stale_from - base - 1, step - base)  # states that still hold
        del self._after[valid:]
        x, p = self._after[-1][:2] if self._after else self._checkpoint[1:]
        x, p = x.copy(), p.copy()
        for s in range(base + 1 + valid, step + 1):
            outcomes = self._step(x, p, s)
            self._after.append((x.copy(), p.copy(), outcomes))
        self._stale_from = step + 1
        final = min(step, *(self.known(r) for r in self.team))
        if final > base:
            for _, _, outcomes in self._after[:final - base]:
                self._final_outcomes.update(outcomes)
            self._checkpoint = (final, *self._after[final - base - 1][:2])
            del self._after[:final - base]
        return x, p

    def outcomes(self) -> Counter[Outcome]:
        """What became of this robot's own detections (fused, gated, degenerate) in the filter as last run."""
        total = Counter(self._final_outcomes)
        for _, _, outcomes in self._after:
            total.update(outcomes)
        return total

    def _step(self, x: Vec, p: Mat, s: int) -> Counter[Outcome]:
        """Step ``s`` of the joint filter: the held odometry, then the held detections, in team order;
        returns what became of this robot's own."""
        mine: Counter[Outcome] = Counter()
        held = {r: ins[s] for r, ins in self.inputs.items() if len(ins) > s}
        for r, ins in held.items():
            if ins.odometry is not None:
                v, w, dt = ins.odometry
                l = self._index[r]
                m_v, m_w = self._control.covariance(v, w, dt)
                joint.predict_blocks(x, p, l, motion_step(joint.pose_of(x, l), v, w, dt), m_v, m_w)
        for r in self.team:  # the centralized filter's order: observers in team order
            if r not in held:
                continue
            for target, range_m, bearing_rad in held[r].detections:
                if target in held:
                    var_r, var_b = self._measurement.variances(range_m)
                    outcome = joint.update_detection(x, p, self._index[r], self._index[target], range_m,
                                                     bearing_rad, var_r, var_b, self._gate_nis)
                    if r == self.robot_id:
                        mine[outcome] += 1
        return mine


def pose_block(x: Vec, p: Mat, robot_index: int) -> tuple[Vec, Mat]:
    """One robot's pose and 3x3 covariance in the joint state."""
    k = 3 * robot_index
    return x[k:k + 3], p[k:k + 3, k:k + 3]
