"""MAVLink 2 (Gimbal Protocol v2) for Kardan; see ``docs/mavlink.md``.

``codec`` (framing, transports, tlog, frame conventions), ``params`` (gains as
parameters), ``client`` (``MavlinkClient``, ``open_mavlink_client``), ``decode`` (recorded
frames -> telemetry).  The simulated gimbal's server is ``plant.mavlink_device``.
"""
