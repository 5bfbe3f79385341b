"""Per-key token buckets for network input: a sender that floods is cut down before its samples are decoded.

Pure: no clock inside, the caller passes the receive time of each sample. A bucket holds up to ``burst``
tokens and refills at ``rate`` tokens per second; a sample takes one token or is dropped. For the daemon
(:func:`for_period`): 3 x the nominal rate 1/T, and a burst of half a second of samples (10 at 20 Hz), so a
sender that catches up after a stall of the network is not cut, one that sends 3 times too fast is.

The number of buckets is bounded (``max_keys``): a bucket that has refilled to ``burst`` is the same as no
bucket, so those are forgotten first; past that, new keys share one overflow bucket.
"""

from __future__ import annotations

import math
from collections.abc import Hashable

__all__ = ["BURST_S", "RATE_FACTOR", "RateLimiter", "for_period"]

#: Samples per second allowed per key, as a multiple of the nominal rate 1/T.
RATE_FACTOR = 3.0
#: The burst allowed per key, in seconds of samples at the nominal rate.
BURST_S = 0.5

_OVERFLOW = object()


class RateLimiter:
    """Token buckets keyed by any hashable: :meth:`allow` says whether one more sample may pass."""

    def __init__(self, rate: float, burst: float, max_keys: int = 256) -> None:
        if not (rate > 0 and math.isfinite(rate)) or not (burst >= 1 and math.isfinite(burst)):
            raise ValueError(f"rate must be > 0 and burst >= 1, got rate={rate!r} burst={burst!r}")
        self.rate = float(rate)
        self.burst = float(burst)
        self.max_keys = max(int(max_keys), 1)
        self._buckets: dict[Hashable, list[float]] = {}  # key -> [tokens, time of the last update]

    def allow(self, key: Hashable, now: float) -> bool:
        """Take a token from ``key``'s bucket at time ``now`` (s, any monotonic-ish clock; a clock that steps
        back refills nothing). True: let the sample through; False: drop it."""
        b = self._buckets.get(key)
        if b is None:
            if len(self._buckets) >= self.max_keys:
                self._forget_full(now)
            if len(self._buckets) >= self.max_keys:
                b = self._buckets.setdefault(_OVERFLOW, [self.burst, now])
            else:
                b = self._buckets[key] = [self.burst, now]
        tokens = min(self.burst, b[0] + max(now - b[1], 0.0) * self.rate)
        b[1] = max(b[1], now)
        if tokens >= 1.0 - 1e-9:  # (a sender at exactly the rate is not cut by rounding)
            b[0] = max(tokens - 1.0, 0.0)
            return True
        b[0] = tokens
        return False

    def _forget_full(self, now: float) -> None:
        full = [k for k, (tokens, t) in self._buckets.items()
                if k is not _OVERFLOW and tokens + max(now - t, 0.0) * self.rate >= self.burst]
        for k in full:
            del self._buckets[k]

    def __len__(self) -> int:
        return len(self._buckets)


def for_period(T: float, factor: float = RATE_FACTOR, burst_s: float = BURST_S, max_keys: int = 256) -> RateLimiter:
    """The limiter for input nominally sent once per T s: ``factor`` / T per second, a burst of
    ``burst_s`` / T samples (at least ``factor``)."""
    return RateLimiter(factor / T, max(math.ceil(burst_s / T - 1e-9), factor), max_keys)
