"""FR3 forward kinematics and Jacobians with pinocchio, built from the compiled MjModel.

The pinocchio model is assembled programmatically from MuJoCo's compiled body
frames (``body_pos``/``body_quat``, MuJoCo quaternions are w-x-y-z), so it is the
same rigid-body tree MuJoCo simulates, for the menagerie FR3 and for the built-in
fallback alike. pinocchio's MJCF parser is not used: it drops ``<frame>`` elements
and equality constraints.

Frames: world = robot base frame. ``T_a_b`` is a (4, 4) homogeneous transform
mapping points expressed in frame ``b`` to frame ``a``; e.g. ``T_world_tcp @ [p; 1]``
takes a TCP-frame point to the world. Lengths in metres, angles in radians.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pinocchio as pin

from novaplan_core.errors import ConfigError, ModelLoadError
from novaplan_core.robot_model.fr3 import (
    ARM_JOINTS,
    JOINT_LOWER,
    JOINT_TORQUE_LIMITS,
    JOINT_UPPER,
    JOINT_VEL_LIMITS,
)

LINK_NAMES: tuple[str, ...] = tuple(f"fr3_link{i}" for i in range(1, 8))
"""Arm link bodies, base to flange; link i is moved by ``fr3_joint{i}``."""
EXTRA_BODY_FRAMES: tuple[str, ...] = ("gripper",)
"""Fixed (jointless) bodies below ``fr3_link7`` exposed as frames."""
SITE_FRAMES: tuple[str, ...] = ("tcp", "attachment_site")
"""Sites exposed as frames."""
FRAME_NAMES: tuple[str, ...] = LINK_NAMES + EXTRA_BODY_FRAMES + SITE_FRAMES
"""Every name accepted by :meth:`Fr3Kinematics.fk_frame`."""


def _se3(pos: np.ndarray, quat_wxyz: np.ndarray) -> pin.SE3:
    """SE3 from a MuJoCo position (3,) and unit quaternion (4,) in w-x-y-z order."""
    w, x, y, z = (float(v) for v in quat_wxyz)
    rot = pin.Quaternion(w, x, y, z).normalized().toRotationMatrix()
    return pin.SE3(rot, np.asarray(pos, dtype=float).copy())


def _body_id(model: mujoco.MjModel, name: str) -> int:
    bid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if bid < 0:
        raise ModelLoadError(f"body {name!r} not found in the MjModel; need {LINK_NAMES + EXTRA_BODY_FRAMES}")
    return bid


def _fixed_chain(model: mujoco.MjModel, body: int, ancestor: int) -> pin.SE3:
    """T_ancestor_body through jointless bodies; ``ancestor`` = 0 means the world."""
    T = pin.SE3.Identity()
    b = body
    while b != ancestor:
        if b == 0:
            raise ModelLoadError(
                f"body {model.body(body).name!r} is not below {model.body(ancestor).name!r}"
            )
        T = _se3(model.body_pos[b], model.body_quat[b]) * T
        b = int(model.body_parentid[b])
        if b != ancestor and model.body_jntnum[b] != 0:
            raise ModelLoadError(
                f"body {model.body(b).name!r} between {model.body(ancestor).name!r} and "
                f"{model.body(body).name!r} has {model.body_jntnum[b]} joint(s); expected a fixed chain"
            )
    return T


def _body_inertia(model: mujoco.MjModel, body: int) -> pin.Inertia:
    """Spatial inertia of one MuJoCo body expressed in its own body frame."""
    mass = float(model.body_mass[body])
    R = _se3(np.zeros(3), model.body_iquat[body]).rotation
    I_com = R @ np.diag(model.body_inertia[body]) @ R.T
    return pin.Inertia(mass, np.asarray(model.body_ipos[body], dtype=float).copy(), I_com)


class Fr3Kinematics:
    """pinocchio model of the FR3 (plus the fixed gripper frames) from a compiled MjModel.

    Attributes:
        lower: (7,) joint position lower limits, rad (from ``novaplan_core.sim.fr3``).
        upper: (7,) joint position upper limits, rad.
        velocity_limits: (7,) joint speed limits, rad/s.
        pin_model: the pinocchio ``Model`` (nq = nv = 7).
        frame_ids: pinocchio frame index of every name in :data:`FRAME_NAMES`.

    Not thread-safe: one instance owns one ``pinocchio.Data`` scratch buffer.
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        """Build the pinocchio model.

        Args:
            model: compiled scene (or arm) model containing bodies ``fr3_link1..7``,
                joints ``fr3_joint1..7`` (hinges), body ``gripper`` and sites ``tcp``
                and ``attachment_site``.

        Raises:
            ModelLoadError: a required body/joint/site is missing or not of the expected kind.
        """
        self.lower = JOINT_LOWER.astype(float).copy()
        self.upper = JOINT_UPPER.astype(float).copy()
        self.velocity_limits = JOINT_VEL_LIMITS.astype(float).copy()
        pm = pin.Model()
        pm.name = "fr3_from_mjmodel"
        pm.gravity = pin.Motion(np.concatenate([np.asarray(model.opt.gravity, float), np.zeros(3)]))
        link_ids = [_body_id(model, n) for n in LINK_NAMES]
        self._link_body_ids = link_ids
        joint_ids: list[int] = []
        body_frame_in_joint: dict[int, pin.SE3] = {}
        parent_joint, parent_body = 0, 0
        for i, (bid, jname) in enumerate(zip(link_ids, ARM_JOINTS)):
            jid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_JOINT, jname)
            if jid < 0 or model.jnt_bodyid[jid] != bid or model.body_jntnum[bid] != 1:
                raise ModelLoadError(f"expected exactly one joint {jname!r} on body {LINK_NAMES[i]!r}")
            if model.jnt_type[jid] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ModelLoadError(f"joint {jname!r} has type {model.jnt_type[jid]}; expected a hinge")
            # T_parentjoint_body: fixed chain from the previous link (or world) to this body.
            T_parent_body = _fixed_chain(model, bid, parent_body)
            if parent_body != 0:
                T_parent_body = body_frame_in_joint[parent_body] * T_parent_body
            axis = np.asarray(model.jnt_axis[jid], dtype=float)
            axis = axis / np.linalg.norm(axis)
            anchor = np.asarray(model.jnt_pos[jid], dtype=float)
            # MuJoCo rotates hinges by (qpos - qpos0); fold -qpos0 into the placement.
            qpos0 = float(model.qpos0[model.jnt_qposadr[jid]])
            R_ref = pin.exp3(-qpos0 * axis)
            T_body_joint = pin.SE3(R_ref, anchor)
            if np.allclose(axis, [0.0, 0.0, 1.0], atol=1e-12):
                jmodel = pin.JointModelRZ()
            else:
                jmodel = pin.JointModelRevoluteUnaligned(axis)
            pj = pm.addJoint(
                parent_joint, jmodel, T_parent_body * T_body_joint, jname,
                np.array([JOINT_TORQUE_LIMITS[i]]), np.array([self.velocity_limits[i]]),
                np.array([self.lower[i]]), np.array([self.upper[i]]),
            )
            T_joint_body = T_body_joint.inverse()
            body_frame_in_joint[bid] = T_joint_body
            pm.appendBodyToJoint(pj, _body_inertia(model, bid), T_joint_body)
            pm.addFrame(pin.Frame(LINK_NAMES[i], pj, T_joint_body, pin.FrameType.BODY))
            joint_ids.append(pj)
            parent_joint, parent_body = pj, bid
        link7, j7 = link_ids[-1], joint_ids[-1]
        # Everything rigidly (or, for the fingers, approximately) attached below link7.
        for b in range(model.nbody):
            if b != link7 and self._is_below(model, b, link7):
                T_j7_b = body_frame_in_joint[link7] * self._chain_any(model, b, link7)
                if model.body_mass[b] > 0.0:
                    pm.appendBodyToJoint(j7, _body_inertia(model, b), T_j7_b)
        for name in EXTRA_BODY_FRAMES:
            b = _body_id(model, name)
            T = body_frame_in_joint[link7] * _fixed_chain(model, b, link7)
            pm.addFrame(pin.Frame(name, j7, T, pin.FrameType.BODY))
        for name in SITE_FRAMES:
            sid = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)
            if sid < 0:
                raise ModelLoadError(f"site {name!r} not found in the MjModel; need {SITE_FRAMES}")
            b = int(model.site_bodyid[sid])
            T = body_frame_in_joint[link7] * _fixed_chain(model, b, link7)
            T = T * _se3(model.site_pos[sid], model.site_quat[sid])
            pm.addFrame(pin.Frame(name, j7, T, pin.FrameType.OP_FRAME))
        self.pin_model = pm
        self._data = pm.createData()
        self.frame_ids = {n: pm.getFrameId(n) for n in FRAME_NAMES}
        self._tcp = self.frame_ids["tcp"]
        # The chain as arrays for the batched FK below: per joint its placement in the parent joint's
        # frame and its unit axis (joint frame); the TCP's placement in the last joint's frame.
        self._chain_T = np.stack([pm.jointPlacements[j].homogeneous for j in joint_ids])
        self._chain_axis = np.stack([
            np.array([0.0, 0.0, 1.0]) if pm.joints[j].shortname() == "JointModelRZ"
            else np.asarray(pm.joints[j].extract().axis, dtype=float) for j in joint_ids
        ])
        if int(pm.frames[self._tcp].parentJoint) != j7:
            raise ModelLoadError("the tcp frame is not attached to fr3_joint7")
        self._T_j7_tcp = pm.frames[self._tcp].placement.homogeneous.copy()

    @staticmethod
    def _is_below(model: mujoco.MjModel, body: int, ancestor: int) -> bool:
        b = body
        while b != 0:
            if b == ancestor:
                return True
            b = int(model.body_parentid[b])
        return False

    @staticmethod
    def _chain_any(model: mujoco.MjModel, body: int, ancestor: int) -> pin.SE3:
        """T_ancestor_body at zero qpos of any joints in between (finger slides)."""
        T = pin.SE3.Identity()
        b = body
        while b != ancestor:
            T = _se3(model.body_pos[b], model.body_quat[b]) * T
            b = int(model.body_parentid[b])
        return T

    def _check_q(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        if q.shape != (7,):
            raise ConfigError(f"q has shape {q.shape}; expected (7,) joint angles in rad")
        if not np.all(np.isfinite(q)):
            raise ConfigError(f"q={q.tolist()} contains non-finite values")
        return q

    def _placement(self, q: np.ndarray, frame_id: int) -> np.ndarray:
        q = self._check_q(q)
        pin.framesForwardKinematics(self.pin_model, self._data, q)
        return self._data.oMf[frame_id].homogeneous.copy()

    def fk(self, q: np.ndarray) -> np.ndarray:
        """T_world_tcp (4, 4) for joint angles q (7,) rad."""
        return self._placement(q, self._tcp)

    def _joint_frames_batch(self, qs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World placements of the 7 joint frames and of the TCP for (N, 7) q: ((N, 7, 4, 4), (N, 4, 4))."""
        qs = np.asarray(qs, dtype=float)
        if qs.ndim != 2 or qs.shape[1] != 7 or not np.all(np.isfinite(qs)):
            raise ConfigError(f"qs has shape {qs.shape} or non-finite values; expected finite (N, 7) rad")
        n = len(qs)
        T = np.broadcast_to(np.eye(4), (n, 4, 4)).copy()
        Ts_joint = np.empty((n, 7, 4, 4))
        c, s = np.cos(qs), np.sin(qs)
        for j in range(7):
            a = self._chain_axis[j]
            K = np.array([[0.0, -a[2], a[1]], [a[2], 0.0, -a[0]], [-a[1], a[0], 0.0]])
            # Rodrigues: R = I + sin(q) K + (1 - cos(q)) K^2, as pinocchio's revolute joints
            R = (np.eye(3)[None] + s[:, j, None, None] * K[None]
                 + (1.0 - c[:, j])[:, None, None] * (K @ K)[None])
            T = T @ self._chain_T[j]
            T[:, :3, :3] = T[:, :3, :3] @ R
            Ts_joint[:, j] = T
        return Ts_joint, T @ self._T_j7_tcp

    def fk_batch(self, qs: np.ndarray) -> np.ndarray:
        """T_world_tcp (N, 4, 4) for (N, 7) joint angles, rad (``fk`` of each row, vectorised)."""
        return self._joint_frames_batch(qs)[1]

    def tcp_linear_velocities(self, qs: np.ndarray, qds: np.ndarray) -> np.ndarray:
        """(N, 3) TCP linear velocity in the world, m/s, for (N, 7) q (rad) and qd (rad/s).

        The same as ``jacobian(q)[:3] @ qd`` per row: revolute joint j at world position p_j with world
        axis a_j moves the TCP (at p) at qd_j a_j x (p - p_j).
        """
        Ts_joint, T_tcp = self._joint_frames_batch(qs)
        qds = np.asarray(qds, dtype=float)
        if qds.shape != (len(Ts_joint), 7):
            raise ConfigError(f"qds has shape {qds.shape}; expected {(len(Ts_joint), 7)} rad/s")
        axes_w = np.einsum("njab,jb->nja", Ts_joint[:, :, :3, :3], self._chain_axis)
        lever = T_tcp[:, None, :3, 3] - Ts_joint[:, :, :3, 3]
        return np.einsum("nja,nj->na", np.cross(axes_w, lever), qds)

    def fk_frame(self, q: np.ndarray, name: str) -> np.ndarray:
        """T_world_<name> (4, 4); name in :data:`FRAME_NAMES` (links, "gripper", "tcp", "attachment_site")."""
        if name not in self.frame_ids:
            raise ConfigError(f"frame {name!r} unknown; allowed: {FRAME_NAMES}")
        return self._placement(q, self.frame_ids[name])

    def jacobian(self, q: np.ndarray) -> np.ndarray:
        """TCP Jacobian (6, 7) in the world-aligned frame at the TCP: rows [v (m/s); w (rad/s)] per rad/s."""
        q = self._check_q(q)
        return pin.computeFrameJacobian(
            self.pin_model, self._data, q, self._tcp, pin.ReferenceFrame.LOCAL_WORLD_ALIGNED
        ).copy()

    def fk_and_local_jacobian(self, q: np.ndarray) -> tuple[pin.SE3, np.ndarray]:
        """(T_world_tcp as pin.SE3, TCP Jacobian (6, 7) in the TCP's LOCAL frame); used by IK."""
        q = self._check_q(q)
        # computeFrameJacobian(q) does not refresh data.oMi/oMf, so take the two-step route:
        # joint Jacobians (which run the forward kinematics), then the frame placement.
        pin.computeJointJacobians(self.pin_model, self._data, q)
        oMtcp = pin.updateFramePlacement(self.pin_model, self._data, self._tcp)
        J = pin.getFrameJacobian(self.pin_model, self._data, self._tcp, pin.ReferenceFrame.LOCAL)
        return pin.SE3(oMtcp), J.copy()

    def gravity_torques(self, q: np.ndarray) -> np.ndarray:
        """(7,) N·m holding the arm (with the gripper lumped on link7) against gravity."""
        q = self._check_q(q)
        return pin.computeGeneralizedGravity(self.pin_model, self._data, q).copy()

    def within_limits(self, q: np.ndarray, slack: float = 1e-6) -> bool:
        """True if lower - slack <= q <= upper + slack (rad) for every joint."""
        q = self._check_q(q)
        return bool(np.all(q >= self.lower - slack) and np.all(q <= self.upper + slack))


__all__ = ["FRAME_NAMES", "LINK_NAMES", "Fr3Kinematics"]
