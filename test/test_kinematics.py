"""DH reference, URDF, URDF->KDL converter and KDL kinematics (FK, IK, probe transform)."""
import math

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from dvrk_radioguide import config, paths
from dvrk_radioguide.robot import dh_kinematics, kinematics, psm_model, urdf_kdl
from dvrk_radioguide.robot.kinematics import IKError, PsmKinematics

LND = "LARGE_NEEDLE_DRIVER:400006"
# measured_cp of the dVRK's own simulated PSM console (Large Needle Driver), see dvrk_interface.md
REFERENCE_POSES = [
    ([0, 0, 0.12, 0, 0, 0], [0.0, 0.0, -0.1135], [0.707107, 0.707107, 0.000003, -0.000003]),
    ([0.2, -0.1, 0.15, 0.3, 0.2, -0.2], [0.027842, 0.012590, -0.140035],
     [0.807634, 0.588952, -0.029278, -0.002304]),
    ([-0.3, 0.4, 0.10, -0.5, -0.4, 0.6], [-0.027235, -0.033266, -0.082296],
     [0.542522, 0.832701, 0.105112, -0.035065]),
    ([0.5, 0.3, 0.2, 1.0, -0.6, 0.3], [0.092086, -0.054061, -0.159542],
     [0.802192, 0.213247, 0.497501, 0.252006]),
    ([1.5, 0.925025, 0.24, 2.0, 1.39626, 1.39626], [0.138053, -0.178231, -0.017959],
     [0.752456, -0.439460, -0.185689, 0.454097]),
]


def random_q(rng, n):
    return rng.uniform(psm_model.JOINT_LOWER, psm_model.JOINT_UPPER, size=(n, 6))


def rot_angle(rot_a, rot_b):
    """Independent of the package: scipy's rotation vector of the relative rotation."""
    return np.linalg.norm(Rotation.from_matrix(rot_a.T.dot(rot_b)).as_rotvec())


@pytest.fixture(scope="module")
def kin():
    return PsmKinematics()


# -- DH reference -------------------------------------------------------------------------------

@pytest.mark.parametrize("q, position, quat", REFERENCE_POSES)
def test_dh_matches_dvrk_console(q, position, quat):
    pose = dh_kinematics.fk_dh(q, LND)
    assert np.abs(pose[:3, 3] - position).max() < 2e-6
    got = Rotation.from_matrix(pose[:3, :3]).as_quat()
    if np.dot(got, quat) < 0:
        got = -got
    assert np.abs(got - quat).max() < 2e-5


def test_dh_prograsp_home():
    pose = dh_kinematics.fk_dh(psm_model.HOME_JP)
    assert np.abs(pose[:3, 3] - (0.0, 0.0, -0.1659)).max() < 1e-12
    assert np.abs(pose[:3, 2] - (0.0, 0.0, -1.0)).max() < 1e-12


def test_dh_batch_and_split_agree_with_single():
    q = random_q(np.random.default_rng(1), 20)
    batch = dh_kinematics.fk_dh_batch(q)
    frames = dh_kinematics.split_chain()
    for row, pose in zip(q, batch):
        assert np.allclose(pose, dh_kinematics.fk_dh(row), atol=1e-15)
        split = frames[0]
        for i, qi in enumerate(row):
            motion = dh_kinematics.rot_z(qi) if psm_model.JOINT_TYPES[i] == psm_model.REVOLUTE \
                else dh_kinematics.trans(z=qi)
            split = split.dot(motion).dot(frames[i + 1])
        assert np.abs(split - pose).max() < 1e-14


@pytest.mark.parametrize("bad", [[0.0] * 5, [0.0, 0.0, float("nan"), 0, 0, 0], [0, 0, float("inf"), 0, 0, 0]])
def test_dh_rejects_bad_q(bad):
    with pytest.raises(ValueError):
        dh_kinematics.fk_dh(bad)
    with pytest.raises(ValueError):
        dh_kinematics.fk_dh_batch(np.zeros(6))


def test_dh_unknown_instrument():
    with pytest.raises(ValueError, match="unknown instrument"):
        dh_kinematics.fk_dh(psm_model.HOME_JP, "NO_SUCH_TOOL:1")


# -- URDF ---------------------------------------------------------------------------------------

def test_urdf_file_is_generator_output():
    with open(paths.package_file(*kinematics.URDF_FILE)) as stream:
        assert stream.read() == kinematics.default_urdf_xml()


