# Pioneer 2 AT mission DFSA, from Wang, Ray & Khatkhate (2005), Applied Mathematical Modelling 29, §4.
#
# PUBLISHED (seed Tables 1-3 and the text of §4.2):
#   - the 22 events and their descriptions (Table 1);
#   - the 17 states, their descriptions and the paper's own labels, q0..q14, q17, q16, with no q15
#     (Table 2). We keep the paper's labels and its order;
#   - chi (Table 2), with the minus signs the text of §4.2 restores: q10 -0.2, q13 -1, q16 -0.1;
#   - theta = 0.05: every row of Table 3 sums to 0.95 (two rows to 0.9501 and 0.9499 by rounding);
#   - every non-zero pi below, which is Table 3's state-to-state cost.
# RECONSTRUCTED by us (the seed's Fig. 1, which draws the DFSA, is not in the text we have):
#   - which 7 events are controllable: Table 1 marks 7, but the marks' rows were lost. We take the
#     robot's commands: a, d, g, h, i, s, v;
#   - which event labels each Table 3 entry: chosen from the event descriptions;
#   - the rows of q3 and q13, empty in the print: q3 --i--> q16 (0.95) and q13 --s--> q1 (0.95);
#   - transitions the mission implies but that have pi = 0 in the print. They stay in the DFSA so that
#     a physical robot producing them is still a valid plant: q11 --P--> q13, q12 --Q--> q13,
#     q17 --x--> q10, q7 --h--> q0 (return home after a delivery), q9 --v--> q9 (the avoid command
#     while avoiding), q8 --y--> q10 (losing the grabbed object) and q3 --l--> q10 (a robot that may
#     not ignore the object it found while full goes on and loses sight of it).
# The zero-pi transitions change no measure. The open-loop mu is
#   q0 0.323771, q1 0.340812, q2 0.410380, q3 0.044684, q4 0.651440, q5 1.014204, q6 0.653204,
#   q7 1.123771, q8 0.723771, q9 0.308354, q10 0.123771, q11 1.067583, q12 0.687583, q13 -0.676229,
#   q14 0.616363, q17 0.358974, q16 0.047035,
# and the optimal supervisor disables nothing (tests/unit/test_pioneer.py checks both).
name: pioneer-2at
description: >-
  Pioneer 2 AT mission DFSA of Wang, Ray & Khatkhate (2005), section 4. Events, states, chi, theta and
  the non-zero pi are published; controllability, event labels of Table 3, the rows of q3 and q13 and
  the zero-pi transitions are reconstructed (see the comments at the top of this file).
theta: 0.05
initial: q0
states:
  - {name: q0,  chi: 0.0,  description: Robot ready for mission}
  - {name: q1,  chi: 0.0,  description: Searching for target}
  - {name: q2,  chi: 0.1,  description: Found object 2}
  - {name: q3,  chi: 0.0,  description: Found an object but gripper is full}
  - {name: q4,  chi: 0.0,  description: Approaching target}
  - {name: q5,  chi: 0.0,  description: Ready to drop object at destination}
  - {name: q6,  chi: 0.0,  description: Ready to grab object}
  - {name: q7,  chi: 0.8,  description: Drop an object successfully}
  - {name: q8,  chi: 0.4,  description: Grab an object successfully}
  - {name: q9,  chi: 0.0,  description: Avoiding obstacle}
  - {name: q10, chi: -0.2, description: Lost target}
  - {name: q11, chi: 0.0,  description: Dropping an object at destination}
  - {name: q12, chi: 0.0,  description: Grabbing an object}
  - {name: q13, chi: -1.0, description: Failed grabbing or dropping}
  - {name: q14, chi: 0.3,  description: Found object 1}
  - {name: q17, chi: 0.0,  description: Found the destination}
  - {name: q16, chi: -0.1, description: Ignoring an object}
