"""IHN: the iterative homography estimator and the 1-/2-scale wiring (paper Sec. 3.3, 3.4).

Each iteration k: project the source feature grid ``X`` with ``H^k`` to ``X'^k`` (coordinate
projector), take the homography flow ``F^k = X'^k - X``, sample the correlation windows around
``X'^k`` (correlation updater), and let the GMA predict ``dD^k``; ``D^{k+1} = D^k + dD^k`` and
``H^{k+1}`` follows by DLT. ``D^0 = 0`` (identity).

The 2-scale model warps the target image by the first scale's ``H_1``, estimates the residual
``H_2`` on 1/2-resolution features, and answers ``H = H_1 @ H_2``.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import nn

from .. import geometry as geo
from .corr import BandCorrVolume, CorrVolume
from .encoder import Encoder
from .gma import GMA, GMAMov


def _no_autocast(device_type: str):
    # Coordinates and DLT need fp32: bf16 has ~3 significant digits, i.e. ~0.5 px at x = 127.
    return torch.autocast(device_type=device_type, enabled=False)


def feature_grid(h: int, w: int, device) -> torch.Tensor:
    """``(1, h*w, 2)`` feature-pixel coordinates (x, y), row-major."""
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    return torch.stack([xs, ys], dim=-1).view(1, h * w, 2).float()


class Estimator(nn.Module):
    """The iterative homography estimator at one feature resolution (``stride`` image px per feature px)."""

    def __init__(self, width: int, radius: int, mov: bool, size: int, stride: int, band: int = 0):
        super().__init__()
        self.radius, self.size, self.stride, self.band = radius, size, stride, band
        cin = 2 * (2 * radius + 1) ** 2 + 2  # two correlation windows + homography flow
        self.gma = (GMAMov if mov else GMA)(cin, width, size)

    def volume(self, feat_s, feat_t):
        """The correlation volume this estimator looks up: all pairs, or the band (``band`` > 0)."""
        if self.band:
            return BandCorrVolume(feat_s, feat_t, self.radius, margin=self.band)
        return CorrVolume(feat_s, feat_t, self.radius)

    def forward(self, feat_s, feat_t, iters: int, image_size: int):
        """Returns (list of ``(B, 4, 2)`` displacements in image pixels, one per iteration; last mask or None)."""
        B, _, h, w = feat_s.shape
        dev = feat_s.device
        corr = self.volume(feat_s, feat_t)
        grid = feature_grid(h, w, dev).expand(B, -1, -1)  # X, feature px
        s = float(self.stride)
        grid_img = grid * s + (s - 1) / 2  # the same points in image px (pixel-centre frame)
        disp = torch.zeros(B, 4, 2, device=dev)
        disps, mask = [], None
        dtype = self.gma.head.weight.dtype  # bf16 for a model cast with .bfloat16() (inference)
        ch = 2 * (2 * self.radius + 1) ** 2
        exporting = torch.compiler.is_exporting()
        for _ in range(iters):
            disp = disp.detach()  # as in RAFT: each iteration learns its own step
            with _no_autocast(dev.type):
                H = geo.disp_to_H(disp, image_size, image_size)
                proj = (geo.project(H, grid_img) - (s - 1) / 2) / s  # X', feature px
                flow = (proj - grid).view(B, h, w, 2)  # homography flow
                coords = proj.transpose(1, 2).reshape(B, 2, h, w)
                if exporting:  # an ONNX graph: concatenated, no in-place writes (they become ScatterND)
                    flow_chw = coords - grid[:1].transpose(1, 2).reshape(1, 2, h, w)  # channels first as it is
                    x = torch.cat([corr.lookup(coords), flow_chw], dim=1)
                else:
                    # The GMA's input, (B, h, w, windows + flow), filled in place: no concatenation copy.
                    x = torch.empty(B, h, w, ch + 2, device=dev, dtype=dtype)
                    x[..., ch:] = flow
                    corr.lookup(coords, out=x)
                    x = x.permute(0, 3, 1, 2)  # channels-last view
            delta, mask = self.gma(x)
            disp = disp + delta.float()
            disps.append(disp)
        return disps, mask


def warp_by_H(img: torch.Tensor, tgt_H_src: torch.Tensor) -> torch.Tensor:
    """Resample ``img`` (B, C, S, S) so that pixel x of the result shows ``img`` at ``H x``."""
    B, _, h, w = img.shape
    grid = feature_grid(h, w, img.device).expand(B, -1, -1)
    pts = geo.project(tgt_H_src.float(), grid)
    gx = 2 * pts[..., 0] / (w - 1) - 1
    gy = 2 * pts[..., 1] / (h - 1) - 1
    g = torch.stack([gx, gy], dim=-1).view(B, h, w, 2)
    return F.grid_sample(img, g, mode="bilinear", padding_mode="zeros", align_corners=True)


class IHN(nn.Module):
    """The iterative homography network.

    ``forward(src, tgt)`` with ``(B, 3, S, S)`` RGB in [0, 1] (S = ``image_size``, 128) returns a dict:
    ``H`` ``(B, 3, 3)`` tgt_H_src in the S x S frame, ``disp`` ``(B, 4, 2)``, ``disps`` the list of every
    iteration's displacement (scale 1, then scale 2 composed with H_1), ``scale_iters`` how many of
    ``disps`` each scale produced, and ``mask`` (the last run scale's inlier mask, -mov only, else None).
    """

    def __init__(self, scales: int = 1, mov: bool = False, dim: int = 256, n1: int = 128, n2: int = 80,
                 radius: int = 4, iters: int = 6, image_size: int = 128, band2: int = 0):
        super().__init__()
        if scales not in (1, 2):
            raise ValueError("scales must be 1 or 2")
        self.scales, self.iters, self.image_size = scales, iters, image_size
        self.encoder = Encoder(dim, half=scales == 2)
        self.est1 = Estimator(n1, radius, mov, image_size // 4, stride=4)
        # band2 > 0: the 1/2 scale correlates only target positions within band2 feature px of the
        # source (its residual after H_1 is small); 0: all pairs, as in the paper.
        self.est2 = Estimator(n2, radius, mov, image_size // 2, stride=2, band=band2) if scales == 2 else None
        # Channels-last convolutions and pools are several times faster on CPUs (oneDNN).
        self.to(memory_format=torch.channels_last)

    def forward(self, src: torch.Tensor, tgt: torch.Tensor, iters: int | None = None, scales: int | None = None,
                h1_jitter: float = 0.0):
        """``h1_jitter`` (training only, 2 scales): move the corners of the scale-1 estimate that scale 2
        starts from by up to this many px, so that scale 2 learns from residuals of that size; a
        warm-started scale 1 leaves it ~0.4 px to learn from otherwise. Each pair draws its own bound
        in [0, h1_jitter] and then each corner and axis uniformly within it, so that sub-px residuals
        (those it meets in use) are as common as px-sized ones."""
        iters = iters or self.iters
        scales = min(scales or self.scales, self.scales)
        S = self.image_size
        two = scales == 2
        B = src.shape[0]
        # One encoder pass over both images (normalisation is per image, so this equals two passes).
        dtype = self.encoder.proj_q.weight.dtype  # fp32, or bf16 for a model cast with .bfloat16()
        pair = torch.cat([src, tgt]).to(dtype).contiguous(memory_format=torch.channels_last)
        fq, fh = self.encoder(pair, half=two)
        fq_s, fq_t = fq[:B], fq[B:]
        fh_s = fh[:B] if two else None
        disps, mask = self.est1(fq_s, fq_t, iters, S)
        scale_iters = [len(disps)]
        with _no_autocast(src.device.type):
            H = geo.disp_to_H(disps[-1], S, S)
        if two:
            H1 = H.detach()
            if h1_jitter > 0 and self.training:
                with _no_autocast(src.device.type):
                    d1 = disps[-1].detach()
                    bound = torch.rand(B, 1, 1, device=d1.device) * h1_jitter
                    H1 = geo.disp_to_H(d1 + (torch.rand_like(d1) * 2 - 1) * bound, S, S)
            with _no_autocast(src.device.type):
                tgt_w = warp_by_H(tgt.float(), H1)
            tgt_w = tgt_w.to(dtype).contiguous(memory_format=torch.channels_last)
            _, fh_t = self.encoder(tgt_w, quarter=False, half=True)
            res, mask = self.est2(fh_s, fh_t, iters, S)
            with _no_autocast(src.device.type):
                composed = [geo.H_to_disp(geo.compose(H1, geo.disp_to_H(d, S, S)), S, S) for d in res]
                H = geo.compose(H1, geo.disp_to_H(res[-1], S, S))
            disps = disps + composed
            scale_iters.append(len(composed))
        return {"H": H, "disp": disps[-1], "disps": disps, "scale_iters": scale_iters, "mask": mask}
