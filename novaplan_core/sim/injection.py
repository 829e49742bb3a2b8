"""Failure injection for recovery demos: make the simulated world go wrong on purpose, at a chosen step.

``--inject KIND@STEP`` (repeatable) perturbs the physics of that step's execution:

- ``slip``: once the carried object is lifted clear of its support, the grasp gives
  way: its friction drops and the fingers loosen to the open stroke, and it falls.
- ``misplace``: after the step has settled, the object is knocked off its place: when it
  was set on a support it is left 2-3 cm off centre on it (a push can fix that); else it
  lands 5-8 cm away, on the table or on whatever is there (a part knocked onto its board).
- ``jam``: after the step has settled, the object is left tilted with one edge resting
  on the rim of what it was placed on (a part caught on a socket edge); physics then
  keeps it there or lets it settle. A push (non-prehensile poke) can seat it.

Nothing here feeds a decision: the loop's critic has to notice what happened from the
camera. The injected events are logged as ``injected``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.sim.scene import GRIPPER_STROKE
from novaplan_core.sim.world import SimWorld

KINDS = ("slip", "misplace", "jam")
"""Injectable failures."""
SLIP_LIFT_M = 0.03
"""Slip triggers once the carried object is this far above where it started, metres."""
SLIP_FRICTION_FACTOR = 0.02
"""The slipping object's sliding friction is scaled by this for the rest of the step."""
MISPLACE_DISTANCE_M = (0.05, 0.08)
"""A misplaced object with no support lands this far (uniform range) from where it was put, metres."""
MISPLACE_ON_SUPPORT_M = (0.02, 0.03)
"""A misplaced object on a support is left this far (uniform range) off centre on it, metres."""
JAM_TILT_DEG = 22.0
"""A jammed object is left tilted by this much about a horizontal axis, degrees."""

JAM_OVERLAP_M = 0.001
"""A jammed object set down overlapping anything deeper than this is raised first, metres."""
JAM_RAISE_STEP_M = 0.001
"""... in steps of this, metres ..."""
JAM_MAX_RAISE_M = 0.05
"""... by at most this, metres."""

_SPEC = re.compile(r"^(?P<kind>[a-z_]+)@(?P<step>\d+)$")


@dataclass(frozen=True)
class Injection:
    """One failure to inject: ``kind`` at (1-based) step ``step``."""

    kind: str
    step: int

    def __str__(self) -> str:
        return f"{self.kind}@{self.step}"


def parse_injections(specs: list[str] | tuple[str, ...] | None) -> tuple[Injection, ...]:
    """``["slip@2", "jam@3"]`` -> Injections; raises ConfigError naming the bad spec."""
    out: list[Injection] = []
    for spec in specs or ():
        m = _SPEC.match(spec.strip())
        if m is None or m["kind"] not in KINDS or int(m["step"]) < 1:
            raise ConfigError(f"--inject {spec!r}: expected KIND@STEP with KIND one of {list(KINDS)} and STEP >= 1 "
                              "(e.g. slip@2)")
        out.append(Injection(m["kind"], int(m["step"])))
    steps = [i.step for i in out]
    if len(set(steps)) != len(steps):
        raise ConfigError(f"--inject {[str(i) for i in out]}: at most one failure per step")
    return tuple(out)


