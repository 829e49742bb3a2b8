"""Grasp proposal and hand-guided selection on camera-visible block clouds."""


import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from novaplan_core.config import GraspConfig
from novaplan_core.errors import GraspError
from novaplan_core.grasping.grasp_set import GraspSet, frames_from_axes
from novaplan_core.grasping.gripper_model import (
    BOX_HALVES,
    box_centres,
    collision_free,
    palm_lines,
    points_in_gripper,
    support_fraction,
)
from novaplan_core.grasping.proposer import AntipodalGraspProposer, estimate_normals
from novaplan_core.grasping.selection import palm_line_distances, select_grasp
from novaplan_core.grasping.synthetic import (
    CAMERA_POS,
    CUBE_SIZE_M,
    Cube,
    benchmark_inputs,
    synthetic_scene,
    visible_cube_points,
)

CFG = GraspConfig()

# The gripper boxes as written in robot_model/description.py::add_gripper, relative to the TCP, for an
# opening o: (name, centre(o), half extents). Kept independent of gripper_model on purpose.
_PAD, _FINGER = (0.004, 0.011, 0.022), (0.006, 0.012, 0.02)
REFERENCE_BOXES = (
    ("pad_left", lambda o: (o / 2 + 0.004, 0.0, 0.0), _PAD),
    ("pad_right", lambda o: (-o / 2 - 0.004, 0.0, 0.0), _PAD),
    ("finger_left", lambda o: (o / 2 + 0.012, 0.0, 0.09 - 0.13), _FINGER),
    ("finger_right", lambda o: (-o / 2 - 0.012, 0.0, 0.09 - 0.13), _FINGER),
    ("housing", lambda o: (0.0, 0.0, 0.065 - 0.13), (0.05, 0.025, 0.025)),
    ("coupling", lambda o: (0.0, 0.0, 0.02 - 0.13), (0.038, 0.038, 0.02)),
)


def reference_distance(points_g: np.ndarray, opening: float) -> np.ndarray:
    """(N,) unsigned distance from gripper-frame points to the reference boxes (0 inside)."""
    out = np.full(len(points_g), np.inf)
    for _, centre, half in REFERENCE_BOXES:
        q = np.maximum(np.abs(points_g - np.array(centre(opening))) - np.array(half), 0.0)
        out = np.minimum(out, np.linalg.norm(q, axis=1))
    return out


def to_gripper(T: np.ndarray, points: np.ndarray) -> np.ndarray:
    return (points - T[:3, 3]) @ T[:3, :3]


def random_pose(quat: list[float], xyz: list[float]) -> np.ndarray:
    q = np.asarray(quat) / np.linalg.norm(quat)
    w, x, y, z = q
    T = np.eye(4)
    T[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    T[:3, 3] = xyz
    return T


# Target aligned with the camera (top + one side visible) and turned (top + two sides).
SCENES = {
    "one_side": dict(target_yaw=0.0, neighbour_angle=np.pi / 2),
    "two_sides": dict(target_yaw=np.radians(30.0), neighbour_angle=np.radians(200.0)),
}


@pytest.fixture(scope="module", params=sorted(SCENES))
def case(request):
    scene = synthetic_scene(7, **SCENES[request.param])
    grasps = AntipodalGraspProposer.from_config(CFG).propose(scene.object_points, num_candidates=5000, rng=1)
    sel = select_grasp(grasps, scene.object_points, scene.scene_points, CFG, contact_points=scene.contact_points)
    return request.param, scene, grasps, sel


def test_synthetic_cloud_is_what_the_camera_sees(case):
    name, scene, _, _ = case
    assert scene.object_points.shape == (2000, 3) and scene.scene_points.shape == (20000, 3)
    local = (scene.object_points - scene.target.centre) @ scene.target.R
    axis = np.argmax(np.abs(local), axis=1)  # nearest face of each point
    sign = np.sign(local[np.arange(len(local)), axis])
    faces_seen = [np.mean((axis == a) & (sign == s)) > 0.05 for a in range(3) for s in (1.0, -1.0)]
    assert faces_seen[4] and not faces_seen[5]  # top seen, bottom not
    assert sum(faces_seen[:4]) == (1 if name == "one_side" else 2)
    assert np.linalg.norm(scene.target.centre[:2] - scene.neighbour.centre[:2]) == pytest.approx(0.08)


def test_proposals_are_valid_poses_within_the_stroke(case):
    _, _, grasps, _ = case
    assert len(grasps) == 5000
    assert grasps.widths_m.max() <= CFG.max_opening_m
    assert grasps.confidence.min() >= 0.0 and grasps.confidence.max() <= 1.0
    R = grasps.Ts_world_tcp[:, :3, :3]
    assert np.allclose(np.einsum("gji,gjk->gik", R, R), np.eye(3), atol=1e-9)
    assert np.allclose(np.linalg.det(R), 1.0)
    assert np.all(-grasps.approach_axes[:, 2] >= 0.3 - 1e-9)  # from above the table


def test_selected_grasp_is_a_centred_top_down_face_grasp(case):
    _, scene, _, sel = case
    T = sel.best.T_world_tcp
    cos_face = np.abs(scene.target.face_normals[:4] @ T[:3, 0]).max()
    assert np.degrees(np.arccos(min(cos_face, 1.0))) < 10.0
    assert np.linalg.norm(T[:2, 3] - scene.target.centre[:2]) < 0.01
    assert -T[2, 2] > 0.8  # approach within ~37 degrees of straight down
    assert 0.0 < T[2, 3] < CUBE_SIZE_M  # TCP between the table and the top face
    assert sel.best.width_m == pytest.approx(CUBE_SIZE_M, abs=0.008)
    assert sel.best.confidence == pytest.approx(sel.scores[sel.best_index]) and sel.scores.max() == sel.best.confidence


def test_selected_grasp_never_collides(case):
    _, scene, _, sel = case
    T = sel.best.T_world_tcp
    opening = CFG.max_opening_m  # selection tests the approach with the gripper fully open
    d = reference_distance(to_gripper(T, scene.scene_points), opening)
    assert d.min() > CFG.collision_threshold_m
    for _, centre, half in REFERENCE_BOXES:
        corners = np.array(centre(opening)) + np.array(half) * np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]
        )
        assert (corners @ T[:3, :3].T + T[:3, 3])[:, 2].min() > 0.0  # every box above the table top
    table = scene.scene_points[np.abs(scene.scene_points[:, 2]) < 0.005]
    assert reference_distance(to_gripper(T, table), opening).min() > 0.001


