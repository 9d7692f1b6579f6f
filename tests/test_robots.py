"""D-H tables: shipped arms, the modified-to-standard conversion, the qpos sign, bad tables."""

import copy
import math
import tomllib
from pathlib import Path

import numpy as np
import pytest

from ddpg_jax.model import kinematics
from ddpg_jax.model.robot import RobotTableError, list_robots, load_robot, robot_from_table, robot_table_path


def test_shipped_robots_are_listed():
    assert {"ur5e", "aubo_i5"} <= set(list_robots())


def test_unknown_robot_lists_known_names():
    with pytest.raises(RobotTableError, match=r"unknown robot 'kuka'.*ur5e"):
        load_robot("kuka")


def test_ur5e_table_is_the_published_one(ur5e):
    np.testing.assert_allclose(ur5e.dh.d, [0.1625, 0, 0, 0.1333, 0.0997, 0.0996])
    np.testing.assert_allclose(ur5e.dh.a, [0, -0.425, -0.3922, 0, 0, 0])
    np.testing.assert_allclose(ur5e.dh.alpha, np.array([90, 0, 0, 90, -90, 0]) * math.pi / 180)
    np.testing.assert_array_equal(ur5e.dh.theta_offset, np.zeros(6))
    np.testing.assert_allclose(ur5e.mass, [3.761, 8.058, 2.846, 1.37, 1.3, 0.365])
    np.testing.assert_allclose(ur5e.vel_max, np.full(6, math.pi))


def test_ur5e_flange_at_zero(ur5e):
    pos, _ = kinematics.tcp_pose(ur5e.dh, np.zeros(6, np.float32))
    np.testing.assert_allclose(pos, [-0.8172, -0.2329, 0.0628], atol=1e-6)


def _modified_chain(rows, theta):
    """Reference: modified (Craig) D-H product Rx(alpha_{i-1}) Tx(a_{i-1}) Rz(theta_i) Tz(d_i)."""
    pose = np.eye(4)
    for row, th in zip(rows, theta):
        al, a, d = math.radians(row["alpha_deg"]), row["a"], row["d"]
        rx = np.array([[1, 0, 0, a], [0, math.cos(al), -math.sin(al), 0], [0, math.sin(al), math.cos(al), 0], [0, 0, 0, 1]])
        rz = np.array([[math.cos(th), -math.sin(th), 0, 0], [math.sin(th), math.cos(th), 0, 0], [0, 0, 1, d], [0, 0, 0, 1]])
        pose = pose @ rx @ rz
    return pose


def test_aubo_i5_conversion_matches_published_modified_chain(aubo_i5):
    import jax

    table = tomllib.loads(robot_table_path("aubo_i5").read_text())
    assert table["convention"] == "modified"
    rng = np.random.default_rng(0)
    with jax.enable_x64(True):
        for _ in range(20):
            q = rng.uniform(aubo_i5.q_min, aubo_i5.q_max)
            theta = q + np.radians([r["theta_offset_deg"] for r in table["joints"]])
            expected = _modified_chain(table["joints"], theta)
            got = np.asarray(kinematics.forward_kinematics(aubo_i5.dh, q))
            np.testing.assert_allclose(got, expected, atol=1e-12)


def test_aubo_i5_published_zero_pose_and_screw_axes(aubo_i5):
    """AUBO's zero pose: arm straight up, flange at (0, -0.2155, 1.0085) m; published joint axes."""
    import jax

    with jax.enable_x64(True):
        frames = np.asarray(kinematics.link_frames(aubo_i5.dh, np.zeros(6)))
    np.testing.assert_allclose(frames[-1, :3, 3], [0.0, -0.2155, 1.0085], atol=1e-12)
    # Published space screw axes (w, v) of the six joints at the zero pose: v = -w x p.
    screws = np.array(
        [
            [0, 0, 1, 0, 0, 0],
            [0, -1, 0, 0, 0, 0.122 * 0],  # axis through (0, *, 0.122)
            [0, 1, 0, -0.53, 0, 0],
            [0, -1, 0, 0.906, 0, 0],
            [0, 0, 1, -0.1215, 0, 0],
            [0, -1, 0, 1.0085, 0, 0],
        ],
        dtype=float,
    )
    screws[1, 3:] = -np.cross(screws[1, :3], [0, 0, 0.122])
    for i in range(6):
        w = frames[i, :3, 2]
        v = -np.cross(w, frames[i, :3, 3])
        np.testing.assert_allclose(w, screws[i, :3], atol=1e-12, err_msg=f"joint {i + 1} axis")
        np.testing.assert_allclose(v, screws[i, 3:], atol=1e-12, err_msg=f"joint {i + 1} moment")


