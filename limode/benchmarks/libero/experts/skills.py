"""Skills: phase machines that emit OSC_POSE delta actions (why each works the way it does is in its docstring)."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional, Sequence

import numpy as np
from scipy.spatial.transform import Rotation as R

from limode.benchmarks.libero.experts.scene import (GRIP_CLOSE, GRIP_OPEN, HAND_MAX_WIDTH, ROT_SCALE, Scene, _rect_gap,
                                                    _yaw_to)


class Skill:
    """A phase machine that emits actions. Subclasses implement `step(obs)`.

    `done` is set once the skill has run through its phases (successfully or not: the plan
    checks the predicate afterwards); `max_steps` bounds a skill that gets stuck.
    """

    max_steps = 400

    def __init__(self, scene: Scene, topdown: R) -> None:
        self.scene = scene
        self.topdown = topdown  # canonical top-down hand orientation of this episode
        self.rot = topdown
        self.phase, self.t, self.steps = 0, 0, 0
        self.done = False

    # shared P-controller on the OSC_POSE delta action
    def servo(self, obs: dict, goal: np.ndarray, grip: float, gain: float = 10.0, vmax: float = 1.0) -> np.ndarray:
        a = np.zeros(7)
        a[:3] = np.clip((goal - obs["robot0_eef_pos"]) * gain, -vmax, vmax)
        err = (self.rot * R.from_quat(obs["robot0_eef_quat"]).inv()).as_rotvec()
        a[3:6] = np.clip(err / ROT_SCALE * 2.0, -1.0, 1.0)
        a[6] = grip
        return a

    def rot_err(self, obs: dict) -> float:
        return float(np.linalg.norm((self.rot * R.from_quat(obs["robot0_eef_quat"]).inv()).as_rotvec()))

    def advance(self, cond: bool, to: Optional[int] = None) -> None:
        if cond:
            self.phase, self.t = (self.phase + 1 if to is None else to), 0

    def act(self, obs: dict) -> np.ndarray:
        self.steps += 1
        self.t += 1
        a = self.step(obs)
        if self.steps >= self.max_steps:
            self.done = True
        return a

    def step(self, obs: dict) -> np.ndarray:  # pragma: no cover - abstract
        raise NotImplementedError


@dataclass
class _Grasp:
    xy_off: np.ndarray  # grasp point minus object body origin (xy), held fixed while carrying
    rot: R
    depth: float  # below the object's top
    rim: bool


class PickPlace(Skill):
    """Top-down pick of `obj`, place on/in `target` (an object or a site).

    Why these choices:
    - Objects up to 7.5 cm across are grasped at their centre across the short side of their
      footprint; wider ones (bowls, plates, mugs) on the rim, the side picked by the clearance of
      fingers and hand from the neighbours (a tall box next to a bowl blocks that side).
    - The carry height clears every obstacle along the straight path; the goal is corrected by
      the measured object position, so grasp offsets and slip do not shift the drop point.
    - Release happens with the object's bottom ~1 cm above the surface under the target, found
      from the geom boxes (the basket floor, a plate's rim, a drawer bottom).
    - A miss (fingers closed on nothing, or object left behind on lift) restarts the pick.
    """

    max_steps = 700

    def __init__(self, scene: Scene, topdown: R, obj: str, target: Optional[str], relation: str,
                 place_at: Optional[np.ndarray] = None) -> None:
        """`target` names an object or site; with `target=None`, `place_at` is a table xy."""
        super().__init__(scene, topdown)
        self.obj, self.target, self.relation = obj, target, relation
        self.place_at = None if place_at is None else np.asarray(place_at, float)
        self.oroot = scene.root(obj)
        self.retries = 0
        self.prev_eef = np.zeros(3)
        self.grasp = self._plan_grasp()
        self.rot = self.grasp.rot
        self.phase = 0

    # --- planning
    def _plan_grasp(self) -> _Grasp:
        sc = self.scene
        pts = sc.entity_points(self.obj)
        p = sc.pos(self.obj)
        top = float(pts[:, 2].max())
        xy = pts[:, :2]
        ctr = 0.5 * (xy.min(0) + xy.max(0))
        cov = np.cov((xy - xy.mean(0)).T)
        w, v = np.linalg.eigh(cov)
        short = v[:, 0]
        long_ = v[:, 1]
        ext_s = float(np.ptp(xy @ short))
        ext_l = float(np.ptp(xy @ long_))
        lo, hi = sc.obstacles((self.oroot,))
        if ext_s <= HAND_MAX_WIDTH:
            # centre grasp, closing across the short side (keep the current yaw for round objects)
            axis = short if ext_l > 1.15 * ext_s else self.topdown.apply([0.0, 1.0, 0.0])[:2]
            depth = min(0.035, 0.6 * (top - p[2] + 0.02))
            gz = top - depth
            cands = []
            for s in (0.0, -0.015, 0.015, -0.025, 0.025):
                c = ctr + s * long_ if ext_l > 1.15 * ext_s else ctr
                cands.append((c, axis))
                if ext_l <= 1.15 * ext_s:
                    break
            best = max(cands, key=lambda ca: self._clearance(lo, hi, ca[0], ca[1], gz) - 0.2 * np.linalg.norm(ca[0] - ctr))
            # a centre grasp that already clears the neighbours is preferred to a shifted one
            if self._clearance(lo, hi, cands[0][0], axis, gz) > 0.0:
                best = cands[0]
            return _Grasp(best[0] - p[:2], _yaw_to(self.topdown, best[1]), depth, False)
        # rim grasp: fingers straddle the wall, closing axis radial
        depth = 0.015
        gz = top - depth
        best, score = None, -np.inf
        for ang in np.linspace(0, 2 * np.pi, 8, endpoint=False):
            d = np.array([np.cos(ang), np.sin(ang)])
            r = 0.5 * float(np.ptp(xy @ d)) - 0.007
            c = ctr + d * r
            s = self._clearance(lo, hi, c, d, gz)
            s += 0.004 * float(d @ np.array([-1.0, 0.0]))  # mild preference for the side facing the robot
            s -= 0.002 * float(abs(np.sin(2 * ang)) > 0.5)  # and for axis-aligned sides
            if s > score:
                best, score = (c, d), s
        c, d = best
        return _Grasp(c - p[:2], _yaw_to(self.topdown, d), depth, True)

    @staticmethod
    def _clearance(lo: np.ndarray, hi: np.ndarray, c: np.ndarray, axis: np.ndarray, gz: float) -> float:
        """Smallest gap between the neighbours and the fingers (at the grasp height) or the hand
        (4 cm higher); rectangles approximate the Panda hand seen from above."""
        if len(lo) == 0:
            return 1.0
        axis = axis / np.linalg.norm(axis)
        gap = np.inf
        for hl, hw, zmin in ((0.05, 0.012, gz + 0.003), (0.11, 0.035, gz + 0.04)):
            sel = hi[:, 2] > zmin
            if sel.any():
                gap = min(gap, float(_rect_gap(lo[sel], hi[sel], c, axis, hl, hw).min()))
        return gap if np.isfinite(gap) else 1.0

    def _place_xy(self, half: float) -> np.ndarray:
        """Where the object's origin should go. Objects: the target's origin. Sites: the point of
        the site box with the lowest obstacles over the object's footprint (the open part of a
        drawer rather than under the cabinet top; the middle of a basket), closest to the centre."""
        sc = self.scene
        if self.place_at is not None:
            return self.place_at
        if sc.is_entity(self.target):
            return sc.pos(self.target)[:2]
        site = sc.e.object_sites_dict[self.target]
        c = sc.d.site(self.target).xpos.copy()
        mat = sc.d.site(self.target).xmat.reshape(3, 3)
        hs = np.abs(mat @ np.asarray(site.size, float))[:2] if self.relation == "in" else np.asarray(site.size, float)[:2]
        hs = np.maximum(hs - 0.015, 0.0)
        if not np.any(hs > 0.01):
            return c[:2]
        grid = [c[:2] + np.array([i * hs[0], j * hs[1]]) for i in np.linspace(-1, 1, 7) for j in np.linspace(-1, 1, 7)]
        lo, hi = sc.obstacles((self.oroot,))

        def top(q: np.ndarray) -> float:
            hit = np.all((lo[:, :2] - half < q) & (q < hi[:, :2] + half), axis=1)
            return float(hi[hit, 2].max()) if hit.any() else 0.0

        return min(grid, key=lambda q: (round(top(q), 2), float(np.linalg.norm(q - c[:2]))))

    # --- execution
    def _grasp_point(self, obs: dict) -> np.ndarray:
        return obs[self.obj + "_pos"][:2] + self.grasp.xy_off if self.obj + "_pos" in obs else self.scene.pos(self.obj)[:2] + self.grasp.xy_off

    def _obj_pos(self, obs: dict) -> np.ndarray:
        key = self.obj + "_pos"
        return np.asarray(obs[key]) if key in obs else self.scene.pos(self.obj)

    def _restart(self) -> None:
        self.retries += 1
        if self.retries > 3:
            self.done = True
            return
        self.grasp = self._plan_grasp()
        self.rot = self.grasp.rot
        self.phase, self.t = 1, 0

    def step(self, obs: dict) -> np.ndarray:
        a = self._step(obs)
        self.prev_eef = obs["robot0_eef_pos"].copy()
        return a

    def _step(self, obs: dict) -> np.ndarray:
        sc = self.scene
        eef = obs["robot0_eef_pos"]
        p = self._obj_pos(obs)
        ph = self.phase
        if ph == 0:  # rise (if needed) while turning the hand to the grasp orientation
            safe = max(eef[2], sc.entity_box(self.obj)[1][2] + 0.10)
            goal = np.array([eef[0], eef[1], min(safe, sc.z_cap)])
            self.advance(self.rot_err(obs) < 0.15 or self.t > 60)
            return self.servo(obs, goal, GRIP_OPEN, 10)
        if ph == 1:  # above the grasp point
            top = sc.entity_box(self.obj)[1][2]
            g = self._grasp_point(obs)
            goal = np.array([g[0], g[1], max(top + 0.08, min(eef[2], top + 0.2))])
            err = np.linalg.norm(goal[:2] - eef[:2])
            self.advance((err < 0.007 and abs(goal[2] - eef[2]) < 0.03 and self.rot_err(obs) < 0.1)
                         or (self.t > 150 and err < 0.02))
            return self.servo(obs, goal, GRIP_OPEN, 12)
        if ph == 2:  # descend
            top = sc.entity_box(self.obj)[1][2]
            self.gz = top - self.grasp.depth
            g = self._grasp_point(obs)
            goal = np.array([g[0], g[1], self.gz])
            self.advance(abs(self.gz - eef[2]) < 0.006 or self.t > 60)
            return self.servo(obs, goal, GRIP_OPEN, 8, 0.6)
        if ph == 3:  # close
            self.advance(self.t >= 12)
            if self.phase == 4:
                self._start_carry(obs)
            return self.servo(obs, np.array([*eef[:2], self.gz]), GRIP_CLOSE, 8)
        if ph == 4:  # lift
            goal = np.array([eef[0], eef[1], self.carry])
            width = float(obs["robot0_gripper_qpos"][0] - obs["robot0_gripper_qpos"][1])
            if width < 0.004 or (self.t > 10 and p[2] - self.z0 < 0.01 and eef[2] - self.z0 > 0.05):
                self._restart()  # fingers met each other, or the object stayed down: missed
                return self.servo(obs, np.array([eef[0], eef[1], eef[2] + 0.05]), GRIP_OPEN)
            self.advance(eef[2] > self.carry - 0.02)
            return self.servo(obs, goal, GRIP_CLOSE, 12)
        if ph == 5:  # carry above the target
            tp = self._place_xy(self.half) if self.relation == "in" and self.t % 20 == 1 else self.tp
            self.tp = tp
            goal = eef + np.r_[tp - p[:2], 0.0]
            goal[2] = self.carry
            err = np.linalg.norm(tp - p[:2])
            speed = np.linalg.norm(eef - self.prev_eef) * 20.0  # m/s at 20 Hz
            self.advance((err < 0.006 and speed < 0.05) or self.t > 150)
            return self.servo(obs, goal, GRIP_CLOSE, 12)
        if ph == 6:  # lower onto the surface
            want = self.surf + 0.012
            bottom = p[2] + self.bot_off
            goal = eef + np.r_[self.tp - p[:2], want - bottom]
            self.advance(bottom < want + 0.004 or self.t > 100)
            return self.servo(obs, goal, GRIP_CLOSE, 8, 0.5)
        if ph == 7:  # release
            self.advance(self.t >= 10)
            return self.servo(obs, eef, GRIP_OPEN)
        # retreat straight up
        goal = np.array([eef[0], eef[1], self.carry + 0.05])
        self.done = self.t > 15 or eef[2] > self.carry
        return self.servo(obs, goal, GRIP_OPEN, 8)

    def _start_carry(self, obs: dict) -> None:
        sc = self.scene
        p = self._obj_pos(obs)
        lo, hi = sc.entity_box(self.obj)
        self.z0 = p[2]
        self.bot_off = lo[2] - p[2]
        self.half = 0.5 * float(min(hi[0] - lo[0], hi[1] - lo[1]))
        self.tp = self._place_xy(self.half if self.relation == "in" else 0.02)
        excl = (self.oroot,)
        self.surf = sc.top_over(self.tp, 0.02, excl)
        hang = obs["robot0_eef_pos"][2] - lo[2]
        clear = sc.corridor_top(p, self.tp, 0.06, excl)
        self.carry = min(max(clear, self.surf) + 0.05 + hang, sc.z_cap)


class _Articulated(Skill):
    """Shared set-up for drawer skills: the joint, the direction the drawer opens in, the handle."""

    def __init__(self, scene: Scene, topdown: R, name: str, joints: Sequence[str]) -> None:
        super().__init__(scene, topdown)
        m, d = scene.m, scene.d
        self.name = name
        self.jname = joints[0]
        j = m.joint(self.jname).id
        bid = m.jnt_bodyid[j]
        axis = d.xmat[bid].reshape(3, 3) @ m.jnt_axis[j]
        # LIBERO's cabinets open towards negative joint positions
        self.od = -axis / np.linalg.norm(axis)
        lo, hi = scene.boxes()
        sel = np.flatnonzero((m.geom_bodyid == bid) & scene.collide)
        # the handle bar: the drawer geom that sticks out furthest along the opening direction
        reach = np.maximum(lo[sel] @ self.od, hi[sel] @ self.od)
        bar = sel[int(np.argmax(reach))]
        self.bar = 0.5 * (lo[bar] + hi[bar])
        self.q0 = scene.joint_q(self.jname)
        self.ret = 0
        # hand sideways: approach axis (local z) against the opening direction, fingers closing
        # vertically (local y = +-world z) so that they straddle the horizontal bar; of the two
        # symmetric choices take the smaller turn from top-down (the other winds up the wrist)
        z_ax = -self.od
        cands = []
        for up in (1.0, -1.0):
            y_ax = np.array([0.0, 0.0, up])
            cands.append(R.from_matrix(np.stack([np.cross(y_ax, z_ax), y_ax, z_ax], 1)))
        self.side = min(cands, key=lambda r: (r * topdown.inv()).magnitude())
        self.rot = self.side
        self.pre_phase = 0
        self.fixture_root = int(m.body_rootid[bid])
        self.high: Optional[float] = None

    def above_pre(self, obs: dict, pre: np.ndarray) -> np.ndarray:
        """`pre` raised over whatever stands between the hand and it (a bottle next to the
        cabinet), so that the sideways hand comes down onto the handle's height from above."""
        if self.high is None:
            top = self.scene.corridor_top(obs["robot0_eef_pos"], pre, 0.05, (self.fixture_root,))
            self.high = min(max(pre[2] + 0.04, top + 0.08), self.scene.z_cap)
        return np.array([pre[0], pre[1], self.high])

    def q(self) -> float:
        return self.scene.joint_q(self.jname)

    def prelude(self, obs: dict, grip: float) -> Optional[np.ndarray]:
        """Turn the hand sideways at the start position (the mirror image of `retract`); None
        once it is sideways. Turning it elsewhere (over a drawer just filled) can lock the wrist."""
        eef = obs["robot0_eef_pos"]
        if self.pre_phase == 0:
            if self.t <= 1:
                self.rot = R.from_quat(obs["robot0_eef_quat"])  # keep the orientation on the way
            if (self.side * R.from_quat(obs["robot0_eef_quat"]).inv()).magnitude() < 0.3 \
                    or np.linalg.norm(self.scene.home - eef) < 0.05 or self.t > 80:
                self.pre_phase, self.t = 1, 0  # already sideways, or home: turn now
            else:
                return self.servo(obs, self.scene.home, grip, 10)
        if self.pre_phase == 1:
            self.rot = self.side
            if self.rot_err(obs) < 0.1 or self.t > 40:
                self.pre_phase, self.t = 2, 0
            else:
                return self.servo(obs, eef, grip, 10)
        return None

    def approach(self, obs: dict, pre: np.ndarray, grip: float, tol: float, rot_tol: float,
                 pre_tol: float) -> Optional[np.ndarray]:
        """Phases 0-1 of both drawer skills: turn the hand and go above `pre` (in front of the
        handle), then to `pre`; None once there (phase 2 on)."""
        eef = obs["robot0_eef_pos"]
        if self.phase == 0:
            a = self.prelude(obs, grip)
            if a is not None:
                return a
            goal = self.above_pre(obs, pre)
            self.advance((np.linalg.norm(goal - eef) < tol and self.rot_err(obs) < rot_tol) or self.t > 150)
            return self.servo(obs, goal, grip, 10)
        if self.phase == 1:
            self.advance(np.linalg.norm(pre - eef) < pre_tol or self.t > 60)
            return self.servo(obs, pre, grip, 10)
        return None

    def retract(self, obs: dict, grip: float) -> np.ndarray:
        """Back off the handle, return to the start position with the hand still sideways, then
        turn it top-down there. Turning it near the cabinet drives the wrist into its limits
        (the arm freezes); the way back is the way the hand came."""
        eef = obs["robot0_eef_pos"]
        if self.ret == 0:  # back off along the opening direction, then a little up
            if self.t == 1:
                self.backoff = eef + 0.08 * self.od + np.array([0, 0, 0.03])
            if np.linalg.norm(self.backoff - eef) < 0.015 or self.t > 25:
                self.ret, self.t = 1, 0
            return self.servo(obs, self.backoff, grip, 10)
        if self.ret == 1:  # home, still sideways
            if np.linalg.norm(self.scene.home - eef) < 0.04 or self.t > 80:
                self.ret, self.t = 2, 0
                self.rot = self.topdown
            return self.servo(obs, self.scene.home, grip, 10)
        self.done = self.rot_err(obs) < 0.1 or self.t > 40
        return self.servo(obs, self.scene.home, grip, 10)

    def bar_now(self) -> np.ndarray:
        """Handle position now: the drawer moves by -q along the opening direction."""
        return self.bar + (self.q0 - self.q()) * self.od

    def bar_closed(self) -> np.ndarray:
        return self.bar + self.q0 * self.od


