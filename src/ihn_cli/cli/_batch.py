"""``ihn align --batch``: read pair lines, align them in chunks, one NDJSON record per line.

No line can stop the batch: a line that is not UTF-8, holds a NUL byte, is longer than
:data:`MAX_LINE_BYTES` (never held nor echoed whole), names a missing or unreadable image, or
fails in the network gets an ``"error"`` record with its 1-based line number, and the batch goes
on. Images are read with their long side at most ``--max-side``, and a
chunk is sent through the network once it holds ``batch_size`` pairs, or :data:`CHUNK_BYTES` of
pixels, or when a slow input (a pipe) has been quiet for :data:`IDLE_FLUSH_S`.
"""

from __future__ import annotations

import os
import select
import stat
import sys
from typing import Iterator

from .. import textfiles
from ..errors import IHNError, InputError
from ._options import check_image_output, echo_json
from ._progress import progress

__all__ = ["BATCH_LINE", "MAX_LINE_BYTES", "CHUNK_BYTES", "IDLE_FLUSH_S", "IDLE", "run_batch", "run_chunks", "chunks",
           "open_batch", "read_lines", "parse_line", "load_entry", "chunk_records", "emit"]

#: One line of a batch file.
BATCH_LINE = "SOURCE<TAB>TARGET[<TAB>OUTPUT]"
#: The longest line taken (three paths of PATH_MAX bytes fit); a longer one is an error record.
MAX_LINE_BYTES = 16384
#: The decoded pixels one chunk may hold before it goes through the network, whatever its pair count.
CHUNK_BYTES = 256 << 20
#: After this long without input from a pipe or terminal, the pairs read so far are answered.
IDLE_FLUSH_S = 0.25
# What read_lines yields when a pipe has been idle for IDLE_FLUSH_S.
IDLE = None
_BLOCK = 1 << 16


def run_batch(batch: str, aligner, batch_size: int, align_kw: dict, min_confidence) -> tuple[int, int, dict]:
    """Run a whole batch from ``batch`` (a path, or ``-`` for stdin); returns ``(pairs, failed,
    statuses)``, ``statuses`` the answers' ``status`` -> how many.

    ``align_kw``: ``Aligner.align``'s settings (``max_side`` among them: the images are read with
    their long side at most that). A record is exactly ``ihn align``'s for the pair plus its ``"line"``.
    """
    side = align_kw.get("max_side") or aligner.pipeline.max_side
    return run_chunks(batch, batch_size, side,
                      lambda chunks: (chunk_records(aligner, chunk, align_kw, min_confidence) for chunk in chunks))


def run_chunks(batch: str, batch_size: int, side: int | None, records_of) -> tuple[int, int, dict]:
    """Read a batch in :func:`chunks` and print the records ``records_of`` makes of them; returns
    ``(pairs, failed, statuses)`` as :func:`run_batch`.

    ``records_of(chunks)`` takes the iterator of chunks and yields each chunk's records (one a line),
    chunk after chunk in input order: here (:func:`chunk_records`) or on a cluster (:mod:`._dask`).
    """
    f = open_batch(batch)
    total = failed = 0
    statuses: dict = {}
    try:
        with progress("aligned", "pairs") as shown:
            for records in records_of(chunks(f, batch_size, side)):
                failed += emit(records, statuses)
                total += len(records)
                shown.advance(len(records))
    finally:
        if batch != "-":
            f.close()
    return total, failed, statuses


def chunks(f, batch_size: int, side: int | None) -> Iterator[list]:
    """The entries (:func:`parse_line`) of the batch stream ``f`` in chunks, in input order. A chunk
    is complete once it holds ``batch_size`` pairs to align, or :data:`CHUNK_BYTES` of pixels, or
    when a slow input (a pipe) has been quiet for :data:`IDLE_FLUSH_S`, and at the end.

    ``side``: each entry's images are read as it comes (:func:`load_entry`, long side at most
    ``side``); None: they are not read here (a Dask worker reads them).
    """
    chunk, alignable, nbytes = [], 0, 0
    for item in read_lines(f, MAX_LINE_BYTES, IDLE_FLUSH_S):
        entry = None if item is IDLE else parse_line(*item)
        if entry is not None:
            if side is not None and "error" not in entry:
                nbytes += load_entry(entry, side)
            chunk.append(entry)
            alignable += "error" not in entry
        if chunk and (item is IDLE or alignable >= batch_size or nbytes >= CHUNK_BYTES):
            yield chunk
            chunk, alignable, nbytes = [], 0, 0
    if chunk:
        yield chunk


def open_batch(batch: str):
    """The batch file as a binary stream (stdin's for ``-``). Raises InputError."""
    if batch == "-":
        return getattr(sys.stdin, "buffer", sys.stdin)
    return textfiles.open_binary(batch, "batch file")


# ----------------------------------------------------------------------------------------------
# lines


def read_lines(f, max_bytes: int, idle_s: float | None) -> Iterator:
    """The lines of the binary stream ``f`` as ``(lineno, line_bytes, length)``, 1-based, without
    the newline; ``line_bytes`` is None for a line longer than ``max_bytes`` (its bytes are
    skipped, never held). Where ``f`` is a pipe or a terminal, :data:`IDLE` is yielded each
    time it has had nothing to read for ``idle_s`` seconds (None: never).
    """
    fd, poll = _fd(f), False
    if fd is not None and idle_s is not None:
        try:
            poll = not stat.S_ISREG(os.fstat(fd).st_mode)
        except OSError:
            poll = False
    buf, pos, lineno = bytearray(), 0, 0
    skipping, skipped = False, 0
    while True:
        nl = buf.find(b"\n", pos)
        if nl >= 0:
            lineno += 1
            if skipping or nl - pos > max_bytes:
                yield lineno, None, skipped + nl - pos
                skipping, skipped = False, 0
            else:
                yield lineno, bytes(buf[pos:nl]), nl - pos
            pos = nl + 1
            continue
        del buf[:pos]
        pos = 0
        if len(buf) > max_bytes:  # drop the long line's bytes as they come
            skipping, skipped = True, skipped + len(buf)
            buf.clear()
        block = _read_block(f, fd, idle_s if poll else None)
        if block is None:
            yield IDLE
            continue
        if not block:  # end of input; a last line without newline still counts
            if buf or skipping:
                lineno += 1
                yield (lineno, None, skipped + len(buf)) if skipping else (lineno, bytes(buf), len(buf))
            return
        buf += block


