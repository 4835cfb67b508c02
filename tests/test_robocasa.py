"""The RoboCasa recipe against a faithful RoboCasa double (``tests/fixtures/robocasa_double.py``,
versions 0.2.0, 1.0.0 and 1.0.1) and, for the robot's observation keys, a real robosuite PandaOmron."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

pytest.importorskip("robosuite")
pytest.importorskip("lerobot")
pytestmark = [pytest.mark.sim, pytest.mark.lerobot]

from deas_vla import Critic  # noqa: E402
from deas_vla.critic import CriticConfig  # noqa: E402
from deas_vla.errors import DeasError  # noqa: E402
from deas_vla.recipes.robocasa import cli as rc  # noqa: E402
from deas_vla.recipes.robocasa import env as rc_env  # noqa: E402
from deas_vla.recipes.robocasa import policies as rc_policies  # noqa: E402
from deas_vla.recipes.robocasa import protocol as rc_protocol  # noqa: E402
from deas_vla.recipes.robocasa import views as rc_views  # noqa: E402
from deas_vla.recipes.robosuite_env import STATE_KEY, as_policy_batch, run_episode  # noqa: E402
from tests.fixtures import robocasa_double as dbl  # noqa: E402

V02, V100, V10 = dbl.VERSIONS
RUN_VERSIONS = (V02, V10)  # 1.0.0 runs as 1.0.1 but for its horizons (test_each_versions_horizons)
GRIPPER, MODE = rc_views.BINARY_DIMS["gripper_close"], rc_views.BINARY_DIMS["control_mode"]


@pytest.fixture(autouse=True)
def _fresh_cache():
    rc_policies._CACHE.clear()  # policies and critics are loaded once per process
    yield
    rc_policies._CACHE.clear()


@pytest.fixture(params=RUN_VERSIONS)
def robocasa(request, monkeypatch, tmp_path):
    return dbl.install(monkeypatch, tmp_path, request.param)


def _env(task="PnPCounterToMicrowave", **kw) -> rc_env.RoboCasaEnv:
    kw.setdefault("camera_size", 16)
    return rc_env.RoboCasaEnv(rc_env.RoboCasaConfig(task=task, **kw))


def _lift(hold: bool):
    """An env-action callable running the double's lift plan (what a correct policy does)."""

    def f(obs, n):
        state = np.asarray(obs[STATE_KEY]).reshape(-1, 16)[0]  # unbatched or a batch of one
        z, grip = float(state[2]), float(state[7])
        chunk = np.zeros((dbl.CHUNK, 12), np.float32)
        for t, (dz, close) in enumerate(dbl.lift_plan(z, grip, hold)):
            chunk[t, 2], chunk[t, GRIPPER], chunk[t, MODE] = dz, 1.0 if close else -1.0, -1.0
        return np.repeat(chunk[None], n, 0)

    return f


def _tiny_critic(tmp_path: Path, name: str, horizon: int = 16) -> str:
    torch.manual_seed(0)
    critic = Critic(
        CriticConfig(
            embedding_dim=0, state_dim=16, action_dim=12, horizon=horizon, q_hidden=(16,), v_hidden=(16,)
        )
    )
    critic.save_pretrained(tmp_path / name)
    return str(tmp_path / name)


# ---- names, splits, plans ---------------------------------------------------------------------------
def test_names_splits_scene_protocol_and_plan() -> None:
    assert rc_protocol.env_name("PnPCounterToMicrowave", "1.0.1") == "PickPlaceCounterToMicrowave"
    assert rc_protocol.env_name("PickPlaceCounterToMicrowave", "0.2.0") == "PnPCounterToMicrowave"
    assert rc_protocol.env_name("CoffeeSetupMug", "1.0") == "CoffeeSetupMug"
    assert rc_protocol.horizon("PnPCounterToMicrowave", "0.2.0") == 600
    assert rc_protocol.horizon("PnPCounterToMicrowave", "1.0.1") == 1050
    assert rc_protocol.horizon("TurnOffStove", "0.2.0") == 500
    assert rc_protocol.horizon("PnPCounterToMicrowave", "1.0.0") == 700  # tag v1.0's dataset_registry.py
    # 1.0.1 (commit 29f7ce88) raised every 1.0.0 horizon 1.5x
    assert all(t.horizon_v101 * 2 == t.horizon_v100 * 3 for t in rc_protocol.TASKS)
    for unknown in ("1.1.0", "2.0", "unknown"):
        with pytest.raises(DeasError, match=rf"robocasa {unknown}: the recipe knows .* pass --max-steps"):
            rc_protocol.horizon("TurnOffStove", unknown)
    with pytest.raises(DeasError, match="several 0.2 counterparts"):
        rc_protocol.env_name("OpenCabinet", "0.2.0")
    with pytest.raises(DeasError, match="valid tasks: PnPCounterToCab, PickPlaceCounterToCabinet"):
        rc_protocol.find_task("PnPCounterToMicrowav")
    assert set(rc_protocol.PAPER_TASKS) <= {t.v02 for t in rc_protocol.TASKS} and len(rc_protocol.TASKS) == 24
    assert (rc_protocol.object_split("0.2.0", False), rc_protocol.object_split("0.2.0", True)) == ("A", "B")
    assert (rc_protocol.object_split("1.0.1", False), rc_protocol.object_split("1.0.1", True)) == (
        "pretrain",
        "target",
    )
    # scenes: 0.2 evaluates in 5 scenes and collects on the other styles; 1.0 pretrain / target
    eval02 = rc_protocol.scene_protocol("0.2.0", True)
    assert [s for s, _ in eval02] == list(rc_protocol.EVAL_SCENES)
    assert all(kw == {"obj_instance_split": "B", "layout_and_style_ids": [s]} for s, kw in eval02)
    ((_, col02),) = rc_protocol.scene_protocol("0.2.0", False)
    assert col02["obj_instance_split"] == "A" and not set(col02["style_ids"]) & {
        s for _, s in rc_protocol.EVAL_SCENES
    }
    assert set(col02["style_ids"]) | {1, 2, 4, 9, 10} == set(range(12))
    assert rc_protocol.scene_protocol("1.0.1", True) == [(None, {"split": "target"})]
    assert rc_protocol.scene_protocol("1.0.1", False) == [(None, {"split": "pretrain"})]
    plan = rc_protocol.eval_plan()
    assert len(plan) == 150 and len({t.seed for t in plan}) == 150
    for g in range(3):
        assert [sum(1 for t in plan if t.group == g and t.scene == s) for s in rc_protocol.EVAL_SCENES] == [
            10
        ] * 5
    assert not {t.seed for t in plan} & set(rc_protocol.collection_plan(300))
    plan10 = rc_protocol.eval_plan(50, 3, scenes=[None])
    assert len(plan10) == 150 and {t.scene for t in plan10} == {None}
    # the paper's camera size, and the CLI's default
    assert rc_env.RoboCasaConfig(task="TurnOffStove").camera_size == 256
    assert rc.EvaluateConfig(task="t", policy="p", output="o", critic="c").camera_size == 256


