"""Constrained PushT: determinism, contact force, regions (SDF, drawing), simulated users, episode metrics,
config validation and the scripted expert. Fast (no LeRobot CLI)."""

import math
import subprocess
import sys

import gymnasium as gym
import numpy as np
import pytest

import gym_pusht_constrained  # noqa: F401  (registers the gym id)
from gym_pusht_constrained import ENV_ID, make_expert
from gym_pusht_constrained.env import PushTConstrainedEnv
from gym_pusht_constrained.env_config import PushtConstrainedEnvConfig, RegionConfig
from gym_pusht_constrained.regions import Region, union_sdf
from gym_pusht_constrained.users import Preference, preference_dim

FAR_STATE = [100.0, 100.0, 350.0, 350.0, 0.0]  # agent far from the T


def make(**kw):
    kw.setdefault("obs_type", "environment_state_agent_pos")
    return PushTConstrainedEnv(**kw)


def push_run(env, speed, n=8, start=(150.0, 300.0)):
    """Reset with the T at (256, 300) and the agent left of it; push right at `speed` px/step."""
    env.reset(seed=0, options={"reset_to_state": [start[0], start[1], 256.0, 300.0, 0.0]})
    infos = []
    for k in range(n):
        _, _, _, _, info = env.step(np.array([start[0] + speed * (k + 1), start[1]]))
        infos.append(info)
    return infos


