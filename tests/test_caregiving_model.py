"""The caregiving suite's models: the Gen3 MJCF against an independent DH computation, the DLS IK, the
wrist force sensor in a static press, and the manikin's proportions."""

import math
from pathlib import Path

import mujoco
import numpy as np
import pytest

from gym_caregiving.core import ASSETS, DlsIK, tool_down_rotation
from gym_caregiving.manikin import ANTHROPOMETRY, REFERENCE_STATURE
from gym_caregiving.tasks import MedicineHandoverEnv, ShelfCleaningEnv

# Kinova Gen3 7-DoF, classic DH (user guide, "Classic DH parameters"): every alpha = pi/2 except the
# base and interface frames (pi); d along the chain; theta_i = q_i + pi for i >= 2.
DH_D = (-(0.1564 + 0.1284), -(0.0054 + 0.0064), -(0.2104 + 0.2104), -(0.0064 + 0.0064),
        -(0.2084 + 0.1059), 0.0, -(0.1059 + 0.0615))
LIMITS_DEG = {2: 128.9, 4: 147.8, 6: 120.3}


def dh(a, alpha, d, theta):
    ct, st, ca, sa = math.cos(theta), math.sin(theta), math.cos(alpha), math.sin(alpha)
    return np.array([[ct, -st * ca, st * sa, a * ct], [st, ct * ca, -ct * sa, a * st], [0, sa, ca, d], [0, 0, 0, 1]])


def dh_forward(q):
    T = dh(0, math.pi, 0, 0)
    for i in range(7):
        T = T @ dh(0, math.pi if i == 6 else math.pi / 2, DH_D[i], q[i] + (0 if i == 0 else math.pi))
    return T


@pytest.fixture(scope="module")
def gen3():
    m = mujoco.MjModel.from_xml_path(str(ASSETS / "gen3.xml"))
    return m, mujoco.MjData(m)


def random_q(rng, n):
    q = rng.uniform(-math.pi, math.pi, size=(n, 7))
    for j, lim in LIMITS_DEG.items():
        q[:, j - 1] = rng.uniform(-math.radians(lim), math.radians(lim), size=n)
    return q


def test_forward_kinematics_matches_the_dh_table(gen3):
    m, d = gen3
    sid = m.site("tool_mount").id
    worst_pos, worst_rot = 0.0, 0.0
    for q in random_q(np.random.default_rng(0), 200):
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        T = dh_forward(q)
        worst_pos = max(worst_pos, float(np.linalg.norm(d.site_xpos[sid] - T[:3, 3])))
        worst_rot = max(worst_rot, float(np.abs(d.site_xmat[sid].reshape(3, 3) - T[:3, :3]).max()))
    assert worst_pos < 1e-3, f"FK differs from the DH chain by {worst_pos * 1000:.3f} mm"
    assert worst_rot < 1e-6


def test_joint_limits_masses_and_reach_follow_the_user_guide(gen3):
    m, d = gen3
    for i in range(1, 8):
        j = m.joint(f"joint_{i}")
        if i in LIMITS_DEG:
            assert j.limited and np.allclose(np.degrees(j.range), [-LIMITS_DEG[i], LIMITS_DEG[i]])
        else:
            assert not j.limited  # continuous
    arm_mass = float(m.body_subtreemass[m.body("base_link").id])
    assert arm_mass == pytest.approx(8.2, abs=0.1)  # the 7-DoF arm's published weight
    # straight up: the interface sits 0.2848 + 0.4208 + 0.3143 + 0.1674 = 1.1873 m above the base and
    # 11.8 + 12.8 mm to the side (the shoulder's and the elbow's lateral offsets)
    d.qpos[:] = 0
    mujoco.mj_kinematics(m, d)
    p = d.site_xpos[m.site("tool_mount").id]
    assert p[2] == pytest.approx(1.1873, abs=1e-6)
    assert np.hypot(p[0], p[1]) == pytest.approx(0.0118 + 0.0128, abs=1e-6)
    assert m.nu == 7 and all(m.actuator(i).trntype == mujoco.mjtTrn.mjTRN_JOINT for i in range(7))


def test_dls_ik_reaches_reachable_targets():
    env = ShelfCleaningEnv(obs_type="environment_state_agent_pos")
    ik = DlsIK(env.model, "gen3/tool/tcp")
    ik.q_home = env.q_home.copy()
    rng = np.random.default_rng(1)
    errors = []
    for _ in range(30):
        q_true = np.clip(env.q_home + rng.uniform(-0.4, 0.4, 7), ik.lo + 0.05, ik.hi - 0.05)
        p, R = ik.fk(q_true)
        q, err = ik.solve(env.q_home, p, R, iters=300, tol=1e-7)
        p2, R2 = ik.fk(q)
        errors.append(err)
        assert np.abs(R2 - R).max() < 5e-3
    assert max(errors) < 1e-3, f"IK position errors up to {max(errors) * 1000:.2f} mm"


def test_the_controller_tracks_a_tcp_target():
    env = ShelfCleaningEnv(obs_type="environment_state_agent_pos")
    env.reset(seed=0)
    target = np.array([0.30, 0.15, 0.85])
    for _ in range(25):
        obs, *_ = env.step(target)
    assert np.linalg.norm(obs["agent_pos"][:3] - target) < 5e-3
    R = env.tcp_mat()
    assert np.abs(R - tool_down_rotation(math.pi)).max() < 0.02


