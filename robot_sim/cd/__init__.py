"""The continuous-to-discrete (C/D) event generator for the physics robot.

`tracker.TargetTracker` follows each kind of target with a Bernoulli particle filter on the camera's
detections; `obstacle.ObstacleFilter` smooths the distance ahead with a Kalman filter; both report
through hysteresis, so noise does not flicker between "find" and "lost". `generator.CDGenerator`
turns their output, the gripper's outcomes and the robot's commands into events of the Pioneer
DFSA, and every event it emits is a transition of the plant. `threshold.ThresholdTracker` is the
raw-thresholding baseline the particle filter is measured against. None of it imports zenoh.
"""
