"""Refused messages: counted per kind, and said once per kind per interval.

Every process that receives messages (agents, the simhub, the launcher, the
viewer) refuses what it cannot use and carries on. A flood of one kind of
bad input is one log line per ``LOG_INTERVAL_S``, the next line saying how
many were not said; the counts per kind go into the process's report and,
summed, into the run's ``summary.json``.
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Callable

LOG_INTERVAL_S = 10.0

# The kinds of refusal.
UNDECODABLE = "undecodable"  # not a message of this protocol, or a field out of its range
TOO_LARGE = "too-large"  # over protocol.messages.MAX_MESSAGE_BYTES: not read
WRONG_SENDER = "wrong-sender"  # names another sender than its key does
MISADDRESSED = "misaddressed"  # for another robot
UNKNOWN_SENDER = "unknown-sender"  # from a robot not of the team
UNEXPECTED = "unexpected"  # a kind of message this receiver does not take
DUPLICATE = "duplicate"  # a second input for one step
INCONSISTENT = "inconsistent"  # parts of one step's inputs that disagree
OFF_SCHEDULE = "off-schedule"  # an anchor the schedule does not name
TOO_FAR = "too-far"  # for a step or stamp too far ahead of the present
TOO_OLD = "too-old"  # for a stamp the filter has passed
UNSOLICITED = "unsolicited"  # a reply to no request waited for: late, or never asked
BUFFER_FULL = "buffer-full"  # more waiting inputs than the buffer holds
FAILED = "failed"  # its handling raised: a defect of the receiver's, not of the input
INCOMPLETE = "incomplete"  # a step's inputs that never all came, in real time: it went on without them

KINDS = (UNDECODABLE, TOO_LARGE, WRONG_SENDER, MISADDRESSED, UNKNOWN_SENDER, UNEXPECTED, DUPLICATE, INCONSISTENT,
         OFF_SCHEDULE, TOO_FAR, TOO_OLD, UNSOLICITED, BUFFER_FULL, FAILED, INCOMPLETE)


class Rejections:
    """Counts of refused messages per kind, and a rate-limited log of them."""

    def __init__(self, say: Callable[[str], None], interval_s: float = LOG_INTERVAL_S) -> None:
        self.counts: Counter[str] = Counter()
        self._say = say
        self._interval_s = interval_s
        self._said_at_s: dict[str, float] = {}
        self._unsaid: Counter[str] = Counter()

    def note(self, kind: str, text: str, now_s: float) -> None:
        """Count one refusal of ``kind``; say ``text`` unless this kind was said in the last interval."""
        self.counts[kind] += 1
        last = self._said_at_s.get(kind)
        if last is not None and now_s - last < self._interval_s:
            self._unsaid[kind] += 1
            return
        self._said_at_s[kind] = now_s
        unsaid = self._unsaid.pop(kind, 0)
        more = f" (and {unsaid} more of this kind unsaid; {self.counts[kind]} in all)" if unsaid else ""
        self._say(f"refused ({kind}): {text}{more}")

    @property
    def total(self) -> int:
        return sum(self.counts.values())

    def summary(self) -> str:
        """One line of every kind's count, e.g. 'undecodable 6, wrong-sender 3'; '' if none."""
        return ", ".join(f"{k} {n}" for k, n in sorted(self.counts.items()))
