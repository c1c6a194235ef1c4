"""Shared by every agent process: the bus, the runtime (zenoh settings, session, signals, main
loop) and the argument parser."""
