"""Observation images drawn with pillow from what the robot can see: the place it stands at, what is in or on
it (contents of closed receptacles hidden), object states, and what it holds."""

from __future__ import annotations

import hashlib
from typing import List

from PIL import Image, ImageDraw

from embrl.envs.alfred_env import SymbolicWorld

SIZE = (224, 224)


def _color(name: str) -> tuple:
    h = hashlib.md5(name.encode()).digest()
    return (60 + h[0] % 160, 60 + h[1] % 160, 60 + h[2] % 160)


def _visible(world: SymbolicWorld) -> List[str]:
    if world.place is None:
        return []
    out, stack = [], [world.place]
    while stack:
        name = stack.pop()
        e = world.ent(name)
        if name != world.place:
            out.append(name)
        if e.openable and not e.is_open:  # a closed receptacle hides what it holds
            continue
        stack.extend(c.name for c in world.scene.children(name) if c.name != world.holding)
    return out


def _tags(world: SymbolicWorld, name: str) -> str:
    e = world.ent(name)
    tags = []
    if e.openable:
        tags.append("open" if e.is_open else "closed")
    if e.toggleable:
        tags.append("on" if e.is_on else "off")
    tags += [t for t, v in (("sliced", e.sliced), ("clean", e.clean), ("hot", e.hot), ("cold", e.cold)) if v]
    return ",".join(tags)


def render_world(world: SymbolicWorld) -> Image.Image:
    img = Image.new("RGB", SIZE, (235, 230, 220))
    d = ImageDraw.Draw(img)
    place = world.place or "start: nothing in view"
    d.rectangle([0, 0, SIZE[0], 22], fill=_color(place) if world.place else (120, 120, 120))
    label = place if world.place is None else f"{place} [{_tags(world, place)}]" if _tags(world, place) else place
    d.text((4, 5), label[:36], fill=(255, 255, 255))
    for i, name in enumerate(_visible(world)[:12]):
        x, y = 6 + (i % 3) * 72, 30 + (i // 3) * 44
        d.rectangle([x, y, x + 66, y + 38], fill=_color(world.ent(name).type), outline=(30, 30, 30))
        d.text((x + 3, y + 4), name[:11], fill=(255, 255, 255))
        d.text((x + 3, y + 20), _tags(world, name)[:11], fill=(255, 255, 210))
    held = world.holding
    d.rectangle([0, SIZE[1] - 22, SIZE[0], SIZE[1]], fill=(40, 40, 40))
    d.text((4, SIZE[1] - 17), f"holding: {held} {_tags(world, held)}"[:36] if held else "holding: nothing", fill=(255, 255, 255))
    return img


def render_trajectory(traj) -> List[Image.Image]:
    """One view per ALFRED high-level step n: the scene after the expert's EB-ALFRED actions of steps 0..n-1."""
    from embrl.envs.episode import ExpertError, build_episode

    rec = {"task_dir": traj.task_dir, "trial": traj.trial, "task_type": traj.task_type, "pddl_params": traj.pddl_params,
           "scene": traj.scene, "anns": traj.anns, "high_pddl": traj.high_pddl}
    try:
        ep = build_episode(rec)
    except (ExpertError, KeyError, ValueError):
        return []
    env = ep.make_env(max_steps=10_000, render=False)
    views, done = [], 0
    for start, end in ep.step_spans:
        views.append(render_world(env.world))
        for a in ep.expert_actions[done:end]:
            if not env.done:
                env.step(a)
        done = end
    return views