class PullOpen(_Articulated):
    """Open a drawer: grasp the handle bar with a sideways hand and pull.

    A top-down hook fails on middle/bottom drawers (the hand hits the handle above, and the
    fingers are too thick for the 1.6 cm gap behind the bar); a sideways hand with vertically
    closing fingers grips the bar itself.
    """

    def step(self, obs: dict) -> np.ndarray:
        eef = obs["robot0_eef_pos"]
        od = self.od
        bar = self.bar_now()
        pre = bar + 0.12 * od
        a = self.approach(obs, pre, GRIP_OPEN, 0.01, 0.08, 0.006)
        if a is not None:
            return a
        ph = self.phase
        if ph == 2:  # approach along -od
            goal = bar + 0.004 * od
            self.advance(np.linalg.norm(goal - eef) < 0.005 or self.t > 80)
            return self.servo(obs, goal, GRIP_OPEN, 8, 0.5)
        if ph == 3:
            self.advance(self.t >= 12)
            return self.servo(obs, bar + 0.004 * od, GRIP_CLOSE, 8)
        if ph == 4:  # pull
            goal = bar + 0.05 * od
            self.advance(self.q() < -0.155 or self.t > 150)
            return self.servo(obs, goal, GRIP_CLOSE, 6, 0.5)
        if ph == 5:
            self.advance(self.t >= 8)
            return self.servo(obs, eef, GRIP_OPEN)
        return self.retract(obs, GRIP_OPEN)


