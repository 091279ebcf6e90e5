"""Ports: the small Protocols a navigator, a robot and a time model implement."""

from livevln.ports.navigator import Navigator, NavReply, NavRequest, Observation
from livevln.ports.robot import InProgress, Robot
from livevln.ports.timing import TimingModel

__all__ = [
    "InProgress",
    "NavReply",
    "NavRequest",
    "Navigator",
    "Observation",
    "Robot",
    "TimingModel",
]
