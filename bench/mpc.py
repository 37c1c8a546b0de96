"""Benchmark of the MPC of problem (16): per-solve latency over closed-loop runs, against a baseline.

For each example, the reference closed loop runs with the product's solver (CasADi sqpmethod + qpOASES, built
once, warm-started). At every MPC instant where the product solved the NLP, the same problem (same state and
estimates) is also solved by
  - the baseline a user would otherwise pick: CasADi's IPOPT with its default options, built once, cold-started
    (the same NLP; re-building it each step would cost ~10x more);
  - a tight IPOPT solve (tol 1e-10), to check the product's first input.
Printed figures: p50/p99 per solve for product and baseline, their ratio, bound violations of the applied
inputs, and the largest difference between the product's first input and the tight solve's.

Usage: python -m bench.mpc [--examples ex1 ex2] [--duration S]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import time
from pathlib import Path

import numpy as np

from agents.mpc import FormationMpc
from agents.scenario import load_scenario
from sim.world.reference import run_reference

SCENARIOS = Path(__file__).resolve().parents[1] / "deploy" / "scenarios"


def bench(name: str, duration: float | None) -> dict[str, float]:
    scenario = load_scenario(SCENARIOS / f"{name}.toml")
    baseline_options = dataclasses.replace(scenario.mpc, solver="ipopt")
    baselines = {a.id: FormationMpc(a, scenario.timing, baseline_options) for a in scenario.agents}
    tights = {a.id: FormationMpc(a, scenario.timing, scenario.mpc, tight=True) for a in scenario.agents}
    product_ms: list[float] = []
    baseline_ms: list[float] = []
    differences: list[float] = []
    violations = 0
    original = FormationMpc.decide

    def decide(self: FormationMpc, state, xi_hat, s_hat, delta_hat):  # type: ignore[no-untyped-def]
        decision = original(self, state, xi_hat, s_hat, delta_hat)
        spec = self.spec
        nonlocal violations
        violations += int(np.any(decision.input < spec.input_lower) or np.any(decision.input > spec.input_upper))
        if self in baselines.values() or self in tights.values() or decision.source != "mpc":
            return decision
        product_ms.append(decision.solve_s * 1e3)
        base = baselines[spec.id]
        base._warm_u = None  # the baseline is cold-started, as a user of the defaults would have it
        started = time.perf_counter()
        original(base, state, xi_hat, s_hat, delta_hat)
        baseline_ms.append((time.perf_counter() - started) * 1e3)
        tight = tights[spec.id]
        tight._warm_u = None
        reference = original(tight, state, xi_hat, s_hat, delta_hat)
        if reference.source == "mpc":
            scale = spec.input_upper - spec.input_lower
            differences.append(float(np.max(np.abs(decision.input - reference.input) / scale)))
        return decision

    FormationMpc.decide = decide  # type: ignore[method-assign]
    try:
        started = time.perf_counter()
        run_reference(scenario, duration_s=duration)
        wall = time.perf_counter() - started
    finally:
        FormationMpc.decide = original  # type: ignore[method-assign]
    p = np.percentile
    return {
        "solves": len(product_ms),
        "product_p50_ms": float(p(product_ms, 50)), "product_p99_ms": float(p(product_ms, 99)),
        "baseline_p50_ms": float(p(baseline_ms, 50)), "baseline_p99_ms": float(p(baseline_ms, 99)),
        "speedup_p50": float(p(baseline_ms, 50) / p(product_ms, 50)), "bound_violations": violations,
        "first_input_max_rel_diff": float(np.max(differences)), "first_input_p99_rel_diff": float(p(differences, 99)),
        "wall_s_with_baselines": wall,
    }


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(prog="python -m bench.mpc", description=__doc__.split("\n")[0])
    parser.add_argument("--examples", nargs="+", default=["ex1", "ex2"])
    parser.add_argument("--duration", type=float, help="simulated seconds (default: the scenario's)")
    args = parser.parse_args(argv)
    print(f"{'example':>7} {'solves':>6} {'ours p50':>9} {'ours p99':>9} {'ipopt p50':>9} {'ipopt p99':>9} "
          f"{'x p50':>6} {'viol':>4} {'|du| max':>9} {'|du| p99':>9}   (ms; |du| relative to the input range)")
    for name in args.examples:
        r = bench(name, args.duration)
        print(f"{name:>7} {r['solves']:>6} {r['product_p50_ms']:9.3f} {r['product_p99_ms']:9.3f} "
              f"{r['baseline_p50_ms']:9.3f} {r['baseline_p99_ms']:9.3f} {r['speedup_p50']:6.1f} "
              f"{r['bound_violations']:>4} {r['first_input_max_rel_diff']:9.2e} {r['first_input_p99_rel_diff']:9.2e}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