# ---- the double, and the env on it -------------------------------------------------------------------
@pytest.mark.parametrize(("version", "steps"), [(V100, 700), (V10, 1050)])
def test_each_versions_horizons(monkeypatch, tmp_path, capsys, version, steps) -> None:
    """The installed version picks the horizon table: 1.0.0 is not 1.0.1 (which raised them 1.5x)."""
    from deas_vla.cli import main

    dbl.install(monkeypatch, tmp_path, version)
    env = _env()
    assert env.version == version and env.time_limit == steps
    assert _env(max_steps=20).time_limit == 20
    assert main(["robocasa", "check", "--task", "PnPCounterToMicrowave"]) == 0
    said = capsys.readouterr().out
    assert f"robocasa {version}: task PnPCounterToMicrowave" in said
    assert f"horizon {steps} (RoboCasa {version}'s table)" in said


def test_double_is_strict_about_each_versions_arguments(monkeypatch, tmp_path) -> None:
    mod = dbl.install(monkeypatch, tmp_path, V02)
    create = mod.utils.env_utils.create_env
    with pytest.raises(TypeError):
        create("PnPCounterToMicrowave", split="target")  # 0.2 has no split
    with pytest.raises(ValueError, match="obj_instance_split"):
        create("PnPCounterToMicrowave", obj_instance_split="target")
    with pytest.raises(ValueError, match="style"):
        create("PnPCounterToMicrowave", layout_and_style_ids=[(1, 12)])
    with pytest.raises(AssertionError):
        create("PnPCounterToMicrowave", layout_and_style_ids=[(1, 1)], style_ids=[1])
    with pytest.raises(Exception, match="not found"):
        create("PickPlaceCounterToMicrowave")
    mod = dbl.install(monkeypatch, tmp_path, V10)
    create = mod.utils.env_utils.create_env
    with pytest.raises(ValueError, match="split must be"):
        create("PickPlaceCounterToMicrowave", split="test")
    with pytest.raises(ValueError, match="obj_instance_split"):
        create("PickPlaceCounterToMicrowave", obj_instance_split="B")
    env = create("PickPlaceCounterToMicrowave", split="target", camera_widths=8, camera_heights=8)
    env.rng = np.random.default_rng(5)
    raw = env.reset()
    assert (
        raw["robot0_agentview_left_image"].dtype == np.uint8
        and raw["robot0_base_to_eef_pos"].dtype == np.float64
    )
    assert (raw["robot0_agentview_left_image"][-2:, :2] == 255).all()  # stored bottom row first
    np.testing.assert_array_equal(raw["robot0_base_to_eef_quat"], [0, 0, 0, 1])  # x, y, z, w
    scene = (env.layout_id, env.style_id, env.object)
    env.rng = np.random.default_rng(5)
    env.reset()
    assert (env.layout_id, env.style_id, env.object) == scene and env.layout_id <= 10


