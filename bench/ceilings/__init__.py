"""This machine's ceilings for the distributed runtime's targets: what the least work the design allows reaches here.

``python -m bench.swarm`` measures the product against the runtime's targets (lockstep Example 2 >= 10x real time,
>= 100 real-time follower processes, the proxy forwarding >= 50k messages/s). This script measures, on the same machine
and through the same bus (``agents.bus.Bus``: the product's Zenoh configuration, one-thread client sessions,
callbacks on Zenoh's thread, blocking congestion control), processes that do only what the design cannot avoid
and nothing else, so each target can be read against what is possible here at all. Every process is real: its
own OS process, a real Zenoh session, real loopback TCP. Each figure is an upper bound for the product (a lower
bound of its cost): null processes skip the product's validation, logging, fault logic and status reports.

followers  N null followers (``--followers``, default 100) in a binary tree, each its own process with a client
           session: it wakes every h (``time.sleep`` to the next tick, as the product's realtime loop does),
           publishes an estimate of Example 2's size on tx/<i> and keeps the latest estimate of its parent
           (i // 2) from a subscription, nothing else; a router-mode process between them routes in Zenoh only.
           The math a follower must do per simulated second (observer, MPC, plant) is measured in one process
           by the reference simulation (``sim.world.reference.ClosedLoop``) on the same scenario
           ``python -m bench.swarm --only scale`` runs (h = 50 ms, delta = 0.2 s, T = 0.8 s), warm caches.
           Ceiling: the N for which N x (null + math) + the router's CPU fills every core: reached only at
           100 % CPU, with no proxy logic, no recorder, no cache misses and no margin for a deadline.
lockstep   Example 2's participants (the leader and 5 followers) as null processes exchanging one clock and one
           reply per tick through a Python hub that sends tick k + 1 once every reply of tick k is in, for 3000
           ticks (60 s at h = 20 ms): the messaging's CPU per tick. Lower bound of a lockstep run's total wall
           time: null start-up (each process importing the product's modules and opening a session, all in
           parallel) + (messaging CPU + the reference's compute CPU) / cores, perfectly overlapped. No results
           or figures written, no vehicles: a MAVLink run adds five processes and the vehicles' handshake.
           The same with the product's math (lean participants, estimates routed along Example 2's graph
           inside the clock), and the product itself (``swarm up ex2 --mode lockstep --vehicles plant``) in
           the same run, so their ticking compares directly.
relay      a hub that re-publishes every tx sample unchanged on an rx key (the proxy's put: not express), a
           sender putting as fast as it can, a receiver counting: the best 1-s rate at the receiver and the
           hub's CPU per forward, against a plain hop through a router (no hub) in the same run.

Usage:
    python -m bench.ceilings [--only followers|lockstep|relay] [--followers N] [--seconds S]
        [--ticks K] [--json PATH]

Every process is started in its own process group and killed in a ``finally``; ports are picked free. The child
processes are ``bench.ceilings.roles``; ``__main__`` takes the measurements.
"""
