"""The package's error types: each message names the file and the field.

The CLI turns any of these into one ``error: ...`` line and a non-zero exit.
"""


class ExportError(Exception):
    """Base of every error the CLI reports without a traceback."""


class BundleError(ExportError):
    """A bundle that cannot be written, or one whose files or manifest are wrong."""


class CheckpointError(ExportError):
    """A checkpoint that cannot be read or does not match the model config."""


class EpisodeError(ExportError):
    """A malformed CARLA100 episode: a missing frame, field or non-numeric value."""


class CommandError(ExportError):
    """An unknown high-level command name."""
