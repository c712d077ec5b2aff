"""A small progress bar on stderr: redrawn in place on a terminal, sparse lines otherwise."""

from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    def __init__(self, total: int, label: str, stream: TextIO | None = None, enabled: bool = True) -> None:
        self.total = max(1, total)
        self.label = label
        self.stream = stream or sys.stderr
        self.enabled = enabled
        self.done = 0
        self.start_s = time.monotonic()
        self._tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._last_line_pct = -1

    def advance(self, n: int = 1, note: str = "") -> None:
        self.done += n
        if not self.enabled:
            return
        frac = self.done / self.total
        elapsed = time.monotonic() - self.start_s
        eta = elapsed / frac - elapsed if frac > 0 else 0.0
        width = 30
        bar = "#" * int(width * frac) + "." * (width - int(width * frac))
        text = f"{self.label} [{bar}] {self.done}/{self.total} {elapsed:5.1f}s, eta {eta:4.0f}s {note}"
        if self._tty:
            self.stream.write("\r" + text)
            if self.done >= self.total:
                self.stream.write("\n")
        else:
            pct = int(100 * frac) // 10 * 10
            if pct != self._last_line_pct or self.done >= self.total:
                self._last_line_pct = pct
                self.stream.write(text.rstrip() + "\n")
        self.stream.flush()
