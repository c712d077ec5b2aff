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

``RelayEstimator`` runs the rule by step (the simulated scenario);
``TimedRelay`` by time stamp (logs and live robots, in process and in the
agents), where what a robot holds of a teammate is bounded by a place in
the order of the team's inputs, not by a step.
"""

from __future__ import annotations

import copy
import heapq
import math
from bisect import bisect_right
from collections import Counter
from dataclasses import dataclass
from typing import Iterator, Mapping, NamedTuple, Sequence


from agent import joint
from agent.ekf import Outcome
from agent.filter import ControlNoise, MeasurementNoise
from agent.joint import Mat, Vec
from agent.models import Cov3, Pose, motion_step
from agent.timedjoint import KnownLandmark, TimedJoint
from agent.timeline import FRAME, MOTION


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


# --- by time stamp ---------------------------------------------------------------------

# How often a TimedRelay keeps its filter, in inputs run (about 0.6 s of an MRCLAM log): an
# exchange runs the filter on from the last kept before the first place it changed.
SNAPSHOT_EVERY = 200
# The fewest inputs of a robot forgotten at once, once every teammate holds them (``TimedRelay._drop``).
DROP_EVERY = 1000

# A place in the order of the team's inputs: (stamp_s, rank), rank = kind * N + the robot's index in
# the team. The order is the in-process replay's: by stamp, odometry before frames, then team order.
Place = tuple[float, float]
NOWHERE: Place = (-math.inf, 0.0)
# An input's key: its place, then its number among its robot's inputs (a robot may have two at a place).
Key = tuple[float, float, float]
_FIRST: Key = (-math.inf, 0.0, -1.0)
_LAST: Key = (math.inf, 0.0, 0.0)


class TimedInput(NamedTuple):
    """One input of one robot: its control from ``stamp_s`` on, or a camera frame."""

    stamp_s: float
    kind: int  # MOTION or FRAME
    v_mps: float  # motion only (0 for a frame)
    omega_radps: float
    sightings: tuple[tuple[str, float, float], ...]  # frame only: (target, range_m, bearing_rad)


class RobotStart(NamedTuple):
    """Where a robot's filter starts: its prior."""

    stamp_s: float
    pose: Pose
    cov: Cov3


class Holding(NamedTuple):
    """What a robot holds of one robot: every input at places up to ``bound``, ``count`` inputs."""

    bound: Place
    count: int


class Section(NamedTuple):
    """One robot's part of a relay message: its inputs from number ``first`` on, and the
    bound the sender holds them to; its start, if the receiver may lack it."""

    robot: str
    bound: Place
    first: int
    start: RobotStart | None
    inputs: tuple[TimedInput, ...]


class RelayError(ValueError):
    """Relayed inputs that do not continue what is held (a gap, or places out of order)."""


def _upto(place: Place) -> Key:
    """The last key at ``place``: every input at it or before comes at or before this."""
    return (place[0], place[1], math.inf)


class Exchange(NamedTuple):
    """What one detection's pair sent: the Seen's holdings and sections, the Answer's sections."""

    observer: str
    target: str
    place: Place
    held: dict[str, Holding]  # the observer's, in its Seen
    answered: dict[str, Holding]  # the target's, in its Answer
    seen: tuple[Section, ...]
    answer: tuple[Section, ...]


def exchange(observer: TimedRelay, target: TimedRelay, place: Place) -> Exchange:
    """A detection at ``place`` in process, as the agents make it: the target, which has
    every input of its own before the detection, takes the observer's Seen (its holdings, and
    what it holds past what it last learned the target holds) and answers with what the
    observer lacks, and its holdings; each then runs its filter on.

    Each learns only what it knows the other holds: the observer, the target's holdings
    as answered; the target, the observer's as the Seen gave them (it cannot know that
    its Answer arrives)."""
    target.reach(place)
    held = observer.holdings()
    seen = observer.missing_for(observer.known[target.me], target.me)
    answer, answered = target.answer(observer.me, held, seen)
    target.settle()
    observer.answered(target.me, answer, answered)
    return Exchange(observer.me, target.me, place, held, answered, seen, answer)


