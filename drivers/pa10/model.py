"""The Mitsubishi PA-10-7C model: the one source of truth for every PA-10 backend.

The mock arm, the PyBullet URDF (`urdf()`, written to sim/pa10.urdf by sim/urdf_gen.py) and
the real `pa10` driver all use `PA10` below.

Kinematics (joint axes z, x, z, x, z, x, z; S1 S2 S3 E1 E2 W1 W2). At q = 0 the arm points
straight up. Offsets: shoulder (S2) 0.315 m above the base, upper arm S2→E1 0.45 m, forearm
E1→W1 0.50 m, W1→flange 0.08 m. Sources:
  * ARTE toolbox, robots/MITSUBISHI/PA-10_7DOF/parameters.m (A. Gil, UMH): DH d = 0.315,
    0.45, 0.50, 0.08 m and joint ranges S1 ±177°, S2 ±91°.
  * OpenBionics "Anthropomorphism" Arm/modelMitsubishiPA10.m: PA-10 ranges ±177°, ±90°,
    ±174°, ±137°, ±255°, ±165°, ±255° (S1 … W2).
  Joint limits used: S1 ±177°, S2 ±91°, S3 ±174°, E1 ±137°, E2 ±255°, W1 ±165°, W2 ±255°.
  Velocity limits: 1 rad/s (S1, S2), 2 rad/s (S3, E1), 2π rad/s (E2, W1, W2), the values
  usually quoted for the PA-10 (57/114/360 °/s). They are conservative: ARTE lists higher
  maxima (200–450 °/s) for its 6-DOF model. Not checked against a Mitsubishi datasheet.
  Masses: the PA-10-7C arm is about 40 kg. How that mass splits between the links, and the
  inertias (solid cylinders), are our own estimates. They only feed the simulator's dynamics
  and never the kinematics.

Tool chain (our cell, relative to the flange, z along the tool):
  * `ft_sensor`: wrist F/T sensor measurement frame, 0.035 m above the flange (a 35 mm
    sensor body), axes parallel to the flange.
  * `tool_tip`: the contact tip, `TOOL_LENGTH` = 0.20 m beyond the sensor.
  * `camera`: eye-in-hand camera, OpenCV optical frame (z along the optical axis, x right, y
    down in the image), parallel to the tool, 0.03 m off the tool axis (flange +x) and
    0.035 m down from the flange: 0.20 m (`CAMERA_STANDOFF`) above the contact plane. The
    tool tip is in view, 30 mm behind the optical axis, so the contact point p_c is fixed
    in the image beside the principal point (paper Fig. 4) and the camera sees the surface
    ahead of the tool when it moves along flange +x.
  * `laser`: the LASIRIS ring projector, 0.10 m beside the camera along flange +y, its axis
    tilted (26.6°) to cross the optical axis at the standoff, so the rings centre on the
    image on a flat surface and break or kink by parallax where the surface changes: a
    height change h shifts a ring along the baseline (image v) by about
    f·h·(baseline/standoff)/standoff, 1 px per mm at f = 400 px. The baseline is across the
    direction of travel (flange x) on purpose: a discontinuity crossing the path then lies
    along the baseline, where the rings cross it with their tangents across the shift, so
    the break shows; a baseline along the travel would slide the arcs along themselves.

`READY_Q`: the tool points straight down (tool z = −base z), with the tip at (0.6, 0, 0) in
the base frame (a surface at the base's height, in front of the robot): S1 90°, S2 35.4°,
E1 101.9°, W1 42.8°, W2 90°, the roll joints S3 and E2 at 0. Every joint is at least 35°
from its limits there, and the smallest singular value of the Jacobian is 0.27.
"""

from __future__ import annotations

import numpy as np

from vfd_hal.calibration import NOMINAL
from vfd_hal.kinematics import (
    Joint,
    SerialChain,
    matrix_rpy,
    transform,
)

