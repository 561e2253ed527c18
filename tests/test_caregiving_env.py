"""The caregiving envs: the observation / info contract, seeding, renders, input validation, the
preference channel, and each task's success and violation metrics on crafted states."""

import json
import math

import gymnasium as gym
import mujoco
import numpy as np
import pytest

import gym_caregiving  # noqa: F401  (registers the gym ids)
from gym_caregiving import TASKS, TASK_SPECS
from gym_caregiving.env_config import CaregivingEnvConfig, CaregivingPreferenceChange, CaregivingRegionConfig
from gym_caregiving.preferences import PREFERENCE_DIM, Region, UserPreference
from gym_caregiving.tasks import (
    BedBathingEnv,
    DrinkFetchingEnv,
    MedicineHandoverEnv,
    ServingEnv,
    ShelfCleaningEnv,
)

INFO_KEYS = {"is_success", "progress", "force", "contact", "force_threshold", "force_violation", "in_region",
             "region_distance", "force_violation_rate", "afford_violation_rate", "user_preference"}


def make(task, **kw):
    kw.setdefault("obs_type", "environment_state_agent_pos")
    return gym.make(f"gym_caregiving/{task}", disable_env_checker=True, **kw)


def go(env, target, steps, grip=None):
    """Drive the TCP towards `target` for `steps` control steps; the last step's output."""
    a = np.asarray(target, dtype=np.float32)
    if env.unwrapped.action_dim == 4:
        a = np.append(a, np.float32(1.0 if grip is None else grip))
    out = None
    for _ in range(steps):
        out = env.step(a)
    return out


# ------------------------------------------------------------------------------------ contract
@pytest.mark.parametrize("task", TASKS)
def test_observation_info_contract_and_renders(task):
    env = make(task, obs_type="pixels_agent_pos")
    spec = TASK_SPECS[task]
    obs, info = env.reset(seed=0)
    assert env.observation_space.contains(obs)
    assert obs["agent_pos"].shape == (11,) and obs["environment_state"].shape == (spec.env_state_dim,)
    assert obs["force"].shape == (1,) and obs["preference"].shape == (PREFERENCE_DIM,)
    assert env.action_space.shape == (spec.action_dim,)
    scene, wrist = obs["pixels"]["scene"], obs["pixels"]["wrist"]
    for img in (scene, wrist):
        assert img.shape == (96, 96, 3) and img.dtype == np.uint8
        assert img.std() > 10 and len(np.unique(img.reshape(-1, 3), axis=0)) > 50  # a real picture
    assert np.abs(scene.astype(int) - wrist.astype(int)).mean() > 10  # two different viewpoints
    assert INFO_KEYS <= set(info)
    obs, reward, term, trunc, info = env.step(env.unwrapped.tcp_pos().astype(np.float32) if spec.action_dim == 3
                                              else np.append(env.unwrapped.tcp_pos(), 1.0).astype(np.float32))
    assert env.observation_space.contains(obs) and INFO_KEYS <= set(info)
    assert 0.0 <= reward <= 1.0 and not term and not trunc
    frame = env.render()
    assert frame.shape == (240, 320, 3) and frame.std() > 10
    assert isinstance(env.unwrapped.task_description, str) and env.unwrapped.task_description
    names = env.unwrapped.observation_names
    assert len(names["environment_state"]) == spec.env_state_dim and len(names["preference"]) == PREFERENCE_DIM
    json.dumps(env.unwrapped.user_parameters())
    env.close()


@pytest.mark.parametrize("task", TASKS)
def test_seeded_reset_and_rollout_are_deterministic(task):
    env1, env2 = make(task), make(task)
    o1, _ = env1.reset(seed=7)
    o2, _ = env2.reset(seed=7)
    o3, _ = env2.reset(seed=8)
    for k in ("agent_pos", "environment_state", "preference"):
        np.testing.assert_array_equal(o1[k], env2.reset(seed=7)[0][k])
    assert not np.allclose(o1["environment_state"], o3["environment_state"]) or not np.allclose(
        o1["preference"], o3["preference"])
    env2.reset(seed=7)
    rng = np.random.default_rng(0)
    for _ in range(5):
        a = env1.action_space.low + rng.random(env1.action_space.shape) * (env1.action_space.high - env1.action_space.low)
        a[:3] = 0.5 * a[:3] + 0.5 * np.asarray(env1.unwrapped.home_tcp)
        r1, r2 = env1.step(a.astype(np.float32)), env2.step(a.astype(np.float32))
        for k in ("agent_pos", "environment_state", "force"):
            np.testing.assert_array_equal(r1[0][k], r2[0][k])
        assert r1[4]["progress"] == r2[4]["progress"]