class TimedRelay:
    """One robot's relayed inputs, by time stamp, and C-EKF's filter (``TimedJoint``) on them.

    ``bound[l]``: every input of robot ``l`` up to a place is held. A robot's own
    bound moves with its inputs, and to the place of an exchange it answers (in
    lockstep every input of its own before it has come). A teammate's detection of
    another is taken once the other's inputs up to it are held. ``known[t]`` is
    what the robot last learned that teammate ``t`` holds: a message to ``t``
    carries what it holds past that. ``settle`` runs the filter on from the last
    state that an exchange or an input out of order left valid, and forgets the
    inputs that every teammate is known to hold and that no rerun needs.
    """

    def __init__(self, robot_id: str, team: Sequence[str], landmarks: Mapping[str, KnownLandmark],
                 control: ControlNoise, measurement: MeasurementNoise, gate_nis: float) -> None:
        self.me = robot_id
        self.team = tuple(team)
        self._rank = {r: float(i) for i, r in enumerate(self.team)}
        self._n = len(self.team)
        # Each robot's inputs held, from number dropped[r] on (the earlier ones every teammate holds).
        self.inputs: dict[str, list[TimedInput]] = {r: [] for r in self.team}
        self.dropped: dict[str, int] = dict.fromkeys(self.team, 0)
        self._places: dict[str, list[Place]] = {r: [] for r in self.team}
        self.bound: dict[str, Place] = dict.fromkeys(self.team, NOWHERE)
        self.starts: dict[str, RobotStart] = {}
        self.known: dict[str, dict[str, Holding]] = {
            t: dict.fromkeys(self.team, Holding(NOWHERE, 0)) for t in self.team if t != robot_id}
        self.filter = TimedJoint(self.team, landmarks, control, measurement, gate_nis)
        self._every = SNAPSHOT_EVERY  # read here, so that a test may set the module's
        self._run = 0  # inputs run since the filter was made
        self._snapshots: list[tuple[Key, TimedJoint]] = [(_FIRST, copy.deepcopy(self.filter))]
        self._applied: Key = _FIRST  # the key of the last input run
        self._valid: Key = _LAST  # the states after inputs up to this key still hold
        self._drop_due = False  # whether what may be forgotten has grown since it was last looked at

    def place(self, robot: str, stamp_s: float, kind: int) -> Place:
        return (stamp_s, kind * self._n + self._rank[robot])

    def holdings(self) -> dict[str, Holding]:
        """What this robot holds: what its Seen tells the target."""
        return {r: Holding(self.bound[r], self.count(r)) for r in self.team}

    def count(self, robot: str) -> int:
        """How many of ``robot``'s inputs are held, from its first: those dropped too."""
        return self.dropped[robot] + len(self.inputs[robot])

    def start(self, robot: str, start: RobotStart) -> None:
        """A robot's prior, once known: its block, uncorrelated, in the filter and in every state
        kept (nothing of it was run before, so each holds it as it would have from the first)."""
        if robot in self.starts:
            return
        self.starts[robot] = start
        for f in (self.filter, *(kept for _, kept in self._snapshots)):
            f.start(robot, *start)

    def own(self, item: TimedInput) -> None:
        """This robot's next input."""
        self._add(self.me, (item,), self.count(self.me))
        self._raise(self.me, self.place(self.me, item.stamp_s, item.kind))

    def reach(self, place: Place) -> None:
        """Every input of this robot before ``place`` has been taken: its bound moves there."""
        self._raise(self.me, place)

    def missing_for(self, held: Mapping[str, Holding], receiver: str | None = None) -> tuple[Section, ...]:
        """What this robot holds past ``held``, robot by robot (none of ``receiver``'s own:
        a robot holds all of its own)."""
        out = []
        for r in self.team:
            theirs = held.get(r, Holding(NOWHERE, 0))
            if r == receiver or (self.bound[r] <= theirs.bound and self.count(r) <= theirs.count):
                continue
            # (never before what was dropped: every teammate was known to hold that)
            first = max(min(theirs.count, self.count(r)), self.dropped[r])
            start = self.starts.get(r) if theirs.bound == NOWHERE else None
            out.append(Section(r, self.bound[r], first, start, tuple(self.inputs[r][first - self.dropped[r]:])))
        return tuple(out)

    def accepts(self, stamp_s: float, kind: int) -> bool:
        """Whether an input of this robot's own comes at or after its last (else: too old)."""
        places = self._places[self.me]
        return not places or self.place(self.me, stamp_s, kind) >= places[-1]

    def take(self, sections: Sequence[Section]) -> None:
        """A teammate's sections: each robot's inputs past those held, and its bound; this
        robot's own are left (it holds them all). All or nothing: ``RelayError`` for a section
        that does not continue what is held, in order, from the robot's start, within its bound."""
        counts = {r: self.count(r) for r in self.team}
        last = {r: max(places[-1] if places else NOWHERE, self.bound[r]) for r, places in self._places.items()}
        # (every input held of a robot is at or before its bound: a new one comes at it or after)
        starts = dict(self.starts)
        for sec in sections:  # a robot's inputs may come in several sections, each continuing the last
            r = sec.robot
            if r not in counts:
                raise RelayError(f"inputs of {r!r}, who is not in the team")
            if r == self.me:
                continue
            if sec.first > counts[r]:
                raise RelayError(f"inputs of {r!r} from number {sec.first}, but {counts[r]} are held")
            if sec.start is not None:
                starts.setdefault(r, sec.start)
            new = sec.inputs[counts[r] - sec.first:]
            if new and r not in starts:
                raise RelayError(f"inputs of {r!r}, whose start is not known")
            for item in new:
                place = self.place(r, item.stamp_s, item.kind)
                if place < last[r] or place > sec.bound or item.stamp_s < starts[r].stamp_s:
                    raise RelayError(f"an input of {r!r} at {item.stamp_s:.3f} s out of order: before what is held, "
                                     "past the bound it came with, or before the robot's start")
                last[r] = place
            counts[r] = max(counts[r], sec.first + len(sec.inputs))
        for sec in sections:
            if sec.robot == self.me:
                continue
            if sec.start is not None:
                self.start(sec.robot, sec.start)
            held = self.count(sec.robot)
            self._add(sec.robot, sec.inputs[held - sec.first:], held)
            self._raise(sec.robot, sec.bound)

    def answer(self, observer: str, held: Mapping[str, Holding], sections: Sequence[Section]
               ) -> tuple[tuple[Section, ...], dict[str, Holding]]:
        """The target's half of an exchange: take what the observer's Seen brought (``RelayError``
        if it does not continue what is held) and learn what the observer holds; return what it
        lacks and this robot's holdings, the Answer's. The filter is run on by ``settle``."""
        self.take(sections)
        back = self.missing_for(held, observer)
        self.learned(observer, held)  # what we know it holds: our Answer may not arrive
        return back, self.holdings()

    def answered(self, target: str, sections: Sequence[Section], held: Mapping[str, Holding]) -> None:
        """The observer's half: the target's Answer, its inputs and its holdings."""
        self.take(sections)
        self.learned(target, held)

    def learned(self, teammate: str, held: Mapping[str, Holding]) -> None:
        """What a teammate holds, as an exchange with it told."""
        known = self.known[teammate]
        self._drop_due = True  # what every teammate holds may have grown
        for r, h in held.items():
            if r in known:
                k = known[r]
                known[r] = Holding(max(k.bound, h.bound), max(k.count, h.count))

    def _add(self, robot: str, items: Sequence[TimedInput], first: int) -> None:
        if not items:
            return
        places = self._places[robot]
        new = [self.place(robot, i.stamp_s, i.kind) for i in items]
        last = places[-1] if places else NOWHERE
        if any(b < a for a, b in zip([last, *new], new)):
            raise RelayError(f"inputs of {robot!r} out of order")
        key = (*new[0], first - 0.5)
        if key < self._applied:
            self._valid = min(self._valid, key)
        self.inputs[robot].extend(items)
        places.extend(new)

    def _raise(self, robot: str, bound: Place) -> None:
        old = self.bound[robot]
        if bound <= old:
            return
        self.bound[robot] = bound
        if _upto(old) < self._applied and self._sighted(robot, old, bound):
            self._valid = min(self._valid, _upto(old))  # a detection of it run before may now be taken

    def _sighted(self, robot: str, after: Place, upto: Place) -> bool:
        """Whether a frame held at a place in (after, upto] detects ``robot``."""
        for r, places in self._places.items():
            if r == robot:
                continue
            items = self.inputs[r]
            for k in range(bisect_right(places, after), bisect_right(places, upto)):
                if items[k].kind == FRAME and any(s[0] == robot for s in items[k].sightings):
                    return True
        return False

    def settle(self) -> None:
        """Run the filter over every input held up to this robot's own bound (its clock: a
        teammate's inputs past it wait until its own reach them, as the centralized filter would
        take them), from the last state still valid, on."""
        if self._valid < self._applied:
            while len(self._snapshots) > 1 and self._snapshots[-1][0] > self._valid:
                self._snapshots.pop()
            self._applied, kept = self._snapshots[-1]
            self.filter = copy.deepcopy(kept)
        limit = _upto(self.bound[self.me])
        for key, robot, item in heapq.merge(*(self._after(r, self._applied) for r in self.team)):
            if key > limit:
                break
            self._apply(robot, item, key)
        self._valid = _LAST
        final = _upto(min(self.bound.values()))
        while len(self._snapshots) > 1 and self._snapshots[1][0] <= final:
            self._snapshots.pop(0)
            self._drop_due = True
        if self._drop_due:
            self._drop()

    def _drop(self) -> None:
        """Forget the inputs that every teammate is known to hold and that no rerun needs (up to
        the oldest state kept): no message will carry them again. In runs of DROP_EVERY, so that
        the lists are not shifted at every input."""
        self._drop_due = False
        oldest = self._snapshots[0][0]
        for r in self.team:
            known = min((held[r].count for held in self.known.values()), default=0)
            places, off = self._places[r], self.dropped[r]
            n = min(known - off, self._index_after(r, oldest))
            if n >= DROP_EVERY:
                del self.inputs[r][:n]
                del places[:n]
                self.dropped[r] += n

    def _index_after(self, robot: str, key: Key) -> int:
        """The index, among ``robot``'s inputs held, of its first input whose key is past ``key``."""
        places, number = self._places[robot], key[2] - self.dropped[robot]
        place = (key[0], key[1])
        i = bisect_right(places, place)
        while i > 0 and places[i - 1] == place and i - 1 > number:  # (a robot's inputs at one place: by number)
            i -= 1
        return i

    def _after(self, robot: str, key: Key) -> Iterator[tuple[Key, str, TimedInput]]:
        places, off, items = self._places[robot], self.dropped[robot], self.inputs[robot]
        for j in range(self._index_after(robot, key), len(places)):
            yield (*places[j], float(j + off)), robot, items[j]

    def _apply(self, robot: str, item: TimedInput, key: Key) -> None:
        f = self.filter
        if robot in f.blocks:
            if item.kind == MOTION:
                f.odometry(robot, item.stamp_s, item.v_mps, item.omega_radps)
            else:
                place = key[:2]
                bound = self.bound
                f.frame(robot, item.stamp_s, tuple(s for s in item.sightings if s[0] not in bound
                                                   or bound[s[0]] >= place))
        self._applied = key
        self._run += 1
        if self._run % self._every == 0:
            self._snapshots.append((key, copy.deepcopy(f)))

    def belief_at(self, robot: str, stamp_s: float) -> tuple[Pose, Cov3] | None:
        return self.filter.belief_at(robot, stamp_s)

    def outcomes(self) -> Counter[str]:
        """What became of this robot's own detections in the filter as last run."""
        return Counter({kind: n for (r, kind), n in self.filter.outcomes.items() if r == self.me})

    def outcome_count(self, outcome: Outcome) -> int:
        """How many of this robot's own detections came out so (an agent asks after every input)."""
        return self.filter.outcomes[self.me, outcome.value]
