"""The offline commands: solve, identify, plant, plants and plot. Nothing here opens a zenoh session."""
