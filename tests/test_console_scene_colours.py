"""The console's mirror shows the blocks in their colours (their colour lives in a texture mjviser cannot map)."""

from __future__ import annotations

import copy

import mujoco
import numpy as np

from app.console.scene_view import flatten_textures_of_primitives
from novaplan_core.sim.tasks import make_task, make_world

EXPECTED_DOMINANT = {"red": 0, "green": 1, "blue": 2}
"""Block name -> the RGB channel that must dominate its mirrored colour."""


def test_mirrored_blocks_carry_their_texture_colour_and_the_camera_model_is_untouched() -> None:
    world = make_world(make_task("block_stacking", 0), 0)
    before = world.model.mat_rgba.copy()
    model = copy.deepcopy(world.model)
    changed = flatten_textures_of_primitives(model)
    assert changed, "no textured primitive found"
    np.testing.assert_array_equal(world.model.mat_rgba, before)
    seen = {}
    for g in range(model.ngeom):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        for colour, channel in EXPECTED_DOMINANT.items():
            if name == f"block_{colour}_geom":
                rgb = model.mat_rgba[model.geom_matid[g], :3]
                seen[colour] = rgb
                assert int(np.argmax(rgb)) == channel and rgb[channel] - np.delete(rgb, channel).max() > 0.3, (
                    f"block {colour} mirrored as {rgb}")
    assert set(seen) == set(EXPECTED_DOMINANT)


def test_the_cloud_is_greyed_and_labelled_once_the_arm_moved_and_fresh_again_at_the_next_observation() -> None:
    import viser

    from app.console.scene_view import SceneView

    world = make_world(make_task("block_stacking", 0), 0)
    server = viser.ViserServer(host="127.0.0.1", port=0, verbose=False)
    try:
        view = SceneView(server, world)
        obs = world.observe()
        view.show_observation(obs)
        assert view._cloud is not None
        fresh = np.asarray(view._cloud.colors, dtype=np.float64)
        view.mark_cloud_stale(1)
        stale = np.asarray(view._cloud.colors, dtype=np.float64)
        assert view.cloud_stale and view._stale_label is not None
        assert "step 1" in view._stale_label.text
        assert stale.std(axis=0).max() < 0.5 * fresh.std(axis=0).max(), "the stale cloud is not greyed"
        view.show_observation(obs)
        assert not view.cloud_stale and view._stale_label is None
        np.testing.assert_array_equal(np.asarray(view._cloud.colors), fresh.astype(np.uint8))
    finally:
        server.stop()
