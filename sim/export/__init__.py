"""A run's results in other tools' formats: read a run directory (``rundir``), write it as MCAP (``mcap``)."""
