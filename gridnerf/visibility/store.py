"""RUN/visibility.pt: save_head / load_head (a head with its config; loads with weights_only=True)."""
from __future__ import annotations

import torch

from .head import VisibilityHead, config_of_saved_head, head_from_config


def save_head(head: VisibilityHead, vc, path, extra: dict | None = None) -> None:
    """RUN/visibility.pt: the head's state_dict, its config and metrics (loads with weights_only=True)."""
    import dataclasses
    import io

    from ..files import atomic_write_bytes

    buf = io.BytesIO()
    torch.save({"format": "gridnerf-visibility", "version": 1,
                "head": {k: v.detach().cpu() for k, v in head.state_dict().items()},
                "config": dataclasses.asdict(vc), "extra": extra or {}}, buf)
    atomic_write_bytes(path, buf.getvalue())


def load_head(path, aabb: torch.Tensor, device="cpu") -> VisibilityHead:
    """The head saved by save_head at path (its own config decides the architecture); a missing or foreign
    file -> CheckpointError with a one-line message."""
    import warnings

    from ..config import VisibilityConfig
    from ..errors import CheckpointError

    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            state = torch.load(path, map_location=device, weights_only=True)
    except FileNotFoundError:
        raise CheckpointError(f"{path}: no visibility head (run `gridnerf distill RUN` or train with "
                              f"[visibility] enabled = true; or relight with --visibility march)") from None
    except Exception as e:  # noqa: BLE001
        raise CheckpointError(f"{path}: not a readable visibility head ({type(e).__name__})") from None
    if not isinstance(state, dict) or state.get("format") != "gridnerf-visibility" \
            or not isinstance(state.get("config"), dict) or not isinstance(state.get("head"), dict):
        raise CheckpointError(f"{path}: not a gridnerf visibility head")
    known = {k: v for k, v in state["config"].items() if k in VisibilityConfig.__dataclass_fields__}
    try:
        head = head_from_config(config_of_saved_head(VisibilityConfig(**known), state["head"]), aabb).to(device)
        head.load_state_dict(state["head"])
    except (RuntimeError, TypeError, ValueError) as e:
        raise CheckpointError(f"{path}: visibility head does not match its stored config "
                              f"({' '.join(str(e).split())[:160]})") from None
    return head