def _fd(f) -> int | None:
    try:
        return f.fileno()
    except (AttributeError, OSError, ValueError):  # io.UnsupportedOperation is an OSError
        return None


def _read_block(f, fd, timeout):
    """Up to one block of bytes; b"" at the end; None when nothing came within ``timeout``."""
    if fd is None:
        return f.read(_BLOCK)
    if timeout is not None:
        try:
            ready, _, _ = select.select([fd], [], [], timeout)
        except (OSError, ValueError):  # not selectable here (e.g. a Windows pipe): just block
            ready = [fd]
        if not ready:
            return None
    return os.read(fd, _BLOCK)


def parse_line(lineno: int, raw: bytes | None, length: int) -> dict | None:
    """One batch line as ``{"line", "source", "target", "output"}`` (plus ``"error"`` when bad),
    or None for a blank or comment line."""
    if raw is None:
        return {"line": lineno, "source": None, "target": None, "output": None,
                "error": f"line is {length} bytes long, more than {MAX_LINE_BYTES}: skipped"}
    if raw.endswith(b"\r"):
        raw = raw[:-1]
    try:
        line = raw.decode("utf-8")
        bad_utf8 = None
    except UnicodeDecodeError as e:
        line = raw.decode("utf-8", errors="replace")
        bad_utf8 = f"line is not valid UTF-8 (byte 0x{raw[e.start]:02x} at byte {e.start + 1})"
    if not line.strip() or line.lstrip().startswith("#"):
        return None
    cols = line.split("\t")
    entry = {
        "line": lineno,
        "source": cols[0],
        "target": cols[1] if len(cols) > 1 else None,
        "output": (cols[2] or None) if len(cols) > 2 else None,
    }
    if bad_utf8 is not None:
        entry["error"] = bad_utf8
    elif "\0" in line:
        entry["error"] = "line holds a NUL byte"
    elif len(cols) not in (2, 3):
        entry["error"] = f"expected {BATCH_LINE}, got {len(cols)} column(s)"
    elif not entry["source"] or not entry["target"]:
        entry["error"] = "empty SOURCE or TARGET"
    elif "-" in (entry["source"], entry["target"], entry["output"]):
        entry["error"] = "'-' (stdin or stdout) cannot be used inside a batch file"
    else:
        try:
            check_image_output(entry["output"], inputs=(entry["source"], entry["target"]))
        except IHNError as e:
            entry["error"] = str(e)
    return entry


# ----------------------------------------------------------------------------------------------
# chunks


def load_entry(entry: dict, side: int) -> int:
    """Read an entry's two images with their long side at most ``side`` (or set its "error"); their bytes."""
    from ..pair import load_image

    try:
        src = load_image(entry["source"], side, what="source")
        tgt = load_image(entry["target"], side, what="target")
    except IHNError as err:
        entry["error"] = str(err)
        return 0
    entry["images"] = (src, tgt)
    return src.work.nbytes + tgt.work.nbytes


def chunk_records(aligner, chunk: list, align_kw: dict, min_confidence) -> list[dict]:
    """Align and write one chunk of entries (their images loaded by :func:`load_entry`, or an
    ``"error"``); their records, in order: a pair's record, or an error record."""
    from ..result import error_record, pair_record
    from ._outputs import check_confidence, write_outputs

    todo = [e for e in chunk if "error" not in e]
    results = []
    if todo:  # one forward pass for the chunk; a pair that fails gets its IHNError in its slot
        results = aligner.align_batch([e["images"] for e in todo], batch_size=len(todo), on_error="return",
                                      **align_kw)
    for e, result in zip(todo, results):
        src, _ = e.pop("images")
        if isinstance(result, IHNError):
            e["error"] = str(result)
            continue
        try:
            check_confidence(result, min_confidence)
            full = None if e["output"] is None else _full_image(e["source"], src)
            outputs = write_outputs(result, full, None, warped=e["output"])
        except IHNError as err:
            e["error"] = str(err)
            continue
        e["record"] = pair_record(e["source"], e["target"], result, outputs, line=e["line"])
    return [e["record"] if "record" in e else
            error_record(e["error"], line=e["line"], source=e["source"], target=e["target"]) for e in chunk]


def emit(records: list, statuses: dict) -> int:
    """Print records as NDJSON; count the answers' ``status`` in ``statuses``; return the errors."""
    failed = 0
    for rec in records:
        echo_json(rec)
        if "error" in rec:
            failed += 1
        else:
            statuses[rec["status"]] = statuses.get(rec["status"], 0) + 1
    return failed


def _full_image(path: str, img):
    """The image at its own size for writing (an :class:`ihn_cli.pair.Image`): read again where
    only its working copy was kept."""
    from ..imageio import image_size, read_image

    if img.full is not None:
        return img.full
    full = read_image(path)
    if image_size(full) != tuple(img.full_wh):  # the file changed since it was read
        raise InputError(f"'{path}' changed while the batch ran")
    return full
