"""Starting lmid: `lmid up` on one machine; `lmid deploy` and `lmid launch` for a fleet of machines; child processes."""
