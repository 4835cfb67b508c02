"""LeRobot plugin: the DEAS value-guided policy as LeRobot policy type ``"deas"``.

LeRobot's ``register_third_party_plugins()`` (called by lerobot-eval, -train, -record, -rollout)
imports this package by its distribution name; importing it registers ``DeasConfig`` under
``"deas"``. LeRobot then finds ``DeasPolicy`` in ``modeling_deas`` and
``make_deas_pre_post_processors`` in ``processor_deas`` by its naming convention; both are loaded
only when asked for.
"""

from .configuration_deas import DeasConfig

__all__ = ["DeasConfig", "DeasPolicy", "make_deas_pre_post_processors"]
__version__ = "0.1.0"


def __getattr__(name: str):
    if name == "DeasPolicy":
        from .modeling_deas import DeasPolicy

        return DeasPolicy
    if name == "make_deas_pre_post_processors":
        from .processor_deas import make_deas_pre_post_processors

        return make_deas_pre_post_processors
    raise AttributeError(f"module 'lerobot_policy_deas' has no attribute {name!r}")
