"""Resource limits of a scenario, checked at load so that a scenario cannot ask for an unbounded run.

Each error message names the limit it broke.
"""

MAX_FILE_BYTES = 1_000_000
MAX_MAGNITUDE = 1e9
"""Every number of a scenario lies within +-1e9 (1e300 initial states overflowed the math)."""
MAX_DURATION_S = 86_400.0
MAX_TICKS = 10_000_000
"""duration / h: the run's observer steps."""
MAX_MOVES = 50
"""T / delta: the MPC's moves (the NLP grows with them)."""
MAX_SUBSTEPS = 64
"""[observer] substeps and [mpc] substeps_per_move."""
MAX_FOLLOWERS = 200
MAX_STATE_DIM = 64
"""r n, the leader's state size (the observers carry (r n)^2 matrices)."""
