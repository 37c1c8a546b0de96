"""Benchmarks of the product, each a module run from the repository root as ``python -m bench.NAME [--help]``.

``bench`` is a package so that one benchmark imports another's helpers by name (``bench.chaos`` runs
``bench.attacks``; ``bench.ceilings`` reuses ``bench.swarm``'s). It is not in the wheel (pyproject.toml names only
agents, bridge and sim): it needs the checkout (deploy/scenarios, bench/results) and is found by ``python -m`` from
the repository root, where the current directory is first on the import path.
"""