def test_env_collects_and_evaluates_on_disjoint_scenes_and_maps_observations(robocasa) -> None:
    version = robocasa.__version__
    collect = _env()
    assert collect.version == version and collect.name == rc_protocol.env_name(
        "PnPCounterToMicrowave", version
    )
    seen = set()
    for seed in range(40):
        obs = collect.reset(seed)
        seen.add((collect.env.layout_id, collect.env.style_id))
        assert collect.env.object in collect.env.objects
    obs = collect.reset(3)
    raw = collect.raw
    assert obs[STATE_KEY].dtype == np.float32 and obs[STATE_KEY].shape == (16,)
    np.testing.assert_allclose(obs[STATE_KEY][:3], raw["robot0_base_to_eef_pos"], rtol=1e-6)
    np.testing.assert_allclose(obs[STATE_KEY][3:7], raw["robot0_base_to_eef_quat"], rtol=1e-6)
    np.testing.assert_allclose(obs[STATE_KEY][7:9], raw["robot0_gripper_qpos"], rtol=1e-6)
    img = obs["observation.images.left_view"]
    assert img.shape == (16, 16, 3) and (img[:2, :2] == 255).all() and img[-1, -1, 0] != 255  # upright
    assert obs["task"] == collect.env.get_ep_meta()["lang"] and "pick the" in obs["task"]
    ev_scenes = set()
    for scene, _ in rc_protocol.scene_protocol(version, True):
        ev = _env(unseen_objects=True, scene=scene)
        for seed in (2_000_000, 2_000_001, 2_000_002):
            ev.reset(seed)
            ev_scenes.add((ev.env.layout_id, ev.env.style_id))
            assert ev.env.object not in collect.env.objects  # unseen objects
        ev.close()
    if version.startswith("0."):
        assert ev_scenes <= set(rc_protocol.EVAL_SCENES)
        assert not {s for _, s in seen} & {s for _, s in rc_protocol.EVAL_SCENES}  # styles held out
        with pytest.raises(DeasError, match="name one of the evaluation scenes"):
            _env(unseen_objects=True)
    else:
        assert all(a <= 10 for a, _ in ev_scenes) and all(a >= 11 and b >= 11 for a, b in seen)
    with pytest.raises(DeasError, match="12-dim actions"):
        collect.step(np.zeros(7))
    # rewards: the recipe records float(success); RoboCasa 1.0's env gives the same, 0.2's gives 0
    collect.reset(0)
    ep = run_episode(collect, lambda o: _lift(True)(o, 1)[0], seed=0)
    assert ep.succeeded and len(ep) == 10 and ep.reward[-1] == 1.0
    hold = np.zeros(12)
    hold[GRIPPER], hold[MODE] = 1.0, -1.0
    _, env_reward, _, _ = collect.env.step(hold)
    assert env_reward == (0.0 if version.startswith("0.") else 1.0)


def test_success_check_step_vs_chunk(monkeypatch, tmp_path) -> None:
    dbl.install(monkeypatch, tmp_path, V10)
    step = _env(unseen_objects=True, max_steps=48)
    chunk = _env(unseen_objects=True, max_steps=40, success_check="chunk", check_every=16)
    through, hold = _lift(False), _lift(True)
    ep = run_episode(step, lambda o: through(o, 1)[0], seed=1)
    assert ep.succeeded and len(ep) == 10  # true at step 10 only, counted and ended there
    ep = run_episode(chunk, lambda o: through(o, 1)[0], seed=1)
    assert not ep.succeeded and len(ep) == 40  # never true at a chunk boundary; runs to the horizon
    ep = run_episode(chunk, lambda o: hold(o, 1)[0], seed=1)
    assert len(ep) == 40 and np.flatnonzero(ep.success).tolist() == [15, 31, 39]  # steps 16, 32, horizon
    with pytest.raises(DeasError, match="success-check"):
        rc_env.RoboCasaConfig(task="TurnOffStove", success_check="episode")


# ---- policies: one representation, both directions -------------------------------------------------
@pytest.mark.parametrize("client", [False, True], ids=["modality-config", "no-modality-config"])
def test_groot_policy_candidates_are_env_actions_in_the_recipes_part_order(
    monkeypatch, tmp_path, client
) -> None:
    dbl.install(monkeypatch, tmp_path, V10)
    policy = dbl.ExternalRobotInferenceClient(dbl.Gr00tPolicy()) if client else dbl.Gr00tPolicy()
    loaded = rc_policies.LoadedPolicy(policy, kind="gr00t")
    adapter = rc_policies.robocasa_adapter(loaded)
    assert isinstance(adapter, rc_views.RoboCasaPolicyAdapter)
    assert [k.split(".", 1)[1] for k in adapter.inner.action_keys] == [n for n, _ in rc_views.ACTION_PARTS]
    env = _env(view=adapter.view)
    obs = env.reset(0)
    assert obs["policy.video.left_view"].shape == (1, 16, 16, 3) and "policy.state.gripper_qpos" in obs
    assert obs["policy.annotation.human.action.task_description"] == [env.task]
    assert np.shares_memory(obs["policy.video.left_view"], obs["observation.images.left_view"])  # no copy
    assert not any(k.startswith(("video.", "state.")) for k in obs)  # the recipe's own keys stay LeRobot's
    cands = adapter.sample_chunks(as_policy_batch(obs), 4, torch.Generator().manual_seed(0))[0]
    assert cands.shape == (4, 16, 12)
    assert set(cands[..., GRIPPER].unique().tolist()) == {-1.0, 1.0}  # GR00T's {0, 1} -> the env's -1 / +1
    assert (cands[..., MODE] == -1).all() and (cands[..., 7:11] == 0.5).all()  # arm mode; base parts in place
    assert cands[0, 0, GRIPPER] == -1 and cands[0, 1, GRIPPER] == 1  # open, then close
    assert (cands[:, 2:10, 2] == 1).all()  # lift: eef z at dim 2
    # driven through the recipe, it lifts (wrong order or sign would move the base / half-open the gripper)
    chunk_policy = rc_policies.AdapterChunkPolicy(adapter)
    ep = run_episode(env, lambda o: chunk_policy(o, 1)[0], seed=0)
    assert ep.succeeded and np.isin(ep.actions[:, [GRIPPER, MODE]], [-1, 1]).all()
    assert (env.env.base == 0).all()

    class Sorted:  # a GR00T adapter whose parts are concatenated alphabetically (dataset order)
        name, chunk_size, default_execute_steps = "sorted", 16, None
        action_keys = sorted(f"action.{n}" for n, _ in rc_views.ACTION_PARTS)

    with pytest.raises(DeasError, match="concatenates action parts as"):
        rc_views.RoboCasaPolicyAdapter(Sorted(), adapter.view)
    dataset_order = [
        ["base_motion", 4],
        ["control_mode", 1],
        ["end_effector_position", 3],
        ["end_effector_rotation", 3],
        ["gripper_close", 1],
    ]
    with pytest.raises(DeasError, match="trained on actions in the order"):
        adapter.bind_critic(CriticConfig(0, 16, 12, metadata={"action_parts": dataset_order}))
    with pytest.raises(DeasError, match="--modality is for lerobot"):
        rc_policies.robocasa_adapter(loaded, modality="x.json")