def _ur5e_table():
    return tomllib.loads(robot_table_path("ur5e").read_text())


@pytest.mark.parametrize(
    "mutate, message",
    [
        (lambda t: t["joints"].pop(), r"has 5 \[\[joints\]\] rows; a six-axis arm needs exactly 6"),
        (lambda t: t["joints"][2].pop("mass"), r"joint row 3: missing field 'mass'"),
        (lambda t: t["joints"][1].__setitem__("d", float("nan")), r"joint row 2: field 'd' is nan; it must be finite"),
        (lambda t: t["joints"][0].__setitem__("q_min_deg", 400.0), r"joint row 1: q_min_deg \(400.0\) must be below q_max_deg"),
        (lambda t: t["joints"][4].__setitem__("mass", 0.0), r"joint row 5: field 'mass' is 0.0; it must be > 0"),
        (lambda t: t["joints"][5].__setitem__("kp", -1.0), r"joint row 6: field 'kp' is -1.0; it must be > 0"),
        (lambda t: t["joints"][3].__setitem__("kd", 0), r"joint row 4: field 'kd' is 0; it must be > 0"),
        (lambda t: t["joints"][0].__setitem__("a", "x"), r"joint row 1: field 'a' must be a number"),
        (lambda t: t["joints"][0].__setitem__("lenght", 1.0), r"joint row 1: unknown field\(s\) \['lenght'\]"),
        (lambda t: t.__setitem__("convention", "craig"), r"field 'convention' is 'craig'; allowed"),
        (lambda t: t.pop("name"), r"field 'name' must be a non-empty string"),
    ],
)
def test_bad_tables_are_rejected_naming_row_and_field(mutate, message):
    table = copy.deepcopy(_ur5e_table())
    mutate(table)
    with pytest.raises(RobotTableError, match=message):
        robot_from_table(table)


def test_modified_table_with_base_offset_is_rejected():
    table = copy.deepcopy(_ur5e_table())
    table["convention"] = "modified"
    table["joints"][0]["a"] = 0.1
    with pytest.raises(RobotTableError, match=r"joint row 1: a modified-convention table must have a = 0"):
        robot_from_table(table)


def test_user_table_from_path(tmp_path):
    text = robot_table_path("ur5e").read_text().replace('name = "ur5e"', 'name = "my_arm"')
    path = tmp_path / "my_arm.toml"
    path.write_text(text)
    robot = load_robot(path)
    assert robot.name == "my_arm" and robot.path == path
    with pytest.raises(RobotTableError, match="does not exist"):
        load_robot(tmp_path / "missing.toml")


def test_a_source_checkout_finds_the_shipped_arms_without_the_installed_package_data(monkeypatch):
    """Imported straight from a checkout (no ``ddpg_jax._robots``), the arms come from the repository's
    ``robots/`` folder: the fallback must point there from the module's place in its package."""
    from ddpg_jax.model import robot as robot_module

    def missing(name):
        raise ModuleNotFoundError(name)

    monkeypatch.setattr(robot_module.importlib.resources, "files", missing)
    folder = robot_module.robots_dir()
    beside_the_package = Path(robot_module.__file__).resolve().parents[2]  # the folder holding ddpg_jax/
    assert (beside_the_package / "ddpg_jax" / "model" / "robot.py").is_file()
    assert folder == beside_the_package / "robots"
    if (Path(__file__).resolve().parents[1] / "ddpg_jax").resolve() == (beside_the_package / "ddpg_jax").resolve():
        assert {"ur5e", "aubo_i5"} <= set(robot_module.list_robots())  # imported from this checkout: its arms
