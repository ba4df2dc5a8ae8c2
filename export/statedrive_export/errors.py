"""The package's error types, and how an untrusted value enters a message.

Each message names the file and the field. The CLI turns any of these into
one ``error: ...`` line and a non-zero exit. A value read from a user's file
goes into a message only through `describe` (scalars as they are, anything
large or nested by its type and length), so formatting an error can never
take longer than reading the input did.
"""

from __future__ import annotations


class ExportError(Exception):
    """Base of every error the CLI reports without a traceback."""


class InputError(ExportError):
    """A file that cannot be read: not a regular file, too large, not strict JSON."""


class BundleError(ExportError):
    """A bundle that cannot be written, or one whose files or manifest are wrong."""


class CheckpointError(ExportError):
    """A checkpoint that cannot be read or does not match the model config."""


class EpisodeError(ExportError):
    """A malformed CARLA100 episode or PNG: a missing frame, field or non-numeric value."""


class TrainError(ExportError):
    """Training cannot go on: a bad config, dataset or a loss that is not finite."""


class CommandError(ExportError):
    """An unknown high-level command name."""


def describe(value: object) -> str:
    """A short, one-line description of an untrusted value for an error message.

    None, booleans, numbers, short strings and short lists of those are shown
    as they are; a long string, any other container or object by its type and
    length, never its contents (a shared, nested structure can take
    exponential time to print).
    """
    if value is None or isinstance(value, (bool, float)):
        return repr(value)
    if isinstance(value, int):
        return repr(value) if abs(value) < 10**18 else f"an integer of {value.bit_length()} bits"
    if isinstance(value, str):
        return repr(value) if len(value) <= 64 else f"a string of {len(value)} characters"
    if isinstance(value, list) and len(value) <= 8 and all(x is None or isinstance(x, (bool, int, float, str)) for x in value):
        return f"[{', '.join(describe(x) for x in value)}]"
    if isinstance(value, (list, tuple, dict, set, bytes, bytearray)):
        return f"a {type(value).__name__} of {len(value)} items"
    return f"a {type(value).__name__}"


def one_line(text: object, limit: int = 1000) -> str:
    """``text`` (an exception's message, say) on one line of at most ``limit`` characters."""
    s = " ".join(str(text).split())
    return s if len(s) <= limit else s[: limit - 3] + "..."