def test_groot_view_follows_the_policys_modality_config(monkeypatch, tmp_path) -> None:
    """RoboCasa 1.0's GR00T naming (camera names, annotation.human.task_description)."""
    dbl.install(monkeypatch, tmp_path, V10)
    adapter = rc_policies.robocasa_adapter(
        rc_policies.LoadedPolicy(dbl.Gr00tPolicy(views="cameras"), kind="gr00t")
    )
    env = _env(view=adapter.view)
    obs = env.reset(0)
    assert "policy.video.robot0_agentview_left" in obs and "policy.annotation.human.task_description" in obs
    assert adapter.sample_chunks(as_policy_batch(obs), 2).shape == (1, 2, 16, 12)


DEAS_MODALITY = {  # the public DEAS data's layout (csmile-1006/DEAS-Isaac-GR00T assets/robocasa/meta)
    "state": {
        name: {"start": s, "end": e}
        for name, s, e in [
            ("base_position", 0, 3),
            ("base_rotation", 3, 7),
            ("end_effector_position_absolute", 7, 10),
            ("end_effector_position_relative", 10, 13),
            ("end_effector_rotation_absolute", 13, 17),
            ("end_effector_rotation_relative", 17, 21),
            ("gripper_qpos", 21, 23),
            ("gripper_qvel", 23, 25),
            ("joint_position", 25, 32),
            ("joint_position_cos", 32, 39),
            ("joint_position_sin", 39, 46),
            ("joint_velocity", 46, 53),
        ]
    },
    "action": {
        "base_motion": {"start": 0, "end": 4},
        "control_mode": {"start": 4, "end": 5, "range": [0, 1]},
        "end_effector_position": {"start": 5, "end": 8},
        "end_effector_rotation": {"start": 8, "end": 11},
        "gripper_close": {"start": 11, "end": 12, "range": [0, 1]},
    },
    "video": {
        v: {"original_key": f"observation.images.{v}"} for v in ("left_view", "right_view", "wrist_view")
    },
}


@pytest.mark.parametrize("layout", ["robocasa-1.0", "deas"])
def test_lerobot_policy_reads_and_emits_its_datasets_layout(monkeypatch, tmp_path, layout) -> None:
    dbl.install(monkeypatch, tmp_path, V10)
    modality = dbl.PANDA_OMRON_MODALITY if layout == "robocasa-1.0" else DEAS_MODALITY
    monkeypatch.setattr(rc_policies, "_load_lerobot", lambda path: (dbl.DatasetOrderPolicy(modality), {}))
    ckpt = tmp_path / "ckpt"
    ckpt.mkdir()
    loaded = rc_policies.load_policy(f"lerobot:{ckpt}")
    assert loaded.kind == "lerobot"
    with pytest.raises(DeasError, match="pass --modality <dataset>/meta/modality.json"):
        rc_policies.robocasa_adapter(loaded)
    data = tmp_path / "data"
    (data / "meta").mkdir(parents=True)
    (data / "meta" / "modality.json").write_text(json.dumps(modality))
    with pytest.raises(DeasError, match="--modality"):
        rc_policies.robocasa_adapter(loaded, str(tmp_path / "nowhere"))
    if layout == "robocasa-1.0":  # no 'range': the switches' values come from the data's statistics
        with pytest.raises(DeasError, match=r"'gripper_close' has no 'range' and no statistics of the data"):
            rc_policies.robocasa_adapter(loaded, str(data))
        low, high = -np.ones(12), np.ones(12)  # RoboCasa's converter writes meta/stats.json
        stats = {"action": {"min": low.tolist(), "max": high.tolist(), "mean": [0.0] * 12}}
        (data / "meta" / "stats.json").write_text(json.dumps(stats))
    # found through the checkpoint's train_config.json, or given
    (ckpt / "train_config.json").write_text(json.dumps({"dataset": {"root": str(data)}}))
    adapter = rc_policies.robocasa_adapter(loaded)
    assert rc_policies.robocasa_adapter(loaded, str(data)).view == adapter.view
    env = _env(view=adapter.view)
    obs = env.reset(0)
    state = obs["policy.observation.state"]
    raw = env.raw
    start = modality["state"]["end_effector_position_relative"]["start"]
    np.testing.assert_allclose(state[start : start + 3], raw["robot0_base_to_eef_pos"], rtol=1e-6)
    np.testing.assert_allclose(state[:3], raw["robot0_base_pos"], rtol=1e-6)  # base_position first
    assert obs[STATE_KEY].shape == (16,)  # the critic's state stays the recipe's
    cands = adapter.sample_chunks(as_policy_batch(obs), 3)[0]
    assert cands.shape == (3, 16, 12) and np.isin(cands[..., [GRIPPER, MODE]].numpy(), [-1, 1]).all()
    assert adapter.view.thresholds == (((GRIPPER, 0.0), (MODE, 0.0)) if layout == "robocasa-1.0" else
                                       ((GRIPPER, 0.5), (MODE, 0.5)))
    assert (cands[..., 7:11] == 0.5).all() and (cands[:, 2:10, 2] == 1).all()  # base_motion and eef z moved
    chunk_policy = rc_policies.AdapterChunkPolicy(adapter)
    ep = run_episode(env, lambda o: chunk_policy(o, 1)[0], seed=0)
    assert ep.succeeded and (env.env.base == 0).all()
    bad = json.loads(json.dumps(modality))
    bad["state"]["wheel_speed"] = {"start": 200, "end": 201}
    with pytest.raises(DeasError, match="wheel_speed|gap"):
        rc_views.lerobot_view(bad, "bad.json")
    bad = json.loads(json.dumps(modality))
    del bad["action"]["control_mode"]
    with pytest.raises(DeasError, match="action parts"):
        rc_views.lerobot_view(bad, "bad.json")