JOINT_NAMES = ["S1", "S2", "S3", "E1", "E2", "W1", "W2"]
SHOULDER_HEIGHT = 0.315
UPPER_ARM = 0.45
FOREARM = 0.50
FLANGE = 0.08
TIP_RADIUS = 0.002     # the tool's ball tip (sim.world.TIP_RADIUS_M is this value)
STYLUS_LENGTH = 0.02   # thin stylus between the tool body and the ball

_deg = np.deg2rad
Q_MAX = _deg([177.0, 91.0, 174.0, 137.0, 255.0, 165.0, 255.0])
Q_MIN = -Q_MAX
QDOT_MAX = np.array([1.0, 1.0, 2.0, 2.0, 2 * np.pi, 2 * np.pi, 2 * np.pi])
EFFORT_MAX = np.array([158.0, 158.0, 68.0, 68.0, 20.0, 20.0, 20.0])  # N·m, estimates (sim)
_Z, _X = (0.0, 0.0, 1.0), (1.0, 0.0, 0.0)
AXES = [_Z, _X, _Z, _X, _Z, _X, _Z]
# joint origins (parent frame → joint frame at q = 0): roll joints sit at the start of their
# segment, so the link frames are S1 base, S2 shoulder, S3 = S2, E1 elbow, E2 = E1, W1 wrist.
ORIGINS = [(0, 0, 0), (0, 0, SHOULDER_HEIGHT), (0, 0, 0), (0, 0, UPPER_ARM), (0, 0, 0),
           (0, 0, FOREARM), (0, 0, 0)]

# link masses (kg) and cylinder (length, radius) for inertia and geometry — estimates
BASE_MASS = 9.0
LINK_MASSES = np.array([8.0, 7.0, 4.5, 4.0, 3.0, 2.0, 0.5])
_LINK_GEOMETRY = [(SHOULDER_HEIGHT, 0.09), (0.12, 0.08), (UPPER_ARM, 0.07), (0.12, 0.065),
                  (FOREARM, 0.06), (0.10, 0.05), (FLANGE, 0.04)]

# The tool chain on the flange is the cell's nominal geometry (vfd_hal.calibration.NOMINAL,
# the one place these mounts are written down); a cell config's calibration files override
# it for the software, this model keeps the nominal values for the simulators' URDF.
_GEOM = NOMINAL
CAMERA_STANDOFF = _GEOM.standoff_m()  # optical centre above the contact plane
LASER_BASELINE = float(np.linalg.norm(_GEOM.laser.apex_m))  # laser beside the camera (m)
FT_SENSOR_OFFSET = float(_GEOM.ft_sensor.translation_m[2])  # sensor body above the flange
TOOL_LENGTH = float(_GEOM.tool.translation_m[2]) - FT_SENSOR_OFFSET  # tip beyond the sensor

ATTACHMENTS = {
    "ft_sensor": _GEOM.ft_sensor.matrix(),
    "tool_tip": _GEOM.T_flange_tool(),
    "camera": _GEOM.T_flange_camera(),
    "laser": _GEOM.T_flange_camera() @ _GEOM.T_camera_laser(),
}

PA10 = SerialChain(
    joints=[Joint(n, transform(o), np.array(a), lo, hi, v, e)
            for n, o, a, lo, hi, v, e in zip(JOINT_NAMES, ORIGINS, AXES, Q_MIN, Q_MAX,
                                             QDOT_MAX, EFFORT_MAX, strict=True)],
    flange=transform((0, 0, FLANGE)),
    attachments=ATTACHMENTS,
    tool="tool_tip",
)

# Solved once with PA10.solve_ik for tip (0.6, 0, 0), tool z down, tool x = base x; the
# tests check it still reaches that pose.
READY_Q = np.array([np.pi / 2, 0.6171382940023781, 0.0, 1.7778276783128255, 0.0,
                    0.7466266812745896, np.pi / 2])
READY_TIP = np.array([0.6, 0.0, 0.0])


def fk(q) -> np.ndarray:
    """Tool-tip pose (4×4) in the base frame."""
    return PA10.fk(q)


def frames(q) -> np.ndarray:
    """Joint (link) frames S1 … W2 and the flange, (8, 4, 4), in the base frame."""
    return PA10.frames(q)


