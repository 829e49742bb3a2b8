"""A poke's grounded push: where the closed pads come down, how far they push, against the block's true pose."""

import types

import numpy as np
import pytest

from novaplan_core.config import NovaPlanConfig
from novaplan_core.errors import TrackingError
from novaplan_core.perception.scene_state import perceive_blocks
from novaplan_core.planning.poke_grounding import PAD_HALF_DEPTH_M, POKE_STANDOFF_M, ground_poke
from novaplan_core.sim.scene import BLOCK_SIZE
from novaplan_core.sim.world import SimWorld


@pytest.fixture(scope="module")
def table():
    world = SimWorld(2)
    obs = world.observe()
    return world, obs, perceive_blocks(obs)["red"], world.block_pose("block_red")[0]


def _hand(obs, start_world: np.ndarray, travel: np.ndarray, frames=range(10, 30)) -> types.SimpleNamespace:
    """Non-prehensile hand flow whose calibrated fingertip moves ``travel`` (world) from ``start_world``."""
    fi = np.array(list(frames))
    tips = np.full((41, 3), np.nan)
    T_cw = np.linalg.inv(obs.T_world_cam)
    for k, t in enumerate(fi):
        p = start_world + travel * k / (len(fi) - 1)
        tips[t] = T_cw[:3, :3] @ p + T_cw[:3, 3]
    return types.SimpleNamespace(valid=True, mode="non_prehensile", frame_indices=fi, tips_calibrated=tips,
                                 rejection_reason=None)


def test_the_push_starts_behind_the_face_and_moves_the_pads_by_the_fingertips_travel(table):
    world, obs, red, p = table
    d = np.array([0.0, 1.0, 0.0])
    g = ground_poke(_hand(obs, p, 0.03 * d), obs, red, NovaPlanConfig(), {})
    push = g.Ts_world_tcp[[i for i, lab in enumerate(g.labels) if lab == "push"]]
    face = p[1] - BLOCK_SIZE / 2  # the face the push presses on, true pose
    # the pads' leading face: standoff behind the block's face at the start, the travel past it at the end
    assert push[0][1, 3] + PAD_HALF_DEPTH_M == pytest.approx(face - POKE_STANDOFF_M, abs=0.004)
    assert push[-1][1, 3] + PAD_HALF_DEPTH_M == pytest.approx(face + 0.03, abs=0.004)
    assert np.ptp(push[:, 0, 3]) < 1e-9 and np.ptp(push[:, 2, 3]) < 1e-9  # one straight horizontal line
    assert 0.012 <= push[0][2, 3] <= BLOCK_SIZE  # at the side of the block, not over it
    assert np.allclose(push[0][:3, 1], [0.0, 1.0, 0.0], atol=1e-6)  # the pads' edge squarely on the face
    assert np.all(g.gripper == 0.0)


def test_the_objects_own_shift_in_the_video_sets_the_push_over_the_fingertip(table):
    """The fingertip runs on 5 cm; the block itself moved 2.2 cm in the video: the push is 2.2 cm."""
    world, obs, red, p = table
    d = np.array([0.0, 1.0, 0.0])
    g = ground_poke(_hand(obs, p, 0.05 * d), obs, red, NovaPlanConfig(), {}, object_shift=0.022 * d)
    push = g.Ts_world_tcp[[i for i, lab in enumerate(g.labels) if lab == "push"]]
    assert push[-1][1, 3] + PAD_HALF_DEPTH_M == pytest.approx(p[1] - BLOCK_SIZE / 2 + 0.022, abs=0.004)


def test_a_fingertip_that_barely_moves_is_no_push(table):
    world, obs, red, p = table
    with pytest.raises(TrackingError, match="a push needs"):
        ground_poke(_hand(obs, p, np.array([0.0, 0.002, 0.0])), obs, red, NovaPlanConfig(), {})
