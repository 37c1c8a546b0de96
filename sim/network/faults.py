"""Link faults: which faults are in force on which edge when, the paper's time-varying edge weights (eq. 4)
included. What a network fault in force does to a message is ``sim.network.fate``'s.

Everything here is a pure, seeded function of (scenario, seed, edge, time), so the reference simulation and the
proxy compute the same weights for the same run: a fault is reproducible from its seed alone.

Weight faults keep Assumption 2 (a faulty weight keeps its nominal sign): scenarios are checked at load and
runtime changes are refused (``FaultRequestError``) when a weight could reach zero or below.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any

import numpy as np

from agents.errors import SwarmError
from agents.scenario import Edge, NetworkFault, Scenario, WeightFault


class FaultRequestError(SwarmError, ValueError):
    """A runtime fault request is malformed or would break Assumption 2; nothing was changed."""


class SampleHoldSignal:
    """rand([0, 1]) of the paper's examples: seeded uniform samples held for ``hold_s`` each."""

    def __init__(self, seed: tuple[int, ...], hold_s: float) -> None:
        self._rng = np.random.default_rng(list(seed))
        self._hold_s = hold_s
        self._values = np.empty(0)

    def __call__(self, t_s: float) -> float:
        k = max(0, math.floor(t_s / self._hold_s + 1e-9))
        while k >= self._values.size:
            self._values = np.concatenate([self._values, self._rng.random(1024)])
        return float(self._values[k])


@dataclass
class EdgeFaults:
    """The faults active on one edge: weight faults (scheduled and runtime) and a network fault."""

    edge: Edge
    weight_faults: list[tuple[WeightFault, SampleHoldSignal | None]] = field(default_factory=list)
    runtime_scale: float = 1.0
    network: list[NetworkFault] = field(default_factory=list)
    runtime_network: NetworkFault | None = None
    """What ``swarm fault set`` set on the edge (loss, delay, ...): in force until cleared."""
    runtime_cut: NetworkFault | None = None
    """A runtime outage (``--cut-s``): nothing passes over its window, then ``runtime_network`` holds again."""

    def weight(self, t_s: float) -> float:
        """a_ij^f(t) (or b_i^f(t)): the nominal weight changed by every active weight fault."""
        value = self.edge.weight
        for fault, signal in self.weight_faults:
            if not fault.start_s <= t_s < fault.stop_s:
                continue
            if fault.kind == "sin_rand":
                assert signal is not None
                value += fault.amplitude * math.sin(t_s) * signal(t_s)  # a + 0.5 sin(t) rand (Sec. V)
            elif fault.kind == "fading":
                value *= fault.scale
            else:
                value += fault.bias
        return value * self.runtime_scale

    def network_at(self, t_s: float) -> NetworkFault | None:
        """The network fault in force at t_s (a runtime cut, then a runtime fault, override the scheduled ones)."""
        runtime = self.runtime_network
        if runtime is not None and not runtime.start_s <= t_s < runtime.stop_s:
            runtime = None
        cut = self.runtime_cut
        if cut is not None and cut.start_s <= t_s < cut.stop_s:  # nothing passes; what holds after it is shown
            return replace(runtime or cut, cut=True, start_s=cut.start_s, stop_s=cut.stop_s)
        if runtime is not None:
            return runtime
        active = [f for f in self.network if f.start_s <= t_s < f.stop_s]
        return active[-1] if active else None


