"""Process-level tuning for CPU inference and training.

:func:`keep_freed_memory`: glibc serves allocations above its mmap threshold (a few MB after warm-up) with fresh ``mmap``
pages and returns them on free, so every forward pass page-faults its correlation volume and
feature maps in again. Keeping freed memory in the heap avoids that (docs/benchmarks.md). The cost is that
the process keeps its peak memory until it exits, which suits a command-line run.

:func:`gc_paused`: the imports and the model's loading create tens of thousands of objects that
live as long as the process, and the cyclic garbage collector passes over them again and again,
freeing nothing; a single pair's start-up runs without it, and what it made is left out of the
later collections (``gc.freeze``).

:func:`single_threaded_numpy_blas`: numpy's matrix products here are small (3 x 3 homographies,
8 x 8 normal equations, points times a 3 x 3 matrix), too small for a BLAS thread pool to speed
up, while OpenBLAS's idle workers busy-wait after loading and after each call, on the cores the
network's and OpenCV's threads need (docs/benchmarks.md).

:func:`on_thread`: work that spends its time in C code that releases the GIL (hashing a file,
decoding an image) started on a thread, while the caller does work that holds it (imports,
onnxruntime's start).
"""

from __future__ import annotations

import contextlib
import ctypes
import gc
import os
import sys

_M_TRIM_THRESHOLD, _M_MMAP_THRESHOLD = -1, -3
_done = False


def keep_freed_memory(limit_bytes: int = 256 << 20) -> bool:
    """Ask glibc to serve allocations up to ``limit_bytes`` from the heap and not to trim it.

    Returns True when applied (Linux with glibc), False elsewhere (nothing changes there).
    Idempotent; affects the whole process, so the library leaves it to the caller (the CLI does it).
    """
    global _done
    if _done:
        return True
    if not sys.platform.startswith("linux"):
        return False
    try:
        # The symbols already loaded into the process (libc's among them): find_library would run
        # ldconfig in a subprocess at every start.
        mallopt = ctypes.CDLL(None).mallopt
    except (OSError, AttributeError):  # musl and others have no mallopt
        return False
    ok = mallopt(_M_MMAP_THRESHOLD, int(limit_bytes)) == 1 and mallopt(_M_TRIM_THRESHOLD, int(limit_bytes)) == 1
    _done = ok
    return ok


def single_threaded_numpy_blas() -> bool:
    """Ask numpy's BLAS for one thread (``OPENBLAS_NUM_THREADS=1``), unless the variable is set.

    OpenBLAS reads it when numpy loads it: returns False where numpy was already imported (then
    nothing changes in this process). Affects the whole process and its children, so the library
    leaves it to the caller (the CLI does it).
    """
    os.environ.setdefault("OPENBLAS_NUM_THREADS", "1")
    return "numpy" not in sys.modules


def on_thread(f, *args):
    """``f(*args)`` started on a thread; returns a function that waits for it and gives its value
    (or raises its exception, any kind, in the caller's thread)."""
    import threading

    out = {}

    def work():
        try:
            out["value"] = f(*args)
        except BaseException as e:  # handed to the caller
            out["error"] = e

    thread = threading.Thread(target=work, daemon=True)
    thread.start()

    def result():
        thread.join()
        if "error" in out:
            raise out["error"]
        return out["value"]

    return result


@contextlib.contextmanager
def gc_paused():
    """No cyclic garbage collection inside the block (reference counting still frees as usual);
    afterwards the objects alive are frozen (``gc.freeze``: the collector never examines them
    again) and the collector is back as it was."""
    was = gc.isenabled()
    gc.disable()
    try:
        yield
    finally:
        gc.freeze()
        if was:
            gc.enable()
