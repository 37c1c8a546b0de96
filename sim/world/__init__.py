"""The world around the agents in one process: truth plants and the reference closed loop."""
