"""Tests written by an outside attacker against the claims of the columnar shard (lane, packed batches,
SyncGroup, TickPace, the bus's threads, lmid up's grouping): each failed on the code it attacked, and
passes on the fix."""
