"""Success statistics: rates with 95 % Wilson score intervals (sound at the small n of robot evals)."""

from __future__ import annotations

import math
from dataclasses import dataclass


@dataclass(frozen=True)
class Rate:
    successes: int
    trials: int
    low: float
    high: float

    @property
    def rate(self) -> float:
        return self.successes / self.trials if self.trials else float("nan")

    def percent(self) -> str:
        if not self.trials:
            return "n/a"
        return f"{100 * self.rate:.0f} [{100 * self.low:.0f}-{100 * self.high:.0f}]"

    def to_dict(self) -> dict[str, float | int]:
        return {
            "successes": self.successes,
            "trials": self.trials,
            "rate": self.rate,
            "ci95": [self.low, self.high],
        }


def wilson_interval(successes: int, trials: int, z: float = 1.959963984540054) -> tuple[float, float]:
    """Wilson score interval for a binomial proportion (default 95 %)."""
    if trials < 0 or not 0 <= successes <= trials:
        raise ValueError(f"need 0 <= successes <= trials, got {successes}/{trials}")
    if trials == 0:
        return 0.0, 1.0
    p = successes / trials
    denom = 1 + z * z / trials
    centre = (p + z * z / (2 * trials)) / denom
    half = z * math.sqrt(p * (1 - p) / trials + z * z / (4 * trials * trials)) / denom
    return max(0.0, centre - half), min(1.0, centre + half)


def success_rate(flags: list[bool]) -> Rate:
    k, n = int(sum(bool(f) for f in flags)), len(flags)
    low, high = wilson_interval(k, n)
    return Rate(k, n, low, high)
