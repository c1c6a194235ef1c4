"""Simulated robots that produce the discrete-event stream lmid identifies.

`MarkovRobot` is the simplest backend: at each state it draws the next event with probability
π̃/Σπ̃ over the events its policy enables, from a seeded `numpy.random.Generator`. `physics/` is
the pymunk robot of the seed's §4 with its sensors and mission behaviour, and `cd/` its
continuous-to-discrete event generator; `mission.Mission` runs both in one deterministic loop.
"""

from robot_sim.markov import MarkovRobot

__all__ = ["MarkovRobot"]
