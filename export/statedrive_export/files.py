"""Reading a file the user named: regular files only, the size checked first, strict JSON.

Owns the one rule every reader of this package follows (``manifest.json`` and
the bundle's parts, checkpoints, PNG frames, request lines, episode
measurements and metadata, bench results), the runtime's rule
(``runtime/src/files.rs``): the file is opened non-blocking, so a FIFO
without a writer or a device never blocks the caller; it must be a regular
file (a FIFO, a folder or ``/dev/zero`` is refused by kind); its size is
compared with the caller's limit before it is read, and the read stops one
byte past the limit, so a file that grows while it is read is refused too.

JSON is read as serde_json reads it on the runtime side: the constants
``NaN``, ``Infinity`` and ``-Infinity`` are refused, and so is nesting deeper
than `JSON_DEPTH` (serde_json stops at 128) or an integer too long to convert.
Every error names the file and is raised as the caller's error type.

Writing follows one rule too (`replace`, `check_target`): an output is
written beside its target under a hidden temporary name and renamed over
it, and the rename is refused when the target exists and is not what the
writer makes (a regular file, or a folder for a folder): a device node, a
FIFO, a socket or a symbolic link is never replaced. A folder that exists
is swapped with its replacement in one step (`exchange`, Linux's
``renameat2(RENAME_EXCHANGE)``), so a writer killed at any point leaves the
old folder or the new one under the name, never neither.
"""

from __future__ import annotations

import ctypes
import errno
import hashlib
import json
import os
import stat
from pathlib import Path
from typing import IO, Any

from .errors import ExportError, InputError, one_line

KIB = 1024
MIB = 1024 * KIB
GIB = 1024 * MIB

#: The deepest nesting of arrays and objects read (the manifest has 4 levels;
#: serde_json on the runtime side reads 127 and refuses 128).
JSON_DEPTH = 127


def _kind(mode: int) -> str:
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a plain file"


def open_regular(path: Path, limit: int, error: type[ExportError] = InputError) -> tuple[IO[bytes], int]:
    """``path`` opened for reading, and its size: a regular file of at most ``limit`` bytes."""
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NONBLOCK | os.O_CLOEXEC)
    except FileNotFoundError:
        raise error(f"{path}: no such file") from None
    except (OSError, ValueError) as e:
        raise error(f"{path}: cannot read ({one_line(getattr(e, 'strerror', None) or e)})") from None
    try:
        st = os.fstat(fd)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"{path}: not a regular file ({_kind(st.st_mode)})")
        if st.st_size > limit:
            raise error(f"{path}: {st.st_size} bytes, more than the {limit} bytes this reads")
        return os.fdopen(fd, "rb"), st.st_size
    except BaseException:
        os.close(fd)
        raise


def read_bytes(path: Path, limit: int, error: type[ExportError] = InputError) -> bytes:
    """The bytes of a regular file of at most ``limit`` bytes."""
    f, _size = open_regular(path, limit, error)
    with f:
        try:
            data = f.read(limit + 1)
        except OSError as e:
            raise error(f"{path}: cannot read ({one_line(e.strerror or e)})") from None
    if len(data) > limit:
        raise error(f"{path}: more than the {limit} bytes this reads")
    return data


def read_text(path: Path, limit: int, error: type[ExportError] = InputError) -> str:
    """The text of a regular UTF-8 file of at most ``limit`` bytes."""
    try:
        return read_bytes(path, limit, error).decode("utf-8")
    except UnicodeDecodeError as e:
        raise error(f"{path}: not UTF-8 text (byte {e.start})") from None


def sha256(path: Path, limit: int, error: type[ExportError] = InputError) -> str:
    """The sha256 of a regular file of at most ``limit`` bytes, read in chunks."""
    f, _size = open_regular(path, limit, error)
    h, total = hashlib.sha256(), 0
    with f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            total += len(chunk)
            if total > limit:
                raise error(f"{path}: more than the {limit} bytes this reads")
            h.update(chunk)
    return h.hexdigest()