def test_switch_thresholds_come_from_the_datas_range(tmp_path) -> None:
    """RoboCasa 1.0's converted data keeps the env's -1 / +1 and its modality.json has no range:
    an output of 0.3 is a +1 (the old (0, 1) assumption, threshold 0.5, made it -1)."""
    from lerobot.configs.types import FeatureType, NormalizationMode, PolicyFeature
    from lerobot.processor import PolicyProcessorPipeline, UnnormalizerProcessorStep

    mod = dbl.PANDA_OMRON_MODALITY
    mode = mod["action"]["control_mode"]["start"]
    low, high = -np.ones(12), np.ones(12)
    view = rc_views.lerobot_view(mod, "m.json", (low, high, "stats"))
    assert view.thresholds == ((GRIPPER, 0.0), (MODE, 0.0)) and "the data's range [-1, 1]" in view.source
    env_action = view.to_env(torch.full((1, 12), 0.3))
    assert env_action[0, GRIPPER] == 1 and env_action[0, MODE] == 1
    arm_only = high.copy()
    arm_only[mode] = -1.0  # a task that never drives the base: the switch is -1 in every frame
    assert rc_views.lerobot_view(mod, "m.json", (low, arm_only, "stats")).thresholds[1] == (MODE, 0.0)
    zeros = low.copy()
    zeros[mode] = arm_only[mode] = 0.0  # constant 0: a 0 / 1 switch
    assert rc_views.lerobot_view(mod, "m.json", (zeros, arm_only, "stats")).thresholds[1] == (MODE, 0.5)
    ones = low.copy()
    ones[mode] = 1.0
    with pytest.raises(DeasError, match=r"'control_mode' is 1 in every frame .* does not say whether"):
        rc_views.lerobot_view(mod, "m.json", (ones, high, "stats"))
    with pytest.raises(DeasError, match="has 4 action dims"):
        rc_views.lerobot_view(mod, "m.json", (low[:4], high[:4], "stats"))
    for bad in ([1], [1, 0], "ab"):
        with pytest.raises(DeasError, match=r"'gripper_close' has range .*, expected \[low, high\]"):
            rc_views.switch_threshold("gripper_close", 11, bad, None, "m.json")
    # the policy's own saved postprocessor (its training data's statistics) comes first
    step = UnnormalizerProcessorStep(
        features={"action": PolicyFeature(type=FeatureType.ACTION, shape=(12,))},
        norm_map={FeatureType.ACTION: NormalizationMode.MIN_MAX},
        stats={"action": {"min": torch.zeros(12), "max": torch.ones(12)}},
    )
    where = tmp_path / "meta" / "modality.json"
    where.parent.mkdir()
    (where.parent / "stats.json").write_text(json.dumps({"action": {"min": low.tolist(), "max": high.tolist()}}))
    found = rc_policies.data_action_range(str(where), PolicyProcessorPipeline(steps=[step]))
    assert found[:2] == ([0.0] * 12, [1.0] * 12) and "postprocessor" in found[2]
    assert rc_policies.data_action_range(str(where))[:2] == (low.tolist(), high.tolist())
    (where.parent / "stats.json").write_text("{")
    with pytest.raises(DeasError, match="stats.json: not readable JSON"):
        rc_policies.data_action_range(str(where))
    (where.parent / "stats.json").write_text(json.dumps({"observation.state": {}}))
    with pytest.raises(DeasError, match="stats.json: has no action min / max"):
        rc_policies.data_action_range(str(where))


