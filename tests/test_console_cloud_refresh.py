"""At verification the console's 3D cloud is the post-motion observation, not the pre-motion one.

The loop's ``verification`` event carries the observation taken after the motion (``after``);
the console replaces the greyed pre-motion cloud with it. Checked on the cloud the scene view
sends to the browser: the blue block is moved in the simulator between the two observations,
and the points on its old top face are gone while its new place has them.
"""

from __future__ import annotations

import socket
from pathlib import Path

import mujoco
import numpy as np

from novaplan_core.planning.loop_base import EpisodeEvent
from tests.helpers import UI_CEILING_S, wait_for

BLOCK_HALF_M = 0.025
"""Half the edge of a stacking block, metres."""
NEW_XY_M = np.array([0.62, 0.10])
"""Where the blue block is moved on the table (clear of the other blocks of seed 0), world frame, metres."""


def _free_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _on_top_face(points: np.ndarray, centre: np.ndarray) -> int:
    """How many of ``points`` (N, 3), world frame, lie on the top face of a block centred at ``centre``.

    The cloud is subsampled to ``MAX_CLOUD_POINTS`` (about 9 points on a 4 cm face at this camera).
    """
    p = np.asarray(points, np.float64).reshape(-1, 3)
    near = np.all(np.abs(p[:, :2] - centre[:2]) < 0.8 * BLOCK_HALF_M, axis=1)
    top = np.abs(p[:, 2] - (centre[2] + BLOCK_HALF_M)) < 0.01
    return int(np.count_nonzero(near & top))


def test_the_verification_event_replaces_the_stale_cloud_with_the_post_motion_one(tmp_path: Path) -> None:
    from app.console import ConsoleApp

    app = ConsoleApp(host="127.0.0.1", port=_free_port(), task_name="block_stacking", seed=0,
                     runs_root=tmp_path / "runs", autostart=False, api_port=None)
    try:
        app.start()
        world, scene = app.world, app._scene
        assert scene is not None
        before = world.observe()
        old = world.block_pose("block_blue")[0]
        app._on_event(EpisodeEvent("observation", 1, {"obs": before}))
        wait_for(lambda: scene._cloud is not None, "the pre-motion cloud", ceiling_s=UI_CEILING_S)
        assert scene._cloud is not None
        pre = np.asarray(scene._cloud.points)
        assert _on_top_face(pre, old) >= 5, "the pre-motion cloud does not see the blue block's top face"

        # "the motion": the blue block now stands elsewhere on the table
        with world.lock:
            adr = world.scene.block_qpos_adr["block_blue"]
            world.data.qpos[adr:adr + 2] = NEW_XY_M
            mujoco.mj_forward(world.model, world.data)
        new = world.block_pose("block_blue")[0]
        assert np.linalg.norm(new[:2] - old[:2]) > 0.1
        after = world.observe()
        app._on_event(EpisodeEvent("executed", 1, {}))
        wait_for(lambda: scene.cloud_stale, "the cloud to be marked stale after the motion", ceiling_s=UI_CEILING_S)
        assert scene._cloud is not None
        np.testing.assert_array_equal(np.asarray(scene._cloud.points), pre)  # greyed, still the old points

        app._on_event(EpisodeEvent("verification", 1, {"start": before.rgb, "current": after.rgb, "after": after}))
        wait_for(lambda: not scene.cloud_stale, "the post-motion cloud at verification", ceiling_s=UI_CEILING_S)
        assert scene._cloud is not None and scene._stale_label is None
        post = np.asarray(scene._cloud.points)
        assert _on_top_face(post, old) == 0, "points remain where the blue block stood before the motion"
        assert _on_top_face(post, new) >= 5, "the post-motion cloud does not see the block at its new place"
        blue = np.asarray(scene._cloud.colors)[
            np.all(np.abs(post[:, :2] - new[:2]) < 0.8 * BLOCK_HALF_M, axis=1)
            & (np.abs(post[:, 2] - (new[2] + BLOCK_HALF_M)) < 0.01)].astype(np.int64)
        assert np.median(blue[:, 2] - blue[:, 0]) > 40, f"the points at the new place are not blue: {blue[:5]}"
    finally:
        app.stop()
