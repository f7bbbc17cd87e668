"""The simulated gimbal: rigid-body plant (``simulator``, ``dynamics``, ``kinematics``), firmware
(``firmware``, ``controller``), the UART device (``device``), its MAVLink face
(``mavlink_device``) and the wall-clock pacer (``realtime``).  Imports ``protocol`` only."""