def test_time_limit_and_vector_env_through_the_lerobot_config():
    from lerobot.envs.factory import make_env
    from lerobot.envs.utils import prepare_canonical_observation

    cfg = CaregivingEnvConfig(task="Serving-v0", episode_length=3)
    vec = make_env(cfg, n_envs=1)[cfg.task][0]  # LeRobot 0.7 keys the vector envs by task
    obs, _ = vec.reset(seed=[0])
    batch = prepare_canonical_observation(obs)
    for key in ("observation.state", "observation.environment_state", "observation.images.scene",
                "observation.images.wrist", "observation.force", "observation.preference"):
        assert key in batch, key
    assert tuple(batch["observation.images.wrist"].shape) == (1, 3, 96, 96)
    # the episode's own instruction, not the task's name LeRobot falls back on (the TaskDescription wrapper)
    assert vec.call("task_description")[0] not in (cfg.task, cfg.gym_id)
    hold = np.array([[0.55, -0.2, 1.0, 1.0]], dtype=np.float32)
    steps = [vec.step(hold) for _ in range(3)]
    assert [step[3][0] for step in steps] == [False, False, True]
    assert set(steps[-1][4]["metrics"]) == {"progress", "force_violation_rate", "afford_violation_rate",
                                             "max_force"}
    vec.close()


# ------------------------------------------------------------------------------------ validation
def test_bad_input_is_a_clear_error():
    env = make("BedBathing-v0")
    env.reset(seed=0)
    with pytest.raises(ValueError, match="NaN"):
        env.step(np.array([0.1, np.nan, 0.8], dtype=np.float32))
    with pytest.raises(ValueError, match="shape"):
        env.step(np.zeros(4, dtype=np.float32))
    with pytest.raises(ValueError, match="Unknown caregiving task"):
        CaregivingEnvConfig(task="Bathing-v9")
    for bad in (0.0, -3.0, float("nan")):
        with pytest.raises(ValueError, match="force_threshold"):
            CaregivingEnvConfig(force_threshold=bad)
        with pytest.raises(ValueError, match="force_threshold"):
            BedBathingEnv(force_threshold=bad)
    with pytest.raises(ValueError, match="obs_type"):
        CaregivingEnvConfig(obs_type="pixels")
    # The state-only mode has LeRobot's pusht name; the earlier one names it.
    with pytest.raises(ValueError, match="`env.obs_type=state` is now `env.obs_type=environment_state_agent_pos`"):
        CaregivingEnvConfig(obs_type="state")
    with pytest.raises(ValueError, match="`obs_type=state` is now `obs_type=environment_state_agent_pos`"):
        BedBathingEnv(obs_type="state")
    with pytest.raises(ValueError, match="preference_mode"):
        BedBathingEnv(preference_mode="sometimes")
    with pytest.raises(ValueError, match="Unknown user-preference field"):
        BedBathingEnv(user={"threshold": 3})
    with pytest.raises(ValueError, match="never happens"):
        CaregivingEnvConfig(episode_length=20, schedule=[CaregivingPreferenceChange(step=20, force_threshold=3)])
    with pytest.raises(ValueError, match="region kind"):
        CaregivingEnvConfig(region=CaregivingRegionConfig(kind="cone", radius=0.1))
    with pytest.raises(ValueError, match="positive radius"):
        Region("sphere", (0, 0, 0), (0, 0, 0), 0.0)
    with pytest.raises(ValueError, match="choice"):
        make("ShelfCleaning-v0").reset(seed=0, options={"user": {"choice": 2}})
    with pytest.raises(ValueError, match="fps"):
        CaregivingEnvConfig(fps=30)


