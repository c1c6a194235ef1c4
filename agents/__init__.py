"""The processes of lmid and the one CLI that launches them.

Agents wrap the pure cores (protocol, robot_sim, estimator, supervisor): they decode input, call
the core, encode and publish. `agents.cli:main` is the `lmid` command.
"""

import os

# Agents solve small systems in a latency-sensitive loop. BLAS thread pools only add contention
# there (we measured 95 ms stalls on a 17×17 solve on 2 busy cores), so lmid uses one thread
# unless the user says otherwise. This runs before any agent module imports numpy.
for _variable in ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
