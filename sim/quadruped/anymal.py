"""ANYmal C from the ``example-robot-data`` package (BSD-3, primitive collision shapes), as a Newton builder.

Nothing is downloaded: the URDF ships inside the wheel under ``cmeel.prefix/share/example-robot-data``. Its
<visual> elements reference .dae meshes that Newton would try to load (needs trimesh) although visuals are
hidden, so the builder reads a copy without them.
"""

from __future__ import annotations

import os
import sysconfig
import tempfile
import xml.etree.ElementTree as ET
from pathlib import Path

URDF_RELATIVE = "cmeel.prefix/share/example-robot-data/robots/anymal_c_simple_description/urdf/anymal.urdf"
NUM_BODIES, NUM_DOFS = (
    13,
    18,
)  # base + 12 leg links after collapsing fixed joints; 6 free-joint + 12 joint DoF
URDF_MASS = 52.13485  # [kg], the sum of the URDF's <inertial> masses


def anymal_urdf_path() -> Path:
    """Path of the packaged ANYmal C URDF (or of the file named by $WARP_ISB_ANYMAL_URDF, for machines without
    the package); a one-line error when neither exists."""
    override = os.environ.get("WARP_ISB_ANYMAL_URDF")
    if override:
        if not Path(override).exists():
            raise FileNotFoundError(f"WARP_ISB_ANYMAL_URDF={override} does not exist")
        return Path(override)
    for root in {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}:
        path = Path(root) / URDF_RELATIVE
        if path.exists():
            return path
    raise FileNotFoundError("ANYmal C URDF not found: pip install example-robot-data")


def urdf_without_visuals(src: Path, dst_dir: Path | None = None) -> Path:
    """Copy of ``src`` with every <visual> element removed (collision and inertial data untouched)."""
    tree = ET.parse(src)
    for link in tree.getroot().iter("link"):
        for visual in link.findall("visual"):
            link.remove(visual)
    dst = Path(dst_dir or tempfile.mkdtemp(prefix="warp_isb_")) / "anymal_c_collision_only.urdf"
    tree.write(dst)
    return dst


def anymal_builder(kp: float, kd: float, base_height: float = 0.62):
    """A ``newton.ModelBuilder`` holding one floating-base ANYmal C with PD joint gains ``kp`` [N m/rad], ``kd``
    [N m s/rad] (the defaults are ``QuadrupedEnvConfig``'s), ready to be replicated over worlds. Registers
    SolverMuJoCo's custom attributes."""
    import newton
    import warp as wp

    builder = newton.ModelBuilder()
    newton.solvers.SolverMuJoCo.register_custom_attributes(builder)
    # mass and inertia come from the URDF's <inertial> elements only: with Newton's default shape density
    # (1000 kg/m^3) the collision shapes of links without <inertial> add ~29 kg to the 52.1 kg robot
    builder.default_shape_cfg.density = 0.0
    builder.add_urdf(
        str(urdf_without_visuals(anymal_urdf_path())),
        xform=wp.transform(wp.vec3(0.0, 0.0, base_height), wp.quat_identity()),
        floating=True,
        enable_self_collisions=False,
        collapse_fixed_joints=True,
        hide_visuals=True,
    )
    for i in range(len(builder.joint_target_ke)):
        builder.joint_target_ke[i] = kp
        builder.joint_target_kd[i] = kd
    return builder