def test_groot_n16_nested_policy_gets_the_nested_form(monkeypatch, tmp_path) -> None:
    """N1.6's Gr00tPolicy asserts "video" in observation: the recipe regroups its flat keys; the sim
    wrapper keeps them flat. Both give the flat N1.5 policy's candidates."""
    dbl.install(monkeypatch, tmp_path, V10)
    n16 = dbl.Gr00tN16Policy()
    with pytest.raises(AssertionError, match="must contain a 'video' key"):
        n16.get_action({"video.left_view": np.zeros((1, 1, 4, 4, 3), np.uint8)})
    views = {}
    for name, policy in (
        ("n15", dbl.Gr00tPolicy()),
        ("n16", n16),
        ("sim", dbl.Gr00tSimPolicyWrapper(n16)),
    ):
        views[name] = rc_policies.robocasa_adapter(rc_policies.LoadedPolicy(policy, kind="gr00t"))
    assert views["n16"].view.nested and not views["sim"].view.nested and not views["n15"].view.nested
    assert views["n16"].view.language_key == "annotation.human.task_description"
    env = _env(view=views["n16"].view)
    obs = as_policy_batch(env.reset(0))
    assert "policy.state.gripper_qpos" in obs and not any(k == "policy.video" for k in obs)  # stored flat
    cands = {k: a.sample_chunks(obs, 3, torch.Generator().manual_seed(0)) for k, a in views.items() if k != "n15"}
    torch.testing.assert_close(cands["n16"], cands["sim"])
    flat_env = _env(view=views["n15"].view)
    flat = views["n15"].sample_chunks(as_policy_batch(flat_env.reset(0)), 3, torch.Generator().manual_seed(0))
    torch.testing.assert_close(cands["n16"], flat)
    chunk_policy = rc_policies.AdapterChunkPolicy(views["n16"])
    assert run_episode(env, lambda o: chunk_policy(o, 1)[0], seed=0).succeeded


def test_every_method_scores_the_actions_the_env_executes(monkeypatch, tmp_path) -> None:
    """One conversion point: the base policy, DEAS greedy / softmax and the H = 1 baseline all see
    the env's actions (switches in -1 / +1), the ones run_episode records and env.step gets."""
    from deas_vla.recipes.methods import MethodInputs, PolicyHandle, build_runners, select_methods

    dbl.install(monkeypatch, tmp_path, V10)
    adapter = rc_policies.robocasa_adapter(rc_policies.LoadedPolicy(dbl.Gr00tPolicy(), kind="gr00t"))
    critics = {
        "deas": Critic.from_pretrained(_tiny_critic(tmp_path, "deas")),
        "h1": Critic.from_pretrained(_tiny_critic(tmp_path, "h1", horizon=1)),
    }
    scored: dict[str, list[torch.Tensor]] = {"deas": [], "h1": []}
    for key, critic in critics.items():
        real = critic.score

        def spy(emb, state, cands, _real=real, _key=key):
            scored[_key].append(cands.detach().clone())
            return _real(emb, state, cands)

        monkeypatch.setattr(critic, "score", spy)
    handle = PolicyHandle(chunk=rc_policies.AdapterChunkPolicy(adapter), sampler_policy=adapter)
    methods = select_methods(["deas-greedy", "deas-softmax", "iql-h1"])
    runners = build_runners(methods, MethodInputs(policies={"base": handle}, critics=critics, n=3))
    env = _env(unseen_objects=True, max_steps=20, view=adapter.view)
    for name, runner in runners.items():
        for key in scored:
            scored[key].clear()
        runner.reset(7)
        ep = run_episode(env, runner, seed=7)
        executed = np.stack(env.env.steps_taken[-len(ep) :])
        np.testing.assert_allclose(executed, ep.actions, atol=1e-6)
        assert np.isin(ep.actions[:, [GRIPPER, MODE]], [-1, 1]).all(), name
        key = {"base": None, "iql-h1": "h1"}.get(name, "deas")
        if key is None:
            continue
        assert scored[key], name
        for c in scored[key]:
            assert np.isin(c[..., [GRIPPER, MODE]].numpy(), [-1, 1]).all(), name
        first = scored[key][0][0]  # (N, H, A): the first decision's candidates
        assert any(np.allclose(ep.actions[0], c[0].numpy(), atol=1e-6) for c in first), name


