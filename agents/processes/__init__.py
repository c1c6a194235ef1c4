"""The agent processes: robot, event generator, estimator, supervisor, pool, router. Each is
`main(argv)` → `run(cfg, bus, core)`."""
