"""RatSLAM back end: pose cells (Taichi or NumPy), view cells, experience map, and the per-step loop.

Taichi is imported only when a Taichi pose-cell network is made (`brainslam_ti.slam._taichi`).
"""

from .config import PRESETS, RatSLAMConfig
from .ratslam import RatSLAM, SlamResult

__all__ = ["PRESETS", "RatSLAM", "RatSLAMConfig", "SlamResult"]
