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


LONGEST_FILES = (
    "tests/test_scorer_precision.py",
    "tests/test_console_overrides_browser.py",
    "tests/test_services_episode.py",
    "tests/test_drawer_tasks.py",
    "tests/test_console_demo_browser.py",
    "tests/test_safety_fuzz.py",
    "tests/test_failure_modes.py",
    "tests/test_kill_resume.py",
    "tests/test_console_browser.py",
    "tests/test_hard_flaws.py",
    "tests/test_models_inprocess.py",
    "tests/test_decisions.py",
    "tests/test_goal_grammar.py",
    "tests/test_console_viewer_browser.py",
    "tests/test_recording.py",
    "tests/test_sim_actions.py",
    "tests/test_bench_console.py",
)
"""The files that take longest, longest first (per-file sums of a whole run's ``--durations 0`` on the
2-core machine, 2026-12-21). Only the order matters: a file missing here is placed by its markers."""


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    """Longest files first: ``LONGEST_FILES`` in order, then browser files, then slow ones, then the rest,
    each file kept whole and in order.

    pytest-xdist (``--dist loadfile --no-loadscope-reorder``, see scripts/test.sh) hands files to workers in
    this order; a long file left for the end would run alone while the other workers idle.
    """

    def file_of(item: pytest.Item) -> str:
        return item.nodeid.split("::", 1)[0]

    listed = {f: k for k, f in enumerate(LONGEST_FILES)}
    rank: dict[str, int] = {}
    first: dict[str, int] = {}
    for i, item in enumerate(items):
        f = file_of(item)
        weight = 2 if item.get_closest_marker("browser") else 1 if item.get_closest_marker("slow") else 0
        rank[f] = max(rank.get(f, 0), weight)
        first.setdefault(f, i)
    items.sort(key=lambda item: (listed.get(file_of(item), len(listed)), -rank[file_of(item)],
                                 first[file_of(item)]))
