"""Opening the input files the tool reads: a batch list, a matrix, a ground-truth homography or
list, and (through :func:`read_limited`) images, weights and graphs. One mapping from the system's
refusal to a one-line typed error, so that every such file fails the same way; and every read is
bounded: only regular files are read (a FIFO or a device would block or never end) and never more
than a limit of :mod:`ihn_cli.limits` bytes.
"""

from __future__ import annotations

import errno
import os
import stat
import sys
from pathlib import Path
from typing import BinaryIO

from .errors import InputError, one_line
from .limits import MAX_TEXT_BYTES, size_text

__all__ = ["read_text", "read_stdin_text", "open_binary", "read_limited", "read_stdin_limited", "file_kind"]

_CHUNK = 1 << 20


def read_text(path, what: str, *, limit: int = MAX_TEXT_BYTES, stdin_ok: bool = False) -> str:
    """The whole file as UTF-8 text (a leading byte-order mark dropped).

    Args:
        path: the file.
        what: what the file is, for the message ("matrix file", "ground-truth list", ...).
        limit: the most bytes read (:data:`~ihn_cli.limits.MAX_TEXT_BYTES`).
        stdin_ok: the option also takes ``-`` (standard input): say so when refusing a FIFO.
    Raises:
        InputError: ``{what} not found: 'PATH'``, ``{what} 'PATH' is a directory``, or
        ``cannot read {what} 'PATH': WHY`` (permissions, not UTF-8, a NUL byte in the name, not a
        regular file, more than ``limit`` bytes, ...).
    """
    p = Path(path)
    try:
        data = read_limited(p, f"{what} '{p}'", limit, stdin_ok=stdin_ok)
    except _Missing:
        raise InputError(f"{what} not found: '{p}'") from None
    except _Directory:
        raise InputError(f"{what} '{p}' is a directory") from None
    return _decode(data, f"{what} '{p}'")


def read_stdin_text(what: str, *, limit: int = MAX_TEXT_BYTES) -> str:
    """Standard input as UTF-8 text, at most ``limit`` bytes; raises InputError as :func:`read_text`."""
    return _decode(read_stdin_limited(what, limit), what)


def _decode(data: bytes, label: str) -> str:
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise InputError(f"cannot read {label}: not UTF-8 text (byte {e.start})") from None


def open_binary(path, what: str) -> BinaryIO:
    """The file opened for reading bytes (a pipe is fine: it is read as a stream); raises
    InputError as :func:`read_text` does."""
    p = Path(path)
    try:
        return open(p, "rb")
    except (OSError, ValueError) as e:
        raise _refusal(e, what, p) from None


def _refusal(e: Exception, what: str, p: Path) -> InputError:
    if isinstance(e, FileNotFoundError):
        return InputError(f"{what} not found: '{p}'")
    if isinstance(e, IsADirectoryError):
        return InputError(f"{what} '{p}' is a directory")
    why = getattr(e, "strerror", None) or str(e)
    return InputError(f"cannot read {what} '{p}': {why}")


# ----------------------------------------------------------------------------------------------
# bounded reading


class _Missing(Exception):
    pass


class _Directory(Exception):
    pass


def file_kind(mode: int) -> str:
    """What a ``st_mode`` that is not a regular file is, for a message: ``a FIFO (named pipe)``, ..."""
    if stat.S_ISDIR(mode):
        return "a directory"
    if stat.S_ISFIFO(mode):
        return "a FIFO (named pipe)"
    if stat.S_ISCHR(mode):
        return "a character device"
    if stat.S_ISBLK(mode):
        return "a block device"
    if stat.S_ISSOCK(mode):
        return "a socket"
    return "not a regular file"


