"""A run's results: the recorder process's logic, the run log (log.csv, summary.json) and its figures."""
