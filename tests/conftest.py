"""Shared pytest setup: offscreen GL and the offline FR3 model, before anything imports mujoco."""

import os
from pathlib import Path

os.environ.setdefault("MUJOCO_GL", "egl")
_shared = Path(__file__).resolve().parents[1].parent / "shared" / "menagerie"
if "MENAGERIE_ROOT" not in os.environ and (_shared / "franka_fr3").is_dir():
    os.environ["MENAGERIE_ROOT"] = str(_shared)


import pytest  # noqa: E402  (after the environment is set)


@pytest.fixture(scope="module")
def openai_fake_server():
    """The in-process OpenAI-compatible fake (``tests/fakes/openai_fake.py``), one per test module.

    Its ``url`` attribute is the ``.../v1`` base URL; tests call ``reset()`` before each use.
    """
    from tests.fakes.openai_fake import running

    with running() as (fk, url):
        fk.url = url
        yield fk
