"""Scene props beyond the blocks: containers, drawer units, slot bases, an FMB-like board and parts,
a watering can and a plant pot.

Each prop is a frozen dataclass that knows its geometry and adds its bodies to an
``MjSpec`` world body (``build``). Object names follow ``<kind>_<colour>`` like the
blocks (``block_red``): ``cup_yellow``, ``drawer_green``, ``slot_blue``,
``fmb_base_red``, ``u_purple``, ``bar_yellow``, ``arch_green``, ``can_cyan``,
``pot_white``. Every visible surface has a speckled texture (point trackers need
texture to lock on) in a colour away from skin. Fixed props (containers, drawer
cabinets, bases, the pot) have no joint; drawers slide on one slide joint
(``<name>_slide``, qpos = opening in metres); parts and the can have free joints
(``<name>_free``).

Local frames: the origin of every prop is on the table (z = 0) under its centre,
+x along its yaw; a drawer unit's +x is the direction it opens.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import ClassVar, Protocol

import mujoco
import numpy as np

from novaplan_core.errors import ConfigError
from novaplan_core.priors.fmb_kit import (  # noqa: F401  (PART_GRASP_FACE, PART_HEIGHT re-exported for sim modules)
    PART_BOXES,
    PART_GRASP_FACE,
    PART_HEIGHT,
    part_bottom,
    part_footprint,
)
from novaplan_core.sim.scene import BLOCK_COLORS, BLOCK_SIZE, CONTACT_SOLREF

PROP_COLORS: dict[str, tuple[float, float, float]] = {
    **BLOCK_COLORS,
    "black": (0.07, 0.07, 0.08),
    "cyan": (0.05, 0.62, 0.72),
    "purple": (0.50, 0.18, 0.72),
    "white": (0.86, 0.86, 0.84),
}
"""Named prop colours (linear RGB in [0, 1]). Blocks' four plus black, cyan, purple and white: all
far from skin (hue ~22 deg, saturation ~0.4) and, except the block colours, outside the block
colour masks of ``perception.segmentation``."""

CABINET_RGB = (0.80, 0.81, 0.86)
"""Cabinet and drawer-box colour of a drawer unit: a cool light grey (saturation 0.07, no colour mask matches)."""
DARK_RGB = (0.20, 0.22, 0.25)
"""Spout and rose of the watering can: dark grey."""
SOIL_RGB = (0.22, 0.15, 0.10)
"""Potting soil: dark brown (value 0.22, far darker than skin)."""
LEAF_RGB = (0.35, 0.50, 0.28)
"""Plant leaves: a muted sage green (saturation 0.44, below the green block mask's 0.51)."""
CONTAINER_RGB: dict[str, tuple[float, float, float]] = {
    "red": (0.88, 0.50, 0.64),
    "yellow": (0.93, 0.91, 0.55),
    "blue": (0.525, 0.60, 0.90),
    "green": (0.525, 0.80, 0.575),
}
"""Container colours: pale tints of the block colours (OpenCV saturation 89-110, below the block
masks' 130), so a block in its container stays separable by colour. Their hues avoid skin's
(OpenCV 0-25): the red container is a rose (hue 169), the yellow one a lemon (hue 28)."""
PASTEL_MIX = 0.5
"""A container of another colour is tinted toward white by this fraction of it."""

TIGHT_CLEARANCE = 0.003
"""Inner width minus block edge of a tight container, metres: a block yawed by more than ~3 degrees
no longer fits (a square of edge a yawed by t spans a (cos t + sin t))."""
PROP_DENSITY = 1100.0
"""Density of the FMB parts (ABS-like plastic), kg/m^3."""
STATIC_FRICTION = (1.0, 0.02, 0.002)
"""Sliding, torsional, rolling friction of prop surfaces."""


def prop_rgb(color: str) -> tuple[float, float, float]:
    """RGB of a named prop colour; ConfigError listing the names if unknown."""
    if color not in PROP_COLORS:
        raise ConfigError(f"unknown prop colour {color!r}; known: {sorted(PROP_COLORS)}")
    return PROP_COLORS[color]


def _quat_yaw(yaw_deg: float) -> list[float]:
    h = math.radians(yaw_deg) / 2.0
    return [math.cos(h), 0.0, 0.0, math.sin(h)]


def _rot_yaw(yaw_deg: float) -> np.ndarray:
    c, s = math.cos(math.radians(yaw_deg)), math.sin(math.radians(yaw_deg))
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def speckled_material(spec: mujoco.MjSpec, name: str, rgb: tuple[float, float, float],
                      speckle: float = 0.25) -> str:
    """Add a speckled cube texture + material (marks at 55% brightness); returns the material name."""
    spec.add_texture(
        name=f"tex_{name}", type=mujoco.mjtTexture.mjTEXTURE_CUBE, builtin=mujoco.mjtBuiltin.mjBUILTIN_FLAT,
        mark=mujoco.mjtMark.mjMARK_RANDOM, random=speckle, width=16, height=16,
        rgb1=list(rgb), rgb2=list(rgb), markrgb=[0.55 * c for c in rgb],
    )
    spec.add_material(name=f"mat_{name}", textures=["", f"tex_{name}"] + [""] * 8)
    return f"mat_{name}"


def _box(body: mujoco.MjsBody, name: str, center, half, material: str, **kw) -> None:
    body.add_geom(name=name, type=mujoco.mjtGeom.mjGEOM_BOX, size=list(half), pos=list(center),
                  material=material, friction=list(STATIC_FRICTION), **kw)


def plate_boxes(half_x: float, half_y: float, holes: list[tuple[float, float, float, float]]
                ) -> list[tuple[float, float, float, float]]:
    """Boxes that tile a rectangle [-hx, hx] x [-hy, hy] minus a union of rectangular holes.

    Args:
        holes: (x0, x1, y0, y1) rectangles, may overlap.

    Returns:
        (cx, cy, half_x, half_y) boxes: vertical strips between the holes' x edges, each split
        into the y intervals no hole covers.
    """
    xs = sorted({-half_x, half_x, *[min(max(v, -half_x), half_x) for h in holes for v in h[:2]]})
    out = []
    for xa, xb in zip(xs[:-1], xs[1:]):
        if xb - xa < 1e-9:
            continue
        xm = 0.5 * (xa + xb)
        cover = sorted((h[2], h[3]) for h in holes if h[0] < xm < h[1])
        y = -half_y
        for y0, y1 in [*cover, (half_y, half_y)]:
            if y0 - y > 1e-9:
                out.append((xm, 0.5 * (y + y0), 0.5 * (xb - xa), 0.5 * (y0 - y)))
            y = max(y, y1)
    return out


class Prop(Protocol):
    """What the scene builder needs from a prop."""

    kind: ClassVar[str]
    """Object kind."""
    movable: ClassVar[bool]
    """Whether it is on a free joint."""

    @property
    def color(self) -> str: ...

    @property
    def name(self) -> str: ...

    def build(self, spec: mujoco.MjSpec) -> None: ...

    def footprint(self) -> tuple[float, float, float]: ...


@dataclass(frozen=True)
class Container:
    """An open box (cup, container, saucer) on the table; fixed."""

    kind: ClassVar[str] = "cup"
    """Object kind (the parser's noun class)."""
    movable: ClassVar[bool] = False
    """Fixed to the table (no joint, or only a drawer's slide)."""
    color: str
    """Colour name (PROP_COLORS); the box is a pale tint of it (CONTAINER_RGB)."""
    xy: tuple[float, float]
    """Centre on the table, world frame, metres."""
    yaw_deg: float = 0.0
    """Turn about world z, degrees."""
    clearance: float = 0.02
    """Inner width minus the block edge (50.8 mm), metres; TIGHT_CLEARANCE for a jamming fit."""
    wall_height: float = 0.035
    """Height of the walls above the table, metres (a seated block sticks out ~2 cm to be grasped)."""
    wall: float = 0.006
    """Wall thickness, metres."""
    floor: float = 0.006
    """Floor thickness, metres (a seated block's bottom is at this height)."""

    @classmethod
    def tight(cls, color: str, xy: tuple[float, float], yaw_deg: float = 0.0) -> Container:
        """The low-tolerance variant (the paper's yellow cup)."""
        return cls(color=color, xy=xy, yaw_deg=yaw_deg, clearance=TIGHT_CLEARANCE)

    @property
    def name(self) -> str:
        return f"cup_{self.color}"

    @property
    def inner_half(self) -> float:
        """Half the inner width, metres."""
        return 0.5 * (BLOCK_SIZE + self.clearance)

    def footprint(self) -> tuple[float, float, float]:
        """(x, y, radius) of a disc covering the prop on the table, metres."""
        return (*self.xy, math.sqrt(2.0) * (self.inner_half + self.wall))

    def build(self, spec: mujoco.MjSpec) -> None:
        if self.clearance <= 0 or self.wall <= 0 or self.wall_height <= self.floor:
            raise ConfigError(f"container {self.name}: clearance={self.clearance}, wall={self.wall} must be > 0 "
                              f"and wall_height={self.wall_height} > floor={self.floor}")
        rgb = CONTAINER_RGB.get(self.color) or tuple(
            PASTEL_MIX * c + (1 - PASTEL_MIX) * 0.95 for c in prop_rgb(self.color))
        mat = speckled_material(spec, self.name, rgb)  # type: ignore[arg-type]
        b = spec.worldbody.add_body(name=self.name, pos=[*self.xy, 0.0], quat=_quat_yaw(self.yaw_deg))
        a, w, h = self.inner_half, self.wall, self.wall_height
        _box(b, f"{self.name}_floor", (0, 0, self.floor / 2), (a + w, a + w, self.floor / 2), mat)
        for s in (-1, 1):
            _box(b, f"{self.name}_wall_x{s:+d}", (s * (a + w / 2), 0, h / 2), (w / 2, a + w, h / 2), mat)
            _box(b, f"{self.name}_wall_y{s:+d}", (0, s * (a + w / 2), h / 2), (a, w / 2, h / 2), mat)


@dataclass(frozen=True)
class DrawerUnit:
    """A fixed cabinet with one drawer on a slide joint and a bar handle in the drawer's colour.

    Local frame: +x is the direction the drawer opens (its front faces +x). ``yaw_deg`` = 90
    makes it open toward world +y (image right in the front camera), -90 toward image left.
    """

    kind: ClassVar[str] = "drawer"
    """Object kind (the parser's noun class)."""
    movable: ClassVar[bool] = False
    """Fixed to the table (no joint, or only a drawer's slide)."""
    color: str
    """Handle colour name (the drawer is named after it, e.g. "drawer_green")."""
    xy: tuple[float, float]
    """Cabinet centre on the table, world frame, metres."""
    yaw_deg: float = 90.0
    """Opening direction as a world yaw, degrees (0 = +x)."""
    opening: float = 0.0
    """Initial opening, metres in [0, travel]."""
    travel: float = 0.12
    """Slide range, metres."""
    depth: float = 0.22
    """Cabinet size along the opening axis, metres."""
    width: float = 0.22
    """Cabinet size across the opening axis, metres."""
    height: float = 0.13
    """Cabinet height, metres (its top is a surface objects can be put on)."""
    wall: float = 0.008
    """Cabinet wall thickness, metres."""
    drawer_mass: float = 0.8
    """Mass of the drawer (box, front and handle), kilograms."""
    damping: float = 4.0
    """Slide damping, N s/m."""
    frictionloss: float = 0.5
    """Dry friction of the slide, N (keeps a released drawer where it was left)."""

    @property
    def name(self) -> str:
        return f"drawer_{self.color}"

    @property
    def joint(self) -> str:
        return f"{self.name}_slide"

    @property
    def cabinet(self) -> str:
        return f"{self.name}_cabinet"

    # Geometry in the drawer body frame (equal to the cabinet frame when closed). The drawer box
    # keeps 3-4 mm from the cabinet walls and 12 mm below its top: it slides without touching.
    @property
    def _box_half_y(self) -> float:
        return self.width / 2 - self.wall - 0.004

    @property
    def _floor_z(self) -> float:
        return self.wall + 0.003

    @property
    def _back_x(self) -> float:
        return -self.depth / 2 + self.wall + 0.01

    PANEL: ClassVar[float] = 0.012
    """Drawer front panel thickness, metres."""
    HANDLE_STANDOFF: ClassVar[float] = 0.04
    """Gap between the front panel and the handle bar, metres: room for fingers, or for a gripper
    finger beside the bar. A fully open (85 mm) jaw centred on the bar would reach 60 mm back, past
    the front; it straddles the bar >= 12 mm off-centre instead (``grasping.proposer``)."""
    HANDLE_HALF: ClassVar[tuple[float, float, float]] = (0.01, 0.06, 0.01)
    """Half extents of the handle bar (along the axis, across, vertical), metres: 20 mm thick."""
    HANDLE_BELOW_TOP: ClassVar[float] = 0.03
    """The handle's axis is this far below the cabinet top, metres: high enough that a top-down
    gripper holding it keeps its housing (40 mm above the pad centre) over the cabinet top."""

    @property
    def handle_local(self) -> np.ndarray:
        """(3,) centre of the handle bar in the drawer body frame, metres."""
        return np.array([self.depth / 2 + self.HANDLE_STANDOFF + self.HANDLE_HALF[0], 0.0,
                         self.height - self.HANDLE_BELOW_TOP])

    @property
    def interior_local(self) -> tuple[np.ndarray, np.ndarray]:
        """(centre (3,), half extents (3,)) of the drawer's inner volume above its floor, drawer frame."""
        x0, x1 = self._back_x + 0.006, self.depth / 2 - self.PANEL
        z0, z1 = self._floor_z + 0.006, self.height - self.wall - 0.003
        y = self._box_half_y - 0.006
        return np.array([(x0 + x1) / 2, 0.0, (z0 + z1) / 2]), np.array([(x1 - x0) / 2, y, (z1 - z0) / 2])

    @property
    def floor_z(self) -> float:
        """Height of the drawer's inner floor above the table, metres."""
        return self._floor_z + 0.006

    def R_world_unit(self) -> np.ndarray:
        """(3, 3) rotation of the unit (and drawer) frame in the world."""
        return _rot_yaw(self.yaw_deg)

    def footprint(self) -> tuple[float, float, float]:
        ax = self.R_world_unit()[:, 0]
        c = np.array(self.xy) + ax[:2] * (self.travel / 2)
        return (float(c[0]), float(c[1]), 0.5 * math.hypot(self.depth + self.travel + 0.05, self.width))

    def build(self, spec: mujoco.MjSpec) -> None:
        if not 0.0 <= self.opening <= self.travel:
            raise ConfigError(f"drawer {self.name}: opening={self.opening} m outside [0, travel={self.travel}]")
        if self.travel > self.depth - 0.06:
            raise ConfigError(f"drawer {self.name}: travel={self.travel} m needs depth > travel + 0.06 m")
        mat = speckled_material(spec, f"{self.name}_cabinet", CABINET_RGB)
        hmat = speckled_material(spec, f"{self.name}_handle", prop_rgb(self.color))
        cab = spec.worldbody.add_body(name=self.cabinet, pos=[*self.xy, 0.0], quat=_quat_yaw(self.yaw_deg))
        D, W, H, w = self.depth, self.width, self.height, self.wall
        _box(cab, f"{self.cabinet}_bottom", (0, 0, w / 2), (D / 2, W / 2, w / 2), mat)
        _box(cab, f"{self.cabinet}_top", (0, 0, H - w / 2), (D / 2, W / 2, w / 2), mat)
        for s in (-1, 1):
            _box(cab, f"{self.cabinet}_side{s:+d}", (0, s * (W / 2 - w / 2), H / 2), (D / 2, w / 2, H / 2 - w), mat)
        _box(cab, f"{self.cabinet}_back", (-D / 2 + w / 2, 0, H / 2), (w / 2, W / 2 - w, H / 2 - w), mat)
        drw = cab.add_body(name=self.name, pos=[0, 0, 0])
        drw.add_joint(name=self.joint, type=mujoco.mjtJoint.mjJNT_SLIDE, axis=[1, 0, 0], range=[0.0, self.travel],
                      damping=self.damping, frictionloss=self.frictionloss, armature=0.02)
        hy, fz, bx, P = self._box_half_y, self._floor_z, self._back_x, self.PANEL
        box_top = H - w - 0.012
        front_x = D / 2 - P
        parts = [
            ("floor", ((bx + front_x) / 2, 0, fz + 0.003), ((front_x - bx) / 2, hy, 0.003)),
            ("back", (bx + 0.003, 0, (fz + box_top) / 2), (0.003, hy, (box_top - fz) / 2)),
            ("side-1", ((bx + front_x) / 2, -hy + 0.003, (fz + box_top) / 2), ((front_x - bx) / 2, 0.003, (box_top - fz) / 2)),
            ("side+1", ((bx + front_x) / 2, hy - 0.003, (fz + box_top) / 2), ((front_x - bx) / 2, 0.003, (box_top - fz) / 2)),
            ("front", (D / 2 - P / 2, 0, H / 2), (P / 2, W / 2 - w - 0.001, H / 2 - w - 0.001)),
        ]
        # Masses by volume share so the drawer weighs drawer_mass in total.
        vol = [8 * h[0] * h[1] * h[2] for _, _, h in parts]
        for (n, c, h), v in zip(parts, vol):
            _box(drw, f"{self.name}_{n}", c, h, mat, mass=0.85 * self.drawer_mass * v / sum(vol))
        hc = self.handle_local
        hx, hyy, hz = self.HANDLE_HALF
        _box(drw, f"{self.name}_handle", hc, (hx, hyy, hz), hmat, mass=0.1 * self.drawer_mass,
             solref=list(CONTACT_SOLREF), condim=4)
        for s in (-1, 1):
            _box(drw, f"{self.name}_post{s:+d}", (D / 2 + self.HANDLE_STANDOFF / 2, s * (hyy - 0.008), hc[2]),
                 (self.HANDLE_STANDOFF / 2, 0.006, 0.006), hmat, mass=0.025 * self.drawer_mass)


@dataclass(frozen=True)
class SlotBase:
    """A fixed block with a square slot (hole) in its top for block insertion."""

    kind: ClassVar[str] = "slot"
    """Object kind (the parser's noun class)."""
    movable: ClassVar[bool] = False
    """Fixed to the table (no joint, or only a drawer's slide)."""
    color: str
    """Colour name of the base (PROP_COLORS)."""
    xy: tuple[float, float]
    """Centre on the table, world frame, metres."""
    yaw_deg: float = 0.0
    """Turn about world z, degrees (the slot is square to it)."""
    slot_width: float = BLOCK_SIZE + 0.006
    """Inner width of the slot, metres (3 mm clearance per side for the 50.8 mm block)."""
    slot_depth: float = 0.03
    """Depth of the slot below the top surface, metres."""
    size: float = 0.16
    """Edge of the square base, metres."""
    height: float = 0.05
    """Height of the top surface, metres."""

    @property
    def name(self) -> str:
        return f"slot_{self.color}"

    @property
    def slot_bottom_z(self) -> float:
        return self.height - self.slot_depth

    def footprint(self) -> tuple[float, float, float]:
        return (*self.xy, self.size / math.sqrt(2.0))

    def build(self, spec: mujoco.MjSpec) -> None:
        if not 0 < self.slot_width < self.size - 0.02 or not 0 < self.slot_depth < self.height - 0.005:
            raise ConfigError(f"slot {self.name}: slot_width={self.slot_width} must be in (0, size - 0.02) and "
                              f"slot_depth={self.slot_depth} in (0, height - 0.005)")
        mat = speckled_material(spec, self.name, prop_rgb(self.color))
        b = spec.worldbody.add_body(name=self.name, pos=[*self.xy, 0.0], quat=_quat_yaw(self.yaw_deg))
        s, zb, h = self.size / 2, self.slot_bottom_z, self.height
        _box(b, f"{self.name}_bottom", (0, 0, zb / 2), (s, s, zb / 2), mat)
        a = self.slot_width / 2
        for i, (cx, cy, hx, hy) in enumerate(plate_boxes(s, s, [(-a, a, -a, a)])):
            _box(b, f"{self.name}_rim{i}", (cx, cy, (zb + h) / 2), (hx, hy, (h - zb) / 2), mat)
        b.add_site(name=f"{self.name}_slot", pos=[0, 0, zb], group=5)


@dataclass(frozen=True)
class FmbPart:
    """An FMB-like part (U shape, bar or arch): a compound rigid body on a free joint."""

    kind: ClassVar[str] = "part"
    """Object category; the scene lists a part under its shape ("u", "bar", "arch")."""
    movable: ClassVar[bool] = True
    """On a free joint: the hand can carry it."""
    shape: str
    """One of "u", "bar", "arch"."""
    color: str
    """Colour name (PROP_COLORS)."""
    xy: tuple[float, float]
    """Centre of the part's bounding box on the table, world frame, metres."""
    yaw_deg: float = 0.0
    """Turn about world z, degrees."""

    SHAPES: ClassVar[tuple[str, ...]] = ("u", "bar", "arch")
    """The part shapes there are."""

    @property
    def name(self) -> str:
        return f"{self.shape}_{self.color}"

    def footprint(self) -> tuple[float, float, float]:
        return (*self.xy, 0.06)

    def build(self, spec: mujoco.MjSpec) -> None:
        if self.shape not in self.SHAPES:
            raise ConfigError(f"unknown FMB part shape {self.shape!r}; known: {list(self.SHAPES)}")
        mat = speckled_material(spec, self.name, prop_rgb(self.color))
        b = spec.worldbody.add_body(name=self.name, pos=[*self.xy, -part_bottom(self.shape)],
                                    quat=_quat_yaw(self.yaw_deg))
        b.add_freejoint(name=f"{self.name}_free")
        for i, (c, h) in enumerate(PART_BOXES[self.shape]):
            b.add_geom(name=f"{self.name}_geom{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=list(h), pos=list(c),
                       material=mat, density=PROP_DENSITY, friction=[1.0, 0.02, 0.002],
                       solref=list(CONTACT_SOLREF), condim=4)


@dataclass(frozen=True)
class FmbBase:
    """An FMB-like fixed board with four sockets: recesses shaped like a U part, a bar, the arch's
    two legs and a 2-inch block."""

    kind: ClassVar[str] = "fmb_base"
    """Object kind (the parser's noun class)."""
    movable: ClassVar[bool] = False
    """Fixed to the table (no joint, or only a drawer's slide)."""
    color: str
    """Colour name of the board (PROP_COLORS)."""
    xy: tuple[float, float]
    """Board centre on the table, world frame, metres."""
    yaw_deg: float = 0.0
    """Turn about world z, degrees."""
    clearance: float = 0.0015
    """Gap between a seated part and the socket wall on each side, metres (millimetre precision)."""
    recess_depth: float = 0.015
    """Depth of the sockets, metres."""
    size: tuple[float, float] = (0.30, 0.22)
    """Board extent (x, y), metres."""
    height: float = 0.04
    """Height of the board's top surface, metres."""
    sockets: tuple[tuple[str, float, float], ...] = (
        ("u", -0.075, -0.05), ("bar", 0.075, -0.05), ("arch", -0.075, 0.055), ("block", 0.075, 0.055))
    """(part shape, x, y) of each socket centre in the board frame, metres; each socket is aligned
    with the board (a seated part has the board's yaw, or that plus its symmetry)."""

    def socket_xy(self, shape: str) -> tuple[float, float]:
        """Socket centre in the board frame, metres; ConfigError listing the sockets if unknown."""
        for s, x, y in self.sockets:
            if s == shape:
                return (x, y)
        raise ConfigError(f"{self.name} has no {shape!r} socket; sockets: {[s for s, _, _ in self.sockets]}")

    @property
    def name(self) -> str:
        return f"fmb_base_{self.color}"

    def socket_site(self, shape: str) -> str:
        return f"{self.name}_socket_{shape}"

    @property
    def socket_bottom_z(self) -> float:
        return self.height - self.recess_depth

    def footprint(self) -> tuple[float, float, float]:
        return (*self.xy, 0.5 * math.hypot(*self.size))

    def build(self, spec: mujoco.MjSpec) -> None:
        if not 0 < self.recess_depth < self.height - 0.005:
            raise ConfigError(f"{self.name}: recess_depth={self.recess_depth} must be in (0, height - 0.005)")
        mat = speckled_material(spec, self.name, prop_rgb(self.color))
        b = spec.worldbody.add_body(name=self.name, pos=[*self.xy, 0.0], quat=_quat_yaw(self.yaw_deg))
        hx, hy = self.size[0] / 2, self.size[1] / 2
        zb, h = self.socket_bottom_z, self.height
        _box(b, f"{self.name}_bottom", (0, 0, zb / 2), (hx, hy, zb / 2), mat)
        holes = []
        for shape, sx, sy in self.sockets:
            if shape not in PART_BOXES:
                raise ConfigError(f"{self.name}: unknown socket shape {shape!r}; known: {list(PART_BOXES)}")
            for x0, x1, y0, y1 in part_footprint(shape, self.clearance):
                holes.append((x0 + sx, x1 + sx, y0 + sy, y1 + sy))
            b.add_site(name=self.socket_site(shape), pos=[sx, sy, zb], group=5)
        for x0, x1, y0, y1 in holes:
            if x0 < -hx or x1 > hx or y0 < -hy or y1 > hy:
                raise ConfigError(f"{self.name}: a socket reaches past the board edge (hole {x0:.3f}..{x1:.3f}, "
                                  f"{y0:.3f}..{y1:.3f} m; board half size {hx}, {hy} m)")
        for i, (cx, cy, bx, by) in enumerate(plate_boxes(hx, hy, holes)):
            _box(b, f"{self.name}_top{i}", (cx, cy, (zb + h) / 2), (bx, by, (h - zb) / 2), mat)


@dataclass(frozen=True)
class WateringCan:
    """A watering can on a free joint: cylindrical body, a vertical bar handle at the back (-x) and a
    spout rising toward +x. Body frame origin at the centre of its base."""

    kind: ClassVar[str] = "can"
    """Object kind (the parser's noun class)."""
    movable: ClassVar[bool] = True
    """On a free joint: the hand can carry it."""
    color: str = "cyan"
    """Body colour name (PROP_COLORS), handle included (one-piece plastic, so a colour mask holds the
    handle a grasp needs: ``perception.can``); the spout and its rose are dark grey."""
    xy: tuple[float, float] = (0.45, 0.0)
    """Centre of the base on the table, world frame, metres."""
    yaw_deg: float = 0.0
    """Spout direction as a world yaw, degrees."""

    RADIUS: ClassVar[float] = 0.045
    """Body radius, metres."""
    BODY_HEIGHT: ClassVar[float] = 0.15
    """Body height, metres."""
    HANDLE_X: ClassVar[float] = -0.095
    """x of the handle's grip bar axis, metres (a 41 mm gap to the body for fingers or a pad)."""
    HANDLE_RADIUS: ClassVar[float] = 0.009
    """Grip bar radius, metres (18 mm thick)."""
    HANDLE_Z: ClassVar[tuple[float, float]] = (0.045, 0.125)
    """Grip bar end heights, metres."""
    SPOUT_BASE: ClassVar[tuple[float, float, float]] = (0.04, 0.0, 0.03)
    """Where the spout leaves the body, body frame, metres."""
    SPOUT_TIP: ClassVar[tuple[float, float, float]] = (0.155, 0.0, 0.126)
    """End of the spout (the rose), body frame, metres: the spout rises 40 degrees."""

    @property
    def name(self) -> str:
        return f"can_{self.color}"

    def footprint(self) -> tuple[float, float, float]:
        return (*self.xy, 0.17)

    def build(self, spec: mujoco.MjSpec) -> None:
        mat = speckled_material(spec, self.name, prop_rgb(self.color))
        dmat = speckled_material(spec, f"{self.name}_dark", DARK_RGB)
        b = spec.worldbody.add_body(name=self.name, pos=[*self.xy, 0.0], quat=_quat_yaw(self.yaw_deg))
        b.add_freejoint(name=f"{self.name}_free")
        kw = dict(friction=[1.0, 0.02, 0.002], solref=list(CONTACT_SOLREF), condim=4)
        b.add_geom(name=f"{self.name}_body", type=mujoco.mjtGeom.mjGEOM_CYLINDER,
                   size=[self.RADIUS, self.BODY_HEIGHT / 2, 0], pos=[0, 0, self.BODY_HEIGHT / 2],
                   material=mat, mass=0.22, **kw)
        z0, z1 = self.HANDLE_Z
        b.add_geom(name=f"{self.name}_handle", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[self.HANDLE_RADIUS, 0, 0],
                   fromto=[self.HANDLE_X, 0, z0, self.HANDLE_X, 0, z1], material=mat, mass=0.02, **kw)
        for i, z in enumerate((z0, z1)):
            half = (-self.RADIUS - self.HANDLE_X) / 2 + 0.004
            b.add_geom(name=f"{self.name}_strut{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[half, 0.007, 0.007],
                       pos=[self.HANDLE_X + half - 0.004, 0, z], material=mat, mass=0.01, **kw)
        b.add_geom(name=f"{self.name}_spout", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.008, 0, 0],
                   fromto=[*self.SPOUT_BASE, *self.SPOUT_TIP], material=dmat, mass=0.015, **kw)
        b.add_geom(name=f"{self.name}_rose", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[0.014, 0.006, 0],
                   pos=list(self.SPOUT_TIP), quat=[math.cos(0.436), 0, math.sin(0.436), 0], material=dmat,
                   mass=0.005, **kw)


