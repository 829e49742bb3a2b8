"""Joint impedance control of the simulated FR3 along a :class:`JointTrajectory`.

Every physics step (``model.opt.timestep``, 2 ms) the controller reads the desired
(q_d, qd_d, gripper) at the current trajectory time and applies

    tau = Kp (q_d - q) + Kd (qd_d - qd) + qfrc_bias,     Kd_j = 2 sqrt(Kp_j M_jj(q))

clipped to the actuator torque ranges (N·m). ``qfrc_bias`` (gravity + Coriolis of the
whole tree, gripper and held object included) is evaluated at the current state with
``mj_step1`` before the torques are set and the step is finished with ``mj_step2``.
Both finger position servos get the trajectory's gripper half-opening (m).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError, UnsafeTrajectory
from novaplan_core.robot.kinematics import Fr3Kinematics
from novaplan_core.robot.trajectory import GRIPPER_MAX, JointTrajectory, hold

KP = np.array([600.0, 600.0, 600.0, 600.0, 250.0, 150.0, 50.0]) * 3.0
"""Joint stiffness, N·m/rad (critically damped against the diagonal of M(q))."""
SETTLE_S = 0.3
"""Time the final pose is held after the trajectory ends, s."""
BRAKE_S = 0.2
"""After an E-STOP the arm is held where it was for this long, s (brings it to rest)."""
LOG_RATE_HZ = 20.0
"""Rate of ExecutionResult.q_log, Hz."""
START_TOLERANCE_RAD = 0.1
"""The trajectory's first sample may differ from the current arm pose by at most this, rad."""


@dataclass(frozen=True)
class ExecutionResult:
    """Outcome of one controller run.

    Attributes:
        completed: the trajectory (and the settle phase) ran to the end.
        stopped: the stop event (E-STOP) ended the run early.
        duration_s: simulated time spent, s (including settle / brake).
        max_tracking_error_rad: max over time and joints of |q_d - q|, rad.
        final_tcp_error_m: distance between the TCP at the end and FK of the trajectory's
            last sample, m (for a stopped run: to where the trajectory would have ended).
        q_log: (M, 7) measured joint angles sampled at 20 Hz, rad.
        t_log: (M,) times of q_log since the start of the run, s.
    """

    completed: bool
    stopped: bool
    duration_s: float
    max_tracking_error_rad: float
    final_tcp_error_m: float
    q_log: np.ndarray
    t_log: np.ndarray


class ArmModel(Protocol):
    """The compiled MuJoCo model of an FR3 cell and where the arm lives in it (``sim.scene.SceneModel`` is one)."""

    model: mujoco.MjModel
    arm_qpos_adr: np.ndarray
    """(7,) qpos addresses of the arm joints."""
    arm_dof_adr: np.ndarray
    """(7,) dof addresses of the arm joints."""
    arm_actuators: np.ndarray
    """(7,) actuator ids of the arm's torque motors."""
    finger_actuators: np.ndarray
    """(2,) actuator ids of the finger position servos."""
    tcp_site_id: int
    """Site id of the TCP."""


class ArmController(Protocol):
    """Runs a validated joint trajectory on an arm (the simulated FR3's ``SimArmController`` is one)."""

    def execute(self, traj: JointTrajectory, *, stop_event: threading.Event | None = None,
                on_tick: Callable[[float], None] | None = None, tick_every_s: float = 0.05) -> ExecutionResult:
        """Track ``traj`` from now; ``on_tick(t_s)`` every ``tick_every_s`` of arm time; stop on ``stop_event``."""
        ...


