"""The scene as the skills see it: body poses, collision-geom boxes and joints, read from the simulator;
the controller's scales and the hand's limits."""
from __future__ import annotations

from typing import Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation as R

POS_SCALE = 0.05  # metres per unit of the position action (OSC_POSE output_max)
ROT_SCALE = 0.5  # radians per unit of the rotation action
GRIP_OPEN, GRIP_CLOSE = -1.0, 1.0
HAND_MAX_WIDTH = 0.075  # wider objects do not fit between the Panda fingers: grasp their rim
CARRY_HEADROOM = 0.28  # above the start height of the hand the arm runs into its reach limit

_BOX_SIGNS = np.array([[x, y, z] for x in (-1, 1) for y in (-1, 1) for z in (-1, 1)], float)


class Scene:
    """Geometry queries on the live MuJoCo state of a LIBERO env.

    Boxes are world-axis-aligned bounds of collision geoms (from MuJoCo's per-geom AABBs),
    coarse but enough to find surfaces to release onto, heights to clear and grasp sides.
    """

    def __init__(self, env) -> None:
        self.env = env
        self.e = env.env  # the robosuite/LIBERO problem env
        self.m, self.d = env.sim.model, env.sim.data
        m = self.m
        self.collide = (m.geom_contype | m.geom_conaffinity) != 0
        # every body's chain of ancestors, to map geoms to entities (objects/fixtures)
        self._anc: list[set[int]] = []
        for b in range(m.nbody):
            chain, x = {b}, b
            while x != 0:
                x = m.body_parentid[x]
                chain.add(x)
            self._anc.append(chain)
        names = [m.body(b).name for b in range(m.nbody)]
        robot_bodies = {b for b, n in enumerate(names) if n.startswith(("robot0", "gripper0", "mount0"))}
        self.robot = np.array([m.geom_bodyid[g] in robot_bodies for g in range(m.ngeom)])
        self._masks: dict[int, np.ndarray] = {}
        # scenes sit at different heights (floor vs table scenes): limits are relative to the hand's
        # height at the start of the episode
        self.home = np.array(env.env._get_observations()["robot0_eef_pos"], float)
        self.z_cap = float(self.home[2]) + CARRY_HEADROOM

    # --- names
    def entity(self, name: str):
        return self.e.objects_dict.get(name) or self.e.fixtures_dict.get(name)

    def is_entity(self, name: str) -> bool:
        return name in self.e.objects_dict or name in self.e.fixtures_dict

    def is_site(self, name: str) -> bool:
        return name in self.e.object_sites_dict

    def root(self, name: str) -> int:
        """Body id of an object/fixture; for a site, of its parent entity (-1 for table regions)."""
        if self.is_entity(name):
            return self.m.body(self.entity(name).root_body).id
        parent = self.e.object_sites_dict[name].parent_name
        return self.root(parent) if parent and self.is_entity(parent) else -1

    def mask(self, root: int) -> np.ndarray:
        """Geoms on bodies below `root`."""
        if root not in self._masks:
            m = self.m
            self._masks[root] = np.array([root in self._anc[m.geom_bodyid[g]] for g in range(m.ngeom)])
        return self._masks[root]

    # --- poses
    def pos(self, name: str) -> np.ndarray:
        """Body origin of an entity, or a site's position (what LIBERO's predicates compare)."""
        if self.is_entity(name):
            return self.d.xpos[self.root(name)].copy()
        return self.d.site(name).xpos.copy()

    def joint_q(self, joint: str) -> float:
        return float(self.d.qpos[self.m.jnt_qposadr[self.m.joint(joint).id]])

    def holds(self, pred: str, args: Sequence[str]) -> bool:
        """Evaluate a goal atom with LIBERO's own predicate code."""
        return bool(self.e._eval_predicate([pred, *args]))

    # --- boxes
    def boxes(self) -> tuple[np.ndarray, np.ndarray]:
        """World AABB (lo, hi) of every geom, shape (ngeom, 3) each."""
        m, d = self.m, self.d
        c, hs = m.geom_aabb[:, :3], m.geom_aabb[:, 3:]
        local = c[:, None, :] + hs[:, None, :] * _BOX_SIGNS[None]
        world = np.einsum("gij,gkj->gki", d.geom_xmat.reshape(-1, 3, 3), local) + d.geom_xpos[:, None, :]
        return world.min(1), world.max(1)

    def entity_box(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self.boxes()
        sel = self.mask(self.root(name)) & self.collide
        return lo[sel].min(0), hi[sel].max(0)

    def entity_points(self, name: str, z_band: Optional[tuple[float, float]] = None) -> np.ndarray:
        """Corner points (n, 3) of an entity's collision geoms, for its footprint; with `z_band`,
        only of the geoms whose boxes overlap that height range."""
        m, d = self.m, self.d
        sel = self.mask(self.root(name)) & self.collide
        if z_band is not None:
            lo, hi = self.boxes()
            sel &= (hi[:, 2] > z_band[0]) & (lo[:, 2] < z_band[1])
        sel = np.flatnonzero(sel)
        c, hs = m.geom_aabb[sel, :3], m.geom_aabb[sel, 3:]
        local = c[:, None, :] + hs[:, None, :] * _BOX_SIGNS[None]
        world = np.einsum("gij,gkj->gki", d.geom_xmat[sel].reshape(-1, 3, 3), local) + d.geom_xpos[sel][:, None, :]
        return world.reshape(-1, 3)

    def obstacles(self, exclude: Sequence[int] = ()) -> tuple[np.ndarray, np.ndarray]:
        """Boxes of collision geoms that are neither the robot nor below an excluded body."""
        lo, hi = self.boxes()
        sel = self.collide & ~self.robot
        for r in exclude:
            if r >= 0:
                sel &= ~self.mask(r)
        sel &= hi[:, 2] < self.z_cap + 0.15  # walls and the like never matter for table-top motions
        return lo[sel], hi[sel]

    def top_over(self, xy: np.ndarray, rad: float, exclude: Sequence[int] = ()) -> float:
        """Highest box top overlapping a square of half-size `rad` around `xy`."""
        lo, hi = self.obstacles(exclude)
        hit = np.all((lo[:, :2] - rad < xy) & (xy < hi[:, :2] + rad), axis=1)
        return float(hi[hit, 2].max()) if hit.any() else 0.0

    def corridor_top(self, a: np.ndarray, b: np.ndarray, margin: float, exclude: Sequence[int] = ()) -> float:
        """Highest box top within `margin` of the straight xy path from a to b."""
        lo, hi = self.obstacles(exclude)
        pts = a[None, :2] + (b[:2] - a[:2])[None] * np.linspace(0, 1, 25)[:, None]
        hit = np.any(np.all((lo[None, :, :2] - margin < pts[:, None]) & (pts[:, None] < hi[None, :, :2] + margin), -1), 0)
        return float(hi[hit, 2].max()) if hit.any() else 0.0


def _yaw_to(base: R, axis_xy: np.ndarray) -> R:
    """`base` turned about world z so that the gripper's closing axis (local y) lies along
    `axis_xy`; the hand is symmetric, so the smaller of the two turns is taken."""
    cur = base.apply([0.0, 1.0, 0.0])[:2]
    d = np.arctan2(axis_xy[1], axis_xy[0]) - np.arctan2(cur[1], cur[0])
    d = (d + np.pi / 2) % np.pi - np.pi / 2
    return R.from_euler("z", d) * base


def _rect_gap(lo: np.ndarray, hi: np.ndarray, c: np.ndarray, u: np.ndarray, hl: float, hw: float) -> np.ndarray:
    """Signed xy gap between boxes (lo, hi) and a rectangle centred at c with half-length hl along
    unit u and half-width hw across it (negative: overlap). Separating-axis test on the
    rectangle's axes only, which is exact enough for the near-axis-aligned scenes of LIBERO."""
    v = np.array([-u[1], u[0]])
    corners = np.stack([np.stack([lo[:, 0], lo[:, 1]], 1), np.stack([hi[:, 0], lo[:, 1]], 1),
                        np.stack([lo[:, 0], hi[:, 1]], 1), np.stack([hi[:, 0], hi[:, 1]], 1)], 1) - c
    pu, pv = corners @ u, corners @ v
    gu = np.maximum(pu.min(1) - hl, -hl - pu.max(1))
    gv = np.maximum(pv.min(1) - hw, -hw - pv.max(1))
    return np.maximum(gu, gv)
