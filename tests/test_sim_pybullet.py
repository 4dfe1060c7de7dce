"""The PyBullet cell: kinematics against the model, contact force under a P loop, the step's
force jump, lockstep determinism, the laser and the camera pose."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("pybullet")

from vfd_drivers.pa10 import model as pa10_model  # noqa: E402
from vfd_hal.device import DeviceContext  # noqa: E402
from vfd_hal.errors import BackendError  # noqa: E402
from vfd_hal.registry import open_device  # noqa: E402
from vfd_hal.scenario import Scenario  # noqa: E402
from vfd_hal.types import LaserCommand, Twist  # noqa: E402

F_D = 10.0
LAMBDA_F = 0.002
NOISE_STD = 0.2


def scenario(**surface) -> Scenario:
    """A 3 mm step at x = 0; the raised side is x < 0 (direction 90°), where the tool starts
    (x = −6 mm): moving along +x it steps down, as in configs/scenarios/step_3mm.yaml."""
    s = {"discontinuity": {"kind": "step", "height_mm": 3.0, "point_m": [0.0, 0.0],
                           "direction_deg": 90.0},
         "stiffness_n_per_m": 5000.0, "friction": 0.2}
    s.update(surface)
    return Scenario.model_validate({
        "name": "test", "seed": 3, "surface": s,
        "marks": {"center_m": [0.0, 0.0], "spacing_m": 0.1},
        "path": {"start_m": [-0.006, 0.0], "end_m": [0.02, 0.0], "speed_mps": 0.01,
                 "settle_s": 0.5},
        "noise": {"std_n": NOISE_STD}})


class Cell:
    """The four pybullet devices on one context with a hand-stepped sim clock."""

    def __init__(self, sc: Scenario, seed: int = 1, **camera) -> None:
        self.t = 0.0
        self.ctx = DeviceContext(clock=lambda: self.t, scenario=sc, seed=seed)
        cam = {"width": 160, "height": 120, "fx": 200.0, "fy": 200.0, **camera}
        self.arm = open_device("arm", "pybullet", context=self.ctx)
        self.ft = open_device("ft", "pybullet", context=self.ctx)
        self.camera = open_device("camera", "pybullet", context=self.ctx, **cam)
        self.laser = open_device("laser", "pybullet", context=self.ctx)
        self.devices = (self.arm, self.ft, self.camera, self.laser)
        for d in self.devices:
            d.configure()
            d.activate()
        self.world = self.ctx.shared["pybullet_world"]

    def press(self, seconds: float, vx: float = 0.0) -> np.ndarray:
        """A P loop on f_z at 100 Hz (f_z < 0 when pressing), F/T at 1 kHz; the forces."""
        out = []
        for k in range(int(round(seconds * 1000))):
            self.t += 1e-3
            f = self.ft.read().force
            out.append(f)
            if k % 10 == 0:
                vz = -LAMBDA_F * (F_D + f[2])
                self.arm.write(Twist([vx, 0.0, vz], [0.0, 0.0, 0.0]))
        return np.array(out)

    def close(self) -> None:
        for d in self.devices:
            d.close()


@pytest.fixture
def cell():
    c = Cell(scenario())
    yield c
    c.close()


def test_forward_kinematics_matches_the_mock_arm(cell):
    rng = np.random.default_rng(7)
    for q in rng.uniform(pa10_model.Q_MIN * 0.9, pa10_model.Q_MAX * 0.9, size=(12, 7)):
        cell.world.reset_joints(q)
        st = cell.arm.read()
        T = pa10_model.fk(q)  # what the mock arm reports for q
        assert np.allclose(st.joints.position, q, atol=1e-12)
        assert np.linalg.norm(st.tool_pose.position - T[:3, 3]) < 1e-6
        assert np.allclose(st.tool_pose.rotation_matrix(), T[:3, :3], atol=1e-6)
        assert st.header.frame_id == "base"


def test_camera_pose_from_pybullet_equals_the_model(cell):
    rng = np.random.default_rng(8)
    T_base_world = np.linalg.inv(cell.world.T_world_base)
    for q in rng.uniform(pa10_model.Q_MIN * 0.9, pa10_model.Q_MAX * 0.9, size=(8, 7)):
        cell.world.reset_joints(q)
        for frame, model in (("camera", pa10_model.camera_pose),
                             ("laser", pa10_model.laser_pose),
                             ("ft_sensor", pa10_model.ft_sensor_pose)):
            T = T_base_world @ cell.world.world_pose(frame)
            M = model(q)
            assert np.linalg.norm(T[:3, 3] - M[:3, 3]) < 1e-6, frame
            assert np.allclose(T[:3, :3], M[:3, :3], atol=1e-6), frame


def test_free_air_reads_zero_and_pressing_settles_at_the_desired_force(cell):
    free = cell.press(0.05)[:, 2]  # 2 mm above the surface: the P loop starts descending
    # the tool's weight is tared; the first velocity step jerks the tool (m·Δv/Δt, a real
    # inertial spike), so compare the median with the noise
    assert abs(np.median(free)) < 0.1
    assert np.count_nonzero(np.abs(free) > 5 * NOISE_STD) <= 2
    f = cell.press(1.5)
    settled = -f[-300:, 2]
    assert settled.mean() == pytest.approx(F_D, rel=0.1)
    assert np.all(f[-300:, 2] < 0)  # the environment pushes back along −z of the sensor


def test_crossing_the_step_makes_f_z_jump(cell):
    cell.press(1.0)
    before = cell.press(0.3, vx=0.01)[:, 2]   # sliding towards the step, still on top
    sigma = before.std()
    assert sigma < 3 * NOISE_STD
    crossing = cell.press(0.6, vx=0.01)[:, 2]  # x from −3 mm to +3 mm
    jump = np.max(np.abs(crossing - before.mean()))
    assert jump > 3 * sigma
    assert jump > 3 * NOISE_STD
    assert crossing.max() > -0.5 * F_D  # the tool drops off the edge: contact nearly lost
    tip = cell.world.world_pose("tool")[:3, 3]
    assert tip[0] > 0.002 and tip[2] < 0.002  # past the edge, down on the low side


def test_two_lockstep_runs_give_identical_wrenches():
    runs = []
    for _ in range(2):
        c = Cell(scenario(patches=[{"center_m": [-0.004, 0.0], "radius_m": 0.002,
                                    "friction": 0.8}]))
        try:
            runs.append(np.concatenate([c.press(0.6), c.press(0.2, vx=0.01)]))
        finally:
            c.close()
    assert runs[0].shape == (800, 3)
    assert np.array_equal(runs[0], runs[1])


def test_friction_patch_changes_the_surface_friction_under_the_tip():
    c = Cell(scenario(patches=[{"center_m": [-0.006, 0.0], "radius_m": 0.003,
                                "friction": 0.8}]))
    try:
        c.press(0.02)
        assert c.world._mu == 0.8
        c.world.reset_joints(pa10_model.READY_Q)  # the tip far from the patch
        c.press(0.002)
        assert c.world._mu == 0.2
    finally:
        c.close()


def test_laser_off_shows_no_rings_and_on_shows_them(cell):
    cell.t += 0.01
    cell.laser.write(LaserCommand(False))
    off = cell.camera.read().data
    cell.laser.write(LaserCommand(True))
    on = cell.camera.read().data
    assert off.shape == (120, 160)
    assert np.count_nonzero(off > 120) == 0
    assert np.count_nonzero(on > 120) > 300
    assert cell.laser.read().on
    cell.laser.deactivate()  # safe state: off
    assert not cell.laser.read().on


def test_raycast_occlusion_agrees_with_the_analytic_shadows_on_the_open_surface():
    c = Cell(scenario(), laser_occlusion="raycast")
    try:
        c.laser.write(LaserCommand(True))
        img = c.camera.read().data
        r = c.camera.scene.renderer.shadow
        assert r.rays_cast > 0                       # beams pass the tool and were tested
        assert r.lit_blocked <= 0.05 * np.count_nonzero(img > 120)
        assert np.count_nonzero(img > 120) > 300
    finally:
        c.close()


def test_the_world_needs_a_scenario_and_is_released_by_the_last_device():
    arm = open_device("arm", "pybullet", context=DeviceContext(clock=lambda: 0.0))
    with pytest.raises(BackendError, match="need a scenario"):
        arm.configure()
    c = Cell(scenario())
    world = c.world
    c.arm.close()
    assert world.cid >= 0 and "pybullet_world" in c.ctx.shared
    c.close()
    assert world.cid == -1 and "pybullet_world" not in c.ctx.shared
