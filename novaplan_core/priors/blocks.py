"""The blocks an operator declares: 2-inch cubes."""

from __future__ import annotations

BLOCK_SIZE = 0.0508
"""Edge of a 2-inch block, metres."""
