"""Real autopilot SITL instances (PX4 SIH, ArduCopter) started from a build the user names: ``swarm sitl``."""