class LinkFaults:
    """All edges' faults for one run."""

    def __init__(self, scenario: Scenario, seed: int | None = None) -> None:
        self.seed = scenario.seed if seed is None else seed
        self.edges: dict[str, EdgeFaults] = {e.name: EdgeFaults(e) for e in scenario.edges}
        for index, fault in enumerate(scenario.weight_faults):
            for name, faults in self.edges.items():
                if fault.edge in ("all", name):
                    e = faults.edge
                    signal = (
                        SampleHoldSignal((self.seed, e.source, e.target, index), fault.hold_s)
                        if fault.kind == "sin_rand" else None
                    )
                    faults.weight_faults.append((fault, signal))
        for fault in scenario.network_faults:
            for name, faults in self.edges.items():
                if fault.edge in ("all", name):
                    faults.network.append(fault)

    def weight(self, edge_name: str, t_s: float) -> float:
        """The faulty weight of edge ``edge_name`` ('J-I') at ``t_s`` (eq. 4)."""
        return self.edges[edge_name].weight(t_s)

    def lowest_weight(self, edge_name: str, scale: float | None = None) -> float:
        """The lowest weight the edge's faults can produce (with a proposed runtime scale)."""
        faults = self.edges[edge_name]
        low = faults.edge.weight
        for fault, _ in faults.weight_faults:
            low = min(low, fault.weight_range(low)[0])
        return low * (faults.runtime_scale if scale is None else scale)

    def set_runtime(self, edge_names: list[str], *, weight_scale: float | None = None,
                    knobs: dict[str, float] | None = None, cut_s: float | None = None, now_s: float = 0.0) -> None:
        """Apply a runtime fault to edges atomically: validate all first, then change (or raise, changing nothing).

        ``knobs`` (drop, delay_ms, ...) are merged into each edge's own runtime network fault, in force from
        ``now_s`` until cleared; ``cut_s`` is an outage over [now_s, now_s + cut_s) on top of it, after which the
        edge's runtime fault holds again. (One window for both let a cut's end switch off what was set with it
        or after it, and ``--edge all`` gave every edge the first edge's fault.)"""
        for name in edge_names:
            if name not in self.edges:
                raise FaultRequestError(f"unknown edge {name!r}; edges: {', '.join(sorted(self.edges))}")
        if weight_scale is not None:
            self._check_runtime_scale(edge_names, weight_scale)
        for name in edge_names:
            faults = self.edges[name]
            if weight_scale is not None:
                faults.runtime_scale = weight_scale
            if knobs:
                base = faults.runtime_network or NetworkFault(edge=name, start_s=now_s)
                # Indefinite and never a cut (cuts are ``runtime_cut``), whatever an older saved state said.
                faults.runtime_network = replace(base, start_s=min(base.start_s, now_s), stop_s=math.inf, cut=False,
                                                 **knobs)
            if cut_s is not None:
                faults.runtime_cut = NetworkFault(edge=name, start_s=now_s, stop_s=now_s + cut_s, cut=True)

    def _check_runtime_scale(self, edge_names: list[str], weight_scale: float) -> None:
        """Raise FaultRequestError unless ``weight_scale`` is a fading scale that keeps every edge's weight positive."""
        if not math.isfinite(weight_scale) or weight_scale <= 0.0:
            raise FaultRequestError(
                f"weight scale {weight_scale} would make weights zero or negative: Assumption 2 keeps every"
                " faulty weight's sign (use --drop or --cut-s for an outage)"
            )
        if weight_scale > 1.0:
            raise FaultRequestError(f"a fading scale lies in (0, 1], got {weight_scale}")
        for name in edge_names:
            if self.lowest_weight(name, weight_scale) <= 0.0:
                raise FaultRequestError(f"edge {name}: its weight could reach zero (Assumption 2)")

    def clear_runtime(self, edge_names: list[str]) -> None:
        """Remove the runtime faults of edges atomically (or raise on an unknown edge, changing nothing)."""
        for name in edge_names:
            if name not in self.edges:
                raise FaultRequestError(f"unknown edge {name!r}")
        for name in edge_names:
            self.edges[name].runtime_scale = 1.0
            self.edges[name].runtime_network = self.edges[name].runtime_cut = None

    def runtime_state(self) -> dict[str, Any]:
        """What ``swarm fault`` set, as plain JSON values: per edge with a runtime fault, its weight scale, its
        network fault and its cut (times in run seconds, ``stop_s`` None for never). ``restore_runtime`` takes it
        back."""
        def plain(fault: NetworkFault | None) -> dict[str, Any] | None:
            if fault is None:
                return None
            values = {k: v for k, v in asdict(fault).items() if k != "edge"}
            if math.isinf(values["stop_s"]):
                values["stop_s"] = None  # JSON has no infinity
            return values

        state: dict[str, Any] = {}
        for name, f in sorted(self.edges.items()):
            if f.runtime_scale == 1.0 and f.runtime_network is None and f.runtime_cut is None:
                continue
            state[name] = {"weight_scale": f.runtime_scale, "network": plain(f.runtime_network)}
            if f.runtime_cut is not None:
                state[name]["cut"] = plain(f.runtime_cut)
        return state

    def restore_runtime(self, state: dict[str, Any]) -> list[str]:
        """Put back a ``runtime_state`` (a restarted proxy's): validated whole first, then applied; returns the
        edges restored. Raises FaultRequestError on an unknown edge, field or value, changing nothing."""
        if not isinstance(state, dict):
            raise FaultRequestError("runtime fault state: not an object")
        known = {f.name: f.type for f in fields(NetworkFault) if f.name != "edge"}

        def network_fault(name: str, network: Any) -> NetworkFault | None:
            if network is None:
                return None
            if not isinstance(network, dict) or set(network) - set(known):
                raise FaultRequestError(f"runtime fault state: edge {name}: bad network fault {network!r}")
            values = dict(network)
            if values.get("stop_s") is None:
                values["stop_s"] = math.inf
            for key, value in values.items():
                ok = isinstance(value, bool) if key == "cut" else (
                    not isinstance(value, bool) and isinstance(value, (int, float)) and not math.isnan(value))
                if not ok:
                    raise FaultRequestError(f"runtime fault state: edge {name}: {key} = {value!r}")
            return NetworkFault(edge=name, **values)

        parsed: dict[str, tuple[float, NetworkFault | None, NetworkFault | None]] = {}
        for name, entry in state.items():
            if name not in self.edges or not isinstance(entry, dict) or set(entry) - {"weight_scale", "network", "cut"}:
                raise FaultRequestError(f"runtime fault state: unknown edge {name!r}")
            scale = entry.get("weight_scale", 1.0)
            try:
                if isinstance(scale, bool) or not isinstance(scale, (int, float)):
                    raise TypeError
                scale = float(scale)
            except (TypeError, OverflowError):  # a flag, a string, an integer beyond any float
                raise FaultRequestError(f"runtime fault state: edge {name}: weight scale {scale!r}") from None
            self._check_runtime_scale([name], scale)
            parsed[name] = (scale, network_fault(name, entry.get("network")), network_fault(name, entry.get("cut")))
        for name, (scale, network, cut) in parsed.items():
            self.edges[name].runtime_scale = scale
            self.edges[name].runtime_network = network
            self.edges[name].runtime_cut = cut
        return sorted(parsed)
