"""Make the example pair ``coffee_src.jpg`` / ``coffee_tgt.jpg`` and its ground truth ``coffee_gt.json``.

The target is a 320x240 crop of scikit-image's ``coffee`` photograph (public domain). The source
is a perspective view of the same scene: each source pixel shows the photograph at the point a
fixed homography sends it to. ``coffee_gt.json`` holds that ground truth in ``ihn align``'s JSON
layout, with ``homography`` = ``tgt_H_src`` (a source pixel to the target pixel it shows; pixel
centres at integer coordinates, corners TL, TR, BR, BL).

Run from the repository root:  python examples/make_example.py [PATH/TO/scikit_coffee.jpg]
"""

from __future__ import annotations

import json
import sys
from pathlib import Path

import cv2
import numpy as np

HERE = Path(__file__).resolve().parent
DEFAULT_PHOTO = HERE.parent.parent / "shared" / "photos" / "train" / "scikit_coffee.jpg"

W, H = 320, 240  # size of both example images
CROP_XY = (140, 80)  # top-left of the target crop in the 600x400 photograph
# Where the source's corners (TL, TR, BR, BL) sit in the target, in target pixels: a moderate
# perspective change, about 12% of the image size at most, well inside what IHN is trained for.
SRC_CORNERS_IN_TGT = np.array([[-28.0, 14.0], [W - 1 + 22.0, -18.0], [W - 1 + 34.0, H - 1 + 20.0], [-12.0, H - 1 - 26.0]])
JPEG_QUALITY = 90


def main(photo: Path) -> None:
    full = cv2.imread(str(photo), cv2.IMREAD_COLOR)
    if full is None:
        sys.exit(f"cannot read {photo}")
    x0, y0 = CROP_XY
    tgt = full[y0 : y0 + H, x0 : x0 + W]

    src_corners = np.array([[0, 0], [W - 1, 0], [W - 1, H - 1], [0, H - 1]], dtype=np.float64)
    tgt_H_src = cv2.getPerspectiveTransform(src_corners.astype(np.float32), SRC_CORNERS_IN_TGT.astype(np.float32))
    tgt_H_src = tgt_H_src / tgt_H_src[2, 2]
    # A crop is a pure shift in the pixel-centre frame, so full_H_src = shift(x0, y0) @ tgt_H_src;
    # sampling the full photograph there keeps the source free of the crop's black borders.
    full_H_src = np.array([[1, 0, x0], [0, 1, y0], [0, 0, 1]], dtype=np.float64) @ tgt_H_src
    src = cv2.warpPerspective(full, full_H_src, (W, H), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)

    cv2.imwrite(str(HERE / "coffee_src.jpg"), src, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    cv2.imwrite(str(HERE / "coffee_tgt.jpg"), tgt, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])

    src_H_tgt = np.linalg.inv(tgt_H_src)
    corners = cv2.perspectiveTransform(src_corners[None], tgt_H_src)[0]
    gt = {
        "source": "examples/coffee_src.jpg",
        "target": "examples/coffee_tgt.jpg",
        "source_size": [W, H],
        "target_size": [W, H],
        "homography": tgt_H_src.tolist(),
        "inverse": (src_H_tgt / src_H_tgt[2, 2]).tolist(),
        "corners": corners.tolist(),
    }
    (HERE / "coffee_gt.json").write_text(json.dumps(gt, indent=2) + "\n")


if __name__ == "__main__":
    main(Path(sys.argv[1]) if len(sys.argv) > 1 else DEFAULT_PHOTO)
