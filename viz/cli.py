"""The `inspect` entry of gridnerf.cli's plugin list: its `register(subparsers)` is viz.command's."""
from .command import register

__all__ = ["register"]