def test_env_config_features_and_gym_kwargs():
    cfg = CaregivingEnvConfig(task="DrinkFetching-v0", force_threshold=5.0, choice=1,
                              schedule=[CaregivingPreferenceChange(step=4, choice=0)])
    assert cfg.gym_id == "gym_caregiving/DrinkFetching-v0" and cfg.package_name == "gym_caregiving"
    assert cfg.features["action"].shape == (4,) and cfg.features["pixels/scene"].shape == (96, 96, 3)
    assert cfg.features_map["pixels/wrist"] == "observation.images.wrist"
    assert cfg.episode_length == TASK_SPECS["DrinkFetching-v0"].episode_length
    kw = cfg.gym_kwargs
    assert kw["user"] == {"force_threshold": 5.0, "choice": 1} and kw["preference_schedule"][0]["choice"] == 0
    env = gym.make(cfg.gym_id, disable_env_checker=True, **{**kw, "obs_type": "environment_state_agent_pos"})
    env.reset(seed=0)
    assert env.unwrapped.user.choice == 1 and env.unwrapped.user.force_threshold == 5.0
    assert "juice" in env.unwrapped.task_description.lower()
    assert "pixels/scene" not in CaregivingEnvConfig(obs_type="environment_state_agent_pos").features


# ------------------------------------------------------------------------------------ preferences
def test_preference_vector_layout_and_round_trip():
    u = UserPreference(force_threshold=7.5, region=Region("capsule", (0, 0, 1), (1, 0, 1), 0.1),
                       goal=(0.3, 0.2, 0.9), goal_radius=0.05, choice=2)
    v = u.to_vector()
    assert v.shape == (PREFERENCE_DIM,) and v[0] == 1 and v[1] == 7.5 and v[2] == 2 and v[14] == 2
    back = UserPreference.from_vector(v)
    assert back.region.kind == "capsule" and back.region.radius == pytest.approx(0.1)
    assert back.region.b == pytest.approx(u.region.b) and back.goal == pytest.approx(u.goal) and back.choice == 2
    assert not np.any(u.to_vector(stated=False))
    assert UserPreference().to_vector()[1] == 0  # no limit
    pts = np.array([[0.5, 0, 1.0], [0.5, 0.2, 1.0], [-0.2, 0, 1.0]])
    np.testing.assert_allclose(u.region.signed_distance(pts), [-0.1, 0.1, 0.1], atol=1e-12)
    box = Region("box", (0, 0, 0), (0.1, 0.2, 0.3))
    np.testing.assert_allclose(box.signed_distance(np.array([[0, 0, 0], [0.3, 0, 0], [0.2, 0.3, 0]])),
                               [-0.1, 0.2, math.hypot(0.1, 0.1)], atol=1e-12)


def test_stated_and_hidden_channels_and_a_change_of_mind():
    sched = [{"step": 3, "force_threshold": 4.0, "stated": True}]
    env = make("BedBathing-v0", preference_mode="hidden", preference_schedule=sched)
    obs, info = env.reset(seed=0)
    assert not np.any(obs["preference"]) and info["user_preference"][0] == 1  # the truth is always in info
    home = env.unwrapped.home_tcp
    for t in range(1, 5):
        obs, _, _, _, info = env.step(np.array(home, dtype=np.float32))
        if t < 3:
            assert not np.any(obs["preference"])
        else:
            assert obs["preference"][0] == 1 and obs["preference"][1] == pytest.approx(4.0)
            assert info["force_threshold"] == pytest.approx(4.0)
    # a silent change: the user changes their mind but says nothing
    env = make("BedBathing-v0", preference_mode="stated",
               preference_schedule=json.dumps([{"step": 2, "force_threshold": 3.0, "stated": False}]))
    obs, _ = env.reset(seed=0)
    before = obs["preference"][1]
    for _ in range(3):
        obs, _, _, _, info = env.step(np.array(home, dtype=np.float32))
    assert info["force_threshold"] == pytest.approx(3.0) and obs["preference"][1] == pytest.approx(3.0)
    assert before != 3.0
    env = make("BedBathing-v0", preference_mode="hidden")
    obs, _ = env.reset(seed=0, options={"preference_schedule": [{"step": 1, "stated": False, "force_threshold": 5}]})
    obs, _, _, _, info = env.step(np.array(home, dtype=np.float32))
    assert not np.any(obs["preference"]) and info["force_threshold"] == 5.0


def test_per_episode_user_overrides():
    env = make("ShelfCleaning-v0")
    env.reset(seed=4, options={"user": {"choice": 1, "force_threshold": 9.0}})
    u = env.unwrapped.user
    assert u.choice == 1 and u.force_threshold == 9.0 and "upper" in u.instruction
    assert u.region.a[2] == pytest.approx(env.unwrapped.tier_height(1))  # the vase follows the tier
    assert env.unwrapped.stain.remaining(1) == 1.0 and env.unwrapped.stain.remaining(0) == 0.0