class PushClose(_Articulated):
    """Close a drawer: push its handle bar home with the closed, sideways hand (the fingertips
    lead, nothing else of the arm is at that height in front of the cabinet)."""

    def step(self, obs: dict) -> np.ndarray:
        od = self.od
        bar = self.bar_now()
        pre = bar + 0.10 * od
        a = self.approach(obs, pre, GRIP_CLOSE, 0.012, 0.1, 0.008)
        if a is not None:
            return a
        if self.phase == 2:  # push past the closed position (the joint limit stops the drawer)
            goal = self.bar_closed() - 0.02 * od
            self.advance(self.q() > 0.004 or self.t > 150)
            return self.servo(obs, goal, GRIP_CLOSE, 8, 0.6)
        return self.retract(obs, GRIP_CLOSE)


class PushDoorClosed(Skill):
    """Close a hinged door (the microwave's): push its free edge with the closed, top-down hand
    along the arc it travels while closing, like the knob.

    LIBERO's microwave is closed when its hinge q > -0.005 and q rises while closing; the push
    direction at a door point r (from the hinge) is axis x r. The hand comes down beside the door
    on the side it must be pushed from, at a third of the door's height.
    """

    max_steps = 350

    def __init__(self, scene: Scene, topdown: R, name: str, joints: Sequence[str]) -> None:
        super().__init__(scene, topdown)
        m, d = scene.m, scene.d
        self.jname = joints[0]
        self.j = m.joint(self.jname).id
        self.bid = m.jnt_bodyid[self.j]
        lo, hi = scene.boxes()
        sel = (m.geom_bodyid == self.bid) & scene.collide
        self.z = float(lo[sel, 2].min() + 0.35 * (hi[sel, 2].max() - lo[sel, 2].min()))
        self.top = float(hi[sel, 2].max())
        # door width: farthest corner of the door's boxes from the axis, in the door's frame
        anchor = d.xanchor[self.j]
        pts = np.concatenate([lo[sel], hi[sel]])[:, :2] - anchor[:2]
        self.radius = 0.8 * float(np.linalg.norm(pts, axis=1).max())
        # the free edge's direction from the axis, in the door body's frame (fixed while it swings)
        ctr = 0.5 * (lo[sel].min(0) + hi[sel].max(0))
        self.local_dir = d.xmat[self.bid].reshape(3, 3).T @ np.r_[ctr[:2] - anchor[:2], 0.0]
        self.rot = topdown

    def q(self) -> float:
        return self.scene.joint_q(self.jname)

    def _edge(self, lead: float) -> tuple[np.ndarray, np.ndarray]:
        """Contact point at `radius` on the door (turned `lead` rad further closed) and the
        closing direction there."""
        d = self.scene.d
        axis = d.xaxis[self.j]
        anchor = d.xanchor[self.j]
        v = d.xmat[self.bid].reshape(3, 3) @ self.local_dir
        v = np.r_[v[:2], 0.0]
        v /= max(np.linalg.norm(v), 1e-9)
        v = R.from_rotvec(axis * lead).apply(v)
        tang = np.cross(axis, v)
        tang[2] = 0.0
        tang /= max(np.linalg.norm(tang), 1e-9)
        p = np.r_[anchor[:2] + self.radius * v[:2], self.z]
        return p, tang

    def step(self, obs: dict) -> np.ndarray:
        eef = obs["robot0_eef_pos"]
        ph = self.phase
        p, tang = self._edge(0.0)
        start = p - 0.05 * tang
        if ph == 0:  # above the start point, clear of the door's top
            goal = np.r_[start[:2], max(self.top + 0.06, eef[2] if self.t < 3 else 0.0)]
            self.advance((np.linalg.norm(goal[:2] - eef[:2]) < 0.01 and self.rot_err(obs) < 0.1) or self.t > 150)
            return self.servo(obs, goal, GRIP_CLOSE, 10)
        if ph == 1:
            self.advance(abs(start[2] - eef[2]) < 0.008 or self.t > 80)
            return self.servo(obs, start, GRIP_CLOSE, 10, 0.6)
        if ph == 2:  # sweep along the arc
            goal, _ = self._edge(0.5)
            self.advance(self.q() > 0.0 or self.t > 200)
            return self.servo(obs, goal, GRIP_CLOSE, 8, 0.6)
        goal = eef - 0.06 * tang + np.array([0, 0, 0.04])
        self.done = self.t > 12
        return self.servo(obs, goal, GRIP_CLOSE)


