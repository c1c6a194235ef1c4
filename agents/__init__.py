"""The processes of lmid and the one CLI that launches them.

Agents wrap the pure cores (protocol, robot_sim, estimator, supervisor): they decode input, call
the core, encode and publish. `agents.cli:main` is the `lmid` command.
"""
