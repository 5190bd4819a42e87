"""Planar mosaics from overlapping images: :func:`plan` places them, :func:`render` blends them.

>>> from ihn_cli import Aligner
>>> from ihn_cli.stitch import plan, render
>>> m = plan(Aligner.from_pretrained("ihn-1s"), ["a.jpg", "b.jpg", "c.jpg"])
>>> m.images[0].mosaic_H      # (3, 3): image 0's pixels -> the mosaic's
>>> mosaic = render(m)        # (H, W, 3) uint8 RGB

Modules: :mod:`.overlap` (which images overlap), :mod:`.adjust` (the global adjustment),
:mod:`.composite` (exposure, seams, blending), :mod:`.mosaic` (the steps in order).
"""

from .mosaic import ImageRecord, Mosaic, plan, render

__all__ = ["ImageRecord", "Mosaic", "plan", "render"]
