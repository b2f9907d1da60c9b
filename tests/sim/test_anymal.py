"""The packaged ANYmal C loads into Newton without network access or mesh loaders (CPU, no solver compile)."""

import xml.etree.ElementTree as ET

from sim.quadruped.anymal import (
    NUM_BODIES,
    NUM_DOFS,
    URDF_MASS,
    anymal_builder,
    anymal_urdf_path,
    urdf_without_visuals,
)
from sim.quadruped.env import QuadrupedEnvConfig

DEFAULT = QuadrupedEnvConfig()


def test_urdf_ships_with_example_robot_data(tmp_path):
    src = anymal_urdf_path()
    assert src.name == "anymal.urdf"
    stripped = urdf_without_visuals(src, tmp_path)
    root = ET.parse(stripped).getroot()
    assert not list(root.iter("visual"))
    assert len(list(root.iter("collision"))) == len(list(ET.parse(src).getroot().iter("collision")))


def test_builder_has_the_expected_articulation():
    b = anymal_builder(DEFAULT.kp, DEFAULT.kd)
    assert b.body_count == NUM_BODIES and b.joint_dof_count == NUM_DOFS
    assert b.shape_count == 45  # 29 cylinders, 12 boxes, 4 spheres
    assert set(b.joint_target_ke[6:]) == {80.0} and set(b.joint_target_kd[6:]) == {2.0}  # the 12 leg joints


def test_mass_is_the_urdf_inertials_only():
    """Collision shapes carry no mass: the robot weighs what the URDF's <inertial> elements say."""
    root = ET.parse(anymal_urdf_path()).getroot()
    urdf_mass = sum(float(m.get("value")) for m in root.iter("mass"))
    assert abs(urdf_mass - URDF_MASS) < 1e-6
    assert abs(sum(anymal_builder(DEFAULT.kp, DEFAULT.kd).body_mass) - URDF_MASS) < 1e-4
