"""The resilience benchmark (``swarm bench resilience``): where do the adaptive observers of eqs. (9)-(15) beat
fixed gains, and against which link faults? Method and results: docs/resilience.md.

One concern per module (import what you use from it; this package imports nothing):
  signals   seeded fault signals: deep fading g(t), on/off outage schedules
  plan      observer variants, fault cases, tasks; the sweeps of the full and quick plans
  links     per link, the faults of one case (weights, outages, loss and delay)
  euler     the explicit-Euler counterfactual of the observers
  engine    configure a scenario for a case, run one task on the reference loop, run a plan
  metrics   one run's settling times, snapshots and floors
  analysis  records grouped over seeds, the comparisons and findings the report claims
  results   results.json / results.csv / series CSV, and reading them back
  plotting  what the figures share (pyplot, styles, settling-time axes)
  figures   the report's PNGs
  report    report.md and the console headline
"""
