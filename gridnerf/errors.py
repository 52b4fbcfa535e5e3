"""User-facing errors: the CLI prints their message as one line and exits non-zero (no traceback)."""


class GridNerfError(Exception):
    """Bad input or a run that cannot go on; the message names the file or key at fault."""


class DataError(GridNerfError):
    """A dataset folder, transforms file, image or camera that cannot be used."""


class ConfigError(GridNerfError):
    """An unknown, mistyped or out-of-range configuration key."""


class CheckpointError(GridNerfError):
    """A missing, truncated, corrupt or foreign checkpoint."""


class DivergedError(GridNerfError):
    """Training produced non-finite values (NaN/inf) it cannot recover from; `step` is where it began."""

    def __init__(self, message: str, step: int):
        super().__init__(message)
        self.step = step
