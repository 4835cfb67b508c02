"""Recipes: the whole loop on simulators. Shared pieces sit here, each command in its folder.

- :mod:`~deas_vla.recipes.robosuite_env`: headless robosuite tasks (Lift, Stack, PickPlaceCan),
  seeding, the episode loop, LeRobot / GR00T-style observation mapping.
- :mod:`~deas_vla.recipes.scripted`: a deliberately imperfect scripted chunk policy.
- :mod:`~deas_vla.recipes.rollouts`: rollouts to a resumable LeRobot v3.0 dataset.
- :mod:`~deas_vla.recipes.methods`: the table of evaluated methods and how each one's runner is
  built; :mod:`~deas_vla.recipes.stats` (Wilson intervals, McNemar) and
  :mod:`~deas_vla.recipes.report` (table, ``report.md``, plots).
- :mod:`~deas_vla.recipes.parallel`: collection and evaluation in local processes or on Ray.
- :mod:`~deas_vla.recipes.stage_cache`: reuse every finished stage whose settings did not change.
- :mod:`~deas_vla.recipes.qc`: the QC baseline's chunk table (the policy's chunks at s_{t+H}).
- :mod:`deas_vla.recipes.demo`: ``deas-vla demo`` (robosuite Lift / Stack / PickPlaceCan).
- :mod:`deas_vla.recipes.robocasa`: ``deas-vla robocasa`` (RoboCasa Kitchen, the paper's benchmark).

Importing these modules loads no simulator, lerobot or transformers (those load when used).
"""
