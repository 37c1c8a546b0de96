"""What the benchmark compares, and under what: observer variants, fault cases, tasks, and the sweeps of the
full and quick plans.

Observers compared (``ObserverVariant``): the paper's adaptive c_S, c_Delta (eqs. 12, 14; c(0) = 1); fixed c = 1;
fixed c = 10 (the tuned gain, chosen by the ``tuning`` sweep); each with or without delay compensation, and for
the step sweep an explicit-Euler counterfactual.

Sweeps (the faulty links are the paper's: those with a weight fault in the scenario):
  paper        the scenario's own faults, a^f = a + amplitude sin(t) rand(t)           (Sec. V, eq. 4)
  tuning       fixed gains c in ``TUNING_GAINS`` on the paper's faults
  fading       a^f = a (eps + (1 - eps) g(t)) on the faulty links, eps in ``FADING_EPS``
  onoff        faulty links cut for random dwell times, off-fraction in ``OFF_FRACTIONS``
  network      every link: loss probability x constant delay (``LOSSES`` x ``DELAYS_MS``)
  step         observer step h in ``STEPS_S``
  bias         a constant offset on the leader-state estimate sent on ``BIAS_EDGE`` (outside Assumption 2)
  closed_loop  Example 1 with its MPC and plants in the most telling of the cases above
"""

from __future__ import annotations

import dataclasses
from collections.abc import Iterable, Sequence
from dataclasses import dataclass

TUNED_GAIN = 10.0
"""The tuned fixed gain c_S = c_Delta (see the ``tuning`` sweep and docs/resilience.md)."""
BIAS_EDGE = "1-2"
BIAS_PER_COMPONENT = 0.1
"""The offset added to every component of the leader-state estimate transmitted on ``BIAS_EDGE``."""


@dataclass(frozen=True)
class ObserverVariant:
    """One observer configuration."""

    name: str
    adaptive: bool
    """The paper's adaptive c_S, c_Delta (eqs. 12, 14); False: fixed c = ``gain``."""
    gain: float = 1.0
    """c_S(0) = c_Delta(0)."""
    delay_compensation: bool = True
    scheme: str = "product"
    """'product' (agents.observer.observer_step) or 'euler' (explicit Euler counterfactual, not shipped)."""


ADAPTIVE = ObserverVariant("adaptive", True)
FIXED_1 = ObserverVariant("fixed c=1", False, 1.0)
FIXED_TUNED = ObserverVariant(f"fixed c={TUNED_GAIN:g}", False, TUNED_GAIN)
MAIN_VARIANTS = (ADAPTIVE, FIXED_1, FIXED_TUNED)


def uncompensated(variant: ObserverVariant) -> ObserverVariant:
    """The same variant without delay compensation (neighbour values used as they arrive)."""
    return dataclasses.replace(variant, name=f"{variant.name}, no delay comp.", delay_compensation=False)


def euler(variant: ObserverVariant) -> ObserverVariant:
    """The same variant integrated with the explicit-Euler counterfactual instead of the product's scheme."""
    return dataclasses.replace(variant, name=f"{variant.name}, Euler (counterfactual)", scheme="euler")


def fixed(gain: float) -> ObserverVariant:
    """A fixed-gain observer with c_S = c_Delta = ``gain``."""
    return ObserverVariant(f"fixed c={gain:g}", False, gain)


@dataclass(frozen=True)
class Case:
    """One fault condition on one example."""

    example: str
    sweep: str
    label: str
    parameter: float
    """The swept value (for plots)."""
    paper_weights: bool = True
    """Keep the scenario's (the paper's) weight faults; False: nominal weights except the swept fault."""
    fading_eps: float | None = None
    """Deepest fade of the faulty links' weights (``signals.SmoothFadingSignal``); None or 1: no fading."""
    off_fraction: float | None = None
    """Long-run fraction of time the faulty links are cut (``signals.OnOffSchedule``); None or 0: never."""
    loss: float = 0.0
    """Loss probability on every link."""
    delay_ms: float = 0.0
    """Constant delay on every link."""
    step_s: float = 0.02
    """Observer step h."""
    bias: float = 0.0
    """Offset on every component of the leader-state estimate sent on ``BIAS_EDGE``; 0: none."""
    closed_loop: bool = False
    """Run the MPC and the truth plants too (otherwise the observers alone)."""
    duration_s: float = 40.0


@dataclass(frozen=True)
class Task:
    """One run: a case, an observer variant, a seed."""

    case: Case
    variant: ObserverVariant
    seed: int


FADING_EPS = (1.0, 0.3, 0.1, 0.03, 0.01)
OFF_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 0.85)
LOSSES = (0.0, 0.1, 0.3, 0.6)
DELAYS_MS = (0.0, 50.0, 200.0)
STEPS_S = (0.001, 0.01, 0.05, 0.1)
TUNING_GAINS = (1.0, 3.0, 10.0, 30.0, 100.0)
FULL_SEEDS = (1, 2, 3, 4, 5)
QUICK_SEEDS = (1, 2, 3)
EXAMPLES = ("ex1", "ex2")


