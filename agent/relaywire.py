"""The relay rule's inputs on the wire: ``agent.relay`` sections as ``protocol.messages`` tuples,
and a Seen's or an Answer's sections cut into parts that each fit a message."""

from __future__ import annotations

from typing import Callable, Mapping, Sequence, TypeVar

import msgpack

from agent.models import cov3_of, rowmajor_of, Pose
from agent.relay import FRAME, MOTION, Holding, RelayError, RobotStart, Section, TimedInput
from protocol.messages import MAX_MESSAGE_BYTES, Held, Message, RelayedInput, RelayedSection

# What a part's estimate of its size may miss (msgpack's array headers).
_SLACK_BYTES = 1024
M = TypeVar("M", bound=Message)


def room_for(empty: Message) -> int:
    """What a part's relayed inputs may take in ``empty``, a message of the part's other fields."""
    return MAX_MESSAGE_BYTES - len(empty.encode()) - _SLACK_BYTES


def held_to_wire(holdings: Mapping[str, Holding]) -> Held:
    """The robots held at all (a robot left out is held nowhere)."""
    return tuple((r, h.bound[0], int(h.bound[1]), h.count) for r, h in holdings.items() if h.count or
                 h.bound[0] > float("-inf"))


def held_of_wire(held: Held, team_size: int) -> dict[str, Holding]:
    """Raises ``RelayError`` for a rank outside the team's (a sender with another team)."""
    if any(rank >= 2 * team_size for _, _, rank, _ in held):
        raise RelayError(f"holdings of a rank past a team of {team_size}'s")
    return {r: Holding((stamp_s, float(rank)), n) for r, stamp_s, rank, n in held}


def _input_to_wire(item: TimedInput) -> RelayedInput:
    if item.kind == MOTION:
        return (item.stamp_s, item.v_mps, item.omega_radps)
    return (item.stamp_s, item.sightings)


def _input_of_wire(item: RelayedInput) -> TimedInput:
    if len(item) == 3:
        return TimedInput(item[0], MOTION, item[1], item[2], ())  # type: ignore[misc]
    return TimedInput(item[0], FRAME, 0.0, 0.0, item[1])  # type: ignore[arg-type]


def sections_to_wire(sections: Sequence[Section]) -> tuple[RelayedSection, ...]:
    out = []
    for s in sections:
        start = () if s.start is None else (s.start.stamp_s, *s.start.pose, *rowmajor_of(s.start.cov))
        out.append((s.robot, s.bound[0], int(s.bound[1]), s.first, start,
                    tuple(_input_to_wire(i) for i in s.inputs)))
    return tuple(out)


def sections_of_wire(wire: Sequence[RelayedSection], team_size: int) -> tuple[Section, ...]:
    """Raises ``RelayError`` for a rank outside the team's (a sender with another team)."""
    out = []
    for robot, stamp_s, rank, first, start, items in wire:
        if rank >= 2 * team_size:
            raise RelayError(f"a bound of rank {rank} in a team of {team_size}")
        begin = None if not start else RobotStart(start[0], Pose(*start[1:4]), cov3_of(start[4:]))
        out.append(Section(robot, (stamp_s, float(rank)), first, begin, tuple(_input_of_wire(i) for i in items)))
    return tuple(out)


def in_parts(wire: Sequence[RelayedSection], part_bytes: int) -> list[tuple[RelayedSection, ...]]:
    """The sections cut, between inputs, into parts of at most about ``part_bytes`` each when
    encoded (a section cut in two continues, in the next part, from the input where it was cut;
    its start goes with its first piece). At least one part, maybe empty."""
    parts: list[tuple[RelayedSection, ...]] = []
    part: list[RelayedSection] = []
    size = 0
    for robot, stamp_s, rank, first, start, items in wire:
        head = 64 + 8 * len(start)
        piece: list[RelayedInput] = []
        for item in items:
            n = len(msgpack.packb(item))
            if size + head + n > part_bytes and (piece or part):
                if piece:
                    part.append((robot, stamp_s, rank, first, start, tuple(piece)))
                    first, start, head = first + len(piece), (), 64
                parts.append(tuple(part))
                part, piece, size = [], [], 0
            piece.append(item)
            size += n
        part.append((robot, stamp_s, rank, first, start, tuple(piece)))
        size += head
    parts.append(tuple(part))
    return parts


def messages_in_parts(make: Callable[[tuple[RelayedSection, ...], bool], M], sections: Sequence[Section]) -> list[M]:
    """A Seen's or an Answer's sections as the messages that carry them: ``make(part, more)``
    builds one, and all but the last say more are to come."""
    parts = in_parts(sections_to_wire(sections), room_for(make((), True)))
    return [make(part, k < len(parts) - 1) for k, part in enumerate(parts)]