# ---- the commands end to end on the double ----------------------------------------------------------
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded, use of fork:DeprecationWarning")
@pytest.mark.parametrize("version", RUN_VERSIONS)
def test_collect_and_evaluate_with_a_groot_policy(monkeypatch, tmp_path, capsys, version) -> None:
    from deas_vla.cli import main
    from deas_vla.data.load import load_rollouts

    mod = dbl.install(monkeypatch, tmp_path, version)
    created = mod.utils.env_utils.created
    assert main(["robocasa", "check", "--task", "PnPCounterToMicrowave"]) == 0
    said = capsys.readouterr().out
    assert (
        f"robocasa {version}: task PnPCounterToMicrowave -> env {rc_protocol.env_name('PnPCounterToMicrowave', version)}"
        in said
    )
    assert ("split 'pretrain'" if version == V10 else "styles [0, 3, 5, 6, 7, 8, 11]") in said
    spec = "tests.fixtures.robocasa_double:make_groot_client"
    out = tmp_path / "rollouts"
    common = [
        "--task",
        "PnPCounterToMicrowave",
        "--policy",
        spec,
        "--camera-size",
        "32",
        "--max-steps",
        "20",
        "--no-progress",
    ]
    assert main(["robocasa", "collect", *common, "--output", str(out), "--episodes", "2"]) == 0
    assert "collection scenes: RoboCasa" in capsys.readouterr().out
    _, kwargs, _ = created[-1]
    assert kwargs.get("split") == "pretrain" if version == V10 else kwargs["obj_instance_split"] == "A"
    assert kwargs["camera_widths"] == 32
    r = load_rollouts(out)
    assert r.num_episodes == 2 and r.action_dim == 12 and r.state_dim == 16
    assert r.success is not None and r.success.sum() == 2  # both lifted, terminal at the success step
    assert np.isin(r.action[:, [GRIPPER, MODE]], [-1, 1]).all()  # stored: env actions
    info = json.loads((out / "meta" / "info.json").read_text())
    assert not any(k.startswith(("video.", "state.", "policy.")) for k in info["features"])
    modality = json.loads((out / "meta" / "modality.json").read_text())
    assert list(modality["action"]) == [n for n, _ in rc_views.ACTION_PARTS]
    assert rc_views.lerobot_view(modality, "rollouts").thresholds == ((GRIPPER, 0.0), (MODE, 0.0))
    # train-critic on the collected rollouts (episodes end at success after 10 steps: H = 8)
    critic, h1 = str(tmp_path / "critic"), _tiny_critic(tmp_path, "h1", horizon=1)
    train = ["train-critic", "--dataset", str(out), "--output", critic, "--horizon", "8", "--steps", "3"]
    assert main([*train, "--batch-size", "4", "--q-hidden", "16", "--v-hidden", "16", "--no-progress"]) == 0
    report = tmp_path / "report"
    args = ["robocasa", "evaluate", *common, "--output", str(report), "--critic", critic, "--critic-h1", h1]
    args += ["--episodes", "2", "--seeds", "1", "--n", "3", "--success-check", "chunk"]
    assert main(args) == 0
    text = capsys.readouterr().out
    assert "success counting: chunk: checked at chunk boundaries (every 8 steps" in text
    if version == V10:
        assert "scenes: RoboCasa 1.0.1: split 'target'" in text and created[-1][1]["split"] == "target"
    else:
        assert "the 5 evaluation scenes" in text and created[-1][1]["obj_instance_split"] == "B"
        # 2 episodes over 5 scenes: only the scenes with trials get an env
        assert [kw["layout_and_style_ids"] for _, kw, _ in created[-2:]] == [[(1, 1)], [(2, 2)]]
    for label in ("base policy", "DEAS best-of-N (greedy)", "DEAS softmax-of-N", "H=1 critic"):
        assert label in text
    rec = json.loads((report / "results.json").read_text())
    assert rec["meta"]["success counting"].startswith("chunk")
    methods = [r["method"] for r in rec["results"]]
    assert methods[0] == "base" and {"deas-softmax", "iql-h1"} <= set(methods) and len(methods) == 4
    assert rec["results"][0]["success_rate"] == 1.0  # the lift holds: counted at the step-16 boundary
    assert all(n == 20 for n in rec["per_episode"]["base"]["lengths"])  # chunk counting runs to the horizon


@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded, use of fork:DeprecationWarning")
def test_executor_options_are_the_shared_ones_and_reach_collect(monkeypatch, tmp_path) -> None:
    from deas_vla.recipes import parallel

    assert issubclass(rc.CollectConfig, parallel.ExecutorOptions) and issubclass(
        rc.EvaluateConfig, parallel.ExecutorOptions
    )
    with pytest.raises(DeasError, match="need --executor ray"):
        rc.EvaluateConfig(task="t", policy="p", output="o", critic="c", ray_address="auto")
    dbl.install(monkeypatch, tmp_path, V10)
    seen = {}

    def source(options, make_env, policy, workers=2, **kw):
        seen.update(options=options, env=make_env(), policy=policy, workers=workers)
        return None  # the local executor's answer: collect runs the episodes itself

    monkeypatch.setattr(parallel, "episode_source", source)
    cfg = rc.CollectConfig(
        task="PnPCounterToMicrowave",
        policy="tests.fixtures.robocasa_double:make_groot_policy",
        output=str(tmp_path / "out"),
        episodes=1,
        camera_size=32,
        max_steps=12,
        workers=3,
        progress=False,
    )
    assert rc.collect_robocasa(cfg) == 0
    assert (
        seen["options"] is cfg and seen["workers"] == 3 and seen["env"].create_kwargs["split"] == "pretrain"
    )
    import pickle

    runner = pickle.loads(pickle.dumps(seen["policy"]))  # only the spec travels; the policy loads there
    assert runner._runner is None and runner.spec == cfg.policy
    env = seen["env"]
    runner.reset(0)
    assert runner(env.reset(0)).shape == (16, 12)


@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded, use of fork:DeprecationWarning")
def test_evaluation_in_worker_processes_gives_the_same_table(monkeypatch, tmp_path) -> None:
    """--workers 2 (spawned processes, each building policy, critics and env) = --workers 1."""
    import sys

    dbl.write_package(tmp_path / "pkg", V10)
    for name in [m for m in sys.modules if m == "robocasa" or m.startswith("robocasa.")]:
        monkeypatch.delitem(sys.modules, name)
    monkeypatch.syspath_prepend(str(tmp_path / "pkg"))
    critic = _tiny_critic(tmp_path, "critic")

    def run(workers: int) -> dict:
        cfg = rc.EvaluateConfig(
            task="PnPCounterToMicrowave",
            policy="tests.fixtures.robocasa_double:make_groot_policy",
            output=str(tmp_path / f"w{workers}"),
            critic=critic,
            episodes=3,  # 4/4 would hit report.py's plot bug (Wilson upper bound 1 - 1e-16 -> negative yerr)
            seeds=1,
            n=2,
            camera_size=16,
            max_steps=16,
            workers=workers,
            progress=False,
        )
        assert rc.evaluate_robocasa(cfg) == 0
        rec = json.loads((tmp_path / f"w{workers}" / "results.json").read_text())
        return {r["method"]: rec["per_episode"][r["method"]] for r in rec["results"]}

    try:
        assert run(2) == run(1)
    finally:  # the package was imported here too: leave no robocasa behind for the next tests
        for name in [m for m in sys.modules if m == "robocasa" or m.startswith("robocasa.")]:
            del sys.modules[name]


