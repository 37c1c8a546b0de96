"""Fuzz harnesses for every input surface: what arrives from the network, a file or a radio must be refused cleanly.

Surfaces (each fed seeded inputs: valid ones, structured mutations of valid ones, byte mutations, random bytes):
  wire.estimate, wire.delivery, wire.clock, wire.report, wire.peek_kind   ``agents/wire.py``'s decoders
  status_board   ``sim.results.status.StatusBoard.take``, then ``rows`` and ``format_table``
  recorder       ``sim.results.recorder.Recorder.take``, then ``write`` to a temporary directory
  admin          ``sim.network.admin.FaultAdmin.handle`` (JSON requests)
  scenario       ``agents.scenario.parse_scenario`` / ``load_scenario`` on mutated built-in scenarios
  vehicle        ``sim.vehicle.node.VehicleNode.handle_datagram`` (MAVLink 2 datagrams, plain and signed)
  vehicle.param_set   the vehicle's PARAM_SET handler: adversarial values, names and types; every stored value
                 must stay finite and in its range, a refusal change nothing and show the current value
  bridge         ``bridge.transport.MavlinkTransport``'s parser, then the link's message handling

Structured mutation flips types, puts huge, NaN, infinite or negative numbers, changes shapes, drops keys and
adds nested junk. A surface's only allowed refusal is its documented one (``WireError``, ``ScenarioError``, a
reply ``{"ok": false}``, a counted drop); anything else is an unexpected exception, printed with a reproducer.
What a surface accepts is checked too: no NaN or infinity may reach a decoded value.

Usage: python -m bench.fuzz [--quick] [--surfaces NAME ...] [--seed N]   (10^5 inputs a surface, --quick 10^4)

Modules: ``core`` (the report, the mutator), ``decoders``, ``sim_surfaces`` and ``mavlink`` (the harnesses),
``surfaces`` (every surface by name, ``run_surface``), ``__main__`` (the command).
"""
