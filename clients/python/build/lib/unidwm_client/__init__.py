"""Python client of the UniDWM driving world model server (`unidwm serve`).

    from unidwm_client import Client
    client = Client("http://127.0.0.1:8080")
    poses = client.plan(["f0.png", "f1.png", "f2.png", "f3.png"], command="left")
    poses.shape, poses.interval_s   # (8, 3), 0.5

The NAVSIM agent adapter is `unidwm_client.navsim.UniDWMAgent` (needs navsim installed).
"""

from .client import (
    COMMANDS,
    AsyncClient,
    AsyncSession,
    Client,
    Prediction,
    Session,
    Trajectory,
    UniDWMError,
)

__all__ = [
    "COMMANDS",
    "AsyncClient",
    "AsyncSession",
    "Client",
    "Prediction",
    "Session",
    "Trajectory",
    "UniDWMError",
]
