"""The scene a command line names: `--data PATH` (a dataset folder) or `--scene NAME` (a built-in scene)."""
from __future__ import annotations

from pathlib import Path

from ..errors import ConfigError, GridNerfError
from .analytic import SCENES


def source_config(data: str | None, scene: str | None) -> dict:
    """{"scene": {"source": ...}} for configfile.resolve_config's `extra` ({} when neither is given).
    An unknown scene name or a missing folder is a one-line error, before anything is loaded."""
    if data and scene:
        raise ConfigError("give --data or --scene, not both")
    if scene:
        if scene not in SCENES:
            import difflib

            close = difflib.get_close_matches(scene, SCENES, n=1, cutoff=0.0)
            raise ConfigError(f"--scene {scene!r}: not a built-in scene"
                              f"{f' (did you mean {close[0]!r}?)' if close else ''}; built-in: {', '.join(SCENES)}")
        return {"scene": {"source": scene}}
    if data:
        p = Path(data).expanduser()
        if not p.exists():
            raise GridNerfError(f"{p}: dataset folder not found")
        return {"scene": {"source": str(p.resolve())}}
    return {}
