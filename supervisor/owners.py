"""Which estimator shard may speak for which robot: the check on each entry of a shard's batch.

A shard's batch (`protocol.batches`) travels on a key that names the shard, and under a fleet's
access table only that shard may put it. What the table cannot say is which robots the shard may
speak for: an entry for another shard's robot would pass it. `ShardOwners` decides, per entry:
- with the fleet file's assignment (`lmid launch` passes it to the supervisor as `--shard
  NAME=R1,R2,...`), a robot's entries are taken from its own shard only, and a robot no shard of
  the table holds is refused;
- without one (`lmid up`, where the assignment is not written down and any local client may put
  anything), a robot belongs to the first shard whose batch names it, for as long as that shard keeps
  speaking for it: after `CLAIM_S` without an entry from it, another shard may take the robot over
  (the robot moved, or its shard restarted under another name). This is what can be verified there:
  no two shards speak for one robot at once. At most `MAX_CLAIMS` robots are claimed.
A refusal is `Rejected("wrong_robot", ...)`; the agent counts it on the robot's diagnostics.
Time is an input (`now`), as everywhere in the cores.
"""

from __future__ import annotations

from collections.abc import Iterable

from protocol.errors import InputError, Reason, Rejected

CLAIM_S = 10.0  # a shard silent about a robot this long gives up its claim (lmid up only)
MAX_CLAIMS = 10_000  # robots claimed at once (a supervisor serves at most this many)


class ShardOwners:
    """The shard each robot's batch entries must come from."""

    def __init__(self, table: Iterable[tuple[str, Iterable[str]]] | None = None) -> None:
        """`table`: (shard, its robots) per shard, from a fleet file; None to learn it by first claim."""
        self.assigned: dict[str, str] | None = None
        if table is not None:
            self.assigned = {}
            for shard, robots in table:
                for robot in robots:
                    if self.assigned.setdefault(robot, shard) != shard:
                        raise InputError(f"robot {robot!r} is in shards {self.assigned[robot]!r} and {shard!r}")
        self.claims: dict[str, tuple[str, float]] = {}  # robot → (shard, when it last spoke for it)

    def check(self, shard: str, robot: str, now: float) -> None:
        """Take an entry of `shard` for `robot`, or raise `Rejected` if the robot is not that shard's."""
        if self.assigned is not None:
            owner = self.assigned.get(robot)
            if owner != shard:
                whose = f"shard {owner!r}'s" if owner else "in no shard"
                raise Rejected(Reason.WRONG_ROBOT, f"shard {shard!r} spoke for {robot!r}, {whose} in the fleet file")
            return
        claim = self.claims.get(robot)
        if claim is not None and claim[0] != shard and now - claim[1] < CLAIM_S:
            raise Rejected(Reason.WRONG_ROBOT, f"shard {shard!r} spoke for {robot!r}, which shard {claim[0]!r} holds")
        if claim is None and len(self.claims) >= MAX_CLAIMS:
            raise Rejected(Reason.TOO_MANY_ROBOTS, f"{MAX_CLAIMS} robots are claimed by shards already")
        self.claims[robot] = (shard, now)