def check_target(path: Path, error: type[ExportError] = InputError, folder: bool = False) -> None:
    """Refuse an output ``path`` that exists and is not a regular file (``folder``: a folder)."""
    try:
        st = os.lstat(path)
    except FileNotFoundError:
        return
    except OSError as e:
        raise error(f"{path}: cannot write there ({one_line(getattr(e, 'strerror', None) or e)})") from None
    if stat.S_ISLNK(st.st_mode):
        raise error(f"{path}: a symbolic link; refusing to replace it (name the file itself)")
    want = stat.S_ISDIR if folder else stat.S_ISREG
    if not want(st.st_mode):
        kind = "a regular file" if stat.S_ISREG(st.st_mode) else _kind(st.st_mode)
        raise error(f"{path}: {kind}; refusing to replace it with {'a folder' if folder else 'a file'}")


def replace(tmp: Path, target: Path, error: type[ExportError] = InputError) -> None:
    """Rename the finished ``tmp`` over ``target`` (`check_target` first); ``tmp`` is removed on refusal."""
    try:
        check_target(target, error)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    os.replace(tmp, target)


#: ``renameat2`` flag: swap the two names (linux/fs.h).
RENAME_EXCHANGE = 2
#: ``AT_FDCWD``: paths relative to the working folder (fcntl.h).
_AT_FDCWD = -100


def exchange(a: Path, b: Path) -> bool:
    """Swap the names ``a`` and ``b`` in one step; False where the system
    cannot (no ``renameat2``, or a file system without the flag), and then
    nothing was changed."""
    try:
        libc = ctypes.CDLL(None, use_errno=True)
        renameat2 = libc.renameat2
    except (OSError, AttributeError):
        return False
    renameat2.argtypes = [ctypes.c_int, ctypes.c_char_p, ctypes.c_int, ctypes.c_char_p, ctypes.c_uint]
    if renameat2(_AT_FDCWD, os.fsencode(a), _AT_FDCWD, os.fsencode(b), RENAME_EXCHANGE) == 0:
        return True
    err = ctypes.get_errno()
    if err in (errno.EINVAL, errno.ENOSYS, errno.EOPNOTSUPP):  # not on this system or file system
        return False
    raise OSError(err, os.strerror(err), str(b))


class _NonFinite(ValueError):
    pass


def _refuse_constant(name: str) -> Any:
    raise _NonFinite(f"{name} is not a JSON number")


def _too_deep(value: Any) -> bool:
    stack = [(value, 1)]
    while stack:
        v, depth = stack.pop()
        if isinstance(v, (dict, list)):
            if depth > JSON_DEPTH:
                return True
            stack.extend((c, depth + 1) for c in (v.values() if isinstance(v, dict) else v))
    return False


def loads(text: str, where: str, error: type[ExportError] = InputError) -> Any:
    """Parse strict JSON (no NaN or Infinity, at most `JSON_DEPTH` deep); errors name ``where``."""
    too_deep = f"{where}: not valid JSON (nested deeper than {JSON_DEPTH} arrays or objects)"
    try:
        value = json.loads(text, parse_constant=_refuse_constant)
    except json.JSONDecodeError as e:
        raise error(f"{where}: not valid JSON ({e})") from None
    except RecursionError:
        raise error(too_deep) from None
    except ValueError as e:  # a refused constant, an integer of more than 4300 digits
        raise error(f"{where}: not valid JSON ({one_line(e, 200)})") from None
    if _too_deep(value):
        raise error(too_deep)
    return value


def read_json(path: Path, limit: int, error: type[ExportError] = InputError) -> Any:
    """The strict JSON value of a regular UTF-8 file of at most ``limit`` bytes."""
    return loads(read_text(path, limit, error), str(path), error)


def read_lines(path: Path, limit: int, line_limit: int, error: type[ExportError] = InputError) -> list[tuple[int, str]]:
    """(line number, text) of every line of a UTF-8 file of at most ``limit`` bytes,
    each at most ``line_limit`` bytes."""
    out = []
    for n, line in enumerate(read_bytes(path, limit, error).split(b"\n"), 1):
        if len(line) > line_limit:
            raise error(f"{path}:{n}: a line of {len(line)} bytes, more than the {line_limit} bytes a line may have")
        try:
            out.append((n, line.decode("utf-8")))
        except UnicodeDecodeError as e:
            raise error(f"{path}:{n}: not UTF-8 text (byte {e.start})") from None
    return out