class Injector:
    """Applies a list of injections to a simulated world, step by step."""

    def __init__(self, world: SimWorld, injections: tuple[Injection, ...], seed: int = 0):
        self.world = world
        self.injections = {i.step: i for i in injections}
        self.rng = np.random.default_rng(seed)
        self._slip: dict | None = None

    def at(self, step: int) -> Injection | None:
        return self.injections.get(step)

    # -- slip ---------------------------------------------------------------------------------
    def begin_step(self, step: int, body: str) -> None:
        """Arm a slip for ``body`` if this step has one."""
        inj = self.at(step)
        self._slip = None
        if inj is not None and inj.kind == "slip":
            z0 = float(self._pos(body)[2])
            self._slip = {"body": body, "z0": z0, "fired": False, "saved": None}

    def on_tick(self, controller: Any) -> dict | None:
        """Call during execution; returns the event record the moment a slip fires."""
        s = self._slip
        if s is None or s["fired"]:
            return None
        if float(self._pos(s["body"])[2]) < s["z0"] + SLIP_LIFT_M:
            return None
        m = self.world.model
        gids = self._geoms(s["body"])
        s["saved"] = (m.geom_friction[gids].copy(), m.geom_priority[gids].copy())
        # Contact friction is the larger of the pair's unless one geom has priority: give the
        # object priority so its own (now slippery) friction is what the fingers get.
        m.geom_friction[gids, 0] *= SLIP_FRICTION_FACTOR
        m.geom_priority[gids] = 10
        controller.grip_override = GRIPPER_STROKE / 2.0
        s["controller"] = controller
        s["fired"] = True
        return {"failure": "slip", "body": s["body"], "at_height_m": float(self._pos(s["body"])[2])}

    def end_step(self) -> None:
        """Restore what a slip changed."""
        s = self._slip
        if s is not None and s["saved"] is not None:
            gids = self._geoms(s["body"])
            self.world.model.geom_friction[gids], self.world.model.geom_priority[gids] = s["saved"]
            s["controller"].grip_override = None
        self._slip = None

    # -- after the step -----------------------------------------------------------------------
    def after_step(self, step: int, body: str, support: str | None) -> dict | None:
        """Misplace or jam ``body`` after the step settled; returns the event record."""
        inj = self.at(step)
        if inj is None or inj.kind == "slip":
            return None
        w = self.world
        adr = self._qadr(body)
        with w.lock:
            p = w.data.qpos[adr:adr + 3].copy()
            half = self._half_height(body)
            if inj.kind == "misplace":
                ang = self.rng.uniform(0, 2 * np.pi)
                on_support = support is not None and p[2] > half + 0.01
                dist = self.rng.uniform(*(MISPLACE_ON_SUPPORT_M if on_support else MISPLACE_DISTANCE_M))
                z = p[2] + 0.002 if on_support else half + 0.002
                new = np.array([p[0] + dist * np.cos(ang), p[1] + dist * np.sin(ang), z])
                new[:2] = np.clip(new[:2], [0.33, -0.27], [0.64, 0.27])
                w.data.qpos[adr:adr + 3] = new
                if not on_support:
                    w.data.qpos[adr + 3:adr + 7] = [np.cos(ang / 2), 0.0, 0.0, np.sin(ang / 2)]
                raised = self._clear_overlap(body, adr)  # knocked onto a board or a block: it lands on top
                record = {"failure": "misplace", "body": body, "moved_m": float(np.linalg.norm(new[:2] - p[:2])),
                          "raised_m": raised}
            else:  # jam: tilted on the support's rim
                axis_ang = self.rng.uniform(0, 2 * np.pi)
                tilt = np.radians(JAM_TILT_DEG)
                axis = np.array([np.cos(axis_ang), np.sin(axis_ang), 0.0])
                q_tilt = np.array([np.cos(tilt / 2), *(np.sin(tilt / 2) * axis)])
                q = np.zeros(4)
                mujoco.mju_mulQuat(q, q_tilt, w.data.qpos[adr + 3:adr + 7].copy())  # tilted, keeping its turn
                shift = np.cross([0.0, 0.0, 1.0], axis) * half * 0.8
                new = p + np.array([shift[0], shift[1], half * np.sin(tilt) + 0.003])
                w.data.qpos[adr:adr + 3] = new
                w.data.qpos[adr + 3:adr + 7] = q
                raised = self._clear_overlap(body, adr)
                record = {"failure": "jam", "raised_m": raised, "body": body, "tilt_deg": JAM_TILT_DEG, "support": support}
            w.data.qvel[:] = 0.0
            mujoco.mj_forward(w.model, w.data)
            for _ in range(250):  # let it come to rest where physics puts it
                mujoco.mj_step(w.model, w.data)
        return record

    # -- helpers ------------------------------------------------------------------------------
    def _clear_overlap(self, body: str, adr: int) -> float:
        """Raise ``body`` until it no longer sinks into anything (a part set tilted in its socket, or knocked
        over its board, would overlap it and be thrown out by the contact); returns the rise, metres."""
        w = self.world
        bid = mujoco.mj_name2id(w.model, mujoco.mjtObj.mjOBJ_BODY, body)
        raised = 0.0
        while raised < JAM_MAX_RAISE_M:
            mujoco.mj_forward(w.model, w.data)
            deep = [c for c in w.data.contact[:w.data.ncon]
                    if bid in (w.model.geom_bodyid[c.geom1], w.model.geom_bodyid[c.geom2])
                    and c.dist < -JAM_OVERLAP_M]
            if not deep:
                break
            w.data.qpos[adr + 2] += JAM_RAISE_STEP_M
            raised += JAM_RAISE_STEP_M
        return raised

    def _qadr(self, body: str) -> int:
        table = getattr(self.world.scene, "free_qpos_adr", {})
        if body not in table:
            raise ConfigError(f"cannot inject into {body!r}: not a free object of the scene ({sorted(table)})")
        return int(table[body])

    def _pos(self, body: str) -> np.ndarray:
        adr = self._qadr(body)
        return self.world.data.qpos[adr:adr + 3]

    def _geoms(self, body: str) -> np.ndarray:
        m = self.world.model
        bid = mujoco.mj_name2id(m, mujoco.mjtObj.mjOBJ_BODY, body)
        return np.flatnonzero(m.geom_bodyid == bid)

    def _half_height(self, body: str) -> float:
        m = self.world.model
        g = self._geoms(body)
        return float(max(m.geom_size[g, 2].max() if len(g) else 0.0, 0.01))
