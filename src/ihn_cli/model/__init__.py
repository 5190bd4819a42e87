"""The IHN network: named presets and a builder."""

from __future__ import annotations

from .ihn import IHN

__all__ = ["IHN", "PRESETS", "build_model", "CONFIG_KEYS", "LATER_KEYS"]

_BASE = {"dim": 256, "n1": 128, "n2": 80, "radius": 4, "iters": 6, "image_size": 128, "band2": 0}

# The paper's four variants: 1-/2-scale, static (GMA) or moving-objects (GMA-mov).
PRESETS = {
    "ihn-1s": {**_BASE, "scales": 1, "mov": False},
    # 2-scale: the 1/2-scale correlation in a +-16 px band (see model.corr.BandCorrVolume).
    "ihn-2s": {**_BASE, "scales": 2, "mov": False, "band2": 16},
    "ihn-mov-1s": {**_BASE, "scales": 1, "mov": True},
    "ihn-mov-2s": {**_BASE, "scales": 2, "mov": True, "band2": 16},
}

CONFIG_KEYS = frozenset(PRESETS["ihn-1s"])

# Keys added after weights were first written, with the value that files without them were built with.
LATER_KEYS = {"band2": 0}


def build_model(config: dict) -> IHN:
    """A randomly initialised :class:`IHN` from a config dict (see ``PRESETS``); unknown keys are refused."""
    unknown = set(config) - CONFIG_KEYS
    if unknown:
        raise ValueError(f"unknown config keys: {sorted(unknown)}")
    return IHN(**config)
