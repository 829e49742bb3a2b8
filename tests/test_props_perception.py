"""Containers and slots located from the rendered camera image against the props' true geometry."""

import numpy as np
import pytest

from novaplan_core.errors import PerceptionError
from novaplan_core.perception.props import PerceivedReceptacle, pastel_mask, perceive_receptacle, receptacle_kind
from novaplan_core.perception.segmentation import colour_mask
from novaplan_core.sim.props import Container, SlotBase
from novaplan_core.sim.scene import compile_scene
from novaplan_core.sim.world import SimWorld


def _yaw_err_deg(est_rad: float, true_deg: float) -> float:
    d = (np.degrees(est_rad) - true_deg) % 90.0
    return float(min(d, 90.0 - d))


@pytest.fixture(scope="module")
def cups():
    props = (Container.tight("yellow", (0.58, -0.18)), Container("blue", (0.50, 0.02), yaw_deg=25.0),
             Container("red", (0.40, 0.20), yaw_deg=-10.0))
    world = SimWorld(0, scene=compile_scene(props=props), layout={})
    return props, world.observe()


def test_each_cup_is_found_where_it_stands(cups):
    props, obs = cups
    for p in props:
        r = perceive_receptacle(obs, f"the {p.color} cup")
        assert r is not None, p.name
        assert np.linalg.norm(r.centre[:2] - np.array(p.xy)) < 0.004, (p.name, r.centre)
        assert abs(r.floor_z - p.floor) < 0.003 and abs(r.rim_z - p.wall_height) < 0.003
        assert _yaw_err_deg(r.yaw_rad, p.yaw_deg) < 3.0
        assert abs(max(r.half_extent) - (p.inner_half + p.wall)) < 0.004


def test_pale_cups_and_saturated_blocks_stay_apart(cups):
    _, obs = cups
    for colour in ("yellow", "blue", "red"):
        assert not (pastel_mask(obs.rgb, colour) & colour_mask(obs.rgb, colour)).any()


def test_a_slot_is_the_hole_in_its_base():
    for xy, yaw in (((0.55, 0.12), 0.0), ((0.45, -0.10), 20.0)):
        base = SlotBase("blue", xy, yaw_deg=yaw)
        obs = SimWorld(0, scene=compile_scene(props=(base,)), layout={}).observe()
        r = perceive_receptacle(obs, "blue slot")
        assert r is not None
        assert np.linalg.norm(r.centre[:2] - np.array(xy)) < 0.003, r.centre
        assert abs(r.floor_z - (base.height - base.slot_depth)) < 0.003 and abs(r.rim_z - base.height) < 0.003
        assert _yaw_err_deg(r.yaw_rad, yaw) < 3.0
        assert abs(max(r.half_extent) - base.slot_width / 2) < 0.004


def test_names_are_checked():
    assert receptacle_kind("the red cup") == "cup" and receptacle_kind("red block") is None
    obs = SimWorld(0).observe()
    with pytest.raises(PerceptionError, match="names no receptacle"):
        perceive_receptacle(obs, "red block")
    with pytest.raises(PerceptionError, match="no known colour"):
        perceive_receptacle(obs, "mauve cup")
    assert perceive_receptacle(obs, "red cup") is None  # no cups in the plain scene


def _rec(floor_seen: bool) -> PerceivedReceptacle:
    return PerceivedReceptacle(name="blue slot", centre=np.array([0.5, 0.0, 0.02 if floor_seen else 0.0]), yaw_rad=0.0,
                               half_extent=(0.028, 0.028), rim_z=0.05, floor_z=0.02 if floor_seen else 0.0,
                               floor_seen=floor_seen, points=np.zeros((0, 3)))


@pytest.mark.parametrize("floor_seen", [True, False])
def test_a_block_counts_as_inside_only_when_seated(floor_seen):
    from novaplan_core.perception.scene_state import PerceivedObject
    from novaplan_core.planning.placement_rules import is_inside

    def block(x: float, top: float) -> PerceivedObject:
        return PerceivedObject(name="red block", centroid=np.array([x, 0.0, top - 0.02]), top_z=top, num_pixels=500,
                               points=np.zeros((0, 3)))

    rec = _rec(floor_seen)
    assert is_inside(block(0.502, 0.0708), rec)  # seated: top one block height above the slot floor
    assert not is_inside(block(0.502, 0.088), rec)  # wedged tilted: the top stands ~2 cm too high
    assert not is_inside(block(0.540, 0.0708), rec)  # beside the opening
