"""A NAVSIM agent that plans with a UniDWM server.

`UniDWMAgent` follows navsim's `AbstractAgent` (autonomousvision/navsim,
`navsim/agents/abstract_agent.py`): it reads the front camera (`cam_f0`) of the history frames
and their ego statuses from the `AgentInput`, sends them to the server's `/v1/plan` and returns
navsim's `Trajectory` of 8 poses at 0.5 s. navsim is not on the package registry, so this module
imports it only when it is itself imported; importing it without navsim installed raises an
ImportError that says so.
"""

from __future__ import annotations

from typing import Any, List, Optional

import numpy as np

try:
    from navsim.agents.abstract_agent import AbstractAgent
    from navsim.common.dataclasses import AgentInput, SensorConfig, Trajectory
    from nuplan.planning.simulation.trajectory.trajectory_sampling import TrajectorySampling
except ImportError as e:  # pragma: no cover - depends on the environment
    raise ImportError(
        "unidwm_client.navsim needs navsim (and its nuplan-devkit) installed: "
        "https://github.com/autonomousvision/navsim"
    ) from e

from .client import Client

# navsim's driving command is a one-hot over these, in this order.
NAVSIM_COMMANDS = ("left", "straight", "right", "unknown")


def driving_command(one_hot: Any) -> str:
    """The command of navsim's 4-way one-hot `driving_command` (left, straight, right,
    unknown); `unknown` when none is set."""
    v = np.asarray(one_hot).reshape(-1)
    if v.size != len(NAVSIM_COMMANDS) or not np.any(v):
        return "unknown"
    return NAVSIM_COMMANDS[int(np.argmax(v))]


def camera_image(image: Any) -> np.ndarray:
    """A camera image as HxWx3 uint8 (navsim loads them as arrays of 0..255)."""
    a = np.asarray(image)
    if a.dtype != np.uint8:
        a = np.clip(np.rint(a), 0, 255).astype(np.uint8)
    return a[..., :3]


class UniDWMAgent(AbstractAgent):
    """Plans with a UniDWM server at `url` from the last `history` front-camera frames."""

    def __init__(self, url: str = "http://127.0.0.1:8080", api_key: Optional[str] = None,
                 history: int = 4, steps: Optional[int] = None, seed: Optional[int] = None,
                 timeout: float = 60.0):
        super().__init__(requires_scene=False)
        self.url, self.api_key, self.timeout = url, api_key, timeout
        self.history, self.steps, self.seed = history, steps, seed
        self._client: Optional[Client] = None

    def name(self) -> str:
        return "unidwm"

    def get_sensor_config(self) -> SensorConfig:
        # The front camera of each history frame; no lidar, no other camera.
        frames: List[int] = list(range(self.history))
        return SensorConfig(cam_f0=frames, cam_l0=False, cam_l1=False, cam_l2=False,
                            cam_r0=False, cam_r1=False, cam_r2=False, cam_b0=False,
                            lidar_pc=False)

    def initialize(self) -> None:
        # navsim calls this in each worker, so each worker has its own connection pool.
        self._client = Client(self.url, api_key=self.api_key, timeout=self.timeout)

    def compute_trajectory(self, agent_input: AgentInput) -> Trajectory:
        if self._client is None:
            self.initialize()
        cameras = agent_input.cameras[-self.history:]
        statuses = agent_input.ego_statuses[-self.history:]
        frames = [camera_image(c.cam_f0.image) for c in cameras]
        ego = [{"velocity": np.asarray(s.ego_velocity, np.float64)[:2].tolist(),
                "acceleration": np.asarray(s.ego_acceleration, np.float64)[:2].tolist()}
               for s in statuses]
        command = driving_command(statuses[-1].driving_command)
        poses = self._client.plan(frames, ego=ego, command=command, steps=self.steps,
                                  seed=self.seed)
        sampling = TrajectorySampling(time_horizon=len(poses) * poses.interval_s,
                                      interval_length=poses.interval_s)
        return Trajectory(np.asarray(poses, dtype=np.float32), sampling)
