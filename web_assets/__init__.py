"""Static files served by the app (console help, styles)."""

from pathlib import Path

ROOT = Path(__file__).parent
"""Directory holding the static files."""
