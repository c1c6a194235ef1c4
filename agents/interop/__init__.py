"""lmid beside other tools: the Python client, MCAP recording and replay, the Foxglove bridge."""
