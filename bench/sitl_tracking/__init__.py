"""Real autopilot SITL against the simulated profiles: ``python -m bench.sitl_tracking`` (see its ``__main__``)."""
