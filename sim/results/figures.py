"""The paper's figures from a run's log: link-fault weights, outputs against the leader, formation errors,
estimation errors, control commands with their bounds (Figs. 2-6 and 8-11)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from sim.results.runlog import RunLog

COLORS = ["tab:blue", "tab:orange", "gold", "tab:purple", "tab:green", "tab:red", "tab:brown", "tab:pink"]


def _series(log: RunLog, agent_id: int, column: str) -> tuple[np.ndarray, np.ndarray]:
    rows = [r for r in log.rows if r["agent"] == agent_id]
    return np.array([r["t_s"] for r in rows]), np.array([r[column] for r in rows], dtype=float)


def preload() -> None:
    """Import matplotlib (with the Agg backend) ahead of the first figure."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot


def write_figures(log: RunLog, out_dir: Path, parallel: bool = False) -> list[Path]:
    """Write the figures as PNGs into out_dir; returns their paths.

    Rendering is matplotlib's layout work, not pixels. With ``parallel`` (only for a single-threaded caller:
    forking a process that has other threads, a Zenoh session's for instance, can deadlock the child) the
    figures are split between this process and one forked child on a multi-core machine.
    """
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out_dir.mkdir(parents=True, exist_ok=True)
    jobs = _jobs(plt, log, out_dir)
    forkable = parallel and hasattr(os, "fork") and (os.cpu_count() or 1) > 1 and len(jobs) > 1
    child = os.fork() if forkable else -1
    if child == 0:  # the child renders every other figure and leaves without running any cleanup
        code = 0
        try:
            for job in jobs[::2]:
                job()
        except BaseException:
            code = 1
        os._exit(code)
    mine = jobs[1::2] if child > 0 else jobs
    for job in mine:
        job()
    if child > 0:
        _, status = os.waitpid(child, 0)
        if status != 0:  # the child failed: render its share here rather than lose figures
            for job in jobs[::2]:
                job()
    return sorted(out_dir.glob("*.png"))


def _layout(fig, *, top_in: float = 0.4, hspace_in: float = 0.25, wspace_in: float = 0.0) -> None:  # type: ignore[no-untyped-def]
    """Fixed margins in inches (room for tick labels, axis labels and titles) instead of ``tight_layout``,
    which measured every text's extent and was a third of the figures' rendering time (0.5 of 1.5 s for
    Example 2's five figures)."""
    width, height = fig.get_size_inches()
    rows, cols = fig.axes[0].get_subplotspec().get_geometry()[:2] if fig.axes else (1, 1)
    left_in, right_in, bottom_in = 0.85, 0.2, 0.55
    axes_height = (height - top_in - bottom_in - (rows - 1) * hspace_in) / rows
    axes_width = (width - left_in - right_in - (cols - 1) * wspace_in) / cols
    fig.subplots_adjust(left=left_in / width, right=1 - right_in / width, bottom=bottom_in / height,
                        top=1 - top_in / height, hspace=hspace_in / axes_height, wspace=wspace_in / axes_width)


def _jobs(plt, log: RunLog, out_dir: Path) -> list:  # type: ignore[no-untyped-def]
    """One callable per figure."""
    scenario = log.scenario
    ids = [a.id for a in scenario.agents]
    color = {i: COLORS[(i - 1) % len(COLORS)] for i in ids}
    title = f"{scenario.name} ({log.mode}, seed {log.seed})"
    closed_loop = any(r["source"] for r in log.rows)

    def save(fig: object, name: str) -> None:
        fig.savefig(out_dir / name, dpi=100)  # type: ignore[attr-defined]
        plt.close(fig)  # type: ignore[arg-type]

    def weights() -> None:
        # Link-fault weights (Figs. 2, 9).
        fig, ax = plt.subplots(figsize=(9, 3.8))
        for name in log.edge_names:
            source, target = name.split("-")
            # From the rows of the edge's receiver: it is the one that reports the weight it was delivered with
            # (in realtime the followers decide on different ticks, so another agent's row may not carry it).
            t, w = _series(log, int(target), f"w_{name}")
            if w.size == 0 or np.all(np.isnan(w)):
                continue
            label = f"a_{target}{source} ({source} -> {target})"
            if source == "0":
                label = f"b_{target} (leader -> {target})"
            ax.plot(t, w, label=label, lw=1.0)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("edge weight")
        ax.set_title(f"Communication link weights under faults - {title}")
        ax.legend(loc="upper right", fontsize=8, ncol=2)
        ax.grid(alpha=0.3)
        _layout(fig)
        save(fig, "weights.png")

    def formation_errors() -> None:
        # Norms of formation errors (Figs. 4, 10).
        fig, ax = plt.subplots(figsize=(9, 4))
        for i in ids:
            t, e = _series(log, i, "formation_error")
            ax.semilogy(t, np.maximum(e, 1e-12), color=color[i], label=f"follower {i}")
        ax.set_xlabel("t [s]")
        ax.set_ylabel("|x_i - xi_0 - Delta_i|")
        ax.set_title(f"Formation tracking errors - {title}")
        ax.grid(alpha=0.3, which="both")
        ax.legend(fontsize=8)
        _layout(fig)
        save(fig, "formation_errors.png")

    def estimation_errors() -> None:
        # Norms of estimation errors (Figs. 5, 10).
        fig, axes = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        for ax, column, label in zip(
            axes,
            ("displacement_error", "dynamics_error", "leader_state_error"),
            ("|Delta_hat_i - Delta_i|", "|S_hat_i - S_0|_F", "|xi_hat_i - xi_0|"),
            strict=True,
        ):
            for i in ids:
                t, e = _series(log, i, column)
                ax.semilogy(t, np.maximum(e, 1e-12), color=color[i], label=f"follower {i}")
            ax.set_ylabel(label)
            ax.grid(alpha=0.3, which="both")
        axes[0].set_title(f"Estimation errors - {title}")
        axes[0].legend(fontsize=8, ncol=len(ids))
        axes[-1].set_xlabel("t [s]")
        _layout(fig, hspace_in=0.15)
        save(fig, "estimation_errors.png")

    jobs = [weights, estimation_errors]
    if closed_loop:
        # The 3-D outputs figure is the slowest: first, so the two processes share the work evenly.
        jobs = [
            lambda: _outputs(plt, log, ids, color, title, save), weights, formation_errors, estimation_errors,
            lambda: _inputs(plt, log, ids, color, title, save),
        ]
    return jobs