# ---- a real robosuite PandaOmron, and no RoboCasa ---------------------------------------------------
@pytest.mark.slow
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded, use of fork:DeprecationWarning")
def test_env_loop_and_rollouts_on_a_panda_omron_robosuite_env(tmp_path: Path) -> None:
    """RoboCasa's robot (PandaOmron, 12-dim actions, base and base-to-eef states) in a plain
    robosuite scene, wrapped by the recipe's env: reset/step/time limit, the recipe's and a
    GR00T policy's observation keys and a rollout dataset with camera videos."""
    import os

    import robosuite

    from deas_vla.data.load import load_rollouts
    from deas_vla.recipes.rollouts import ChunkPolicyRunner, collect

    os.environ.setdefault("MUJOCO_GL", "egl")
    cams = ("agentview", "robot0_eye_in_hand")
    suite_env = robosuite.make(
        "Lift",
        robots="PandaOmron",
        has_renderer=False,
        has_offscreen_renderer=True,
        use_camera_obs=True,
        camera_names=list(cams),
        camera_heights=32,
        camera_widths=32,
        hard_reset=False,
    )
    view = rc_views.PolicyView(
        kind="gr00t",
        states=rc_views.STATE_PARTS,
        videos=(("agentview", "video.agentview"), ("robot0_eye_in_hand", "video.wrist_view")),
        language_key=rc_views.GROOT_LANGUAGE,
        thresholds=((GRIPPER, 0.5), (MODE, 0.5)),
    )
    cfg = rc_env.RoboCasaConfig(
        task="PnPCounterToMicrowave", cameras=cams, camera_size=32, max_steps=4, view=view
    )
    env = rc_env.RoboCasaEnv(cfg, env=suite_env, version="1.0.1")
    assert env.name == "PickPlaceCounterToMicrowave" and env.time_limit == 4
    obs = env.reset(3)
    raw = env.raw
    assert obs[STATE_KEY].shape == (16,) and obs[STATE_KEY].dtype == np.float32
    np.testing.assert_allclose(obs[STATE_KEY][:3], raw["robot0_base_to_eef_pos"], rtol=1e-6)
    np.testing.assert_allclose(obs[STATE_KEY][7:9], raw["robot0_gripper_qpos"], rtol=1e-6)
    assert obs["observation.images.wrist_view"].shape == (32, 32, 3)
    assert obs["policy.state.end_effector_rotation_relative"].shape == (1, 4)
    assert obs["policy.state.base_position"].shape == (1, 3)
    assert obs["policy.video.agentview"].shape == (1, 32, 32, 3)
    with pytest.raises(DeasError, match="12-dim actions"):
        env.step(np.zeros(7))

    def wiggle(o, n):
        return np.tile(np.r_[0.2 * np.ones(6), 1.0, np.zeros(5)].astype(np.float32), (n, 16, 1))

    small = rc_env.RoboCasaEnv(
        rc_env.RoboCasaConfig(task="TurnOffStove", cameras=cams, camera_size=16), env=suite_env
    )
    with pytest.raises(DeasError, match="at least 32"):
        collect(small, ChunkPolicyRunner(wiggle), tmp_path / "small", 1, episode_seeds=[0], progress=False)
    res = collect(
        env,
        ChunkPolicyRunner(wiggle),
        tmp_path / "rc",
        2,
        policy_name="wiggle",
        progress=False,
        episode_seeds=[0, 1],
    )
    assert res.lengths == [4, 4] and res.successes == [False, False]
    r = load_rollouts(tmp_path / "rc")
    assert r.num_episodes == 2 and r.state_dim == 16 and r.action_dim == 12
    info = json.loads((tmp_path / "rc" / "meta" / "info.json").read_text())
    assert info["features"]["observation.images.agentview"]["dtype"] == "video"
    assert not any(k.startswith(("video.", "state.", "policy.")) for k in info["features"])
    env.close()


def test_without_robocasa_exits_with_instructions(capsys: pytest.CaptureFixture) -> None:
    from deas_vla.cli import main

    if rc_env.robocasa_status()[0] is not None:
        pytest.skip("RoboCasa is installed here")
    assert main(["robocasa", "check", "--task", "TurnOffStove"]) == 2
    err = capsys.readouterr().err
    assert "git clone https://github.com/robocasa/robocasa" in err and "download_kitchen_assets" in err
    assert main(["robocasa", "tasks"]) == 0
    assert "PickPlaceMicrowaveToCounter" in capsys.readouterr().out
    assert (
        main(["robocasa", "evaluate", "--task", "Nope", "--policy", "a:b", "--critic", "c", "--output", "o"])
        == 2
    )
    assert "valid tasks" in capsys.readouterr().err