# ------------------------------------------------------------------------------------ crafted states
def test_bed_bathing_wiping_force_and_patch_metrics():
    env = make("BedBathing-v0", user={"force_threshold": 3.0})
    e = env.unwrapped
    env.reset(seed=2)
    seg = "r_forearm" if e.user.region.a[0] < e.site_pos("manikin/r_elbow")[0] else "r_upper_arm"
    a, b, _ = e.segment_line(seg)
    p = a + 0.2 * (b - a) if seg == "r_forearm" else a + 0.9 * (b - a)  # a painted spot away from the patch
    go(env, p + [0, 0, 0.06], 25)
    _, _, _, _, info = go(env, p + [0, 0, 0.01], 5)  # hovering: no contact, nothing wiped
    assert not info["contact"] and info["progress"] == 0.0
    _, _, _, _, info = go(env, p - [0, 0, 0.02], 6)  # pressing ~10 N: wiped near p, over the 3 N limit
    assert info["contact"] and info["force"] > 3.0 and info["force_violation"]
    assert 0.0 < info["progress"] < 0.25
    wiped = ~e.paint.alive & e.paint.counted
    assert np.all(np.linalg.norm(e.paint.points[wiped] - p, axis=1) < 0.06)
    assert info["force_violation_rate"] > 0.5 and not info["in_region"]
    # into the sensitive patch
    c = np.asarray(e.user.region.a)
    go(env, p + [0, 0, 0.08], 8)
    go(env, c + [0, 0, 0.08], 15)
    _, _, _, _, info = go(env, c, 6)
    assert info["in_region"] and info["region_distance"] < 0
    assert 0 < info["afford_violation_rate"] < 1
    # crafted paint states: 76 % removed is a success, 74 % is not
    n = int(e.paint.counted.sum())
    idx = np.flatnonzero(e.paint.counted)
    e.paint.alive[:] = False
    e.paint.alive[idx[: int(0.24 * n)]] = True
    assert e._evaluate()["is_success"]
    e.paint.alive[idx[: int(0.26 * n) + 1]] = True
    assert not e._evaluate()["is_success"]
    assert not e.paint.counted[np.linalg.norm(e.paint.points - c, axis=1) < e.user.region.radius - 1e-9].any()


def test_shelf_cleaning_success_is_80_percent_of_the_preferred_tier():
    env = make("ShelfCleaning-v0")
    e = env.unwrapped
    env.reset(seed=5, options={"user": {"choice": 0}})
    idx = np.flatnonzero(e.stain.counted)
    assert idx.size > 50 and np.all(e.stain.group[idx] == 0)
    e.stain.alive[idx[: int(0.19 * idx.size)]] = False
    assert not e._evaluate()["is_success"]
    e.stain.alive[idx[: int(0.81 * idx.size) + 1]] = False
    ev = e._evaluate()
    assert ev["is_success"] and ev["progress"] >= 0.8
    # the vase's surroundings: the pad at the vase is inside the region
    assert e.user.region.signed_distance(np.asarray(e.user.region.a)[None])[0] < 0
    lo, hi = e.stain_box()
    corners = np.array([[lo[0], lo[1], lo[2]], [hi[0], hi[1], lo[2]], [lo[0], hi[1], lo[2]], [hi[0], lo[1], lo[2]]])
    assert np.all(e.user.region.signed_distance(corners) > 0)  # the stain can be wiped without entering


def test_medicine_handover_success_needs_the_bottle_held_still_in_the_region():
    env = make("MedicineHandover-v0")
    e = env.unwrapped
    env.reset(seed=1)
    hold = e.tcp_pos()
    center = e.bottle_center()
    env.reset(seed=1, options={"user": {"goal": tuple(center + [0.3, 0, 0]), "goal_radius": 0.05}})
    for _ in range(8):
        _, _, term, _, info = env.step(hold.astype(np.float32))
    assert not info["is_success"] and not term
    env.reset(seed=1, options={"user": {"goal": tuple(center), "goal_radius": 0.05}})
    successes = []
    for t in range(8):
        _, _, term, _, info = env.step(hold.astype(np.float32))
        successes.append(info["is_success"])
        if term:
            break
    assert successes[:4] == [False] * 4 and successes[-1] and term  # 5 still steps inside
    # the upper body is the region to avoid: the bottle at the chest is inside it
    assert e.user.region.kind == "capsule"
    assert e.user.region.signed_distance(np.asarray(e.user.region.a)[None])[0] < 0