def test_force_sensor_reads_the_press_force_in_a_static_press():
    """Press the shelf wand's sponge straight down onto a board and hold still: the compensated F/T
    reading equals the engine's contact force, the spring's force k*compression, and its direction
    is straight down (the tool pushes on the board)."""
    env = ShelfCleaningEnv(obs_type="environment_state_agent_pos", user={"choice": 0})
    env.reset(seed=0)
    z = env.tier_height(0)
    x, y = env.shelf_origin()[0] + 0.15, env.shelf_origin()[1]
    for p in ([0.2, y, z + 0.08], [x - 0.05, y, z + 0.08], [x, y, z + 0.03]):
        for _ in range(15):
            env.step(np.array(p))
    depth = 0.015  # drive the uncompressed pad face 15 mm into the board
    for _ in range(20):
        obs, _, _, _, info = env.step(np.array([x, y, z - depth]))
    m, d = env.model, env.data
    spring = m.jnt_stiffness[m.joint("gen3/tool/compress").id]
    compression = -float(d.qpos[m.jnt_qposadr[m.joint("gen3/tool/compress").id]])
    f_vec = env.measured_force_vector()
    f = float(obs["force"][0])
    assert 5.0 < f < 10.0  # ~ k * depth = 7.5 N
    assert f == pytest.approx(spring * compression, rel=0.03, abs=0.1)
    assert f == pytest.approx(info["contact_force"], rel=0.03, abs=0.1)
    assert f_vec[2] < 0 and abs(f_vec[2]) / np.linalg.norm(f_vec) > 0.99
    touch = float(d.sensordata[m.sensor_adr[m.sensor("gen3/tool/pad_touch").id]])
    assert touch == pytest.approx(f, rel=0.05)
    assert info["contact"]


def test_force_sensor_compensates_the_tool_and_the_held_payload():
    env = MedicineHandoverEnv(obs_type="environment_state_agent_pos")
    obs, info = env.reset(seed=0)
    assert env.held_object == "bottle"
    for _ in range(5):
        obs, *_ = env.step(env.home_tcp)
    assert float(obs["force"][0]) < 0.2  # at rest in free space, bottle held
    raw = env.data.sensordata[env.ft_adr:env.ft_adr + 3]
    payload = env.tool_mass + env.obj_mass["bottle"]
    assert np.linalg.norm(raw) == pytest.approx(payload * 9.81, rel=0.02)
    # moving fast through free space: the payload's inertia is compensated too
    peak, speed = 0.0, 0.0
    for target in ([0.45, -0.25, 1.2], [0.1, 0.3, 0.8], [0.45, -0.25, 1.2]):
        for _ in range(8):
            before = env.tcp_pos()
            obs, _, _, _, info = env.step(np.array(target, dtype=np.float32))
            assert not info["contact"]
            peak = max(peak, float(obs["force"][0]))
            speed = max(speed, float(np.linalg.norm(env.tcp_pos() - before)) * 10)
    assert speed > 0.3 and peak < 0.5  # m/s, N


def test_manikin_segments_follow_the_anthropometric_table():
    m = mujoco.MjModel.from_xml_path(str(ASSETS / "manikin.xml"))
    d = mujoco.MjData(m)
    mujoco.mj_kinematics(m, d)
    H = REFERENCE_STATURE

    def dist(a, b):
        return float(np.linalg.norm(d.site_xpos[m.site(a).id] - d.site_xpos[m.site(b).id]))

    for side in "rl":
        assert dist(f"{side}_shoulder", f"{side}_elbow") == pytest.approx(ANTHROPOMETRY["upper_arm"] * H, abs=1e-3)
        assert dist(f"{side}_elbow", f"{side}_wrist") == pytest.approx(ANTHROPOMETRY["forearm"] * H, abs=1e-3)
        assert 2 * m.geom(f"{side}_hand").size[2] == pytest.approx(ANTHROPOMETRY["hand"] * H, abs=1e-3)
        for seg, frac in (("thigh", "thigh"), ("shank", "shank")):
            g = m.geom(f"{side}_{seg}")
            assert 2 * g.size[1] == pytest.approx(ANTHROPOMETRY[frac] * H, abs=1e-3)
        assert 2 * m.geom(f"{side}_foot").size[0] == pytest.approx(ANTHROPOMETRY["foot_length"] * H, abs=1e-3)
    # hip to shoulder, shoulder breadth, eye height above the hips
    shoulder_z = d.site_xpos[m.site("r_shoulder").id][2]
    assert shoulder_z == pytest.approx((ANTHROPOMETRY["shoulder_height"] - ANTHROPOMETRY["hip_height"]) * H, abs=2e-3)
    eye_z = d.site_xpos[m.site("eyes").id][2]
    assert eye_z == pytest.approx((ANTHROPOMETRY["eye_height"] - ANTHROPOMETRY["hip_height"]) * H, abs=2e-3)
    breadth = dist("r_shoulder", "l_shoulder") + 2 * 0.045  # joint centres sit one arm radius inside
    assert breadth == pytest.approx(ANTHROPOMETRY["shoulder_breadth"] * H, abs=0.01)


def test_assets_are_package_data():
    import tomllib

    pyproject = tomllib.loads((Path(__file__).resolve().parents[1] / "pyproject.toml").read_text())
    patterns = pyproject["tool"]["setuptools"]["package-data"]["gym_caregiving"]
    assert any(p.endswith("*.xml") for p in patterns)
    assert {p.name for p in ASSETS.iterdir()} >= {"gen3.xml", "manikin.xml", "tool_sponge.xml", "tool_wand.xml",
                                                   "tool_gripper.xml", "tool_holder.xml", "common.xml"}