def test_selected_grasp_is_near_the_human_contacts(case):
    _, scene, grasps, sel = case
    seg = palm_lines(sel.best.T_world_tcp[None], np.array([sel.best.width_m]))[0]
    for c in scene.contact_points:
        t = np.clip((c - seg[0]) @ (seg[1] - seg[0]) / np.sum((seg[1] - seg[0]) ** 2), 0.0, 1.0)
        assert np.linalg.norm(c - (seg[0] + t * (seg[1] - seg[0]))) <= CFG.contact_max_dist_m
    removed = np.array([r == "contact" for r in sel.removed_by])
    far = palm_line_distances(grasps, scene.contact_points).max(axis=1) > CFG.contact_max_dist_m
    assert np.array_equal(removed, far) and sel.num_removed_contact == far.sum()
    assert sum(sel.counts[k] for k in ("contact", "collision", "object_collision", "no_support", "kept")) == len(grasps)
    assert np.all(sel.scores[[r is not None for r in sel.removed_by]] == 0.0)


def test_contacts_elsewhere_leave_nothing_and_the_error_names_the_counts():
    scene = synthetic_scene(3)
    grasps = AntipodalGraspProposer().propose(scene.object_points, num_candidates=500, rng=0)
    far = scene.contact_points + np.array([0.0, 0.0, 0.3])
    with pytest.raises(GraspError, match=r"500 candidates, removed 500 by contact"):
        select_grasp(grasps, scene.object_points, scene.scene_points, CFG, contact_points=far)


def test_an_object_wider_than_the_stroke_has_no_candidates():
    big = Cube(np.array([0.5, 0.0, 0.06]), 0.3, size=0.12)
    pts = visible_cube_points(big, 2000, np.random.default_rng(0))
    with pytest.raises(GraspError, match="wider than the 0.085 m stroke"):
        AntipodalGraspProposer().propose(pts, rng=0)


def test_antipodal_pairs_on_a_complete_cube_cloud():
    rng = np.random.default_rng(4)
    cube = Cube(np.array([0.4, -0.1, CUBE_SIZE_M / 2]), 0.4)
    pts = np.concatenate([  # every face: put the camera on each side in turn
        _cube_face_points(cube, rng, eye) for eye in ([1, 0, 0.3], [-1, 0, 0.3], [0, 1, 0.3], [0, -1, 0.3], [0, 0, -1])
    ])
    proposer = AntipodalGraspProposer(fallback_fraction=0.0)
    grasps = proposer.propose(pts, num_candidates=2000, rng=2)
    assert len(grasps) > 500  # from pairs alone: side-face seeds whose opposite face is seen
    cos_face = np.abs(grasps.closing_axes @ cube.face_normals[:4].T).max(axis=1)
    good = grasps.confidence > 0.3
    assert np.mean(np.degrees(np.arccos(np.minimum(cos_face[good], 1.0))) < 15.0) > 0.9
    assert np.median(grasps.widths_m) == pytest.approx(CUBE_SIZE_M, abs=0.004)


