"""Every limit the tool puts on what it reads, writes and computes, in one place.

The limits protect one process from one hostile input (a decompression bomb, ``/dev/zero``, a file
padded to gigabytes, ``--iters 1000000``): each is checked before the memory or time is spent, and
each refusal names its limit in its one-line message. docs/reliability.md lists them.

This module imports nothing.
"""

from __future__ import annotations

__all__ = [
    "MAX_PIXELS",
    "MAX_OUTPUT_SIDE",
    "MAX_IMAGE_BYTES",
    "MAX_TEXT_BYTES",
    "MAX_WEIGHTS_BYTES",
    "MAX_ITERS",
    "MAX_TRAIN_ITERS",
    "RENDEZVOUS_TIMEOUT_S",
    "size_text",
]

#: Pixels of an image read (checked from its header, before decoding) and of an image written
#: (``ihn warp --size``, a matrix's ``target_size``): 100 Mpx.
MAX_PIXELS = 100_000_000

#: The longest side of an image written (OpenCV's warp takes sides below 2^15).
MAX_OUTPUT_SIDE = 32767

#: Bytes read from one image file or from standard input: 1 GiB (a 100-Mpx 16-bit RGBA image,
#: uncompressed, is 800 MB). A larger file is refused from its size, before it is read.
MAX_IMAGE_BYTES = 1 << 30

#: Bytes read from a matrix, ground-truth or list file: 64 MiB.
MAX_TEXT_BYTES = 64 << 20

#: Bytes read from a weights file, checkpoint or ONNX graph: 1 GiB (the models here are 1-30 MB).
MAX_WEIGHTS_BYTES = 1 << 30

#: Iterations per scale of one alignment (``--iters``; the paper shows IHN stable at 100).
MAX_ITERS = 1000

#: Iterations per scale in training (``ihn train --iters``): training keeps every iteration's
#: activations for the backward pass (about 5 MB per iteration and pair at 128x128).
MAX_TRAIN_ITERS = 32


#: Seconds ``ihn train`` waits for the other processes of a distributed run (WORLD_SIZE > 1) to
#: meet; then it stops with an error (WORLD_SIZE left in the environment of a single process).
RENDEZVOUS_TIMEOUT_S = 300


def size_text(n: int) -> str:
    """A byte count for a message: ``1073741824 bytes (1 GiB)``."""
    for unit, shift in (("GiB", 30), ("MiB", 20), ("KiB", 10)):
        if n >= 1 << shift:
            value = n / (1 << shift)
            return f"{n} bytes ({value:.3g} {unit})"
    return f"{n} bytes"
