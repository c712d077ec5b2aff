"""Robot and landmark ids: short names that are safe inside a key expression."""

from __future__ import annotations

import re
from typing import Iterable

_ID_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_-]{0,63}")

# The sender name of the simhub's messages; no robot may be called so.
SIMHUB = "simhub"


class IdError(ValueError):
    """An id that could break a key expression or a file name."""


def validate_robot_id(robot_id: object, what: str = "robot id") -> str:
    """Return ``robot_id`` if valid: 1-64 of [A-Za-z0-9_-], starting alphanumeric.

    This keeps '/', '*', '$', '?', '#' and whitespace out of key expressions.
    ``what`` names the id in the error (a team's name obeys the same rule).
    """
    if not isinstance(robot_id, str):
        raise IdError(f"{what} must be a string, got {type(robot_id).__name__}")
    if not _ID_RE.fullmatch(robot_id):
        raise IdError(
            f"invalid {what} {robot_id!r}: use 1-64 letters, digits, '_' or '-', "
            "starting with a letter or digit"
        )
    return robot_id


def team_ids(n_robots: int) -> tuple[str, ...]:
    """The ids of a simulated team of n robots: r1 .. rN."""
    if n_robots < 1:
        raise IdError(f"a team needs at least one robot, got {n_robots}")
    return tuple(f"r{i + 1}" for i in range(n_robots))


def validate_team(names: Iterable[object]) -> tuple[str, ...]:
    """A team as an ordered tuple of robot ids: each valid, none twice, at
    least one, and none called ``simhub``."""
    team = tuple(validate_robot_id(n) for n in names)
    if not team:
        raise IdError("a team needs at least one robot")
    twice = sorted({r for r in team if team.count(r) > 1})
    if twice:
        raise IdError(f"the team lists {', '.join(twice)} more than once")
    if SIMHUB in team:
        raise IdError(f"no robot may be called {SIMHUB!r}: it is the simhub's name")
    return team
