"""Containers and slots located from the rendered camera image against the props' true geometry."""

import numpy as np
import pytest

from novaplan_core.errors import PerceptionError
from novaplan_core.perception.props import pastel_mask, perceive_receptacle, receptacle_kind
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
