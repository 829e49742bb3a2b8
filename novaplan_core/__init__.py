"""NovaPlan core: closed-loop video-language planning, grounding and execution.

The core is UI-free: it never imports viser, FastAPI or anything in ``app``.
"""

import os as _os

# MuJoCo picks its offscreen GL backend at import time. EGL (Mesa's llvmpipe on a
# machine without a GPU) renders headless without a display; users may override.
_os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"