def read_limited(path, label: str, limit: int, error: type = InputError, *, missing=None, directory=None,
                 stdin_ok: bool = False) -> bytes:
    """The bytes of the regular file ``path``, at most ``limit`` of them.

    The file is opened without blocking (a FIFO with no writer would block the open for ever),
    then refused unless it is a regular file, or when its size is over ``limit``; it is read in
    1 MiB blocks and refused as soon as more than ``limit`` bytes came (a file that grows).

    Args:
        path: the file. label: how messages name it (``"'a.png'"``, ``"matrix file 'H.json'"``).
        limit: the most bytes read. error: the error class raised (:class:`InputError`, or
            :class:`~ihn_cli.errors.WeightsError` for weights).
        missing, directory: the message for a file that is not there / a directory; None: raise
            the private markers :func:`read_text` maps to its own messages.
        stdin_ok: the caller also reads ``-`` (standard input): the refusal of a FIFO says so.
    Raises:
        ``error``: ``cannot read LABEL: WHY`` (permission denied, a FIFO (named pipe), a
        character device, ..., ``N bytes, more than the limit of L bytes``, a system error).
    """
    p = Path(os.fspath(path))
    try:
        fd = os.open(p, os.O_RDONLY | getattr(os, "O_NONBLOCK", 0) | getattr(os, "O_CLOEXEC", 0))
    except (FileNotFoundError, NotADirectoryError):
        if missing is None:
            raise _Missing() from None
        raise error(missing) from None
    except IsADirectoryError:
        if directory is None:
            raise _Directory() from None
        raise error(directory) from None
    except ValueError:  # an embedded NUL byte
        raise error(f"cannot read {label}: the name holds a NUL byte") from None
    except OSError as e:
        raise error(f"cannot read {label}: {_why(e)}") from None
    try:
        st = os.fstat(fd)
        if stat.S_ISDIR(st.st_mode):
            if directory is None:
                raise _Directory()
            raise error(directory)
        if not stat.S_ISREG(st.st_mode):
            raise error(f"cannot read {label}: it is {file_kind(st.st_mode)}, not a regular file",
                        hint="to read a stream, give '-' and pipe it to standard input" if stdin_ok else None)
        if st.st_size > limit:
            raise error(f"cannot read {label}: {size_text(st.st_size)}, more than the limit of {size_text(limit)}")
        return _read_all(lambda n: os.read(fd, n), label, limit, error, st.st_size)
    except OSError as e:
        raise error(f"cannot read {label}: {_why(e)}") from None
    finally:
        os.close(fd)


def read_stdin_limited(label: str, limit: int, error: type = InputError) -> bytes:
    """Standard input's bytes, at most ``limit`` of them (else ``error``: more than the limit)."""
    stream = getattr(sys.stdin, "buffer", None)
    if stream is None:
        raise error(f"cannot read {label}: standard input is closed")
    try:
        return _read_all(stream.read, label, limit, error, 0)
    except (OSError, ValueError) as e:
        raise error(f"cannot read {label}: {one_line(e)}") from None


def _read_all(read, label: str, limit: int, error: type, expected: int) -> bytes:
    """Call ``read(n)`` until it gives b"": one read of ``expected + 1`` bytes for a regular file of
    that size, 1 MiB blocks otherwise; ``error`` as soon as more than ``limit`` bytes came."""
    parts, total = [], 0
    size = min(expected + 1, limit + 1) if expected else _CHUNK
    while True:
        block = read(min(size, limit + 1 - total))
        if not block:
            break
        parts.append(block)
        total += len(block)
        if total > limit:
            raise error(f"cannot read {label}: more than the limit of {size_text(limit)}")
        size = _CHUNK
    return parts[0] if len(parts) == 1 else b"".join(parts)


def _why(e: OSError) -> str:
    if e.errno == errno.ELOOP:
        return "too many levels of symbolic links (a symlink loop)"
    if e.errno == errno.ENAMETOOLONG:
        return "file name too long"
    if e.errno == errno.ENXIO:
        return "it is a socket or device, not a regular file"
    if isinstance(e, PermissionError):
        return "permission denied"
    return e.strerror or one_line(e)