def _outputs(plt, log, ids, color, title, save) -> None:  # type: ignore[no-untyped-def]
    scenario = log.scenario
    n = scenario.agents[0].displacement.shape[0] // _order(scenario)
    t0, _ = _series(log, ids[0], "xi0_0")
    if n == 1:
        # Outputs y_i against the leader (Fig. 3).
        fig, ax = plt.subplots(figsize=(9, 4))
        _, leader = _series(log, ids[0], "xi0_0")
        ax.plot(t0, leader, "--", color="gray", label="leader xi_01")
        for i in ids:
            # Each agent's own rows (its leader column too): a restarted or late follower has fewer rows.
            t, y = _series(log, i, "x_0")
            ax.plot(t, y, color=color[i], label=f"y_{i}")
            offset = scenario.agent(i).displacement[0]
            ax.plot(t, _series(log, i, "xi0_0")[1] + offset, ":", color=color[i], lw=0.8)
        ax.set_xlabel("t [s]")
        ax.set_ylabel("output")
        ax.set_title(f"Formation tracking (dotted: xi_01 + Delta_i) - {title}")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8)
        _layout(fig)
        save(fig, "outputs.png")
        return
    # Example 2: 3-D and the three plane views (Fig. 9).
    fig = plt.figure(figsize=(12, 9))
    ax3 = fig.add_subplot(2, 2, 1, projection="3d")
    planes = [(0, 1, "x [m]", "y [m]"), (0, 2, "x [m]", "z [m]"), (1, 2, "y [m]", "z [m]")]
    leader = [(_series(log, ids[0], f"xi0_{j}")[1]) for j in range(3)]
    ax3.plot(*leader, "--", color="gray", label="leader")
    for i in ids:
        pos = [_series(log, i, f"x_{j}")[1] for j in range(3)]
        ax3.plot(*pos, color=color[i], label=f"UAV {i}")
        ax3.scatter(*[p[-1] for p in pos], color=color[i], s=15)
    ax3.set_xlabel("x [m]")
    ax3.set_ylabel("y [m]")
    ax3.set_zlabel("z [m]")
    ax3.set_title("3-D")
    ax3.legend(fontsize=7)
    for k, (a, b, la, lb) in enumerate(planes):
        ax = fig.add_subplot(2, 2, k + 2)
        ax.plot(leader[a], leader[b], "--", color="gray")
        for i in ids:
            pa, pb = _series(log, i, f"x_{a}")[1], _series(log, i, f"x_{b}")[1]
            ax.plot(pa, pb, color=color[i])
            ax.scatter([pa[-1]], [pb[-1]], color=color[i], s=15)
        ax.set_xlabel(la)
        ax.set_ylabel(lb)
        ax.grid(alpha=0.3)
        ax.set_title(f"{la[0]}-{lb[0]} plane")
    fig.suptitle(f"Formation tracking of the UAVs - {title}")
    _layout(fig, top_in=0.75, hspace_in=0.85, wspace_in=0.95)
    save(fig, "outputs.png")


def _inputs(plt, log, ids, color, title, save) -> None:  # type: ignore[no-untyped-def]
    scenario = log.scenario
    spec = scenario.agents[0]
    m = spec.input_lower.shape[0]
    names = ["u_F [N]", "phi [rad]", "theta [rad]", "psi [rad]"] if m == 4 else [f"u_{j}" for j in range(m)]
    fig, axes = plt.subplots(m, 1, figsize=(9, 2.4 * m + 0.8), sharex=True, squeeze=False)
    for j in range(m):
        ax = axes[j][0]
        for i in ids:
            t, u = _series(log, i, f"u_{j}")
            ax.step(t, u, where="post", color=color[i], lw=1.0, label=f"follower {i}")
        ax.axhline(spec.input_lower[j], color="k", ls="--", lw=0.8)
        ax.axhline(spec.input_upper[j], color="k", ls="--", lw=0.8)
        ax.set_ylabel(names[j])
        ax.grid(alpha=0.3)
    axes[0][0].set_title(f"Control commands (dashed: bounds) - {title}")
    axes[0][0].legend(fontsize=8, ncol=len(ids))
    axes[-1][0].set_xlabel("t [s]")
    _layout(fig, hspace_in=0.15)
    save(fig, "inputs.png")


def _order(scenario) -> int:  # type: ignore[no-untyped-def]
    return scenario.agents[0].model().order
