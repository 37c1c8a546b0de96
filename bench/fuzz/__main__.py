"""`python -m bench.fuzz`: every surface (or those named), 10^5 inputs each; exit 1 on a finding."""

from __future__ import annotations

import argparse

import bench.fuzz
from bench.fuzz.surfaces import SURFACES, run_surface


def main(argv: list[str] | None = None) -> int:
    """Run the harnesses; exit 1 if any surface raised an unexpected exception or let a non-finite value through."""
    parser = argparse.ArgumentParser(prog="python -m bench.fuzz",
                                     description=(bench.fuzz.__doc__ or "").splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="10^4 inputs a surface instead of 10^5")
    parser.add_argument("--inputs", type=int, default=None, help="inputs a surface (overrides --quick)")
    parser.add_argument("--surfaces", nargs="+", choices=sorted(SURFACES), default=list(SURFACES))
    parser.add_argument("--seed", type=int, default=1)
    args = parser.parse_args(argv)
    n = args.inputs or (10_000 if args.quick else 100_000)
    bad = 0
    for name in args.surfaces:
        report = run_surface(name, n, args.seed)
        print(report.text(), flush=True)
        bad += report.unexpected + sum(report.non_finite.values())
    return 1 if bad else 0


if __name__ == "__main__":
    raise SystemExit(main())
