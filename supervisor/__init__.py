"""Language-measure-optimal supervision (Fu, Ray & Lagoa 2004, the seed's ref. [2]).

- `optimal.synthesize(plant, pi_tilde)`: the state-based supervisor whose closed-loop measure μ is
  elementwise the largest of all, with the smallest disabled set among the optimal ones;
- `robust`: the range of that optimal measure over a box of Π̃;
- `targeted`: a time-uniform test of the sign of each state's optimal measure, from the evidence;
- `anytime`: the rule the service runs on it, so that no act of a run is wrong with probability 1 − α
  (asymptotically; the box of `robust` is the finite-sample baseline of before);
- `explore`: probes that re-enable a disabled event now and then, within a budget;
- `service`: the core the agent runs, one policy per robot.
"""

from supervisor.optimal import Policy, synthesize

__all__ = ["Policy", "synthesize"]