def test_urdf_joints_and_limits():
    from urdf_parser_py.urdf import URDF

    robot = URDF.from_xml_file(paths.package_file(*kinematics.URDF_FILE))
    movable = [j for j in robot.joints if j.type != "fixed"]
    assert tuple(j.name for j in movable) == psm_model.JOINT_NAMES
    assert [j.type for j in movable] == ["revolute", "revolute", "prismatic", "revolute", "revolute", "revolute"]
    for i, joint in enumerate(movable):
        assert joint.limit.lower == psm_model.JOINT_LOWER[i]
        assert joint.limit.upper == psm_model.JOINT_UPPER[i]
        assert joint.limit.velocity == psm_model.MOVE_JP_MAX_VEL[i]
    assert robot.get_root() == "PSM_base"
    assert robot.get_chain("jaw_tip", "gamma_probe_tip", links=False) == ["gamma_probe_tip_joint"]


@pytest.mark.parametrize("rpy", [(0.1, 0.2, 0.3), (-2.0, 1.2, 3.0), (0.4, math.pi / 2, 0.0),
                                 (0.0, -math.pi / 2, 0.7), (math.pi / 2, 0.0, -math.pi / 2)])
def test_rpy_round_trip(rpy):
    rot = urdf_kdl.rpy_to_matrix(rpy)
    assert np.allclose(Rotation.from_euler("xyz", rpy).as_matrix(), rot, atol=1e-15)
    assert np.abs(urdf_kdl.rpy_to_matrix(urdf_kdl.matrix_to_rpy(rot)) - rot).max() < 1e-14


# -- URDF -> KDL converter ---------------------------------------------------------------------

SMALL_URDF = """<robot name="t">
  <link name="a"/><link name="b"/><link name="c"/><link name="d"/><link name="lonely"/>
  <joint name="spin" type="continuous"><parent link="a"/><child link="b"/>
    <origin xyz="0.1 0.2 0.3" rpy="0.3 -0.2 0.1"/><axis xyz="1 0 0"/></joint>
  <joint name="slide" type="prismatic"><parent link="b"/><child link="c"/>
    <origin xyz="0 0 0.5" rpy="0 0.5 0"/><axis xyz="0 1 1"/>
    <limit lower="-0.1" upper="0.2" effort="1" velocity="1"/></joint>
  <joint name="tip" type="fixed"><parent link="c"/><child link="d"/><origin xyz="0.01 0 0"/></joint>
</robot>"""


def _small_fk(q_spin, q_slide):
    """The SMALL_URDF chain written out by hand."""
    rot_x = Rotation.from_rotvec([q_spin, 0.0, 0.0]).as_matrix()
    pose = urdf_kdl.pose_matrix((0.1, 0.2, 0.3), (0.3, -0.2, 0.1))
    spin = np.eye(4)
    spin[:3, :3] = rot_x
    slide = np.eye(4)
    slide[:3, 3] = q_slide * np.array([0.0, 1.0, 1.0]) / math.sqrt(2.0)
    return (pose.dot(spin).dot(urdf_kdl.pose_matrix((0, 0, 0.5), (0, 0.5, 0))).dot(slide)
            .dot(urdf_kdl.pose_matrix((0.01, 0, 0), (0, 0, 0))))


def test_converter_small_chain():
    import PyKDL

    chain, names, lower, upper = urdf_kdl.chain_from_urdf(SMALL_URDF, "a", "d")
    assert names == ["spin", "slide"]
    assert lower[0] == -math.inf and upper[0] == math.inf
    assert (lower[1], upper[1]) == (-0.1, 0.2)
    assert chain.getNrOfJoints() == 2 and chain.getNrOfSegments() == 3
    fk = PyKDL.ChainFkSolverPos_recursive(chain)
    for q_spin, q_slide in [(0.0, 0.0), (0.7, 0.15), (-2.5, -0.08)]:
        q = PyKDL.JntArray(2)
        q[0], q[1] = q_spin, q_slide
        frame = PyKDL.Frame()
        fk.JntToCart(q, frame)
        got = np.array([[frame.M[i, j] for j in range(3)] + [frame.p[i]] for i in range(3)])
        assert np.abs(got - _small_fk(q_spin, q_slide)[:3]).max() < 1e-14


@pytest.mark.parametrize("base, tip, message", [
    ("a", "nowhere", "not in the URDF"),
    ("missing", "d", "not in the URDF"),
    ("d", "a", "not below"),
    ("a", "lonely", "not below"),
])
def test_converter_errors(base, tip, message):
    with pytest.raises(urdf_kdl.UrdfChainError, match=message):
        urdf_kdl.chain_from_urdf(SMALL_URDF, base, tip)


def test_converter_rejects_floating_joint_and_bad_file():
    text = SMALL_URDF.replace('type="continuous"', 'type="floating"')
    with pytest.raises(urdf_kdl.UrdfChainError, match="floating"):
        urdf_kdl.chain_from_urdf(text, "a", "d")
    with pytest.raises(ValueError, match="does not exist"):
        urdf_kdl.chain_from_urdf("/no/such/file.urdf", "a", "d")