def jacobian(q) -> np.ndarray:
    """6×7 geometric Jacobian at the tool tip (linear rows first), base frame."""
    return PA10.jacobian(q)


def twist_to_joint_velocity(q, twist, damping: float = 1e-3, qdot_limits=None,
                            **kwargs) -> np.ndarray:
    """Joint speeds for a tool-tip twist in the base frame (see SerialChain)."""
    return PA10.twist_to_joint_velocity(q, twist, damping, qdot_limits, **kwargs)


def camera_pose(q) -> np.ndarray:
    """Camera optical frame (OpenCV: z along the optical axis) in the base frame."""
    return PA10.pose(q, "camera")


def ft_sensor_pose(q) -> np.ndarray:
    """F/T sensor measurement frame in the base frame."""
    return PA10.pose(q, "ft_sensor")


def camera_to_laser() -> np.ndarray:
    """The laser projector's frame in the camera's optical frame (4×4, fixed mount)."""
    return np.linalg.inv(ATTACHMENTS["camera"]) @ ATTACHMENTS["laser"]


def laser_pose(q) -> np.ndarray:
    """Laser projector frame (beam axis z) in the base frame."""
    return PA10.pose(q, "laser")


# -- URDF ----------------------------------------------------------------------------------
def _origin_xml(T: np.ndarray) -> str:
    r, p, y = (a + 0.0 for a in matrix_rpy(T[:3, :3]))  # + 0.0 turns -0.0 into 0.0
    x = T[:3, 3] + 0.0
    return (f'<origin xyz="{x[0]:.9g} {x[1]:.9g} {x[2]:.9g}" '
            f'rpy="{r:.12g} {p:.12g} {y:.12g}"/>')


def _cylinder_inertia(m: float, length: float, radius: float) -> tuple[float, float, float]:
    ixx = m * (3 * radius**2 + length**2) / 12.0
    return ixx, ixx, 0.5 * m * radius**2


def _link_xml(name: str, mass: float, length: float, radius: float, color: str,
              z_center: float | None = None) -> str:
    ixx, iyy, izz = _cylinder_inertia(mass, length, radius)
    geom = f'<cylinder length="{length:.6g}" radius="{radius:.6g}"/>'
    zc = length / 2 if z_center is None else z_center
    c = f'<origin xyz="0 0 {zc:.6g}" rpy="0 0 0"/>'
    return (
        f'  <link name="{name}">\n'
        f'    <inertial>{c}<mass value="{mass:.6g}"/>'
        f'<inertia ixx="{ixx:.6g}" ixy="0" ixz="0" iyy="{iyy:.6g}" iyz="0" izz="{izz:.6g}"/>'
        f'</inertial>\n'
        f'    <visual>{c}<geometry>{geom}</geometry>'
        f'<material name="{color}"/></visual>\n'
        f'    <collision>{c}<geometry>{geom}</geometry></collision>\n'
        f'  </link>\n'
    )


def _small_link_xml(name: str, mass: float = 0.01) -> str:
    i = 1e-6
    return (f'  <link name="{name}">\n'
            f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass}"/>'
            f'<inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial>\n'
            f'  </link>\n')


def _tip_link_xml(name: str, mass: float = 0.01) -> str:
    """The contact tip: a ball of TIP_RADIUS at the link origin (the only collision shape:
    one contact point, so the contact stiffness is the scenario's) on a stylus along −z."""
    i, r, s = 1e-6, TIP_RADIUS, STYLUS_LENGTH
    ball = f'<origin xyz="0 0 0" rpy="0 0 0"/><geometry><sphere radius="{r:.6g}"/></geometry>'
    rod = (f'<origin xyz="0 0 {-s / 2:.6g}" rpy="0 0 0"/>'
           f'<geometry><cylinder length="{s:.6g}" radius="{r / 2:.6g}"/></geometry>')
    return (f'  <link name="{name}">\n'
            f'    <inertial><origin xyz="0 0 0" rpy="0 0 0"/><mass value="{mass}"/>'
            f'<inertia ixx="{i}" ixy="0" ixz="0" iyy="{i}" iyz="0" izz="{i}"/></inertial>\n'
            f'    <visual>{ball}<material name="dark"/></visual>\n'
            f'    <visual>{rod}<material name="dark"/></visual>\n'
            f'    <collision>{ball}</collision>\n'  # the stylus is visual only: one contact
            f'  </link>\n')


