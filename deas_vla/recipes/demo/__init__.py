"""``deas-vla demo``: the whole loop on a robosuite task (rollouts -> critics -> guided and
fine-tuned policies -> evaluation report).

- :mod:`~deas_vla.recipes.demo.cli`: the command: runs the stages, the evaluation and the report.
- :mod:`~deas_vla.recipes.demo.config`: :class:`DemoConfig` (the whole CLI, every flag checked), presets.
- :mod:`~deas_vla.recipes.demo.stages`: the stages as data (one record per stage, one per critic kind).
- :mod:`~deas_vla.recipes.demo.workbench`: what each worker process builds to evaluate or collect.
- :mod:`~deas_vla.recipes.demo.eval_cache`: each method's per-seed outcomes, reused across reruns.
- :mod:`~deas_vla.recipes.demo.rounds`: ``--rounds K`` (collect guided -> retrain -> fine-tune).
- :mod:`~deas_vla.recipes.demo.diffusion`: the small LeRobot Diffusion base policy.
"""
