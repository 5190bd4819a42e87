"""ihn-cli: image alignment with IHN, the Iterative Homography Network.

Importing this package does not import torch; the heavy modules load on first use.
"""

__version__ = "0.1.0"

__all__ = ["__version__", "Aligner"]


def __getattr__(name):
    # Lazy so that `ihn --help` and `import ihn_cli` stay fast.
    if name == "Aligner":
        from .api import Aligner

        return Aligner
    raise AttributeError(name)
