"""The cumulative ACE plot (the paper's Fig. 4), drawn with OpenCV."""

from __future__ import annotations

import math
from typing import Sequence

import cv2
import numpy as np

__all__ = ["PALETTE", "render_cdf", "write_cdf_plot"]

#: Curve colours (RGB), in method order.
PALETTE = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40), (148, 103, 189), (140, 86, 75),
           (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207)]

_X_MIN, _X_MAX = 0.1, 100.0  # the plot's ACE range, px (log scale)


def render_cdf(curves: Sequence[tuple[str, Sequence[float]]], *, size=(1200, 800), title: str | None = None,
               subtitle: str | None = None, error: str = "average corner error") -> np.ndarray:
    """The cumulative distribution of ACE, one curve per method, as an image.

    Args:
        curves: ``(legend text, ACEs)`` per method; the curve at x is the fraction of pairs with
            ACE <= x. ACEs below 0.1 px count from the left edge; above 100 px the curve stays below 1.
        size: ``(w, h)`` of the image.
        title, subtitle: drawn above the plot.
        error: what the errors are, for the x axis' label.
    Returns:
        ``(h, w, 3)`` uint8 RGB, white background, drawn at twice the size and reduced (smooth edges).
    """
    ss = 2  # supersampling factor
    W, H = size[0] * ss, size[1] * ss
    img = np.full((H, W, 3), 255, np.uint8)
    font, font_bold = cv2.FONT_HERSHEY_SIMPLEX, cv2.FONT_HERSHEY_DUPLEX
    left, right, top, bottom = 105 * ss, 30 * ss, (95 if subtitle else 70) * ss, 80 * ss
    x0, x1, y0, y1 = left, W - right, top, H - bottom  # plot area; y0 is the top (fraction 1)
    lx0, lx1 = math.log10(_X_MIN), math.log10(_X_MAX)

    def px(e):
        return x0 + (math.log10(min(max(e, _X_MIN), _X_MAX)) - lx0) / (lx1 - lx0) * (x1 - x0)

    def py(f):
        return y1 - f * (y1 - y0)

    def text(s, org, scale, color=(40, 40, 40), thick=1, f=font, anchor="l"):
        (tw, th), _ = cv2.getTextSize(s, f, scale * ss, thick * ss)
        x, y = org
        if anchor == "c":
            x -= tw / 2
        elif anchor == "r":
            x -= tw
        cv2.putText(img, s, (int(round(x)), int(round(y))), f, scale * ss, color, thick * ss, cv2.LINE_AA)
        return tw, th

    # Grid: minor lines at 2..9 x 10^k, major ones at each decade and every 0.2 of the fraction.
    for k in range(int(lx0), int(lx1)):
        for m in range(2, 10):
            x = int(round(px(m * 10.0**k)))
            cv2.line(img, (x, y0), (x, y1), (238, 238, 238), ss, cv2.LINE_AA)
    for f in np.linspace(0, 1, 11):
        cv2.line(img, (x0, int(round(py(f)))), (x1, int(round(py(f)))), (238, 238, 238), ss, cv2.LINE_AA)
    for e in (0.1, 1, 10, 100):
        x = int(round(px(e)))
        cv2.line(img, (x, y0), (x, y1), (205, 205, 205), ss, cv2.LINE_AA)
        cv2.line(img, (x, y1), (x, y1 + 6 * ss), (60, 60, 60), ss, cv2.LINE_AA)
        text(f"{e:g}", (x, y1 + 28 * ss), 0.62, anchor="c")
    for f in np.linspace(0, 1, 6):
        y = int(round(py(f)))
        cv2.line(img, (x0, y), (x1, y), (205, 205, 205), ss, cv2.LINE_AA)
        cv2.line(img, (x0 - 6 * ss, y), (x0, y), (60, 60, 60), ss, cv2.LINE_AA)
        text(f"{f:.1f}", (x0 - 12 * ss, y + 7 * ss), 0.62, anchor="r")
    cv2.rectangle(img, (x0, y0), (x1, y1), (60, 60, 60), ss, cv2.LINE_AA)

    # Axis labels; the y label is drawn on its own strip and turned a quarter.
    text(f"{error} (px, log scale)", ((x0 + x1) / 2, H - 22 * ss), 0.7, anchor="c")
    label = "fraction of pairs"
    (tw, th), base = cv2.getTextSize(label, font, 0.7 * ss, ss)
    strip = np.full((th + base + 8 * ss, tw + 8 * ss, 3), 255, np.uint8)
    cv2.putText(strip, label, (4 * ss, th + 4 * ss), font, 0.7 * ss, (40, 40, 40), ss, cv2.LINE_AA)
    strip = cv2.rotate(strip, cv2.ROTATE_90_COUNTERCLOCKWISE)
    sy = (y0 + y1) // 2 - strip.shape[0] // 2
    sx = 18 * ss
    img[sy : sy + strip.shape[0], sx : sx + strip.shape[1]] = np.minimum(
        img[sy : sy + strip.shape[0], sx : sx + strip.shape[1]], strip)
    if title:
        text(title, (x0, 38 * ss), 0.85, color=(20, 20, 20), f=font_bold)
    if subtitle:
        text(subtitle, (x0, 66 * ss), 0.58, color=(90, 90, 90))

    # Curves: the empirical CDF as steps, sub-pixel precise (shift=4: coordinates in 1/16 px).
    colors = [tuple(int(c) for c in PALETTE[i % len(PALETTE)]) for i in range(len(curves))]
    drawn = []  # each curve's vertices, for placing the legend
    for (_, errs), color in zip(curves, colors):
        e = np.sort(np.asarray(errs, np.float64))
        n = len(e)
        if n == 0:
            continue
        pts = [(px(_X_MIN), py(0.0))]
        for i, v in enumerate(e):
            if v > _X_MAX:
                break
            x = px(v)
            pts += [(x, py(i / n)), (x, py((i + 1) / n))]
        pts.append((px(_X_MAX), pts[-1][1]))
        # Dense samples along the curve, so that long flat or steep runs count for the legend too.
        p = np.array(pts)
        seg = [np.linspace(a, b, max(2, int(np.abs(b - a).max() // (4 * ss)) + 1)) for a, b in zip(p[:-1], p[1:])]
        drawn.append(np.concatenate(seg))
        arr = np.round(p * 16).astype(np.int32)
        cv2.polylines(img, [arr], False, color, 3 * ss, cv2.LINE_AA, shift=4)

    # Legend inside the plot, where the fewest curve points fall: lower right first (empty for
    # accurate methods), then the other corners and middles; translucent, in case none is empty.
    if curves:
        scale = 0.6
        row = 30 * ss
        widths = [cv2.getTextSize(lbl, font, scale * ss, ss)[0][0] for lbl, _ in curves]
        bw = max(widths) + 70 * ss
        bh = row * len(curves) + 14 * ss
        pad = 14 * ss
        xs = [x1 - pad - bw, (x0 + x1 - bw) // 2, x0 + pad]
        boxes = [(x, y1 - pad - bh) for x in xs] + [(x, y0 + pad) for x in xs[::-1]]
        counts = [sum(int(np.sum((p[:, 0] >= bx) & (p[:, 0] <= bx + bw) & (p[:, 1] >= by) & (p[:, 1] <= by + bh)))
                      for p in drawn) for bx, by in boxes]
        bx0, by0 = boxes[int(np.argmin(counts))]
        bx1, by1 = bx0 + bw, by0 + bh
        region = img[by0:by1, bx0:bx1]
        region[:] = (0.2 * region + 0.8 * 255).astype(np.uint8)
        cv2.rectangle(img, (bx0, by0), (bx1, by1), (190, 190, 190), ss, cv2.LINE_AA)
        for k, ((lbl, _), color) in enumerate(zip(curves, colors)):
            cy = by0 + 7 * ss + row * k + row // 2
            cv2.line(img, (bx0 + 12 * ss, cy), (bx0 + 46 * ss, cy), color, 3 * ss, cv2.LINE_AA)
            text(lbl, (bx0 + 56 * ss, cy + 7 * ss), scale)

    return cv2.resize(img, size, interpolation=cv2.INTER_AREA)


def write_cdf_plot(path, results: Sequence[dict], *, subtitle: str | None = None, size=(1200, 800),
                   error: str = "average corner error") -> None:
    """Write the ACE plot of :func:`evaluate_methods`' results (legend: label and MACE) as an image
    file, atomically (``imageio.write_image``); ``error`` says what the errors are (the wide
    protocol's: the mean error over the overlap). Raises OutputError."""
    from ..imageio import write_image

    curves = [(f"{r['label']}  (MACE {r['mace']:.2f} px)", r["ace"]) for r in results]
    img = render_cdf(curves, size=size, title=f"Cumulative distribution of the {error}", subtitle=subtitle,
                     error=error)
    write_image(path, img)
