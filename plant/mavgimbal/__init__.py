"""The simulated gimbal's MAVLink server, in parts (see ``server``; ``docs/mavlink.md``).

``server`` (:class:`MavlinkGimbalServer`: lifecycle, dispatch, commands), ``link`` (peers,
parsers, whom to send to, signing), ``manager`` (control and setpoints), ``parameters``
(gains and flash), ``streams`` (periodic and requested messages), ``adapter`` (what the
server needs from a device), ``constants``.
"""

from .adapter import DeviceAdapter
from .server import MavlinkGimbalServer

__all__ = ["DeviceAdapter", "MavlinkGimbalServer"]