def _cases(example: str, sweeps: Iterable[str], *, fading: Sequence[float] = FADING_EPS,
           off: Sequence[float] = OFF_FRACTIONS, losses: Sequence[float] = LOSSES,
           delays: Sequence[float] = DELAYS_MS, steps: Sequence[float] = STEPS_S) -> list[tuple[Case, tuple]]:
    """(case, variants) pairs of the requested sweeps on one example."""
    out: list[tuple[Case, tuple]] = []
    for sweep in sweeps:
        if sweep == "paper":
            out.append((Case(example, "paper", "paper faults", 0.0), (*MAIN_VARIANTS, uncompensated(ADAPTIVE))))
        elif sweep == "tuning":
            out.append((Case(example, "tuning", "paper faults", 0.0), tuple(fixed(c) for c in TUNING_GAINS)))
        elif sweep == "fading":
            out += [(Case(example, "fading", f"eps={eps:g}", eps, paper_weights=False, fading_eps=eps),
                     MAIN_VARIANTS) for eps in fading]
        elif sweep == "onoff":
            out += [(Case(example, "onoff", f"off={f:g}", f, paper_weights=False, off_fraction=f), MAIN_VARIANTS)
                    for f in off]
        elif sweep == "network":
            variants = (*MAIN_VARIANTS, uncompensated(ADAPTIVE))
            out += [(Case(example, "network", f"loss={p:g}, delay={d:g} ms", p, loss=p, delay_ms=d), variants)
                    for d in delays for p in losses]
        elif sweep == "step":
            for h in steps:
                variants: tuple = MAIN_VARIANTS
                if h >= 0.01:
                    variants = (*MAIN_VARIANTS, euler(ADAPTIVE), euler(FIXED_TUNED))
                out.append((Case(example, "step", f"h={1000 * h:g} ms", h, step_s=h), variants))
        elif sweep == "bias":
            out.append((Case(example, "bias", f"bias {BIAS_PER_COMPONENT:g} on {BIAS_EDGE}", BIAS_PER_COMPONENT,
                             bias=BIAS_PER_COMPONENT), MAIN_VARIANTS))
        elif sweep == "closed_loop":
            loop = {"closed_loop": True, "duration_s": 30.0}
            out += [
                (Case(example, "closed_loop", "paper faults", 0.0, **loop), MAIN_VARIANTS),
                (Case(example, "closed_loop", "fading eps=0.01", 0.01, paper_weights=False, fading_eps=0.01,
                      **loop), MAIN_VARIANTS),
                (Case(example, "closed_loop", "off=0.85", 0.85, paper_weights=False, off_fraction=0.85, **loop),
                 MAIN_VARIANTS),
                (Case(example, "closed_loop", "loss=0.3, delay=200 ms", 0.3, loss=0.3, delay_ms=200.0, **loop),
                 (*MAIN_VARIANTS, uncompensated(ADAPTIVE))),
                (Case(example, "closed_loop", f"bias {BIAS_PER_COMPONENT:g} on {BIAS_EDGE}", BIAS_PER_COMPONENT,
                      bias=BIAS_PER_COMPONENT, **loop), MAIN_VARIANTS),
            ]
        else:
            raise ValueError(f"unknown sweep {sweep!r}")
    return out


def _tasks(pairs: Iterable[tuple[Case, tuple]], seeds: Sequence[int]) -> list[Task]:
    """Every (case, variant) pair with every seed, in plan order."""
    return [Task(case, variant, seed) for case, variants in pairs for variant in variants for seed in seeds]


def full_plan(seeds: Sequence[int] = FULL_SEEDS) -> list[Task]:
    """Every sweep on both examples (closed loop: Example 1)."""
    sweeps = ("paper", "tuning", "fading", "onoff", "network", "step", "bias")
    pairs = [p for ex in EXAMPLES for p in _cases(ex, sweeps)] + _cases("ex1", ("closed_loop",))
    tasks = _tasks(pairs, seeds)
    # The 1 ms runs cost 20x a 20 ms run: three seeds (the minimum for an ordering) keep the benchmark inside its
    # budget.
    return [t for t in tasks if not (t.case.step_s < 0.005 and t.seed not in seeds[:3])]


def quick_plan(seeds: Sequence[int] = QUICK_SEEDS) -> list[Task]:
    """A CI-sized slice: one or two points of every sweep, both examples, three seeds."""
    pairs: list[tuple[Case, tuple]] = []
    for ex in EXAMPLES:
        pairs += _cases(ex, ("paper", "bias"))
        pairs += _cases(ex, ("fading",), fading=(0.03,))
        pairs += _cases(ex, ("onoff",), off=(0.75,))
        pairs += _cases(ex, ("network",), losses=(0.3,), delays=(200.0,))
        pairs += _cases(ex, ("step",), steps=(0.05,))
    return _tasks(pairs, seeds)