def _fixed_xml(name: str, parent: str, child: str, T: np.ndarray) -> str:
    return (f'  <joint name="{name}" type="fixed">\n    {_origin_xml(T)}\n'
            f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n  </joint>\n')


def urdf() -> str:
    """The PA-10 + tool URDF, generated from this module's data (sim/pa10.urdf)."""
    out = [
        '<?xml version="1.0"?>\n',
        "<!-- GENERATED by sim/urdf_gen.py from drivers/pa10/model.py: do not edit.\n"
        "     Mitsubishi PA-10-7C (axes z x z x z x z), wrist F/T sensor, tool with contact\n"
        "     tip, eye-in-hand camera (OpenCV optical frame) and laser mount. Sources and\n"
        "     estimates are documented in drivers/pa10/model.py. -->\n",
        '<robot name="pa10">\n',
        '  <material name="grey"><color rgba="0.7 0.7 0.72 1"/></material>\n',
        '  <material name="blue"><color rgba="0.2 0.3 0.8 1"/></material>\n',
        '  <material name="dark"><color rgba="0.15 0.15 0.15 1"/></material>\n',
        _link_xml("base_link", BASE_MASS, 0.02, 0.12, "dark"),
    ]
    parent = "base_link"
    for i, j in enumerate(PA10.joints):
        child = f"link{i + 1}"
        length, radius = _LINK_GEOMETRY[i]
        out.append(_link_xml(child, float(LINK_MASSES[i]), length, radius,
                             "grey" if i % 2 == 0 else "blue"))
        out.append(
            f'  <joint name="{j.name}" type="revolute">\n    {_origin_xml(j.origin)}\n'
            f'    <parent link="{parent}"/>\n    <child link="{child}"/>\n'
            f'    <axis xyz="{j.axis[0]:g} {j.axis[1]:g} {j.axis[2]:g}"/>\n'
            f'    <limit lower="{j.lower:.12g}" upper="{j.upper:.12g}" '
            f'effort="{j.effort:g}" velocity="{j.velocity:.12g}"/>\n  </joint>\n')
        parent = child
    out.append(_small_link_xml("flange"))
    out.append(_fixed_xml("flange_joint", parent, "flange", PA10.flange))
    # the F/T sensor sits between flange and tool: its fixed joint carries the tool's load
    out.append(_link_xml("ft_sensor", 0.3, FT_SENSOR_OFFSET, 0.04, "dark",
                         z_center=-FT_SENSOR_OFFSET / 2))
    out.append(_fixed_xml("ft_sensor_joint", "flange", "ft_sensor", ATTACHMENTS["ft_sensor"]))
    tool_T = np.linalg.inv(ATTACHMENTS["ft_sensor"]) @ ATTACHMENTS["tool_tip"]
    tool_T_base = transform((0, 0, 0))
    # the tool body stops STYLUS_LENGTH short of the tip, so that only the ball touches the
    # surface (a step lower than 18 mm cannot catch the 10 mm-radius tool body)
    out.append(_link_xml("tool", 0.2, TOOL_LENGTH - STYLUS_LENGTH, 0.01, "grey"))
    out.append(_fixed_xml("tool_joint", "ft_sensor", "tool", tool_T_base))
    out.append(_tip_link_xml("tool_tip"))
    out.append(_fixed_xml("tool_tip_joint", "tool", "tool_tip", tool_T))
    out.append(_small_link_xml("camera", 0.15))
    out.append(_fixed_xml("camera_joint", "flange", "camera", ATTACHMENTS["camera"]))
    out.append(_small_link_xml("laser", 0.1))
    out.append(_fixed_xml("laser_joint", "flange", "laser", ATTACHMENTS["laser"]))
    out.append("</robot>\n")
    return "".join(out)
