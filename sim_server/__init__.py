"""The pybullet simulator server (`fleet sim`).

Core (no Zenoh): ``robot`` (Kobuki drive limits, wheel odometry noise; pure numpy),
``world`` (the scene from a fleet file), ``camera`` (RGB-D with the documented pinhole
conventions), ``render_pool`` (camera rendering in worker processes), ``sim`` (the
stepping simulator). Shell: ``node`` (Zenoh keys, lockstep, drop counters). ``bench``
measures real-time factor and CPU per robot.
"""
