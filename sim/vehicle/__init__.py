"""``swarm vehicle``: one simulated PX4-like multicopter on MAVLink 2 over UDP, like one PX4 SITL instance.

Modules, from pure to I/O (docs/vehicle.md has the table and the PX4 behaviour emulated):

* ``physics``: the truth model (translational dynamics under attitude and thrust).
* ``profiles``: how the vehicle responds (ideal, or PX4 SIH's / ArduCopter's identified response);
  ``noise``: the estimator's coloured errors on what is reported; ``ardupilot``: ArduCopter's face (modes,
  parameters, streams) for the ``ardupilot`` profile.
* ``modes``, ``params``, ``position_control``, ``navigator``, ``autopilot``: PX4's commander, navigator and
  position controller as a MAVLink client observes them; pure (time is an argument, no sockets).
* ``framing`` (datagrams, signing), ``links`` (UDP sockets, peers, outbox), ``telemetry`` (one encoder per
  streamed message), ``commands`` (one handler per COMMAND_LONG / COMMAND_INT command), ``microservices``
  (parameter, mission, time sync and ping protocols), ``node`` (the loop, setpoints, lockstep), ``cli``
  (``main(argv)``).

Run it with ``python -m sim.vehicle`` (or ``swarm vehicle``). This package never imports ``bridge`` or
``agents``: the agent side of the protocol is written independently so a shared bug cannot cancel out.
"""
