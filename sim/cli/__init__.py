"""`swarm`: the composition root. Each module here is one command line; it may import anything, nothing imports it.

The dispatcher is ``sim.cli.dispatch``; ``main`` is here so that the console script ``swarm = "sim.cli:main"``
stays what it was, and imports the dispatcher only when called.
"""

from __future__ import annotations


def main(argv: list[str] | None = None) -> int:
    """`swarm ...`: see ``sim.cli.dispatch``."""
    from sim.cli.dispatch import main as dispatch

    return dispatch(argv)