@dataclass(frozen=True)
class PlantPot:
    """A fixed plant pot: round open pot (a ring of wall boxes), soil and a low plant."""

    kind: ClassVar[str] = "pot"
    """Object kind (the parser's noun class)."""
    movable: ClassVar[bool] = False
    """Fixed to the table (no joint, or only a drawer's slide)."""
    color: str = "white"
    """Pot colour name (PROP_COLORS)."""
    xy: tuple[float, float] = (0.45, 0.2)
    """Centre on the table, world frame, metres."""
    radius: float = 0.07
    """Outer radius, metres."""
    height: float = 0.10
    """Rim height, metres."""

    PLANT_TOP: ClassVar[float] = 0.045
    """How far the leaves rise above the rim, metres."""
    PLANT_RADIUS: ClassVar[float] = 0.032
    """Radius the leaves spread to, metres."""

    @property
    def name(self) -> str:
        return f"pot_{self.color}"

    def footprint(self) -> tuple[float, float, float]:
        return (*self.xy, self.radius)

    def build(self, spec: mujoco.MjSpec) -> None:
        mat = speckled_material(spec, self.name, prop_rgb(self.color))
        smat = speckled_material(spec, f"{self.name}_soil", SOIL_RGB)
        lmat = speckled_material(spec, f"{self.name}_leaf", LEAF_RGB)
        b = spec.worldbody.add_body(name=self.name, pos=[*self.xy, 0.0])
        r, h, w, n = self.radius, self.height, 0.008, 12  # 8 mm walls, 12 segments round
        b.add_geom(name=f"{self.name}_base", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r - w, 0.005, 0],
                   pos=[0, 0, 0.005], material=mat)
        half_len = (r - w / 2) * math.tan(math.pi / n) + 0.002
        for i in range(n):
            a = 2 * math.pi * i / n
            b.add_geom(name=f"{self.name}_wall{i}", type=mujoco.mjtGeom.mjGEOM_BOX, size=[w / 2, half_len, h / 2],
                       pos=[(r - w / 2) * math.cos(a), (r - w / 2) * math.sin(a), h / 2],
                       quat=_quat_yaw(math.degrees(a)), material=mat)
        b.add_geom(name=f"{self.name}_soil", type=mujoco.mjtGeom.mjGEOM_CYLINDER, size=[r - w, 0.005, 0],
                   pos=[0, 0, h - 0.02], material=smat, contype=0, conaffinity=0)
        for i in range(5):
            a = 2 * math.pi * i / 5
            tip = [self.PLANT_RADIUS * math.cos(a), self.PLANT_RADIUS * math.sin(a), h + self.PLANT_TOP]
            b.add_geom(name=f"{self.name}_leaf{i}", type=mujoco.mjtGeom.mjGEOM_CAPSULE, size=[0.006, 0, 0],
                       fromto=[0, 0, h - 0.015, *tip], material=lmat, contype=0, conaffinity=0)


