"""The ``fleet`` application: every subcommand of the ``fleet`` console script.

It sits above the process packages (``sim_server``, ``robot_agent``, ``merger``,
``datasets``) and the foundation (``fleetlib``), and may import all of them; nothing
below imports it. ``python -m fleet COMMAND ...`` is the same as ``fleet COMMAND ...``.
"""
