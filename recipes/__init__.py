"""Recipes: the whole loop on simulators (installed as ``deas_vla.recipes``).

- :mod:`~deas_vla.recipes.robosuite_env`: headless robosuite tasks (Lift, Stack, PickPlaceCan),
  seeding, the episode loop, LeRobot / GR00T-style observation mapping.
- :mod:`~deas_vla.recipes.scripted`: a deliberately imperfect scripted chunk policy.
- :mod:`~deas_vla.recipes.rollouts`: rollouts to a resumable LeRobot v3.0 dataset.
- :mod:`~deas_vla.recipes.evaluate`: the table of evaluated methods and how each one's runner is
  built; :mod:`~deas_vla.recipes.stats` (Wilson intervals, McNemar) and
  :mod:`~deas_vla.recipes.report` (table, ``report.md``, plots).
- :mod:`~deas_vla.recipes.parallel`: collection and evaluation in local processes or on Ray.
- ``deas-vla demo``: :mod:`~deas_vla.recipes.demo` (the stages in order and the report),
  :mod:`~deas_vla.recipes.demo_config`, :mod:`~deas_vla.recipes.demo_stages`,
  :mod:`~deas_vla.recipes.workbench`, :mod:`~deas_vla.recipes.eval_cache`, :mod:`~deas_vla.recipes.rounds`,
  :mod:`~deas_vla.recipes.diffusion` and :mod:`~deas_vla.recipes.qc`.
- ``deas-vla robocasa`` (RoboCasa Kitchen, the paper's benchmark): :mod:`~deas_vla.recipes.robocasa`
  (subcommands), :mod:`~deas_vla.recipes.robocasa_protocol`, :mod:`~deas_vla.recipes.robocasa_views`,
  :mod:`~deas_vla.recipes.robocasa_env` and :mod:`~deas_vla.recipes.robocasa_policies`.

Importing these modules loads no simulator, lerobot or transformers (those load when used).
"""
