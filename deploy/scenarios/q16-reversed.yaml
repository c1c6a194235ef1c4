# The q16 ramp there and back (shared/notes on the seed's fragile optimum): the "Ignoring an object" state's
# self-loop rises from 0.6016 to 0.70 over events 2000-4000, holds, and falls back to 0.6016 over events
# 100 000-102 000 (the second ramp is written as a change of -0.0984 from the base). The optimal policy
# disables i at q2, q3, q14 and q17 while the self-loop is above about 0.628, and enables it again after.
# Once i is disabled q16 is never visited, so a supervisor sees the way back only if it explores:
#   lmid up --scenario deploy/scenarios/q16-reversed.yaml --explore
changes:
  - {from: q16, event: X, kind: ramp, start: 2000, end: 4000, to: 0.70, compensate: s}
  - {from: q16, event: X, kind: ramp, start: 100000, end: 102000, to: 0.5032, compensate: s}