def _cube_face_points(cube: Cube, rng: np.random.Generator, eye: list[float]) -> np.ndarray:
    return visible_cube_points(cube, 600, rng, camera=cube.centre + np.asarray(eye, dtype=float))


def test_normals_point_out_of_the_object():
    scene = synthetic_scene(1, target_yaw=0.2)
    n = estimate_normals(scene.object_points)
    top = scene.object_points[:, 2] > CUBE_SIZE_M - 0.003
    assert np.median(n[top, 2]) > 0.98


def test_gripper_model_matches_the_simulated_gripper():
    mujoco = pytest.importorskip("mujoco")
    from novaplan_core.sim.scene import compile_scene, reset_data

    sc = compile_scene()
    d = mujoco.MjData(sc.model)
    names = ["pad_left", "pad_right", "finger_left_link", "finger_right_link", "gripper_housing", "gripper_coupling"]
    for opening in (0.0, 0.031, CFG.max_opening_m):
        reset_data(sc, d)
        d.qpos[sc.finger_qpos_adr] = opening / 2
        mujoco.mj_forward(sc.model, d)
        R, p = d.site_xmat[sc.tcp_site_id].reshape(3, 3), d.site_xpos[sc.tcp_site_id]
        for b, name in enumerate(names):
            gid = mujoco.mj_name2id(sc.model, mujoco.mjtObj.mjOBJ_GEOM, name)
            assert R.T @ (d.geom_xpos[gid] - p) == pytest.approx(box_centres(opening)[0, b], abs=1e-6)
            size = sc.model.geom_size[gid]
            half = size if name != "gripper_coupling" else [size[0], size[0], size[1]]
            assert BOX_HALVES[b] == pytest.approx(half)


@settings(max_examples=60, deadline=None)
@given(
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    xyz=st.lists(st.floats(-0.5, 0.5), min_size=3, max_size=3),
    opening=st.floats(0.0, 0.085),
    u=st.lists(st.floats(-0.99, 0.99), min_size=3, max_size=3),
    left=st.booleans(),
    seed=st.integers(0, 2**16),
)
def test_a_point_inside_a_pad_is_a_collision(quat, xyz, opening, u, left, seed):
    T = random_pose(quat, xyz)
    _, centre, half = REFERENCE_BOXES[0 if left else 1]
    p_g = np.array(centre(opening)) + np.array(u) * np.array(half)
    rng = np.random.default_rng(seed)
    far = rng.uniform(-1.0, 1.0, (200, 3)) + np.array(xyz) + 2.0  # clutter well away from the gripper
    scene = np.vstack([far, T[:3, :3] @ p_g + T[:3, 3]])
    assert not collision_free(T[None], np.array([opening]), scene, CFG.collision_threshold_m)[0]
    assert collision_free(T[None], np.array([opening]), far, CFG.collision_threshold_m)[0]
    assert points_in_gripper(p_g[None], opening)[0]


@settings(max_examples=40, deadline=None)
@given(
    quat=st.lists(st.floats(-1, 1), min_size=4, max_size=4).filter(lambda q: np.linalg.norm(q) > 0.1),
    opening=st.floats(0.0, 0.085),
    threshold=st.floats(0.0, 0.01),
    seed=st.integers(0, 2**16),
)
def test_collision_free_agrees_with_brute_force(quat, opening, threshold, seed):
    rng = np.random.default_rng(seed)
    Ts = np.stack([random_pose(quat, rng.uniform(-0.2, 0.2, 3)) for _ in range(4)])
    Ts[1:, :3, :3] = [random_pose(rng.normal(size=4), [0, 0, 0])[:3, :3] for _ in range(3)]
    pts = rng.uniform(-0.35, 0.35, (3000, 3))
    expect = [reference_distance(to_gripper(T, pts), opening).min() > threshold for T in Ts]
    got = collision_free(Ts, np.full(4, opening), pts, threshold)
    assert got.tolist() == expect


def test_support_fraction_counts_points_between_the_pads():
    T = frames_from_axes(np.array([[1.0, 0, 0]]), np.array([[0, 0, -1.0]]), np.array([[0.3, 0.0, 0.1]]))
    rng = np.random.default_rng(0)
    inside_g = rng.uniform(-1, 1, (100, 3)) * [0.02, 0.011, 0.022]
    outside_g = rng.uniform(-1, 1, (100, 3)) * [0.02, 0.011, 0.022] + [0.0, 0.025, 0.0]  # 3+ mm beyond the pads' side
    pts = np.vstack([inside_g, outside_g]) @ T[0, :3, :3].T + T[0, :3, 3]
    assert support_fraction(T, np.array([0.04]), pts, 0.0)[0] == pytest.approx(0.5)
    assert support_fraction(T, np.array([0.04]), pts, 0.05)[0] == pytest.approx(1.0)