events:
  - {name: "a", controllable: true,  description: Approach the object}
  - {name: "A", controllable: false, description: Avoid obstacle successfully}
  - {name: "c", controllable: false, description: Reach goal with an object}
  - {name: "C", controllable: false, description: Find an object but gripper full}
  - {name: "d", controllable: true,  description: Drop an object}
  - {name: "g", controllable: true,  description: Grab an object}
  - {name: "h", controllable: true,  description: Return to home}
  - {name: "i", controllable: true,  description: Ignore the current observed target}
  - {name: "l", controllable: false, description: Lost the target}
  - {name: "o", controllable: false, description: Obstacle ahead}
  - {name: "p", controllable: false, description: Drop an object successfully}
  - {name: "P", controllable: false, description: Fail to drop an object}
  - {name: "q", controllable: false, description: Grab an object successfully}
  - {name: "Q", controllable: false, description: Fail to grab an object}
  - {name: "T", controllable: false, description: Find goal with a target}
  - {name: "s", controllable: true,  description: Search recognizable target}
  - {name: "v", controllable: true,  description: Avoid obstacle}
  - {name: "w", controllable: false, description: Reach target without an object}
  - {name: "W", controllable: false, description: Find object 1}
  - {name: "x", controllable: false, description: Lost the goal}
  - {name: "X", controllable: false, description: Find target 2}
  - {name: "y", controllable: false, description: Lost an object}
transitions:
  - {from: q0,  event: "s", to: q1,  pi: 0.9500}
  - {from: q1,  event: "X", to: q2,  pi: 0.4087}
  - {from: q1,  event: "o", to: q9,  pi: 0.4087}
  - {from: q1,  event: "W", to: q14, pi: 0.0288}
  - {from: q1,  event: "T", to: q17, pi: 0.0785}
  - {from: q1,  event: "C", to: q3,  pi: 0.0254}
  - {from: q2,  event: "a", to: q4,  pi: 0.4396}
  - {from: q2,  event: "i", to: q16, pi: 0.5104}
  - {from: q3,  event: "i", to: q16, pi: 0.9500}   # reconstructed row
  - {from: q3,  event: "l", to: q10, pi: 0.0}      # reconstructed, zero pi
  - {from: q4,  event: "c", to: q5,  pi: 0.3760}
  - {from: q4,  event: "w", to: q6,  pi: 0.3760}
  - {from: q4,  event: "l", to: q10, pi: 0.1979}
  - {from: q5,  event: "d", to: q11, pi: 0.9500}
  - {from: q6,  event: "g", to: q12, pi: 0.9500}
  - {from: q7,  event: "s", to: q1,  pi: 0.9500}
  - {from: q7,  event: "h", to: q0,  pi: 0.0}      # reconstructed, zero pi
  - {from: q8,  event: "s", to: q1,  pi: 0.9500}
  - {from: q8,  event: "y", to: q10, pi: 0.0}      # reconstructed, zero pi
  - {from: q9,  event: "A", to: q1,  pi: 0.4750}
  - {from: q9,  event: "o", to: q9,  pi: 0.4750}
  - {from: q9,  event: "v", to: q9,  pi: 0.0}      # reconstructed, zero pi
  - {from: q10, event: "s", to: q1,  pi: 0.9500}
  - {from: q11, event: "p", to: q7,  pi: 0.9500}
  - {from: q11, event: "P", to: q13, pi: 0.0}      # reconstructed, zero pi
  - {from: q12, event: "q", to: q8,  pi: 0.9500}
  - {from: q12, event: "Q", to: q13, pi: 0.0}      # reconstructed, zero pi
  - {from: q13, event: "s", to: q1,  pi: 0.9500}   # reconstructed row
  - {from: q14, event: "a", to: q4,  pi: 0.4495}
  - {from: q14, event: "i", to: q16, pi: 0.5005}
  - {from: q17, event: "a", to: q4,  pi: 0.5200}
  - {from: q17, event: "i", to: q16, pi: 0.4300}
  - {from: q17, event: "x", to: q10, pi: 0.0}      # reconstructed, zero pi
  - {from: q16, event: "s", to: q1,  pi: 0.3484}
  - {from: q16, event: "X", to: q16, pi: 0.6016}
