"""The RoboCasa task catalogue and scene protocol: the 24 atomic tasks under their 0.2 and 1.0
names with each version's horizon, the objects and scenes a collection or an evaluation uses
(:func:`scene_protocol`), and the evaluation's trials and the collection's seeds."""

from __future__ import annotations

import re
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

from deas_vla.errors import DeasError

EVAL_SCENES = ((1, 1), (2, 2), (4, 4), (6, 9), (7, 10))
#: 0.2 styles the evaluation scenes do not use (0.2 has styles 0..11): collection kitchens
COLLECT_STYLES_V02 = tuple(s for s in range(12) if s not in {st for _, st in EVAL_SCENES})
PAPER_TASKS = ("CoffeeSetupMug", "PnPCounterToMicrowave", "PnPMicrowaveToCounter", "TurnOffStove")


@dataclass(frozen=True)
class RoboCasaTask:
    """An atomic task: its 0.2 name and horizon, its 1.0 name and its horizons in RoboCasa 1.0.0
    (tag ``v1.0``) and 1.0.1 (commit 29f7ce88 raised every horizon 1.5x), each version's
    ``dataset_registry.py``, and whether the 1.0 task is the same task or only the closest one."""

    v02: str
    v10: str
    horizon_v02: int
    horizon_v100: int
    horizon_v101: int
    exact: bool = True


_T = RoboCasaTask
TASKS: tuple[RoboCasaTask, ...] = (
    _T("PnPCounterToCab", "PickPlaceCounterToCabinet", 500, 500, 750),
    _T("PnPCabToCounter", "PickPlaceCabinetToCounter", 500, 300, 450),
    _T("PnPCounterToSink", "PickPlaceCounterToSink", 700, 400, 600),
    _T("PnPSinkToCounter", "PickPlaceSinkToCounter", 500, 600, 900),
    _T("PnPCounterToMicrowave", "PickPlaceCounterToMicrowave", 600, 700, 1050),
    _T("PnPMicrowaveToCounter", "PickPlaceMicrowaveToCounter", 500, 500, 750),
    _T("PnPCounterToStove", "PickPlaceCounterToStove", 500, 400, 600),
    _T("PnPStoveToCounter", "PickPlaceStoveToCounter", 500, 300, 450),
    _T("OpenSingleDoor", "OpenCabinet", 500, 700, 1050, exact=False),
    _T("CloseSingleDoor", "CloseCabinet", 500, 500, 750, exact=False),
    _T("OpenDoubleDoor", "OpenCabinet", 1000, 700, 1050, exact=False),
    _T("CloseDoubleDoor", "CloseCabinet", 700, 500, 750, exact=False),
    _T("OpenDrawer", "OpenDrawer", 500, 500, 750),
    _T("CloseDrawer", "CloseDrawer", 500, 300, 450),
    _T("TurnOnSinkFaucet", "TurnOnSinkFaucet", 500, 400, 600),
    _T("TurnOffSinkFaucet", "TurnOffSinkFaucet", 500, 200, 300),
    _T("TurnSinkSpout", "TurnSinkSpout", 500, 200, 300),
    _T("TurnOnStove", "TurnOnStove", 500, 300, 450),
    _T("TurnOffStove", "TurnOffStove", 500, 500, 750),
    _T("CoffeeSetupMug", "CoffeeSetupMug", 600, 400, 600),
    _T("CoffeeServeMug", "CoffeeServeMug", 600, 300, 450),
    _T("CoffeePressButton", "StartCoffeeMachine", 300, 200, 300, exact=False),
    _T("TurnOnMicrowave", "TurnOnMicrowave", 500, 300, 450),
    _T("TurnOffMicrowave", "TurnOffMicrowave", 500, 200, 300),
)


def all_task_names() -> list[str]:
    names: list[str] = []
    for t in TASKS:
        names += [n for n in (t.v02, t.v10) if n not in names]
    return names


def find_task(name: str) -> RoboCasaTask:
    """The task called ``name`` under either version's naming; unknown names list the valid ones."""
    for t in TASKS:
        if name == t.v02:
            return t
    for t in TASKS:
        if name == t.v10:
            return t
    raise DeasError(f"unknown RoboCasa task {name!r}; valid tasks: {', '.join(all_task_names())}")


def is_v02(version: str) -> bool:
    return str(version).startswith("0.")


def env_name(name: str, version: str) -> str:
    """The env class name of task ``name`` in RoboCasa ``version`` (``"0.2"`` or ``"1.0"``)."""
    t = find_task(name)
    if is_v02(version):
        if name == t.v10 and name != t.v02 and sum(x.v10 == name for x in TASKS) > 1:
            raise DeasError(
                f"{name!r} is a RoboCasa 1.0 task with several 0.2 counterparts; name the 0.2 task"
            )
        return t.v02
    return t.v10


