"""The EB-Habitat view: the receptacle the robot stands at, the objects on or in what it can reach (a closed fridge
or drawer hides its contents), the doors and drawers within reach, and what the robot holds."""

from __future__ import annotations

from typing import List, Tuple

from PIL import Image

from embrl.envs.habitat_world import RECEPTACLES, HabitatWorld
from embrl.envs.view import draw_view


def _tiles(world: HabitatWorld) -> List[Tuple[str, str, str]]:
    receps, arts = world.near()
    out = [(part, part, "open" if world.scene.open_parts[part] else "closed") for part in sorted(arts)]
    for key in sorted(receps):
        if world.is_closed_in(key):
            continue
        where = f"{'in' if RECEPTACLES[key].articulated else 'on'} {RECEPTACLES[key].action_name}"
        out += sorted((obj, obj, where) for obj, at in world.scene.objects.items() if at == key)
    return out


def visible(world: HabitatWorld) -> List[str]:
    """Labels of what the robot sees from where it stands, in a stable order."""
    return [f"{a} ({b})" for _, a, b in _tiles(world)]


def render_habitat(world: HabitatWorld) -> Image.Image:
    return draw_view(world.location, _tiles(world), f"holding: {world.holding or 'nothing'}", columns=2,
                     background=(225, 232, 236))
