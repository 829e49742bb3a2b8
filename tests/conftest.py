"""Shared pytest setup: point the FR3 loader at the offline menagerie copy if unset."""

import os

os.environ.setdefault("MENAGERIE_ROOT", "/work/shared/menagerie")
