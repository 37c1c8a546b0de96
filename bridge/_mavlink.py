"""pymavlink, imported for MAVLink 2.

pymavlink chooses the wire protocol when it is imported, from the environment, and keeps the chosen dialect
module in a module global (``mavutil.mavlink``, set by ``mavutil.set_dialect``), shared by every connection in
the process. So MAVLINK20 is set before the import, and if some earlier import already loaded the MAVLink 1
module, the dialect is reloaded as MAVLink 2. The dialect itself is left as pymavlink chose it (``all``,
unless MAVLINK_DIALECT says otherwise): it contains the common set that PX4 and ArduPilot both speak.
"""

from __future__ import annotations

import os

os.environ["MAVLINK20"] = "1"

from pymavlink import mavutil  # must follow the environment variable

if mavutil.mavlink is None or mavutil.mavlink.WIRE_PROTOCOL_VERSION != "2.0":
    mavutil.set_dialect(mavutil.current_dialect)

__all__ = ["mavutil"]
