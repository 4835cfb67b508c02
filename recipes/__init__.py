"""Recipes: the whole loop on simulators (installed as ``deas_vla.recipes``).

- :mod:`~deas_vla.recipes.robosuite_env`: headless robosuite tasks (Lift, Stack, PickPlaceCan),
  seeding, the episode loop, LeRobot / GR00T-style observation mapping.
- :mod:`~deas_vla.recipes.scripted`: a deliberately imperfect scripted chunk policy.
- :mod:`~deas_vla.recipes.rollouts`: rollouts to a resumable LeRobot v3.0 dataset.
- :mod:`~deas_vla.recipes.evaluate`: base vs value-guided sampling, Wilson intervals, report, plots.
- :mod:`~deas_vla.recipes.demo`: ``deas-vla demo``.
- :mod:`~deas_vla.recipes.robocasa`: ``deas-vla robocasa`` (RoboCasa Kitchen, the paper's benchmark).

Importing these modules loads no simulator, lerobot or transformers (those load when used).
"""