# -- KDL forward kinematics ---------------------------------------------------------------------

def test_kdl_fk_matches_dh(kin):
    for q in random_q(np.random.default_rng(2), 1000):
        ref, got = dh_kinematics.fk_dh(q), kin.fk_jaw(q)
        assert np.linalg.norm(got[:3, 3] - ref[:3, 3]) < 1e-9
        assert rot_angle(got[:3, :3], ref[:3, :3]) < 1e-9


def test_joint_names_and_limits(kin):
    assert tuple(kin.joint_names) == psm_model.JOINT_NAMES
    assert np.array_equal(kin.lower, psm_model.JOINT_LOWER)
    assert np.array_equal(kin.upper, psm_model.JOINT_UPPER)


@pytest.mark.parametrize("bad", [[0.0] * 5, [0.0] * 7, [0, 0, float("nan"), 0, 0, 0]])
def test_kdl_rejects_bad_q(kin, bad):
    for call in (kin.fk_jaw, kin.probe_pose, kin.probe_tip_axis):
        with pytest.raises(ValueError):
            call(bad)
    with pytest.raises(ValueError):
        kin.ik_probe(kin.probe_pose(psm_model.HOME_JP), bad)


# -- probe transform and config ----------------------------------------------------------------

def test_default_probe_is_20mm_along_jaw_z(kin):
    q = np.array([0.3, -0.2, 0.1, 1.0, 0.4, -0.5])
    jaw = kin.fk_jaw(q)
    tip, axis = kin.probe_tip_axis(q)
    assert np.abs(tip - (jaw[:3, 3] + 0.02 * jaw[:3, 2])).max() < 1e-12
    assert np.abs(axis - jaw[:3, 2]).max() < 1e-12


def test_probe_transform_from_config(tmp_path, kin):
    path = tmp_path / "kinematics.yaml"
    path.write_text("probe:\n  xyz: [0.01, -0.02, 0.03]\n  rpy: [0.1, 0.2, 0.3]\n")
    custom = PsmKinematics.from_config(str(path))
    expected = urdf_kdl.pose_matrix((0.01, -0.02, 0.03), (0.1, 0.2, 0.3))
    assert np.abs(custom.probe_transform - expected).max() < 1e-15
    for q in random_q(np.random.default_rng(3), 10):
        jaw = kin.fk_jaw(q)
        tip, axis = custom.probe_tip_axis(q)
        assert np.abs(tip - (jaw[:3, 3] + jaw[:3, :3].dot([0.01, -0.02, 0.03]))).max() < 1e-12
        rot = Rotation.from_euler("xyz", [0.1, 0.2, 0.3]).as_matrix()
        assert np.abs(axis - jaw[:3, :3].dot(rot[:, 2])).max() < 1e-12


def test_shipped_config_loads():
    kin = PsmKinematics.from_config()
    assert np.allclose(kin.probe_transform[:3, 3], kinematics.DEFAULT_PROBE_XYZ)


