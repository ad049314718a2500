"""Scripted experts for LIBERO, composed from a task's BDDL goal.

LIBERO ships no demonstrations, so demonstrations come from these experts. An expert reads the
goal predicates (`parse_goal`), turns them into a short plan of skills (`plan_goal`) and runs the
skills one after the other with a P-controller on the OSC_POSE delta action. Every skill reads
the scene from the simulator (body poses, collision-geom boxes, joint positions) rather than
from hand-written per-task numbers, so one expert covers the suites' tasks from any layout.

Skills (why each works the way it does is in its docstring):
- `PickPlace`: top-down grasp (across the short side, or on the rim for objects wider than the
  hand's 8 cm opening), lift over the obstacles on the way, lower onto / into the target, release.
- `PullOpen` / `PushClose`: drawers (prismatic joints), the handle bar grasped with a sideways hand.
- `PushDoorClosed`: hinged doors (the microwave), pushed shut along their arc.
- `TurnKnob`: the flat stove's knob, pushed along its arc with closed fingers.

The plan opens a drawer before putting something into it (first moving the object out of the
drawer's way when the drawer would open onto it) and closes it afterwards when the goal says so.
Not covered (`LiberoExpert` raises NotImplementedError): opening hinged doors, putting things
into the microwave. Known weak spots: the white cabinet's drawers (the sideways hand they need
is out of the arm's reach), the moka pot and frying pan (too wide for a centre grasp, solid or
handled so a rim grasp slips), the knob when the stove stands far from the robot.

Predicate semantics mirror `libero.libero.envs.predicates`: `On(a, b)` needs a's body origin
within 3 cm of b's in xy and contact; `In(a, site)` needs a's origin inside the site box;
Open/Close/TurnOn/TurnOff read the fixture's joint positions.
"""
from __future__ import annotations
from __future__ import annotations

from typing import Optional

import numpy as np
from scipy.spatial.transform import Rotation as R

from limode.benchmarks.libero.experts.goal import Goal, parse_goal  # noqa: F401  (the package's API)
from limode.benchmarks.libero.experts.plan import _make_skill, plan_goal
from limode.benchmarks.libero.experts.scene import GRIP_OPEN, Scene
from limode.benchmarks.libero.experts.skills import Skill


class LiberoExpert:
    """Scripted expert for one LIBERO episode: `act(obs)` until `finished`.

    Built after `env.reset()` (+ settling steps); the hand's pose at that moment is taken as the
    canonical top-down orientation and the home position. A step whose atom still does not
    hold after its skill ran is retried (twice at most); atoms that already hold are skipped.
    Raises NotImplementedError for goals with atoms no skill covers. `finished` turns True on
    the first `act` call after the last skill ended; from then on `act` returns a hold action
    (no motion, gripper open).
    """

    max_attempts = 3

    def __init__(self, env, goal: Goal) -> None:
        self.env = env
        self.scene = Scene(env)
        self.goal = list(goal)
        self.plan = plan_goal(self.scene, self.goal)
        self.topdown = R.from_quat(env.env._get_observations()["robot0_eef_quat"])
        self.index = 0
        self.attempts = 0
        self.skill: Optional[Skill] = None
        self.finished = not self.plan

    def _current(self) -> Optional[Skill]:
        while self.index < len(self.plan):
            step = self.plan[self.index]
            if self.skill is None:
                if step.check and self.attempts == 0 \
                        and self.scene.holds(step.check[0], step.check[1]):
                    self.index += 1
                    continue
                self.skill = _make_skill(self.scene, self.topdown, step)
                return self.skill
            if not self.skill.done:
                return self.skill
            # skill ended: verify, retry or move on
            self.skill = None
            ok = step.check is None or self.scene.holds(step.check[0], step.check[1])
            self.attempts += 1
            if ok or self.attempts >= self.max_attempts:
                self.index += 1
                self.attempts = 0
        self.finished = True
        return None

    def act(self, obs: dict) -> np.ndarray:
        """Next action (7-vector in [-1, 1]) for the raw robosuite observation `obs`."""
        skill = self._current()
        if skill is None:
            a = np.zeros(7)
            a[6] = GRIP_OPEN
            return a
        a = skill.act(obs)
        return np.clip(np.nan_to_num(a), -1.0, 1.0)
