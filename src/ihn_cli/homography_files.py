"""Homography files: one reader for the matrix ``ihn warp --matrix`` takes and the ground truth
``ihn compare --gt`` reads.

Formats (chosen by the file's extension, else by its content):

* OpenCV FileStorage XML / YAML / JSON (``.xml``, ``.yml``, ``.yaml``; a JSON object whose nodes
  are ``opencv-matrix`` maps), as ``cv2.FileStorage`` writes it: the one 3x3 matrix node in it
  (an ``opencv-matrix`` or a list of 9 numbers); with several, the one named ``homography``,
  ``H``, ``tgt_H_src``, ``H1to2``, ...
* ``ihn align``'s JSON (its ``homography``, and ``source_size`` / ``target_size``), its NDJSON
  (``--batch`` / ``--sequence``: the first line), or a bare 3x3 JSON list.
* Plain text (anything else, e.g. Oxford's ``H1to2p`` or HPatches' ``H_1_2``): 9
  whitespace-separated numbers, row-major; ``#`` starts a comment.

Every format gives the matrix as ``tgt_H_src`` in the images' own pixels, as is (see
:mod:`ihn_cli.geometry`).
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np

from . import geometry as geo
from .errors import MatrixError
from .textfiles import read_text

__all__ = ["read_homography", "parse_matrix", "json_homography"]

# Node names tried first when an OpenCV FileStorage file holds several 3x3 matrices.
_GT_NODE_NAMES = ("homography", "h", "tgt_h_src", "h1to2", "h12", "h_1_2")
_FILESTORAGE_EXTS = (".xml", ".yml", ".yaml")
_JSON_EXTS = (".json", ".ndjson", ".jsonl")


def read_homography(path) -> np.ndarray:
    """Read a ground-truth homography file (any format of this module).

    Returns:
        ``(3, 3)`` float64, normalised to ``H[2, 2] = 1`` when that entry is not 0.
    Raises:
        InputError: the file is missing or unreadable. MatrixError: it holds no usable matrix.
    """
    p = Path(path)
    H, _ = parse_matrix(read_text(p, "ground-truth file"), str(p), suffix=p.suffix, what="ground truth")
    return geo.normalize(H) if H[2, 2] != 0 else H


def parse_matrix(text: str, name: str = "<stdin>", *, suffix: str = "", what: str = "matrix") -> tuple[np.ndarray, dict]:
    """Parse a homography from a file's text, in any format of this module.

    Args:
        text: the file's contents.
        name: how to name the file in messages (its path, or '<stdin>').
        suffix: the file's extension (``".xml"``, ...), which picks the format; ``""`` = by content.
        what: what the file is, for messages (``"matrix"``, ``"ground truth"``).
    Returns:
        ``(H, sizes)``: ``H`` a ``(3, 3)`` float64 array (finite, not singular, as written: not
        normalised), and ``sizes`` ``{"source_size": (w, h), "target_size": (w, h)}`` with the
        entries the file had (only ``ihn align``'s JSON has them).
    Raises:
        MatrixError: empty, unparsable, no homography in it, not 3x3 numbers, non-finite, or singular.
    """
    from .render import check_homography

    where = f"{what} '{name}'"
    text = text.lstrip("\ufeff").strip()  # a byte-order mark, as some editors write
    if not text:
        raise MatrixError(f"{where} is empty")
    ext = suffix.lower()
    head = text[:16]
    sizes = {}
    if ext in _FILESTORAGE_EXTS or head.startswith(("<?xml", "%YAML", "<opencv_storage")):
        H = _read_filestorage(text, where)
    elif ext in _JSON_EXTS or head.startswith(("{", "[")):
        H, sizes = _read_json(text, where)
    else:
        H = _read_plain(text, where)
    try:
        return check_homography(H), sizes
    except OverflowError:  # an integer too large for a float
        raise MatrixError(f"{where}: homography has non-finite entries") from None
    except MatrixError as e:
        raise MatrixError(f"{where}: {e.message}") from None


def _read_filestorage(text: str, where: str) -> np.ndarray:
    from .decoding import _quiet_cv2

    invalid = f"{where} is not a valid OpenCV FileStorage XML/YAML/JSON file"
    with _quiet_cv2():
        try:
            fs = cv2.FileStorage(text, cv2.FILE_STORAGE_READ | cv2.FILE_STORAGE_MEMORY)
        except Exception:  # cv2.error, or SystemError wrapping it for a parse failure
            raise MatrixError(invalid) from None
    try:
        if not fs.isOpened():
            raise MatrixError(invalid)
        found = {}
        try:
            root = fs.root()
            for key in root.keys() if root.isMap() else []:  # an empty or scalar file has no keys
                m = _node_matrix(fs.getNode(key))
                if m is not None and m.shape == (3, 3):
                    found[key] = m
        except cv2.error:
            raise MatrixError(invalid) from None
    finally:
        fs.release()
    if not found:
        raise MatrixError(f"{where} has no 3x3 matrix")
    if len(found) == 1:
        return next(iter(found.values()))
    for want in _GT_NODE_NAMES:
        for key, m in found.items():
            if key.lower() == want:
                return m
    raise MatrixError(f"{where} has several 3x3 matrices ({', '.join(found)}); name the homography 'H'")


def _node_matrix(node) -> np.ndarray | None:
    """A FileNode as a ``(3, 3)`` float64 array: an ``opencv-matrix`` map of 3 rows, 3 columns and 9
    numbers, or a sequence of 9 numbers; else None.

    The map's entries are read one by one here, never through OpenCV's ``FileNode.mat()``: on a
    map whose entries disagree (no ``cols``, say) that corrupts the process's heap (an abort).
    """
    try:
        if node.isMap():
            rows, cols, dt, data = (node.getNode(k) for k in ("rows", "cols", "dt", "data"))
            if not (rows.isInt() and cols.isInt() and int(rows.real()) == 3 and int(cols.real()) == 3):
                return None
            if not (dt.isString() and dt.string() in ("d", "f", "i")):
                return None  # one channel of float64, float32 or int32
            node = data
        if node.isSeq() and node.size() == 9:
            vals = [node.at(i) for i in range(9)]
            if all(v.isReal() or v.isInt() for v in vals):
                return np.array([v.real() for v in vals], np.float64).reshape(3, 3)
    except cv2.error:
        return None
    return None


def _read_json(text: str, where: str) -> tuple[list, dict]:
    """A JSON file: whole, else its first line (NDJSON); an OpenCV FileStorage JSON object goes there."""
    try:
        try:
            obj = json.loads(text)
        except ValueError:
            try:
                obj = json.loads(text.splitlines()[0])
            except ValueError as e:
                raise MatrixError(f"{where} is not JSON: {e}") from None
    except RecursionError:  # e.g. [[[[...]]]] 100000 deep
        raise MatrixError(f"{where} is not a 3x3 matrix: its JSON is nested too deeply") from None
    if isinstance(obj, dict) and "homography" not in obj and any(
        isinstance(v, dict) and v.get("type_id") == "opencv-matrix" for v in obj.values()
    ):
        return _read_filestorage(text, where), {}
    return json_homography(obj, where)


def json_homography(obj, where: str) -> tuple[list, dict]:
    """The homography in a parsed JSON value: ``ihn align``'s object (its ``"homography"``, and
    ``"source_size"`` / ``"target_size"`` when present) or a bare list of lists.

    Args:
        obj: the parsed JSON value; where: how to name it in messages.
    Returns:
        ``(rows, sizes)``: the matrix as a list of lists of numbers (its shape and values not yet
        checked: see :func:`ihn_cli.render.check_homography`), and ``{"source_size": (w, h),
        "target_size": (w, h)}`` with the entries the object had.
    Raises:
        MatrixError: a failed alignment's record, no "homography", not numbers, a bad size.
    """
    sizes = {}
    if isinstance(obj, dict):
        if "homography" not in obj:
            if "error" in obj:
                raise MatrixError(f"{where} is a failed alignment: {obj['error']}")
            raise MatrixError(f"{where} has no \"homography\" field")
        for key in ("source_size", "target_size"):
            if key in obj:
                sizes[key] = _size(obj[key], f"{where}: {key}")
        obj = obj["homography"]
    # Numbers only: np.asarray would also take strings such as "1".
    if not (isinstance(obj, list) and all(isinstance(row, list) for row in obj)) or not all(
        _is_number(v) for row in obj for v in row
    ):
        raise MatrixError(f"{where} is not a 3x3 list of numbers")
    return obj, sizes


def _is_number(v) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _size(value, where: str):
    """A JSON ``[width, height]`` as ``(w, h)``; MatrixError for anything else, a size
    :func:`ihn_cli.render.size_problem` refuses included (the limits on an image written)."""
    from .render import size_problem

    if not (isinstance(value, list) and len(value) == 2
            and all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise MatrixError(f"{where} must be [width, height] in pixels")
    problem = size_problem(*value)
    if problem:
        raise MatrixError(f"{where} {value[0]}x{value[1]}: {problem}")
    return tuple(value)


def _read_plain(text: str, where: str) -> np.ndarray:
    tokens = [t for line in text.splitlines() for t in line.split("#", 1)[0].split()]
    if len(tokens) != 9:
        raise MatrixError(f"{where} must hold 9 numbers (a 3x3 matrix), found {len(tokens)} values")
    try:
        return np.array([float(t) for t in tokens], np.float64).reshape(3, 3)
    except ValueError:
        raise MatrixError(f"{where} holds something that is not a number") from None