def example_props(task: str) -> tuple[Prop, ...]:
    """Prop sets for the paper's tasks (a starting layout; the task suite may place its own).

    Tasks: "color_sorting", "hidden_object_search", "block_insertion", "open_drawer",
    "water_plant", "fmb_assembly".
    """
    sets: dict[str, tuple[Prop, ...]] = {
        "color_sorting": (
            Container.tight("yellow", (0.58, -0.18)), Container("blue", (0.58, 0.0)), Container("red", (0.58, 0.18)),
        ),
        "hidden_object_search": (
            DrawerUnit("black", (0.42, -0.17), yaw_deg=-90.0), DrawerUnit("green", (0.42, 0.17), yaw_deg=90.0),
        ),
        "block_insertion": (SlotBase("blue", (0.55, 0.12)),),
        "open_drawer": (DrawerUnit("green", (0.45, 0.0), yaw_deg=90.0),),
        "water_plant": (WateringCan("cyan", (0.45, -0.12), yaw_deg=90.0), PlantPot("white", (0.45, 0.17))),
        "fmb_assembly": (
            FmbBase("red", (0.50, 0.0)),
            FmbPart("u", "purple", (0.38, -0.24)), FmbPart("bar", "yellow", (0.62, -0.24)),
            FmbPart("arch", "green", (0.38, 0.24)),
        ),
    }
    if task not in sets:
        raise ConfigError(f"unknown task {task!r}; known: {sorted(sets)}")
    return sets[task]


__all__ = [
    "CONTAINER_RGB", "PART_BOXES", "PROP_COLORS", "TIGHT_CLEARANCE", "Container", "DrawerUnit", "FmbBase", "FmbPart", "PlantPot",
    "Prop", "SlotBase", "WateringCan", "example_props", "part_bottom", "part_footprint", "plate_boxes", "prop_rgb",
    "speckled_material",
]
