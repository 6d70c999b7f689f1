"""RatSLAM back end: pose cells (Taichi or NumPy), view cells, experience map, and the per-step loop.

Taichi is imported only when a Taichi pose-cell network is made (`brainslam_ti.slam._taichi`); the loop
(`RatSLAM`, `SlamResult`) only when first used, so that reading the modes (`PRESETS`) stays cheap.
"""

from .config import PRESETS, RatSLAMConfig

__all__ = ["PRESETS", "RatSLAM", "RatSLAMConfig", "SlamResult"]


def __getattr__(name: str):
    if name in ("RatSLAM", "SlamResult"):
        from . import ratslam

        return getattr(ratslam, name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
