"""Language-measure-optimal supervision (Fu, Ray & Lagoa 2004, the seed's ref. [2]).

`synthesize(plant, pi_tilde)` returns the state-based supervisor whose closed-loop measure μ is
elementwise the largest of all, with the smallest disabled set among the optimal ones.
"""

from supervisor.optimal import Policy, synthesize

__all__ = ["Policy", "synthesize"]