def test_palm_line_ends_at_the_finger_roots():
    seg = palm_lines(np.eye(4)[None], np.array([0.05]))[0]
    assert seg == pytest.approx(np.array([[0.033, 0.0, -0.022], [-0.033, 0.0, -0.022]]))


def test_grasp_set_validates_and_subsets():
    Ts = np.tile(np.eye(4), (3, 1, 1))
    gs = GraspSet(Ts, np.array([0.01, 0.02, 0.03]), np.array([0.1, 0.5, 0.9]))
    assert len(gs.subset(np.array([True, False, True]))) == 2
    assert gs.subset(np.array([2])).grasp(0).width_m == pytest.approx(0.03)
    with pytest.raises(GraspError, match="confidence spans"):
        GraspSet(Ts, np.zeros(3), np.array([0.0, 2.0, 0.0]))
    with pytest.raises(GraspError, match="must both be \\(3,\\)"):
        GraspSet(Ts, np.zeros(2), np.zeros(3))
    with pytest.raises(GraspError, match="openings span"):
        collision_free(Ts, np.array([0.0, 0.1, 0.0]), np.zeros((1, 3)), 0.001)
    with pytest.raises(GraspError, match="object_points have shape"):
        AntipodalGraspProposer().propose(np.zeros((5, 3)))


def test_benchmark_inputs_and_the_full_proposal():
    """The benchmark's inputs, and the paper's 5000 grasps proposed and filtered on them (speed: `novaplan bench core`)."""
    obj, scene, contacts = benchmark_inputs(0)
    assert obj.shape == (2000, 3) and scene.shape == (20000, 3) and contacts.shape == (2, 3)
    assert np.all(np.linalg.norm(scene - CAMERA_POS, axis=1) > 0.3)
    grasps = AntipodalGraspProposer().propose(obj, num_candidates=5000, rng=0)
    assert len(grasps) == 5000
    selection = select_grasp(grasps, obj, scene, CFG, contact_points=contacts)
    assert selection.num_candidates == 5000 and 0 < selection.num_kept < 5000
    # The chosen one passed every filter and ranks first: its palm line within the paper's 5 cm of the contacts.
    assert selection.removed_by[selection.best_index] is None
    assert selection.scores[selection.best_index] == selection.scores.max() > 0
    palm = palm_line_distances(grasps, contacts).max(axis=1)
    assert palm[selection.best_index] <= CFG.contact_max_dist_m
    assert all(palm[i] > CFG.contact_max_dist_m for i, why in enumerate(selection.removed_by) if why == "contact")


def _u_part_top_cloud(step_m: float = 0.002) -> np.ndarray:
    """Points on the top faces (z = 0.06 m) of a U part at the origin: base y in [-0.03, -0.01], x in
    [-0.04, 0.04]; arms x in [+-0.02, +-0.04], y in [-0.01, 0.03] (sim.props.PART_BOXES["u"])."""
    xs = np.arange(-0.04, 0.04 + 1e-9, step_m)
    ys = np.arange(-0.03, 0.03 + 1e-9, step_m)
    X, Y = np.meshgrid(xs, ys)
    keep = (Y <= -0.01) | (np.abs(X) >= 0.02)
    return np.column_stack([X[keep], Y[keep], np.full(keep.sum(), 0.06)])


def test_a_grasp_whose_pad_lands_on_the_object_itself_is_removed():
    """Closing on the right arm (x 0.02..0.04) with a 60 mm width centred at x = 0.01 puts the far pad
    on the left arm at the 85 mm approach opening; a grasp across the U's base is kept."""
    pts = _u_part_top_cloud()
    Ts = frames_from_axes(np.array([[1.0, 0, 0], [0, 1.0, 0]]), np.array([[0, 0, -1.0], [0, 0, -1.0]]),
                          np.array([[0.01, 0.0, 0.045], [0.0, -0.02, 0.045]]))
    grasps = GraspSet(Ts, np.array([0.06, 0.02]), np.array([0.9, 0.5]))
    sel = select_grasp(grasps, pts, np.zeros((0, 3)), CFG)
    assert sel.removed_by == ("object_collision", None)
    assert sel.best_index == 1
    assert sel.counts["object_collision"] == 1
    # the far pad's box at the approach opening holds left-arm points (x < -0.02): why it was removed
    in_pads = points_in_gripper(to_gripper(Ts[0], pts), CFG.max_opening_m)
    assert in_pads.any() and pts[in_pads, 0].max() < -0.02 + 1e-9