#: the RoboCasa versions whose horizon tables the recipe holds
KNOWN_VERSIONS = ("0.2.x", "1.0.0", "1.0.1")


def horizon_table(version: str) -> str:
    """Which table of :class:`RoboCasaTask` horizons RoboCasa ``version`` uses: ``"0.2"``, ``"1.0.0"``
    or ``"1.0.1"``; another version is refused (its horizons are not known here)."""
    if is_v02(version):
        return "0.2"
    parts = re.match(r"(\d+)\.(\d+)(?:\.(\d+))?", str(version))
    number = tuple(int(x or 0) for x in parts.groups()) if parts else None
    if number == (1, 0, 0):
        return "1.0.0"
    if number == (1, 0, 1):
        return "1.0.1"
    raise DeasError(
        f"robocasa {version}: the recipe knows the task horizons of RoboCasa {', '.join(KNOWN_VERSIONS)} "
        "(1.0.1 raised 1.0.0's by 1.5x), not this version's; pass --max-steps"
    )


def horizon(name: str, version: str) -> int:
    """Task ``name``'s episode horizon in RoboCasa ``version`` (:func:`horizon_table`)."""
    t = find_task(name)
    table = horizon_table(version)
    return {"0.2": t.horizon_v02, "1.0.0": t.horizon_v100, "1.0.1": t.horizon_v101}[table]


def object_split(version: str, unseen: bool) -> str:
    """RoboCasa's ``obj_instance_split`` for seen (collection) or unseen (evaluation) objects."""
    if is_v02(version):
        return "B" if unseen else "A"
    return "target" if unseen else "pretrain"


def scene_protocol(version: str, evaluation: bool) -> list[tuple[tuple[int, int] | None, dict[str, Any]]]:
    """The ``create_env`` scene / object arguments of a collection or an evaluation, one entry per
    env to create: ``(scene or None, kwargs)`` (:mod:`deas_vla.recipes.robocasa.cli`'s docstring)."""
    if is_v02(version):
        if evaluation:
            return [(s, {"obj_instance_split": "B", "layout_and_style_ids": [s]}) for s in EVAL_SCENES]
        return [(None, {"obj_instance_split": "A", "style_ids": list(COLLECT_STYLES_V02)})]
    return [(None, {"split": "target" if evaluation else "pretrain"})]


def protocol_text(version: str, evaluation: bool) -> str:
    """One line saying which scenes and objects a collection or evaluation uses."""
    if is_v02(version):
        if evaluation:
            return (
                f"RoboCasa {version}: unseen objects (obj_instance_split 'B'), the 5 evaluation scenes "
                f"(layout, style) {list(EVAL_SCENES)}"
            )
        return (
            f"RoboCasa {version}: seen objects (obj_instance_split 'A'), all layouts, styles "
            f"{list(COLLECT_STYLES_V02)} (none of the evaluation styles)"
        )
    if evaluation:
        return (
            f"RoboCasa {version}: split 'target' (target objects, target kitchens (1,1)..(10,10), drawn per "
            "episode from the seeded env.rng)"
        )
    return f"RoboCasa {version}: split 'pretrain' (pretrain objects, kitchens 11..60)"


@dataclass(frozen=True)
class Trial:
    """One evaluation episode: its scene ``(layout, style)`` (``None``: drawn by the env), its
    seed and which seed group it is in."""

    scene: tuple[int, int] | None
    seed: int
    group: int


def eval_plan(
    episodes: int = 50, num_seeds: int = 3, scenes: Sequence[Any] = EVAL_SCENES, base_seed: int = 2_000_000
) -> list[Trial]:
    """``episodes`` trials per seed group spread evenly over ``scenes`` (``(None,)``: one env that
    draws its scene), for ``num_seeds`` groups (the paper: 50 x 3 = 150). Seeds are disjoint from
    collection seeds (which start at 0)."""
    if episodes < 1 or num_seeds < 1 or not scenes:
        raise DeasError(
            f"evaluation plan needs episodes >= 1, seeds >= 1 and scenes, got {episodes}, {num_seeds}"
        )

    def scene(i: int) -> tuple[int, int] | None:
        s = scenes[i % len(scenes)]
        return None if s is None else (int(s[0]), int(s[1]))

    return [
        Trial(scene=scene(i), seed=base_seed + 100_000 * g + i, group=g)
        for g in range(num_seeds)
        for i in range(episodes)
    ]


def collection_plan(episodes: int, base_seed: int = 0) -> list[int]:
    return [base_seed + i for i in range(episodes)]
