"""Per link, the faults of one case: the scenario's weights (the paper's eq. 4 faults, ``sim.faults``) times a
seeded fading factor, an outage schedule on the faulty links, and loss and delay on every link
(``NetworkFault``, applied by the proxy's ``fate``).

The faulty links are the paper's: those with a weight fault in the scenario. A fading link's weight is
a^f(t) = a(t) (eps + (1 - eps) g(t)), with g from ``signals.SmoothFadingSignal``; a cut link delivers nothing
(the receiver keeps its last value and the weight stamped on it).
"""

from __future__ import annotations

from collections.abc import Callable

from agents.scenario import NetworkFault, Scenario
from sim.network.faults import EdgeFaults, LinkFaults
from sim.resilience.plan import Case
from sim.resilience.signals import OnOffSchedule, SmoothFadingSignal


class _SweptEdgeFaults(EdgeFaults):
    """One edge's faults for the benchmark: the scenario's (``base``) times a factor, plus an outage schedule."""

    def __init__(self, base: EdgeFaults, factor: Callable[[float], float] | None,
                 outage: OnOffSchedule | None, network: NetworkFault | None) -> None:
        super().__init__(base.edge)
        self._base = base
        self._factor = factor
        self._outage = outage
        self._network = network
        self._cut = NetworkFault(edge=base.edge.name, cut=True)

    def weight(self, t_s: float) -> float:
        value = self._base.weight(t_s)
        return value * self._factor(t_s) if self._factor is not None else value

    def network_at(self, t_s: float) -> NetworkFault | None:
        if self._outage is not None and self._outage.off(t_s):
            return self._cut  # the proxy's outage: nothing passes
        return self._network



def faulty_edges(scenario: Scenario) -> tuple[str, ...]:
    """The paper's faulty links: the edges that carry a weight fault in the scenario."""
    names = {f.edge for f in scenario.weight_faults}
    if "all" in names:
        return tuple(e.name for e in scenario.edges)
    return tuple(e.name for e in scenario.edges if e.name in names)


def edge_faults(scenario: Scenario, original: Scenario, case: Case, seed: int) -> dict[str, EdgeFaults]:
    """Per edge, the faults of this case (``scenario`` is configured, ``original`` names the faulty links)."""
    base = LinkFaults(scenario, seed)
    swept = set(faulty_edges(original))
    network = (
        NetworkFault(edge="all", drop=case.loss, delay_ms=case.delay_ms)
        if case.loss > 0.0 or case.delay_ms > 0.0 else None
    )
    out: dict[str, EdgeFaults] = {}
    for name, faults in base.edges.items():
        e = faults.edge
        factor = outage = None
        if name in swept and case.fading_eps is not None and case.fading_eps < 1.0:
            signal = SmoothFadingSignal((seed, e.source, e.target, 11))
            eps = case.fading_eps
            factor = _fading_factor(signal, eps)
        if name in swept and case.off_fraction:
            outage = OnOffSchedule((seed, e.source, e.target, 13), case.off_fraction)
        out[name] = _SweptEdgeFaults(faults, factor, outage, network) if factor or outage or network else faults
    return out


def _fading_factor(signal: SmoothFadingSignal, eps: float) -> Callable[[float], float]:
    """t -> eps + (1 - eps) g(t): the faulty weight over its unfaded value, in [eps, 1]."""
    return lambda t_s: eps + (1.0 - eps) * signal(t_s)  # weight = nominal (eps + (1 - eps) g(t))

