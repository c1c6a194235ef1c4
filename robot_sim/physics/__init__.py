"""The physics backend: a pymunk world, a Pioneer 2 AT-like robot, its sensors and its mission behaviour.

`env.PhysicsRobot` is the Gymnasium-style environment (`reset(seed)`, `step(command)`); the
behaviour layer (`behaviour.Behaviour`) turns the DFSA state and what the robot senses into velocity
commands and controllable events. None of it imports zenoh.
"""