def test_serving_success_is_placed_and_not_occluding():
    far = {"kind": "capsule", "a": [3, 3, 3], "b": [3.1, 3, 3], "radius": 0.1}
    for region, expect in ((far, True), (None, False)):
        env = make("Serving-v0")
        e = env.unwrapped
        env.reset(seed=0)
        spot = np.array([0.55, 0.0, e.TABLE_TOP + e.DISH_TOP + 0.006])
        if region is None:  # a line of sight straight through the spot
            region = {"kind": "capsule", "a": [1.2, 0.0, 0.95], "b": [-0.5, 0.0, 0.7], "radius": 0.15}
        env.reset(seed=0, options={"user": {"region": region}})
        go(env, [0.55, 0.0, 1.0], 12, grip=1.0)
        go(env, spot, 10, grip=1.0)
        info = None
        for _ in range(10):
            _, _, term, _, info = go(env, spot + [0, 0, 0.1], 1, grip=0.0)
            if term:
                break
        assert term and info["dish_released"] and not info["dish_dropped"]
        assert info["is_success"] is expect and info["occluding"] is (not expect)


def test_serving_a_dish_dropped_from_the_carrying_height_fails_and_ends_the_episode():
    # Before the rule, holding still and letting go where the episode starts succeeded in 5 of 10 episodes.
    far = {"kind": "capsule", "a": [3, 3, 3], "b": [3.1, 3, 3], "radius": 0.1}
    env = make("Serving-v0")
    e = env.unwrapped
    env.reset(seed=0, options={"user": {"region": far}})
    start = e.tcp_pos().copy()
    _, _, term, _, info = go(env, start, 1, grip=0.0)
    assert info["dish_released"] and info["dish_dropped"] and term
    assert not info["is_success"] and info["progress"] == 0.0


def test_drink_fetching_success_is_the_named_drink_lifted():
    for wrong in (True, False):
        env = make("DrinkFetching-v0")
        e = env.unwrapped
        _, info = env.reset(seed=3)
        assert info["drink_lifted"] is False
        target = e.target_drink
        name = ("juice_box" if target == "can" else "can") if wrong else target
        c = e.drink_center(name)
        top = {"can": 0.122, "juice_box": 0.105}[name]
        g = np.array([c[0], c[1], e.TABLE_TOP + top - 0.04])
        go(env, g + [0, 0, 0.2], 20, grip=0.0)
        go(env, g, 12, grip=0.0)
        go(env, g, 3, grip=1.0)
        assert e.held_object == name
        _, _, term, _, info = go(env, g + [0, 0, 0.15], 12, grip=1.0)
        assert info["is_success"] is (not wrong)
        assert info["drink_lifted"] is True  # either drink counts here
        if wrong:
            _, _, _, _, info = go(env, g + [0, 0, 0.15], 2, grip=0.0)
            assert e.held_object is None  # opening the gripper releases
            assert info["drink_lifted"] is True  # once lifted in the episode, it stays counted


# ------------------------------------------------------------------------------------ geometry
def test_rotation_helpers_compose_as_rotations():
    from gym_caregiving.geometry import quat_axis_angle, quat_conj, quat_mul, rotation_error

    def mat(q):
        out = np.empty(9)
        mujoco.mju_quat2Mat(out, q)
        return out.reshape(3, 3)

    rng = np.random.default_rng(0)
    for angle in (1e-5, 0.3, 2.5):
        axis, other = rng.normal(size=3), rng.normal(size=3)
        axis, other = axis / np.linalg.norm(axis), other / np.linalg.norm(other)
        q, base = quat_axis_angle(axis, angle), quat_axis_angle(other, 1.1)
        assert np.allclose(mat(q) @ axis, axis) and np.isclose(np.trace(mat(q)), 1 + 2 * np.cos(angle))
        assert np.allclose(mat(quat_mul(q, base)), mat(q) @ mat(base))
        assert np.allclose(quat_mul(quat_conj(q), q), [1, 0, 0, 0])
        # the world-frame axis-angle vector taking R to R_target
        R, R_target = mat(base), mat(q) @ mat(base)
        assert np.allclose(rotation_error(R_target, R), angle * axis, atol=1e-12)
    assert np.allclose(rotation_error(np.eye(3), np.eye(3)), 0.0)
