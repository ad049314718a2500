"""Planning: a goal's predicates as a short list of skill steps over the scene."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation as R

from limode.benchmarks.libero.experts.goal import Goal
from limode.benchmarks.libero.experts.scene import Scene
from limode.benchmarks.libero.experts.skills import PickPlace, PullOpen, PushClose, PushDoorClosed, Skill, TurnKnob


@dataclass
class Step:
    """One plan entry: the skill kind and its arguments, and the atom it should make true
    (checked after the skill to retry it, and before it to skip it)."""

    kind: str
    args: tuple[str, ...]
    check: Optional[tuple[str, tuple[str, ...]]] = None


def _articulation(scene: Scene, name: str) -> tuple[list[str], str]:
    """Non-free joints that LIBERO reads for Open/Close of `name`, and their MuJoCo type."""
    e = scene.e
    if scene.is_site(name):
        joints = list(e.object_sites_dict[name].joints or [])
    elif scene.is_entity(name):
        joints = list(scene.entity(name).joints or [])
    else:
        raise ValueError(f"unknown goal argument {name!r}")
    m = scene.m
    joints = [j for j in joints if m.jnt_type[m.joint(j).id] != 0]  # drop free joints
    if not joints:
        return [], "none"
    kind = {2: "slide", 3: "hinge"}.get(int(m.jnt_type[m.joint(joints[0]).id]), "other")
    return joints, kind


def _container(scene: Scene, region: str) -> Optional[str]:
    """The articulated thing (a drawer site) that must be open to put something in `region`."""
    if scene.is_site(region):
        joints, _ = _articulation(scene, region)
        if joints:
            return region
        parent = scene.e.object_sites_dict[region].parent_name
        if parent and scene.is_entity(parent) and _articulation(scene, parent)[0]:
            return parent
    return None


def plan_goal(scene: Scene, goal: Goal) -> list[Step]:
    """Order the goal's atoms into skills.

    Order: stand-alone Close/Open (in goal order), knobs, then placements; a placement into a
    drawer is preceded by opening it and followed by closing it when the goal asks for that;
    an object that others are placed on is placed first (stacking a bowl that then moves would
    spill it).
    """
    for pred, args in goal:
        for a in args:
            if not (scene.is_site(a) or scene.is_entity(a)):
                raise ValueError(f"goal argument {a!r} of {pred} is not in the scene")
    places = [(p, a) for p, a in goal if p in ("on", "in")]
    for p, a in goal:
        if p not in ("on", "in", "open", "close", "turnon", "turnoff"):
            raise NotImplementedError(f"no scripted skill for the predicate {p!r} ({p}{a})")
    # containers that placements need opened
    needs = {}
    for p, a in places:
        if p == "in":
            c = _container(scene, a[1])
            if c is not None:
                joints, kind = _articulation(scene, c)
                if kind != "slide":
                    raise NotImplementedError(
                        f"no scripted skill to put {a[0]} into {a[1]}: it lies inside the hinged {c} "
                        "(a front insertion with a sideways grasp is not implemented)")
                needs[a] = c
    closed_after = {c: ("close", (c,)) in goal or ("close", (scene.e.object_sites_dict[c].parent_name,)) in goal
                    if scene.is_site(c) else ("close", (c,)) in goal for c in needs.values()}
    steps: list[Step] = []
    handled_close = {c for c, v in closed_after.items() if v}
    for p, a in goal:
        if p in ("open", "close"):
            if p == "close" and a[0] in handled_close:
                continue
            if p == "open" and a[0] in needs.values():
                continue
            joints, kind = _articulation(scene, a[0])
            if kind != "slide" and not (p == "close" and kind == "hinge"):
                raise NotImplementedError(f"no scripted skill for {p}({a[0]}): its joint is a {kind}; "
                                          "drawers (slide joints) open and close, doors only close")
            steps.append(Step(p, a, (p, a)))
    for p, a in goal:
        if p in ("turnon", "turnoff"):
            ent = scene.entity(a[0])
            if ent is None or not any("button" in j for j in ent.joints):
                raise NotImplementedError(f"no scripted skill for {p}({a[0]}): only the flat stove's knob is implemented")
            steps.append(Step(p, a, (p, a)))
    # placements: objects that others go onto come first
    moved = {a[0] for _, a in places}
    order = sorted(places, key=lambda pa: 0 if any(o[1] == pa[1][0] for _, o in places) else
                   (1 if pa[1][1] not in moved else 2))
    for p, a in order:
        c = needs.get(a)
        if c is not None:
            if not scene.holds("open", (c,)) and _in_drawer_path(scene, a[0], c):
                steps.append(Step("clear", (a[0], c)))
            steps.append(Step("open", (c,), ("open", (c,))))
        steps.append(Step("pick", a, (p, a)))
        if c is not None and closed_after.get(c):
            steps.append(Step("close", (c,), ("close", (c,))))
    return steps


def _drawer_sweep(scene: Scene, drawer: str, travel: float = 0.16) -> tuple[np.ndarray, np.ndarray]:
    """xy bounds of the space an opened drawer will fill (its boxes, pulled out by `travel`)."""
    m = scene.m
    joints, _ = _articulation(scene, drawer)
    j = m.joint(joints[0]).id
    bid = m.jnt_bodyid[j]
    od = -(scene.d.xmat[bid].reshape(3, 3) @ m.jnt_axis[j])
    q = scene.joint_q(joints[0])
    lo, hi = scene.boxes()
    sel = (m.geom_bodyid == bid) & scene.collide
    shift = (travel + q) * od  # from the current opening to the full one
    return lo[sel, :2].min(0) + np.minimum(shift[:2], 0), hi[sel, :2].max(0) + np.maximum(shift[:2], 0)


def _in_drawer_path(scene: Scene, obj: str, drawer: str, margin: float = 0.05) -> bool:
    """True when `obj` stands where the opened drawer (plus the hand around it) will be."""
    lo, hi = _drawer_sweep(scene, drawer)
    olo, ohi = scene.entity_box(obj)
    return bool(np.all(olo[:2] < hi + margin) and np.all(ohi[:2] > lo - margin))


def _free_spot(scene: Scene, obj: str, avoid: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """A table spot near `obj`, clear of other things and of the `avoid` xy box, where `obj`
    can wait while a drawer is opened over its old place."""
    p = scene.pos(obj)[:2]
    olo, ohi = scene.entity_box(obj)
    half = 0.5 * float(np.max(ohi[:2] - olo[:2]))
    excl = (scene.root(obj),)
    lo, hi = scene.obstacles(excl)
    base = scene.top_over(p, 0.01, excl)
    best, cost = p, np.inf
    for dx in np.arange(-0.25, 0.2501, 0.025):
        for dy in np.arange(-0.3, 0.3001, 0.025):
            q = p + np.array([dx, dy])
            if np.all(q > avoid[0] - half - 0.07) and np.all(q < avoid[1] + half + 0.07):
                continue
            r = half + 0.04
            hit = np.all((lo[:, :2] - r < q) & (q < hi[:, :2] + r), axis=1)
            if hit.any() and hi[hit, 2].max() > base + 0.005:
                continue
            c = np.linalg.norm(q - p) + 0.2 * np.linalg.norm(q - scene.home[:2])
            if c < cost:
                best, cost = q, c
    return best


def _make_skill(scene: Scene, topdown: R, step: Step) -> Skill:
    if step.kind == "clear":
        obj, drawer = step.args
        spot = _free_spot(scene, obj, _drawer_sweep(scene, drawer))
        return PickPlace(scene, topdown, obj, None, "on", place_at=spot)
    if step.kind == "pick":
        relation = step.check[0] if step.check else "on"
        return PickPlace(scene, topdown, step.args[0], step.args[1], relation)
    if step.kind in ("open", "close"):
        joints, kind = _articulation(scene, step.args[0])
        if kind == "hinge":
            return PushDoorClosed(scene, topdown, step.args[0], joints)
        cls = PullOpen if step.kind == "open" else PushClose
        return cls(scene, topdown, step.args[0], joints)
    if step.kind in ("turnon", "turnoff"):
        return TurnKnob(scene, topdown, step.args[0], on=step.kind == "turnon")
    raise NotImplementedError(step.kind)
