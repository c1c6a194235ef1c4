"""Identification of the language-measure parameters from observed events.

- `frequency`: the paper's recursive frequency estimator of Π̃ (eqs. 15–20);
- `measure`: Π from Π̃ (eq. 9) and μ = (I − Π)⁻¹χ (eq. 12), dense or sparse, warm-startable;
- `stopping`: the Gaussian (eqs. 21–23) and Perron–Frobenius (eqs. 24–26) stopping rules.
"""

from estimator.frequency import FrequencyEstimator
from estimator.measure import language_measure, transition_cost_matrix
from estimator.stopping import StoppingConfig, StoppingMonitor

__all__ = ["FrequencyEstimator", "StoppingConfig", "StoppingMonitor", "language_measure", "transition_cost_matrix"]
