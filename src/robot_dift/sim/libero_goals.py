"""Putting a LIBERO scene into its BDDL goal state directly (no policy): the success-wiring check.

    env.reset(options={"episode": 0})
    reach_goal(env)            # sets object poses / joints so that every goal atom holds
    env.step(NOOP_ACTION)[4]["success"]   # True: success is read from LIBERO's goal predicates

Each atom of the task's `(:goal (And ...))` (LIBERO's `parsed_problem["goal_state"]`) is made
true by the state it describes, judged by LIBERO's own predicate (`_eval_predicate`):

* `Turnon X`, `Turnoff X`, `Open X`, `Close X`: X's joints are set to the middle of the joint
  range where the predicate holds (found by a sweep of the joint's range);
* `In A region`: A is placed at the region site's centre (spread along the site's x extent
  when several objects go into one region), at rest;
* `On A B`: A is dropped from just above B (an object, or a site such as a stove's cook region;
  several objects on one site spread along its diagonal) and the physics runs with the arm
  holding still until the predicate holds (it needs contact).

LIBERO-10's goals use only these predicates; another one is an error naming it.
"""

from __future__ import annotations

import numpy as np

JOINT_PREDICATES = ("turnon", "turnoff", "open", "close")
SETTLE_LIMIT = 80  # env steps allowed for dropped objects to come to rest on their target


def goal_atoms(env) -> list[list[str]]:
    """The task's goal atoms, e.g. [['on', 'moka_pot_1', 'flat_stove_1_cook_region'], ['turnon', ...]]."""
    return [list(atom) for atom in env.libero_env.env.parsed_problem["goal_state"]]


def atom_holds(env, atom: list[str]) -> bool:
    return bool(env.libero_env.env._eval_predicate(atom))


def _joints(inner, name: str) -> list[str]:
    if name in inner.object_sites_dict:
        return list(inner.object_sites_dict[name].joints)
    return list(inner.get_object(name).joints)


def _set_joints(inner, joints: list[str], q: float) -> None:
    for joint in joints:
        inner.sim.data.set_joint_qpos(joint, q)
    inner.sim.forward()


def _satisfy_joint_atom(env, atom: list[str]) -> None:
    inner = env.libero_env.env
    joints = _joints(inner, atom[1])
    if not joints:
        raise ValueError(f"goal atom {atom}: {atom[1]!r} has no joints to set")
    model = inner.sim.model
    lo, hi = model.jnt_range[model.joint_name2id(joints[0])]
    if lo >= hi:  # unlimited joint: sweep a full turn
        lo, hi = -np.pi, np.pi
    good = []
    for q in np.linspace(lo, hi, 201):
        _set_joints(inner, joints, float(q))
        if atom_holds(env, atom):
            good.append(float(q))
    if not good:
        raise ValueError(f"goal atom {atom}: no position of {joints} in [{lo}, {hi}] satisfies it")
    _set_joints(inner, joints, good[len(good) // 2])


def _place(inner, name: str, pos: np.ndarray) -> None:
    joint = inner.get_object(name).joints[-1]  # the free joint
    qpos = np.array(inner.sim.data.get_joint_qpos(joint), dtype=np.float64)
    qpos[:3] = pos
    inner.sim.data.set_joint_qpos(joint, qpos)
    inner.sim.data.set_joint_qvel(joint, np.zeros(6))
    inner.sim.forward()


def _target_position(inner, name: str) -> np.ndarray:
    if name in inner.object_sites_dict:
        return np.array(inner.sim.data.get_site_xpos(name), dtype=np.float64)
    return np.array(inner.sim.data.body_xpos[inner.obj_body_id[name]], dtype=np.float64)


def reach_goal(env) -> None:
    """Make every goal atom of `env`'s task hold (see the module docstring); raises if one cannot."""
    from robot_dift.sim.libero_env import NOOP_ACTION

    inner = env.libero_env.env
    atoms = goal_atoms(env)
    unknown = [a for a in atoms if a[0] not in (*JOINT_PREDICATES, "in", "on")]
    if unknown:
        raise ValueError(f"no goal-state recipe for the predicates of {unknown}")
    for atom in atoms:
        if atom[0] in JOINT_PREDICATES:
            _satisfy_joint_atom(env, atom)
    by_region: dict[str, list[str]] = {}
    for atom in atoms:
        if atom[0] == "in":
            by_region.setdefault(atom[2], []).append(atom[1])
    for region, objects in by_region.items():
        centre = _target_position(inner, region)
        half_x = float(np.abs(inner.object_sites_dict[region].size[0]))
        for k, name in enumerate(objects):
            offset = (k - (len(objects) - 1) / 2) * half_x * 0.8
            _place(inner, name, centre + np.array([offset, 0.0, 0.0]))
    on = [a for a in atoms if a[0] == "on"]
    if not on:
        return
    by_target: dict[str, list[str]] = {}
    for atom in on:
        by_target.setdefault(atom[2], []).append(atom[1])
    for target, objects in by_target.items():
        centre = _target_position(inner, target)
        if target in inner.object_sites_dict:
            size = np.abs(np.asarray(inner.object_sites_dict[target].size, dtype=np.float64))
            half_xy, top = size[:2], centre[2] + size[2]
        else:
            half_xy, top = np.zeros(2), centre[2]
        for k, name in enumerate(objects):
            body = _target_position(inner, name)
            rest_height = body[2] - _table_height(inner)  # the object's origin above the surface it rests on
            # several objects on one site: spread along its diagonal, as far apart as it allows
            t = 0.0 if len(objects) == 1 else 2 * k / (len(objects) - 1) - 1
            xy = centre[:2] + t * 0.8 * half_xy
            _place(inner, name, np.array([xy[0], xy[1], top + rest_height + 0.03]))
    env.set_render(False)
    for _ in range(SETTLE_LIMIT):
        env.step(NOOP_ACTION)
        if all(atom_holds(env, atom) for atom in atoms):
            return
    failing = [a for a in atoms if not atom_holds(env, a)]
    raise ValueError(f"goal atoms {failing} still fail after {SETTLE_LIMIT} settling steps")


def _table_height(inner) -> float:
    """z of the table's top surface (LIBERO's arenas expose it as `table_offset` / workspace offset)."""
    offset = getattr(inner, "workspace_offset", None)
    if offset is None:
        offset = getattr(inner, "table_offset", None)
    if offset is None:
        raise ValueError("cannot find the table height of this LIBERO scene")
    return float(np.asarray(offset)[2])