@pytest.mark.parametrize("text, message", [
    ("probe:\n  xyz: [0, 0]\n", "expected 3 values"),
    ("probe:\n  xyz: [0, 0, 0]\n  rp: [0, 0, 0]\n", "unknown key"),
    ("probe:\n  xyz: [0, 0, 5.0]\n", "out of range"),
    ("probes: {}\n", "unknown section"),
])
def test_bad_config(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(config.ConfigError, match=message):
        PsmKinematics.from_config(str(path))


def test_bad_probe_arguments():
    with pytest.raises(ValueError, match="probe_xyz"):
        PsmKinematics(probe_xyz=(0.0, float("nan"), 0.0))


# -- KDL inverse kinematics --------------------------------------------------------------------

def _perturbed_seed(rng, q, scale=0.1):
    return np.clip(q + rng.normal(0.0, scale, 6), psm_model.JOINT_LOWER, psm_model.JOINT_UPPER)


def test_ik_probe_round_trip(kin):
    rng = np.random.default_rng(4)
    for q in random_q(rng, 100):
        target = kin.probe_pose(q)
        solution = kin.ik_probe(target, _perturbed_seed(rng, q))
        assert psm_model.within_limits(solution)
        reached = dh_kinematics.fk_dh(solution).dot(kin.probe_transform)  # independent FK
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-6
        assert rot_angle(reached[:3, :3], target[:3, :3]) < 1e-6


def test_ik_jaw_round_trip(kin):
    rng = np.random.default_rng(5)
    for q in random_q(rng, 30):
        target = kin.fk_jaw(q)
        solution = kin.ik_jaw(target, _perturbed_seed(rng, q))
        reached = dh_kinematics.fk_dh(solution)
        assert np.linalg.norm(reached[:3, 3] - target[:3, 3]) < 1e-6
        assert rot_angle(reached[:3, :3], target[:3, :3]) < 1e-6


def test_ik_unreachable_raises(kin):
    target = kin.probe_pose(psm_model.HOME_JP)
    target[0, 3] += 1.0
    with pytest.raises(IKError, match="unreachable"):
        kin.ik_probe(target, psm_model.HOME_JP)
    jaw = kin.fk_jaw(psm_model.HOME_JP)
    jaw[2, 3] = 0.3  # above the RCM: the instrument points into the patient only
    with pytest.raises(IKError):
        kin.ik_jaw(jaw, psm_model.HOME_JP)


@pytest.mark.parametrize("bad", [np.eye(3), np.full((4, 4), np.nan), np.diag([2.0, 1.0, 1.0, 1.0])])
def test_ik_rejects_bad_target(kin, bad):
    with pytest.raises(ValueError):
        kin.ik_probe(bad, psm_model.HOME_JP)


def test_jacobian_matches_finite_differences(kin):
    q = np.array([0.2, -0.3, 0.15, 0.5, -0.4, 0.6])
    jac = kin.jacobian_probe(q)
    step = 1e-6
    for i in range(6):
        dq = np.zeros(6)
        dq[i] = step
        ahead, behind = kin.probe_pose(q + dq), kin.probe_pose(q - dq)
        assert np.allclose((ahead[:3, 3] - behind[:3, 3]) / (2 * step), jac[:3, i], atol=1e-7)
        omega = Rotation.from_matrix(ahead[:3, :3].dot(behind[:3, :3].T)).as_rotvec() / (2 * step)
        assert np.allclose(omega, jac[3:, i], atol=1e-7)


# -- instruments --------------------------------------------------------------------------------

@pytest.mark.parametrize("q, position, quat", REFERENCE_POSES)
def test_kdl_of_the_console_instrument_matches_the_console(q, position, quat):
    """The KDL chain built for the instrument the dVRK's console ran reproduces its measured_cp."""
    pose = PsmKinematics(instrument=LND).fk_jaw(q)
    assert np.abs(pose[:3, 3] - position).max() < 2e-6
    got = Rotation.from_matrix(pose[:3, :3]).as_quat()
    if np.dot(got, quat) < 0:
        got = -got
    assert np.abs(got - quat).max() < 2e-5


@pytest.mark.parametrize("instrument", sorted(psm_model.INSTRUMENTS))
def test_every_instrument_kdl_equals_dh_and_its_shaft(instrument):
    kin = PsmKinematics(instrument=instrument)
    q = random_q(np.random.default_rng(7), 10)
    for row in q:
        assert np.abs(kin.fk_jaw(row) - dh_kinematics.fk_dh(row, instrument)).max() < 1e-9
    # At home the jaw tip lies on the shaft axis: insertion + roll d - 0.4318 + the wrist-yaw a.
    roll_d, wrist_a = psm_model.INSTRUMENTS[instrument]
    home = kin.fk_jaw(psm_model.HOME_JP)
    assert abs(home[2, 3] + (0.12 + roll_d - 0.4318 + wrist_a)) < 1e-9


def test_instrument_values_follow_the_generation():
    """S/Si instruments (42xxxx) have the 0.4670 m shaft, Classic ones (40xxxx) 0.4162 m; the
    wrist-yaw a belongs to the jaw type, not to the generation."""
    for name, (roll_d, wrist_a) in psm_model.INSTRUMENTS.items():
        kind, model = name.split(":")
        assert roll_d == (0.4670 if model.startswith("42") else 0.4162), name
        assert wrist_a == {"PROGRASP_FORCEPS": 0.0107, "LARGE_NEEDLE_DRIVER": 0.0091}[kind], name


def test_unknown_instrument_names_the_known_ones():
    with pytest.raises(ValueError, match="PROGRASP_FORCEPS:420093.*set_tool_type"):
        PsmKinematics(instrument="PROGRASP_FORCEPS")


def test_batched_kinematics_follow_the_instrument():
    import torch

    from dvrk_radioguide.robot.batched_kinematics import BatchedPsmKinematics

    kdl = PsmKinematics(instrument="PROGRASP_FORCEPS:400093")
    batched = BatchedPsmKinematics.from_kinematics(kdl)
    assert batched.instrument == "PROGRASP_FORCEPS:400093"
    q = random_q(np.random.default_rng(3), 5)
    got = batched.probe_pose(torch.as_tensor(q)).numpy()
    for row, pose in zip(q, got):
        assert np.abs(pose - kdl.probe_pose(row)).max() < 1e-9
