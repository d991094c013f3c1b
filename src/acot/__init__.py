"""acot-vla: ACoT-VLA (Action Chain-of-Thought for Vision-Language-Action models) in PyTorch."""

__version__ = "0.1.0"