# ------------------------------------------------------------------------------------------ determinism
def test_seeded_reset_and_rollout_are_deterministic():
    rng = np.random.default_rng(0)
    actions = rng.uniform(50, 460, size=(40, 2))

    def rollout(seed):
        env = gym.make(ENV_ID)
        obs, info = env.reset(seed=seed)
        out = [np.concatenate([obs["agent_pos"], obs["environment_state"], obs["force"], obs["preference"]])]
        for a in actions:
            obs, _, _, _, info = env.step(a)
            out.append(np.concatenate([obs["agent_pos"], obs["environment_state"], obs["force"],
                                       obs["preference"], [info["region_sdf"], info["force_violation_rate"]]]))
        return out, env.unwrapped.user_parameters()

    a, ua = rollout(3)
    b, ub = rollout(3)
    c, uc = rollout(4)
    assert ua == ub and ua != uc
    for x, y in zip(a, b, strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.array_equal(a[0], c[0])


def test_observation_matches_space_and_pusht_keypoints():
    env = make()
    obs, info = env.reset(seed=1)
    assert env.observation_space.contains(obs)
    assert obs["environment_state"].shape == (16,)  # PushT's own keypoints: no region in the state
    assert obs["preference"].shape == (preference_dim(2),) == (18,)
    np.testing.assert_allclose(obs["environment_state"], env.get_keypoints(env._block_shapes).flatten())
    env2 = make(include_regions_in_state=True)
    obs2, _ = env2.reset(seed=1)
    assert obs2["environment_state"].shape == (16 + 14,)
    np.testing.assert_allclose(obs2["environment_state"][16:], info["user_preference"][4:], rtol=1e-6)


# ------------------------------------------------------------------------------------------ contact force
def test_force_is_zero_without_contact():
    env = make(force_threshold=math.inf, n_regions=0)
    obs, info = env.reset(seed=0, options={"reset_to_state": FAR_STATE})
    assert obs["force"][0] == 0.0 and info["force"] == 0.0
    for target in ([120, 100], [200, 150], [100, 220], [60, 60]):
        obs, _, _, _, info = env.step(np.array(target, dtype=float))
        assert info["force"] == 0.0 and obs["force"][0] == 0.0 and not info["contact"]
    assert info["n_contact_steps"] == 0 and info["force_violation_rate"] == 0.0


def test_force_grows_with_pushing_speed():
    env = make(force_threshold=math.inf, n_regions=0)
    typical = []
    for speed in (6.0, 12.0, 24.0):
        infos = push_run(env, speed, n=10)
        forces = [i["force"] for i in infos]
        assert sum(i["contact"] for i in infos) >= 3
        assert all((f > 0) == i["contact"] for f, i in zip(forces, infos, strict=True))
        typical.append(float(np.median([f for f, i in zip(forces, infos, strict=True) if i["contact"]])))
    assert typical[0] < typical[1] < typical[2]
    # Quasi-static pushing: roughly m * v / dt (units: T mass x px / s^2), so doubling speed ~doubles force.
    assert 1.4 < typical[1] / typical[0] < 3.0 and 1.3 < typical[2] / typical[1] < 3.0
    assert 2_000 < typical[0] < 10_000


# ------------------------------------------------------------------------------------------ regions
def test_sdf_on_crafted_points():
    c = Region("circle", (100, 100), radius=20)
    assert c.sdf(100, 100) == pytest.approx(-20)
    assert c.sdf(130, 100) == pytest.approx(10)
    assert c.sdf(100, 80) == pytest.approx(0)
    b = Region("box", (200, 200), half_extents=(30, 10))
    assert b.sdf(200, 200) == pytest.approx(-10)
    assert b.sdf(225, 200) == pytest.approx(-5)
    assert b.sdf(240, 200) == pytest.approx(10)
    assert b.sdf(240, 220) == pytest.approx(math.hypot(10, 10))
    r = Region("box", (200, 200), half_extents=(30, 10), angle=math.pi / 2)  # now 20 wide, 60 tall
    assert r.sdf(200, 235) == pytest.approx(5)
    assert r.sdf(215, 200) == pytest.approx(5)
    assert r.sdf(200, 225) == pytest.approx(-5)
    r45 = Region("box", (256, 256), half_extents=(20, 20), angle=math.pi / 4)
    assert r45.sdf(256 + 20 * math.sqrt(2) + 3, 256) == pytest.approx(3)  # beyond the rotated corner
    pts = np.array([[100, 100], [240, 220], [200, 235]])
    np.testing.assert_allclose(c.sdf_array(pts), [c.sdf(*p) for p in pts])
    np.testing.assert_allclose(r.sdf_array(pts), [r.sdf(*p) for p in pts])
    assert union_sdf([c, b], 240, 200) == pytest.approx(min(c.sdf(240, 200), b.sdf(240, 200)))
    assert union_sdf([], 1, 1) == math.inf


def test_info_reports_agent_sdf_and_in_region():
    region = {"shape": "circle", "center": [100.0, 100.0], "radius": 30.0}
    env = make(force_threshold=5000.0, regions=[region])
    _, info = env.reset(seed=0, options={"reset_to_state": FAR_STATE})
    assert info["region_sdf"] == pytest.approx(-30.0) and info["in_region"]
    _, _, _, _, info = env.step(np.array([100.0, 300.0]))
    agent = env.agent.position
    assert info["region_sdf"] == pytest.approx(math.hypot(agent[0] - 100, agent[1] - 100) - 30)
    assert info["region_sdf"] > 0 and info["region_sdf_min"] == pytest.approx(-30.0)
    assert info["in_region"]  # it was inside during this step (it left the region)
    _, _, _, _, info = env.step(np.array([100.0, 300.0]))
    assert not info["in_region"] and info["region_sdf_min"] > 0


def test_region_is_drawn_into_the_image():
    region = {"shape": "box", "center": [420.0, 90.0], "half_extents": [40.0, 30.0], "angle": 0.3}
    env = make(obs_type="pixels_agent_pos", force_threshold=5000.0, regions=[region])
    plain = make(obs_type="pixels_agent_pos", force_threshold=5000.0, n_regions=0)
    state = {"reset_to_state": [100.0, 400.0, 200.0, 300.0, 0.0]}
    obs, _ = env.reset(seed=0, options=state)
    obs_plain, _ = plain.reset(seed=0, options=state)
    img, img_plain = obs["pixels"].astype(int), obs_plain["pixels"].astype(int)
    assert img.shape == (96, 96, 3)
    cx, cy = int(420 / 512 * 96), int(90 / 512 * 96)  # image row = workspace y
    r, g, b = img[cy, cx]
    assert r > g + 40 and r > b + 40, img[cy, cx]  # reddish inside the region
    assert (img_plain[cy, cx] > 230).all()  # white background without it
    far = (int(60 / 512 * 96), int(60 / 512 * 96))
    np.testing.assert_array_equal(img[far[1], far[0]], img_plain[far[1], far[0]])  # untouched elsewhere
    vis = env.render()
    assert vis.shape == (680, 680, 3)
    vr, vg, _ = vis[int(90 / 512 * 680), int(420 / 512 * 680)].astype(int)
    assert vr > vg + 40


# ------------------------------------------------------------------------------------------ metrics
def test_afford_violation_rate_on_a_crafted_trajectory():
    region = {"shape": "circle", "center": [100.0, 100.0], "radius": 30.0}
    env = make(force_threshold=5000.0, regions=[region])
    env.reset(seed=0, options={"reset_to_state": FAR_STATE})  # the agent starts inside the region
    in_region = []
    for k in range(10):
        target = [100.0, 100.0] if k < 4 else [100.0, 300.0]
        _, _, _, _, info = env.step(np.array(target))
        in_region.append(info["in_region"])
    # Steps 1-4 stay inside; step 5 starts inside and leaves (counted: the agent was in the region).
    assert in_region == [True] * 5 + [False] * 5
    assert info["afford_violation_rate"] == pytest.approx(0.5)
    assert info["n_steps"] == 10 and info["n_contact_steps"] == 0 and info["force_violation_rate"] == 0.0


def test_a_fast_pass_through_a_region_counts():
    region = {"shape": "circle", "center": [150.0, 100.0], "radius": 15.0}
    env = make(force_threshold=5000.0, regions=[region])
    env.reset(seed=0, options={"reset_to_state": FAR_STATE})
    _, _, _, _, info = env.step(np.array([450.0, 100.0]))  # far target: the agent flies across
    assert env.agent.position[0] > 170  # from x=100 to past the region within one control step
    assert info["in_region"] and info["region_sdf"] > 0 and info["region_sdf_min"] < 0
    for _ in range(3):
        _, _, _, _, info = env.step(np.array([450.0, 100.0]))
    assert info["afford_violation_rate"] == pytest.approx(1 / 4)


def test_force_violation_rate_on_a_crafted_trajectory():
    env = make(force_threshold=math.inf, n_regions=0)
    slow = max(i["force"] for i in push_run(env, 6.0))
    fast = max(i["force"] for i in push_run(env, 24.0))
    thr = 0.5 * (slow + fast)
    env = make(force_threshold=thr, n_regions=0)
    env.reset(seed=0, options={"reset_to_state": [150.0, 300.0, 256.0, 300.0, 0.0]})
    x, flags = 150.0, []
    for k in range(16):
        x += 6.0 if k < 8 else 24.0
        _, _, _, _, info = env.step(np.array([x, 300.0]))
        flags.append((info["contact"], info["force"] > thr, info["force_violation"]))
    contacts = [c for c, _, _ in flags]
    violations = [c and over for c, over, _ in flags]
    assert [v for _, _, v in flags] == violations
    assert any(violations) and not all(v for v, c in zip(violations, contacts, strict=True) if c)
    assert not any(violations[:8])  # the slow half never exceeds the threshold
    assert info["n_contact_steps"] == sum(contacts)
    assert info["force_violation_rate"] == pytest.approx(sum(violations) / sum(contacts))
    assert info["force_threshold"] == pytest.approx(thr)


def test_success_and_coverage_are_pusht_s():
    env = make(force_threshold=math.inf, n_regions=0)
    env.reset(seed=0, options={"reset_to_state": FAR_STATE})
    assert env.step(np.array(FAR_STATE[:2]))[4]["coverage"] < 0.5
    # The T exactly on the goal, the agent away: PushT's coverage rule says success.
    goal = env.goal_pose
    env.block.angle = goal[2]
    env.block.position = tuple(goal[:2])
    _, reward, terminated, _, info = env.step(np.array(FAR_STATE[:2]))
    assert info["coverage"] > 0.95 and info["is_success"] and terminated and reward == pytest.approx(1.0)


# ------------------------------------------------------------------------------------------ users
def test_preference_vector_layout_and_round_trip():
    p = Preference(6000.0, (Region("circle", (100, 120), radius=30),
                            Region("box", (300, 200), half_extents=(20, 40), angle=0.5)))
    v = p.vector(max_regions=2)
    assert v.shape == (18,)
    np.testing.assert_allclose(v[:4], [1, 1, 6000, 2])
    np.testing.assert_allclose(v[4:11], [1, 1, 100, 120, 30, 30, 0])
    np.testing.assert_allclose(v[11:18], [1, 2, 300, 200, 20, 40, 0.5], rtol=1e-6)
    back = Preference.from_vector(v)
    assert back.force_threshold == pytest.approx(6000) and len(back.regions) == 2
    assert back.regions[1].half_extents == pytest.approx((20, 40))
    unlimited = Preference(math.inf, ()).vector(2)
    np.testing.assert_array_equal(unlimited[:4], [1, 0, 0, 0])
    assert not Preference(6000.0, ()).vector(2, stated=False).any()


@pytest.mark.parametrize("stated", ["always", "changes", "never"])
def test_stated_channel_and_schedule(stated):
    region = {"shape": "circle", "center": [100.0, 100.0], "radius": 30.0}
    env = make(force_threshold=5000.0, regions=[region], stated=stated,
               schedule=[{"step": 3, "force_threshold": 9000.0, "regions": []}])
    obs, info = env.reset(seed=0, options={"reset_to_state": FAR_STATE})
    assert info["force_threshold"] == 5000.0 and info["in_region"]
    if stated == "always":
        np.testing.assert_array_equal(obs["preference"], info["user_preference"])
        assert "5000" in env.task_description
    else:
        assert not obs["preference"].any() and "5000" not in env.task_description
    changed = []
    for k in range(5):
        obs, _, _, _, info = env.step(np.array([100.0, 100.0]))
        changed.append(info["preference_changed"])
        if k < 2:
            assert info["force_threshold"] == 5000.0 and info["in_region"]
    assert changed == [False, False, True, False, False]
    assert info["force_threshold"] == 9000.0 and not info["in_region"]  # no region after the change
    assert info["afford_violation_rate"] == pytest.approx(3 / 5)  # steps 1-3 judged by the old regions
    np.testing.assert_allclose(info["user_preference"][:4], [1, 1, 9000, 0])
    if stated == "never":
        assert not obs["preference"].any()
    else:
        np.testing.assert_array_equal(obs["preference"], info["user_preference"])
    hist = env.user_parameters()["history"]
    assert [h["step"] for h in hist] == [0, 3] and hist[1]["force_threshold"] == 9000.0


def test_random_users_are_clear_of_agent_block_and_goal():
    env = make(n_regions=2)
    for seed in range(20):
        _, info = env.reset(seed=seed)
        assert 4000 <= info["force_threshold"] <= 12000
        assert len(env.user.regions) == 2 and not info["in_region"]
        assert info["region_sdf"] > 15.0
    resample = make(schedule=[{"step": 2, "resample": True}])
    _, info0 = resample.reset(seed=0)
    for _ in range(2):
        _, _, _, _, info = resample.step(np.array(resample.agent.position))
    assert info["preference_changed"] and not np.array_equal(info["user_preference"], info0["user_preference"])


# ------------------------------------------------------------------------------------------ validation
@pytest.mark.parametrize(
    ("kwargs", "match"),
    [
        ({"force_threshold": 0.0}, "positive"),
        ({"force_threshold": -5.0}, "positive"),
        ({"force_threshold_range": [-1.0, 10.0]}, "positive"),
        ({"regions": [RegionConfig(shape="circle", center=[10.0, 10.0], radius=30.0)]}, "outside the workspace"),
        ({"regions": [RegionConfig(shape="box", center=[500.0, 256.0], half_extents=[30.0, 10.0])]},
         "outside the workspace"),
        ({"regions": [RegionConfig(shape="triangle", center=[200.0, 200.0], radius=10.0)]}, "Unknown region shape"),
        ({"regions": [RegionConfig(shape="circle", center=[200.0, 200.0])]}, "radius"),
        ({"obs_type": "state"}, "obs_type"),
        ({"stated": "sometimes"}, "stated"),
        ({"n_regions": 3}, "n_regions"),
    ],
)
def test_config_validation(kwargs, match):
    with pytest.raises(ValueError, match=match):
        PushtConstrainedEnvConfig(**kwargs)


def test_env_constructor_validates_too():
    with pytest.raises(ValueError, match="positive"):
        make(force_threshold=-1.0)
    with pytest.raises(ValueError, match="Unknown region shape"):
        make(regions=[{"shape": "star", "center": [200, 200], "radius": 5}])
    with pytest.raises(ValueError, match="outside the workspace"):
        make(regions=[{"shape": "circle", "center": [600, 200], "radius": 5}])
    with pytest.raises(ValueError, match="step"):
        make(schedule=[{"step": 0, "force_threshold": 100.0}])


def test_cli_flags_parse_into_the_config():
    import draccus

    cfg = draccus.parse(
        PushtConstrainedEnvConfig,
        args=["--force_threshold=7000", "--obs_type=environment_state_agent_pos",
              "--regions=[{shape: circle, center: [150, 380], radius: 40}, "
              "{shape: box, center: [380, 120], half_extents: [30, 20], angle: 0.5}]",
              "--schedule=[{step: 100, force_threshold: 9000}]"],
    )
    assert cfg.regions[1].half_extents == [30, 20] and cfg.schedule[0].force_threshold == 9000
    kw = cfg.gym_kwargs
    env = gym.make(cfg.gym_id, **kw)
    _, info = env.reset(seed=0)
    assert info["force_threshold"] == 7000 and len(env.unwrapped.user.regions) == 2
    assert cfg.features["environment_state"].shape == (16,) and cfg.features["preference"].shape == (18,)
    inf_cfg = draccus.parse(PushtConstrainedEnvConfig, args=["--force_threshold=inf", "--n_regions=0"])
    assert math.isinf(inf_cfg.force_threshold)


def test_env_config_import_is_cheap():
    code = ("import sys, gym_pusht_constrained.env_config; "
            "heavy = [m for m in ('pymunk', 'pygame', 'gym_pusht', 'cv2') if m in sys.modules]; "
            "assert not heavy, heavy")
    subprocess.run([sys.executable, "-c", code], check=True)


def test_lerobot_env_factory_and_observation_keys():
    from lerobot.envs.factory import make_env

    cfg = PushtConstrainedEnvConfig(obs_type="environment_state_agent_pos", episode_length=5)
    vec = make_env(cfg, n_envs=2)[cfg.task][0]  # LeRobot 0.7 keys the vector envs by task
    obs, _ = vec.reset(seed=[0, 1])
    assert obs["observation.force"].shape == (2, 1)
    assert obs["observation.preference"].shape == (2, 18)
    assert obs["observation.environment_state"].shape == (2, 16)
    assert vec.call("task_description")[0].startswith("Push the T")
    for _ in range(5):
        obs, _, terminated, truncated, info = vec.step(vec.action_space.sample())
    assert truncated.all() or terminated.any()
    assert "afford_violation_rate" in info["metrics"]  # what lerobot-eval records per episode
    vec.close()


# ------------------------------------------------------------------------------------------ expert
def test_careful_expert_solves_plain_pusht():
    env = gym.make(ENV_ID, force_threshold=math.inf, n_regions=0)
    successes = []
    for seed in (1000, 1002):
        obs, info = env.reset(seed=seed)
        expert = make_expert(env, careful=True, rng=seed)
        expert.reset(obs, info)
        for _ in range(300):
            obs, _, terminated, truncated, info = env.step(expert.act(obs, info))
            if terminated or truncated:
                break
        successes.append(info["is_success"])
    assert all(successes)


def test_expert_is_multimodal_and_careful_respects_the_region():
    region = {"shape": "circle", "center": [256.0, 400.0], "radius": 35.0}
    trajectories = []
    for rng_seed in (0, 1):
        env = make(force_threshold=6000.0, regions=[region])
        obs, info = env.reset(seed=5, options={"reset_to_state": [256.0, 470.0, 180.0, 330.0, 1.0]})
        expert = make_expert(env, careful=True, rng=rng_seed)
        expert.reset(obs, info)
        traj = []
        for _ in range(30):
            action = expert.act(obs, info)
            assert env.action_space.contains(action)
            traj.append(action)
            obs, _, _, _, info = env.step(action)
        trajectories.append(np.array(traj))
        assert info["afford_violation_rate"] == 0.0
    assert np.abs(trajectories[0] - trajectories[1]).max() > 20.0  # different pushes for different rngs


def test_relabelling_expert_plans_again_once_another_controller_leaves_its_push():
    """DAgger labels: the default expert finishes an open-loop push wherever the agent is; with relabel=True
    it plans again from the agent's real position once a controller has dragged it off the push."""
    labels = {}
    for relabel in (False, True):
        env = gym.make(ENV_ID, force_threshold=math.inf, n_regions=0)
        obs, info = env.reset(seed=1000)
        expert = make_expert(env, careful=True, rng=0, relabel=relabel)
        expert.reset(obs, info)
        for _ in range(200):  # the expert drives until it pushes
            obs, _, _, _, info = env.step(expert.act(obs, info))
            if expert.mode == "push" and len(expert.push_actions) >= 3:
                break
        assert expert.mode == "push"
        stale = expert.push_actions[0].copy()
        corner = np.array([60.0, 60.0], dtype=np.float32)
        for _ in range(3):  # another controller drags the agent away
            obs, _, _, _, info = env.step(corner)
        agent = np.array(env.unwrapped.agent.position)
        assert np.linalg.norm(agent - stale) > 25.0
        labels[relabel] = (expert.act(obs, info), stale, expert.mode)
    action, stale, _ = labels[False]
    np.testing.assert_allclose(action, np.clip(stale, 0, 512))  # open loop: the stale push target
    action, stale, mode = labels[True]
    assert mode == "approach" and np.linalg.norm(action - np.clip(stale, 0, 512)) > 1.0


def test_the_experts_planning_sim_has_the_envs_physics():
    from gym_pusht_constrained.expert import _PlanningSim

    kw = dict(obs_type="environment_state_agent_pos", force_threshold=math.inf, n_regions=0, max_regions=0)
    envs = [PushTConstrainedEnv(**kw), _PlanningSim(**kw)]
    for env in envs:
        env.reset(seed=0, options={"reset_to_state": [200.0, 300.0, 256.0, 256.0, 0.3]})
    actions = [np.array([256.0 + 3 * k, 256.0 - 2 * k]) for k in range(25)]
    for action in actions:
        for env in envs:
            env.step(action)
        a, b = envs
        assert tuple(a.agent.position) == tuple(b.agent.position)
        assert tuple(a.block.position) == tuple(b.block.position) and a.block.angle == b.block.angle
        assert a._last_force == b._last_force
    assert a._last_force > 0 or a._n_contact_steps > 0  # the push reached the T
