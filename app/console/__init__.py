"""The viser operator console: live scene, rollouts, decisions and E-STOP over one episode."""

# MuJoCo picks its GL backend when first imported; the core sets it (EGL) first.
import novaplan_core  # noqa: F401  (must precede any `import mujoco` in this package)
from app.console.server import ConsoleApp

__all__ = ["ConsoleApp"]
