"""Render docs/overlay.png for the README: source | target | overlay of the aligned pair | the same 10 px off.

    ihn align examples/coffee_src.jpg examples/coffee_tgt.jpg > /tmp/example.json
    python scripts/readme_figure.py /tmp/example.json docs/overlay.png
"""

import json
import sys

import cv2
import numpy as np

from ihn_cli.imageio import read_image, to_uint8_rgb, write_image
from ihn_cli.render import render_overlay

# The last panel moves the estimate this far to the right, to show what a misalignment looks like.
OFF_PX = 10.0


def label(img: np.ndarray, text: str) -> np.ndarray:
    out = img.copy()
    cv2.rectangle(out, (0, 0), (len(text) * 11 + 10, 26), (0, 0, 0), -1)
    cv2.putText(out, text, (5, 19), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (255, 255, 255), 1, cv2.LINE_AA)
    return out


def main(record_path: str, out_path: str) -> None:
    rec = json.loads(open(record_path).read())
    src = to_uint8_rgb(read_image(rec["source"]))
    tgt = to_uint8_rgb(read_image(rec["target"]))
    tgt_H_src = np.array(rec["homography"])
    shift = np.array([[1.0, 0.0, OFF_PX], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])
    aligned = render_overlay(src, tgt, tgt_H_src)
    off = render_overlay(src, tgt, shift @ tgt_H_src)
    gap = np.full((tgt.shape[0], 8, 3), 255, np.uint8)
    panel = np.hstack([label(src, "source"), gap, label(tgt, "target"), gap,
                       label(aligned, "--overlay: aligned"), gap, label(off, f"{OFF_PX:.0f} px off")])
    write_image(out_path, panel)


if __name__ == "__main__":
    main(sys.argv[1], sys.argv[2])
