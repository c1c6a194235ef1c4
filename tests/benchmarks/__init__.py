"""lmid's benchmarks: `python -m tests.benchmarks` prints one table, figures beside baselines."""
