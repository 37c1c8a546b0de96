"""The world around the agents: reference simulation, simulated vehicles, the fault-injecting proxy, the CLI."""
