"""The network between the agents, emulated: link faults, what they do to each message, and the proxy.

- ``faults``    which faults are in force on which edge when: the paper's faulty weights a_ij^f(t), b_i^f(t)
                (eq. 4) and the scheduled and runtime network faults.
- ``fate``      what a network fault does to one message (loss, delay, jitter, duplication, reordering, outage,
                corruption), the per-edge random streams, and the delay-to-tick rounding: the one definition
                the proxy and the in-process reference loop share. A new network fault kind starts here (its
                docstring lists the other places).
- ``channel``   one edge in ticks for the in-process reference loop (``LinkChannel``).
- ``lockstep``  the proxy's lockstep scheduler (``LockstepClock``): who may tick, who is left out, what is due.
- ``admin``     the proxy's fault-admin queryable: `swarm fault` requests parsed, validated and applied.
- ``proxy``     the fault-injecting Zenoh router that composes them (started as ``python -m sim.cli.proxy``).
- ``acl``       the Zenoh router's access-control config generator (``swarm acl``).
"""
