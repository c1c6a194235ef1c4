"""Tools for looking at a running system from a terminal: watch."""