class SimArmController:
    """Runs trajectories on the MuJoCo FR3 by stepping ``data`` in the calling thread."""

    def __init__(self, scene: ArmModel, data: mujoco.MjData, kin: Fr3Kinematics) -> None:
        self.grip_override: float | None = None
        """When set, the finger servos get this half-opening (m) whatever the trajectory says (fault injection)."""
        """Bind the controller to a scene, its live ``MjData`` and the arm kinematics."""
        self.scene = scene
        self.model = scene.model
        self.data = data
        self.kin = kin
        self.kp = KP.copy()
        self.dt = float(self.model.opt.timestep)
        self._qadr = np.asarray(scene.arm_qpos_adr)
        self._dadr = np.asarray(scene.arm_dof_adr)
        self._act = np.asarray(scene.arm_actuators)
        self._fingers = np.asarray(scene.finger_actuators)
        self._mdiag = self._mass_diagonal_index()
        rng = self.model.actuator_ctrlrange[self._act]
        self._tau_lo, self._tau_hi = rng[:, 0].copy(), rng[:, 1].copy()

    def _mass_diagonal_index(self) -> np.ndarray | None:
        """Indices of the arm's diagonal entries in the CSR ``data.M`` (None: use mj_fullM)."""
        m = self.model
        if not all(hasattr(m, a) for a in ("M_rowadr", "M_rownnz", "M_colind")):
            return None
        idx = np.asarray(m.M_rowadr)[self._dadr] + np.asarray(m.M_rownnz)[self._dadr] - 1
        if not np.array_equal(np.asarray(m.M_colind)[idx], self._dadr):
            return None
        return idx

    def _arm_mass_diagonal(self) -> np.ndarray:
        """(7,) diagonal of the joint-space inertia M(q) at the arm dofs (armature included), kg·m²."""
        if self._mdiag is not None:
            return self.data.M[self._mdiag]
        full = np.zeros((self.model.nv, self.model.nv))
        mujoco.mj_fullM(self.model, self.data, full)
        return np.diag(full)[self._dadr]

    @property
    def q(self) -> np.ndarray:
        """(7,) current arm joint angles, rad."""
        return self.data.qpos[self._qadr].copy()

    @property
    def gripper(self) -> float:
        """Current finger servo command (half-opening per finger), m."""
        return float(self.data.ctrl[self._fingers[0]])

    def _control_step(self, q_d: np.ndarray, qd_d: np.ndarray, grip: float) -> float:
        """One physics step toward (q_d, qd_d); returns max |q_d - q| before the step."""
        m, d = self.model, self.data
        mujoco.mj_step1(m, d)
        q = d.qpos[self._qadr]
        qd = d.qvel[self._dadr]
        err = q_d - q
        kd = 2.0 * np.sqrt(self.kp * self._arm_mass_diagonal())
        tau = self.kp * err + kd * (qd_d - qd) + d.qfrc_bias[self._dadr]
        d.ctrl[self._act] = np.clip(tau, self._tau_lo, self._tau_hi)
        d.ctrl[self._fingers] = grip if self.grip_override is None else self.grip_override
        mujoco.mj_step2(m, d)
        return float(np.abs(err).max())

    def execute(
        self,
        traj: JointTrajectory,
        *,
        stop_event: threading.Event | None = None,
        on_tick: Callable[[float], None] | None = None,
        tick_every_s: float = 0.05,
        settle_s: float = SETTLE_S,
    ) -> ExecutionResult:
        """Track ``traj`` (its t = 0 is now), then hold its last sample for ``settle_s``.

        Args:
            traj: trajectory whose first sample is (within 0.1 rad) the current arm pose.
            stop_event: when set (checked every step) the arm is held where it is for
                ``BRAKE_S`` and the run returns with ``stopped=True``.
            on_tick: called with the absolute simulation time ``data.time`` (s) every
                ``tick_every_s`` of simulated time, e.g. to redraw a viewer.
            tick_every_s: on_tick period, s (> 0).
            settle_s: hold time after the trajectory, s (>= 0).

        Raises:
            UnsafeTrajectory: the trajectory starts away from the current arm pose.
            ConfigError: tick_every_s <= 0 or settle_s < 0.
        """
        if not tick_every_s > 0.0:
            raise ConfigError(f"tick_every_s={tick_every_s!r} s must be > 0")
        if not settle_s >= 0.0:
            raise ConfigError(f"settle_s={settle_s!r} s must be >= 0")
        offset = np.abs(traj.q[0] - self.q)
        if offset.max() > START_TOLERANCE_RAD:
            j = int(offset.argmax())
            raise UnsafeTrajectory(
                f"trajectory starts {offset[j]:.3f} rad away from the current fr3_joint{j + 1} angle; "
                f"allowed {START_TOLERANCE_RAD} rad (re-plan from the current pose)"
            )
        t_end = traj.duration
        n_track = math.ceil(t_end / self.dt)
        n_total = n_track + math.ceil(settle_s / self.dt)
        t0 = float(self.data.time)
        next_tick, next_log = tick_every_s, 0.0
        log_q, log_t = [], []
        max_err, stopped = 0.0, False
        q_fin, g_fin = traj.q[-1], float(traj.gripper[-1])
        zero = np.zeros(7)
        for step in range(n_total):
            t = step * self.dt
            if t >= next_log - 1e-12:
                log_q.append(self.q)
                log_t.append(t)
                next_log += 1.0 / LOG_RATE_HZ
            if stop_event is not None and stop_event.is_set():
                stopped = True
                break
            if step < n_track:
                q_d, qd_d, grip = traj.sample(t)
            else:
                q_d, qd_d, grip = q_fin, zero, g_fin
            max_err = max(max_err, self._control_step(q_d, qd_d, grip))
            if on_tick is not None and (step + 1) * self.dt >= next_tick - 1e-12:
                on_tick(float(self.data.time))
                next_tick += tick_every_s
        if stopped:
            self._brake(on_tick, tick_every_s)
        mujoco.mj_forward(self.model, self.data)
        tcp = self.data.site_xpos[self.scene.tcp_site_id]
        final_err = float(np.linalg.norm(self.kin.fk(np.asarray(q_fin))[:3, 3] - tcp))
        log_q.append(self.q)
        log_t.append(float(self.data.time) - t0)
        return ExecutionResult(
            completed=not stopped, stopped=stopped, duration_s=float(self.data.time) - t0,
            max_tracking_error_rad=max_err, final_tcp_error_m=final_err,
            q_log=np.array(log_q), t_log=np.array(log_t),
        )

    def _brake(self, on_tick: Callable[[float], None] | None, tick_every_s: float) -> None:
        """E-STOP: hold the pose at the moment of the stop, at zero velocity, for BRAKE_S."""
        q_hold = self.q
        grip = self.gripper
        zero = np.zeros(7)
        next_tick = float(self.data.time) + tick_every_s
        for _ in range(math.ceil(BRAKE_S / self.dt)):
            self._control_step(q_hold, zero, grip)
            if on_tick is not None and self.data.time >= next_tick - 1e-12:
                on_tick(float(self.data.time))
                next_tick += tick_every_s

    def set_gripper(
        self,
        half_opening: float,
        settle_s: float = 0.5,
        *,
        stop_event: threading.Event | None = None,
        on_tick: Callable[[float], None] | None = None,
        tick_every_s: float = 0.05,
    ) -> ExecutionResult:
        """Command both fingers to ``half_opening`` m (0 closed .. 0.0425 open) while holding the arm.

        Raises:
            ConfigError: half_opening outside [0, 0.0425] m or settle_s <= 0.
        """
        if not (0.0 <= half_opening <= GRIPPER_MAX):
            raise ConfigError(f"half_opening={half_opening!r} m out of range; allowed [0, {GRIPPER_MAX}] m")
        if not settle_s > 0.0:
            raise ConfigError(f"settle_s={settle_s!r} s must be > 0")
        traj = hold(self.q, float(half_opening), float(settle_s), kin=self.kin)
        return self.execute(traj, stop_event=stop_event, on_tick=on_tick, tick_every_s=tick_every_s, settle_s=0.0)


__all__ = ["KP", "ExecutionResult", "SimArmController"]
