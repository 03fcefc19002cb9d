"""The EB-Habitat view drawn with pillow: the receptacle the robot stands at, the objects on or in it (a closed
fridge or drawer hides its contents), the doors and drawers within reach, and what the robot holds."""

from __future__ import annotations

import hashlib
from typing import List

from PIL import Image, ImageDraw

from embrl.envs.habitat_world import RECEPTACLES, HabitatWorld

SIZE = (224, 224)


def _color(name: str) -> tuple:
    h = hashlib.md5(name.encode()).digest()
    return (60 + h[0] % 160, 60 + h[1] % 160, 60 + h[2] % 160)


def visible(world: HabitatWorld) -> List[str]:
    """Labels of what the robot sees from where it stands, in a stable order."""
    receps, arts = world.near()
    out = [f"{part} {'open' if world.scene.open_parts[part] else 'closed'}" for part in sorted(arts)]
    for key in sorted(receps):
        if world.is_closed_in(key):
            continue
        out += sorted(f"{obj} ({RECEPTACLES[key].action_name})" for obj, at in world.scene.objects.items() if at == key)
    return out


def render_habitat(world: HabitatWorld) -> Image.Image:
    img = Image.new("RGB", SIZE, (225, 232, 236))
    d = ImageDraw.Draw(img)
    place = world.location or "start: nothing in view"
    d.rectangle([0, 0, SIZE[0], 22], fill=_color(place) if world.location else (120, 120, 120))
    d.text((4, 5), place[:36], fill=(255, 255, 255))
    for i, label in enumerate(visible(world)[:12]):
        x, y = 6 + (i % 2) * 108, 30 + (i // 2) * 28
        d.rectangle([x, y, x + 102, y + 24], fill=_color(label.split(" (")[0]), outline=(30, 30, 30))
        d.text((x + 3, y + 6), label[:17], fill=(255, 255, 255))
    d.rectangle([0, SIZE[1] - 22, SIZE[0], SIZE[1]], fill=(40, 40, 40))
    d.text((4, SIZE[1] - 17), f"holding: {world.holding or 'nothing'}"[:36], fill=(255, 255, 255))
    return img
