"""A fixed-size latency histogram: O(1) memory however long the run."""

from __future__ import annotations

import bisect
import math

# Log-spaced bin edges from 10 us to 10 s, 100 bins per decade (about 2.3 % wide).
BINS_PER_DECADE = 100
_EDGES_S = tuple(10 ** (-5 + k / BINS_PER_DECADE) for k in range(6 * BINS_PER_DECADE + 1))
MAX_S = _EDGES_S[-1]
# How far a percentile's upper edge may lie above the true value.
BIN_WIDTH = 10 ** (1 / BINS_PER_DECADE) - 1


class LatencyHistogram:
    def __init__(self, counts: list[int] | None = None) -> None:
        self.counts = list(counts) if counts is not None else [0] * (len(_EDGES_S) + 1)
        if len(self.counts) != len(_EDGES_S) + 1:
            raise ValueError("histogram counts do not match the bins")

    def add(self, seconds: float) -> None:
        if math.isfinite(seconds):
            self.counts[bisect.bisect_right(_EDGES_S, seconds)] += 1

    @property
    def n(self) -> int:
        return sum(self.counts)

    def merge(self, other: "LatencyHistogram") -> "LatencyHistogram":
        return LatencyHistogram([a + b for a, b in zip(self.counts, other.counts)])

    def percentile_s(self, q: float) -> float | None:
        """The upper edge of the bin holding the q-th percentile (an upper bound,
        within BIN_WIDTH); infinity if it lies beyond the last edge (MAX_S)."""
        total = self.n
        if total == 0:
            return None
        rank = q / 100.0 * total
        seen = 0
        for i, c in enumerate(self.counts):
            seen += c
            if seen >= rank and c:
                return _EDGES_S[i] if i < len(_EDGES_S) else math.inf
        return math.inf

    def summary_ms(self) -> dict[str, float | int | None]:
        """n, p50, p90 and p99 in ms; a percentile beyond MAX_S is None, and
        ``n_beyond_max`` counts the values there."""
        out: dict[str, float | int | None] = {"n": self.n, "n_beyond_max": self.counts[-1]}
        for name, q in (("p50", 50), ("p90", 90), ("p99", 99)):
            v = self.percentile_s(q)
            out[name] = None if v is None or math.isinf(v) else round(v * 1e3, 3)
        return out
