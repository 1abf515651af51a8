"""fleetlib: what the simulator, the robot agents and the merger share.

Config (fleet file schema and checks), key expressions, message schemas, SE(2)
helpers, the Zenoh session helper, errors, the command line and the launcher.
The pure modules (``se2``, ``keys``, ``msgs``, ``config``, ``errors``) do no I/O.
"""

__version__ = "0.1.0"
