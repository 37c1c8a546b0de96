"""Benchmark of the distributed runtime against its targets; prints its figures (and writes them as JSON).

Three measurements, each honest about what it includes. The machine has 2 cores and is shared with other
developers: every figure is a median over repeats (``--repeats``, default 3) and is printed with the machine's
load while it was taken (CPU busy %, and the share not ours: busy minus the CPU time of our own processes).

lockstep  ``swarm up ex2 --mode lockstep`` over 60 simulated seconds, with the default simulated MAVLink vehicles
          (``--vehicles sim``, run with ``--no-gcs`` so no UDP goes to 14550 on a shared machine; ``--gcs`` keeps
          it) and with ``--vehicles plant``, against the in-process ``swarm reproduce ex2`` in the same run
          (interleaved, so both see the same load; both write their figures). Wall time is split three ways:
            total     process start to exit of ``swarm up`` (start-up, the MAVLink handshake, the recorder writing
                      log.csv, summary.json and the figures, stopping every process: what a user waits for);
            run       the proxy log's "proxy up" line to the last follower's "stopping: end of run" line
                      (<out>/logs/*.log; includes the followers' start-up and vehicle handshake);
            ticking   first tick-0 status to the last tick's status on status/<i>, timestamped on arrival by a
                      client session of this script on the swarm's router: the lockstep clock alone.
          The ratio to real time is simulated seconds / wall seconds (target >= 10x on total). CPU % per process
          group while ticking is sampled from /proc, and an extra unmeasured run is profiled with py-spy --gil.
scale     the largest number of follower processes that run in real time with no missed MPC deadline, on
          scenarios from ``generate_scenario`` (a binary tree, or ``--topology ring``, of N followers; Example 2's
          UAV model flown as in-process plants by default, ``--model ex1`` for Example 1's scalar models; the
          leader pinned to follower 1, so it reaches everyone: Assumption 3). The per-follower load is set by the
          generated timing (default h = 0.05 s, delta = 0.2 s, T = 0.8 s; ``--observer-step``, ``--mpc-period``):
          the figure holds for that configuration only, and is printed with it. Each N runs ``swarm up GEN.toml
          --mode realtime --vehicles plant --duration D --quiet``, D = the steady window (15 s) + 2 s (+
          ``--startup-per-follower`` s per follower, default 0: the launcher fixes the epoch once every process
          is ready, so the run does not include the start-up). What counts as a missed deadline, and how it is
          read, is in ``bench.swarm.scale._judge``; an idle-loop probe (``bench.swarm.scale.stall_probe``)
          gives the machine's own wake-up floor. RSS, PSS and USS (Private_Clean + Private_Dirty of
          /proc/<pid>/smaps_rollup) and CPU of every follower are sampled every 3 s while it runs
          (pids from the launcher's status queryable, which is what ``swarm status --json`` prints).
proxy     the proxy alone (``python -m sim.cli.proxy ... --mode realtime --listen ... --duration 3600``) on a
          generated 2-follower chain (leader -> 1 -> 2: tx/1 has one out-edge), driven by two client sessions of
          this process (agents.bus.Bus) with valid estimates (agents.wire.encode_estimate, increasing sequence):
            latency     one message every 0.5 ms, alternating between the proxy path (tx/1 -> rx/2/1) and a plain
                        Zenoh hop through the same router on another key; added latency = the difference of the
                        two distributions' quantiles (both distributions are reported);
            offered     paced sending at increasing rates: the highest rate delivered in full (>= 99 % within
                        1 s) is the sustained forwarding rate;
            blast       as fast as possible for a few seconds: the best 1-s rate at the receiver and by the
                        proxy's own counters (its proxy/faults queryable), with and without a receiver;
            profile     py-spy (all threads, then --gil) of the proxy draining a blast.

Usage:
    python -m bench.swarm [--quick] [--only lockstep|scale|proxy] [--max-followers N]
        [--repeats R] [--topology tree|ring] [--model uav|ex1] [--observer-step H] [--mpc-period D]
        [--out DIR] [--keep-runs] [--no-profile]

Every process this script starts runs in its own process group and is stopped (SIGTERM, then SIGKILL of the
group) in a ``finally``; ports are picked free; a measurement that fails is reported and the others go on.

Modules: ``machine`` (processes started, /proc and load readings), ``runs`` (a `swarm up` run watched from its
router), ``scenarios`` (generated N-follower scenarios), ``lockstep``, ``scale`` and ``proxy`` (one measurement
each), ``profiles`` (py-spy summaries), ``report`` (the table against the targets), ``__main__`` (the command).
Run from the repository root (``python -m`` finds ``bench`` there; it is not part of the installed wheel).
"""
