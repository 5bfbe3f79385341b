"""Per-key token buckets: times are passed in, never read from a clock."""

import pytest

from companion.ratelimit import RateLimiter, for_period


def passed(rl, key, times):
    return sum(rl.allow(key, t) for t in times)


def test_a_burst_passes_and_the_excess_at_the_same_instant_is_dropped():
    rl = RateLimiter(rate=60.0, burst=10)
    assert [rl.allow("a", 5.0) for _ in range(12)] == [True] * 10 + [False] * 2


def test_tokens_refill_at_the_rate_up_to_the_burst():
    rl = RateLimiter(rate=10.0, burst=5)
    assert passed(rl, "a", [0.0] * 5) == 5
    assert rl.allow("a", 0.05) is False  # half a token
    assert rl.allow("a", 0.1) is True  # one
    assert passed(rl, "a", [100.0] * 10) == 5  # a long pause refills no more than the burst


def test_a_flood_gets_the_rate_through_and_no_more():
    rl = RateLimiter(rate=60.0, burst=10)
    times = [i * 0.001 for i in range(10_000)]  # 1000 a second for 10 s
    assert passed(rl, "a", times) == pytest.approx(10 + 60 * 10, abs=1)


def test_each_key_has_its_own_bucket():
    rl = RateLimiter(rate=1.0, burst=2)
    assert passed(rl, "a", [0.0] * 5) == 2
    assert passed(rl, "b", [0.0] * 5) == 2


def test_a_clock_stepping_back_refills_nothing():
    rl = RateLimiter(rate=10.0, burst=2)
    passed(rl, "a", [10.0, 10.0])
    assert rl.allow("a", 9.0) is False
    assert rl.allow("a", 10.05) is False  # still measured from 10.0, not from 9.0
    assert rl.allow("a", 10.1) is True


def test_buckets_are_bounded_full_ones_are_forgotten_and_new_keys_share_an_overflow_bucket():
    rl = RateLimiter(rate=1.0, burst=1, max_keys=3)
    for key in "abc":
        assert rl.allow(key, 0.0)
    assert passed(rl, "d", [0.0, 0.0]) == 1  # table full: d gets the overflow bucket's one token
    assert rl.allow("e", 0.0) is False  # which e shares
    assert len(rl) == 4  # a, b, c and the overflow bucket
    assert rl.allow("f", 5.0) is True  # a, b, c have refilled: forgotten, f gets its own bucket
    assert len(rl) == 2


def test_for_period_allows_three_times_the_nominal_rate_and_half_a_second_of_burst():
    rl = for_period(0.05)
    assert rl.rate == pytest.approx(60.0) and rl.burst == 10


def test_a_sender_at_the_nominal_rate_is_never_limited_even_catching_up_after_a_stall():
    T = 0.05
    rl = for_period(T)
    times = [k * T + 0.004 * ((k * 7) % 5) for k in range(200)]  # 20 Hz with a few ms of jitter
    times += [10.5] * 10  # a 0.5 s stall of the network: ten samples at once
    times += [10.5 + k * T for k in range(1, 100)]
    assert all(rl.allow(2, t) for t in times)


def test_rate_and_burst_must_be_positive():
    with pytest.raises(ValueError):
        RateLimiter(rate=0.0, burst=1)
    with pytest.raises(ValueError):
        RateLimiter(rate=1.0, burst=0.5)
