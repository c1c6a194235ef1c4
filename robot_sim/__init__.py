"""Simulated robots that produce the discrete-event stream lmid identifies.

`MarkovRobot` is the simplest backend: at each state it draws the next event with probability
π̃/Σπ̃ over the events its policy enables, from a seeded `numpy.random.Generator`.
"""

from robot_sim.markov import MarkovRobot

__all__ = ["MarkovRobot"]
