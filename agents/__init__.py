"""What flies on a vehicle: observers, MPC, models, wire format, the follower and leader processes.

Importing this package has no side effects and pulls in no heavy dependency; import submodules directly.
"""
