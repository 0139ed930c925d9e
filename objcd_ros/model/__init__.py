"""OBJ-CDNet with EGMNet (PyTorch, no rclpy): detector, attention, graphs, matching, change net."""
from .status import ChangeStatus

__all__ = ["ChangeStatus"]
