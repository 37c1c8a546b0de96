"""The agent's MAVLink side: frames, thrust mapping, the offboard handshake, setpoint stream, telemetry."""