class TurnKnob(Skill):
    """Turn the flat stove's knob (hinge about world z; on when q >= 0.5, off when q < 0).

    The knob is a disc with a fin on top; closed fingers push the fin's end tangentially and
    keep following it along the arc (a straight push loses contact after ~0.3 rad).
    """

    def __init__(self, scene: Scene, topdown: R, stove: str, on: bool) -> None:
        super().__init__(scene, topdown)
        m, d = scene.m, scene.d
        fixture = scene.entity(stove)
        self.jname = [j for j in fixture.joints if "button" in j][0] if any("button" in j for j in fixture.joints) else fixture.joints[0]
        j = m.joint(self.jname).id
        self.center = d.xanchor[j].copy()
        self.sign = 1.0 if on else -1.0
        bid = m.jnt_bodyid[j]
        lo, hi = scene.boxes()
        sel = np.flatnonzero((m.geom_bodyid == bid) & scene.collide)
        self.fin = sel[int(np.argmax(hi[sel, 2]))]
        top = float(hi[self.fin, 2])
        base_top = float(np.min(hi[sel, 2]))
        self.z = 0.5 * (top + base_top) + 0.004
        self.rot = R.from_euler("z", np.pi / 2) * topdown
        # push at 3.5 cm from the axis, on the fin's long arm (which reaches 5.2 cm)
        self.r_contact = 0.035
        self.end_dir0 = self._end_dir()

    def q(self) -> float:
        return self.scene.joint_q(self.jname)

    def _fin_axis(self) -> np.ndarray:
        """Unit xy direction of the fin's long side, now."""
        d, m = self.scene.d, self.scene.m
        mat = d.geom_xmat[self.fin].reshape(3, 3)
        hs = m.geom_size[self.fin]
        horiz = [(hs[k] * np.linalg.norm(mat[:2, k]), mat[:2, k] / max(np.linalg.norm(mat[:2, k]), 1e-9)) for k in range(3)]
        return max(horiz, key=lambda h: h[0])[1]

    def _end_dir(self) -> np.ndarray:
        """The fin's long arm: the fin box is off-centre towards it."""
        a = self._fin_axis()
        off = self.scene.d.geom_xpos[self.fin][:2] - self.center[:2]
        return a if a @ off > 0 else -a

    def _contact(self, lead: float) -> np.ndarray:
        """Point on the fin end side at radius r_contact, turned `lead` rad further."""
        a = self._fin_axis()
        a = a if a @ self.end_dir0 > 0 else -a  # keep following the same end of the fin
        c, s = np.cos(lead), np.sin(lead)
        r = self.r_contact * np.array([c * a[0] - s * a[1], s * a[0] + c * a[1]])
        return np.array([self.center[0] + r[0], self.center[1] + r[1], self.z])

    def step(self, obs: dict) -> np.ndarray:
        eef = obs["robot0_eef_pos"]
        ph = self.phase
        p = self._contact(0.0)
        tang = self.sign * np.cross([0, 0, 1.0], p - np.r_[self.center[:2], self.z])
        tang /= np.linalg.norm(tang)
        start = p - tang * 0.032
        if ph == 0:
            goal = start + np.array([0, 0, 0.08])
            self.advance((np.linalg.norm(goal - eef) < 0.01 and self.rot_err(obs) < 0.1) or self.t > 150)
            return self.servo(obs, goal, GRIP_CLOSE, 12)
        if ph == 1:
            self.advance(abs(start[2] - eef[2]) < 0.005 or self.t > 80)
            return self.servo(obs, start, GRIP_CLOSE, 8, 0.5)
        if ph == 2:  # push along the arc, aiming ahead of the fin's current angle
            goal = self._contact(self.sign * 0.5)
            q = self.q()
            reached = q > 0.8 if self.sign > 0 else q < -0.002
            self.advance(reached or self.t > 200)
            return self.servo(obs, goal, GRIP_CLOSE, 6, 0.4)
        goal = eef + np.array([0, 0, 0.06])
        self.done = self.t > 10
        return self.servo(obs, goal, GRIP_CLOSE)
