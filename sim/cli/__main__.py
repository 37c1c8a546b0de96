"""`python -m sim.cli ...` is `swarm ...`."""

import sys

from sim.cli.dispatch import main

sys.exit(main())
