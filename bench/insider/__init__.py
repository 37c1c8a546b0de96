"""The insider benchmark (``python -m bench.insider``): lies of each kind and size on ex2 and ex2_redundant, time
to detect, honest followers' displacement, false alarms under the resilience benchmark's faults; and one real
``swarm up`` per lie kind (docs/resilience.md, "Insiders")."""
