"""Items of several queues, handed on in the order of their stamps.

The viewer reads each kind of message from a queue of its own (estimates,
truth, belief requests, replies, anchors, the clock). Drained in turn, a busy
queue falls behind the others: at 20 robots the belief traffic is four times
the estimates' volume, and a tick would be drawn before the exchanges of its
own steps were read. Merged by stamp, what is drawn at a step is what the
team had said by then, whatever each queue's volume.

Each queue is taken to be in stamp order (publishers send in order; a
queue is first in, first out). A queue with nothing waiting is taken to be
caught up: nothing older is held back for it.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from typing import Any

# (stamp in seconds, rank): at one stamp, the lower rank first.
Order = tuple[float, int]
Take = Callable[[], "tuple[Order, Any] | None"]


class StampMerge:
    """``take`` gives the waiting item of the smallest order over all queues."""

    def __init__(self, sources: Sequence[Take]) -> None:
        self.sources = list(sources)
        self.heads: list[tuple[Order, Any] | None] = [None] * len(self.sources)
        self.errors = 0  # items ``drain``'s handler raised on: counted and skipped
        self.last_error = ""

    def take(self) -> Any | None:
        """The next item, or None when every queue is empty."""
        best = -1
        for i, source in enumerate(self.sources):
            if self.heads[i] is None:
                self.heads[i] = source()
            head = self.heads[i]
            if head is not None and (best < 0 or head[0] < self.heads[best][0]):  # type: ignore[index]
                best = i
        if best < 0:
            return None
        item = self.heads[best][1]  # type: ignore[index]
        self.heads[best] = None
        return item

    def drain(self, fn: Callable[[Any], None], limit: int | None = None) -> int:
        """Hand the next items (at most ``limit``) to ``fn``, in order; return how many."""
        n = 0
        while limit is None or n < limit:
            item = self.take()
            if item is None:
                break
            try:
                fn(item)
            except Exception as exc:  # one bad item must not stop the reader's loop
                self.errors += 1
                self.last_error = f"{type(exc).__name__}: {exc}"
            n += 1
        return n
