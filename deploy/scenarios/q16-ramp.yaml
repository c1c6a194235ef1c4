# The seed's fragile optimum (shared/notes/pioneer-2at.md): the "Ignoring an object" state's self-loop
# grows from 0.6016 to 0.70 while its exit s shrinks to match. mu(q16) turns negative near 0.628, and the
# optimal policy then disables i at q2, q3, q14 and q17. Time is the robot's event count.
#   lmid up --scenario deploy/scenarios/q16-ramp.yaml --mode pf
changes:
  - {from: q16, event: X, kind: ramp, start: 6000, end: 24000, to: 0.70, compensate: s}
