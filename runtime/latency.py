"""Per-stage latency statistics whose memory stays fixed however long the input is."""

from __future__ import annotations

import random

import numpy as np

RESERVOIR = 2048  # latency samples kept per stage for percentiles (memory stays bounded)


class LatencyStats:
    """Count, mean, min, max exactly; percentiles from a fixed-size, seeded reservoir sample."""

    def __init__(self, seed: int = 0) -> None:
        self.n = 0
        self.total = 0.0
        self.min = float("inf")
        self.max = 0.0
        self.sample: list[float] = []
        self._rng = random.Random(seed)

    def add(self, ms: float) -> None:
        self.n += 1
        self.total += ms
        self.min = min(self.min, ms)
        self.max = max(self.max, ms)
        if len(self.sample) < RESERVOIR:
            self.sample.append(ms)
        else:
            j = self._rng.randrange(self.n)
            if j < RESERVOIR:
                self.sample[j] = ms

    def as_dict(self) -> dict:
        if not self.n:
            return {"count": 0}
        s = np.asarray(self.sample)
        return {"count": self.n, "mean_ms": self.total / self.n, "min_ms": self.min, "max_ms": self.max,
                "p50_ms": float(np.percentile(s, 50)), "p95_ms": float(np.percentile(s, 95))}
