"""Observation images drawn with pillow from what the robot can see: the place it stands at, what is in or on
it (contents of closed receptacles hidden), object states, and what it holds."""

from __future__ import annotations

from typing import TYPE_CHECKING, List

from PIL import Image

from embrl.envs.drawing import SIZE, draw_view

if TYPE_CHECKING:  # the world imports this module to draw itself
    from embrl.envs.alfred_world import SymbolicWorld

__all__ = ["SIZE", "render_world"]


def _visible(world: "SymbolicWorld") -> List[str]:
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


def _tags(world: "SymbolicWorld", name: str) -> str:
    e = world.ent(name)
    tags = []
    if e.openable:
        tags.append("open" if e.is_open else "closed")
    if e.toggleable:
        tags.append("on" if e.is_on else "off")
    tags += [t for t, v in (("sliced", e.sliced), ("clean", e.clean), ("hot", e.hot), ("cold", e.cold)) if v]
    return ",".join(tags)


def render_world(world: "SymbolicWorld") -> Image.Image:
    place = world.place
    header = "start: nothing in view" if place is None else f"{place} [{_tags(world, place)}]" if _tags(world, place) else place
    tiles = [(name, world.ent(name).type, _tags(world, name)) for name in _visible(world)]
    held = world.holding
    return draw_view(header, place, tiles, f"holding: {held} {_tags(world, held)}" if held else "holding: nothing")
