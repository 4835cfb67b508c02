"""``deas-vla robocasa``: RoboCasa Kitchen, the DEAS paper's VLA benchmark.

- :mod:`~deas_vla.recipes.robocasa.cli`: the subcommands (status, collect, evaluate).
- :mod:`~deas_vla.recipes.robocasa.protocol`: the task catalogue, horizons and scene protocol.
- :mod:`~deas_vla.recipes.robocasa.views`: raw observations to LeRobot / GR00T keys, action layouts.
- :mod:`~deas_vla.recipes.robocasa.env`: the kitchen behind the robosuite env's interface.
- :mod:`~deas_vla.recipes.robocasa.policies`: ``--policy`` loaded with its view and adapter.
"""
