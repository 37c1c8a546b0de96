"""``python -m sim.vehicle``: run one simulated vehicle (see ``sim.vehicle.cli.main``)."""

import sys

from sim.vehicle.cli import main

sys.exit(main())
