"""The NAVSIM adapter on a `unidwm sim` sequence, against navsim's field names (a stand-in
module: navsim itself is not installable here)."""

import sys
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

try:
    import navsim  # noqa: F401
except ImportError:
    sys.path.insert(0, str(Path(__file__).parent / "standin"))

from navsim.common.dataclasses import AgentInput, Camera, Cameras, EgoStatus, Lidar  # noqa: E402

from unidwm_client import Client  # noqa: E402
from unidwm_client.navsim import UniDWMAgent, driving_command  # noqa: E402

ONE_HOT = {"left": [1, 0, 0, 0], "straight": [0, 1, 0, 0], "right": [0, 0, 1, 0],
           "unknown": [0, 0, 0, 1]}


def agent_input(sequence) -> AgentInput:
    meta = sequence["meta"]
    cameras, statuses = [], []
    for path, ego in zip(sequence["frames"], meta["ego"]):
        image = np.asarray(Image.open(path).convert("RGB"))
        empty = Camera()
        cameras.append(Cameras(cam_f0=Camera(image=image), cam_l0=empty, cam_l1=empty,
                               cam_l2=empty, cam_r0=empty, cam_r1=empty, cam_r2=empty,
                               cam_b0=empty))
        statuses.append(EgoStatus(
            ego_pose=np.zeros(3),
            ego_velocity=np.asarray(ego["velocity"], np.float32),
            ego_acceleration=np.asarray(ego["acceleration"], np.float32),
            driving_command=np.asarray(ONE_HOT[meta["command"]]),
        ))
    return AgentInput(ego_statuses=statuses, cameras=cameras, lidars=[Lidar()] * 4)


def test_agent_plans_eight_poses_on_a_sim_sequence(server, sequence):
    agent = UniDWMAgent(server.http, seed=11)
    assert agent.name() == "unidwm"
    config = agent.get_sensor_config()
    assert config.cam_f0 == [0, 1, 2, 3]
    assert config.lidar_pc is False and config.cam_b0 is False
    agent.initialize()
    trajectory = agent.compute_trajectory(agent_input(sequence))
    assert trajectory.poses.shape == (8, 3) and trajectory.poses.dtype == np.float32
    assert trajectory.trajectory_sampling.time_horizon == 4
    assert trajectory.trajectory_sampling.interval_length == 0.5
    # It is the server's plan of the same frames, ego statuses and command.
    with Client(server.http) as c:
        expected = c.plan(sequence["frames"], ego=sequence["meta"]["ego"], command="left",
                          seed=11)
    np.testing.assert_allclose(trajectory.poses, expected, atol=1e-5)


@pytest.mark.parametrize("one_hot, command", [
    ([1, 0, 0, 0], "left"), ([0, 1, 0, 0], "straight"), ([0, 0, 1, 0], "right"),
    ([0, 0, 0, 1], "unknown"), ([0, 0, 0, 0], "unknown"),
])
def test_driving_command_one_hot(one_hot, command):
    assert driving_command(np.asarray(one_hot)) == command
