"""Stand-in for navsim.agents.abstract_agent (navsim's is a torch.nn.Module; the adapter uses
none of torch)."""

from abc import ABC, abstractmethod


class AbstractAgent(ABC):
    def __init__(self, requires_scene: bool = False):
        self.requires_scene = requires_scene

    @abstractmethod
    def name(self) -> str: ...

    @abstractmethod
    def get_sensor_config(self): ...

    @abstractmethod
    def initialize(self) -> None: ...

    def compute_trajectory(self, agent_input):
        raise NotImplementedError
