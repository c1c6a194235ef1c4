"""The benchmark table's own arithmetic: what a figure called p99 is."""

import pytest

from tests.benchmarks.harness import p50_p99


@pytest.mark.parametrize(
    ("n", "p99"), [(1, 1), (2, 2), (99, 99), (100, 99), (101, 100), (1000, 990), (270_000, 267_300)]
)
def test_p99_is_the_nearest_rank_of_the_samples(n, p99):
    """Of the samples 1..n, shuffled: at least 99 % of them are ≤ the p99, and no smaller sample has that."""
    samples = [float((k * 7919) % n + 1) for k in range(n)]  # a permutation of 1..n (7919 is prime)
    assert sorted(samples) == [float(k) for k in range(1, n + 1)]
    median, found = p50_p99(samples)
    assert found == p99
    assert sum(s <= found for s in samples) >= 0.99 * n > sum(s <= found - 1 for s in samples)
    assert median == (n + 1) / 2
