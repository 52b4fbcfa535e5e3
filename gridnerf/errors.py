"""User-facing errors: the CLI prints their message as one line and exits non-zero (no traceback)."""


class GridNerfError(Exception):
    """Bad input or a run that cannot go on; the message names the file or key at fault."""


class DataError(GridNerfError):
    """A dataset folder, transforms file, image or camera that cannot be used."""


class ConfigError(GridNerfError):
    """An unknown, mistyped or out-of-range configuration key."""


class CheckpointError(GridNerfError):
    """A missing, truncated, corrupt or foreign checkpoint."""
