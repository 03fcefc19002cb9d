"""Domain-free pieces of the pillow observation views: a header naming where the robot is, up to 12 labelled tiles
for what it sees, and a footer for what it holds. Each domain's renderer decides what goes in them."""

from __future__ import annotations

import hashlib
from typing import Optional, Sequence, Tuple

from PIL import Image, ImageDraw

SIZE = (224, 224)


def color(name: str) -> tuple:
    h = hashlib.md5(name.encode()).digest()
    return (60 + h[0] % 160, 60 + h[1] % 160, 60 + h[2] % 160)


def draw_view(header: str, header_key: Optional[str], tiles: Sequence[Tuple[str, str, str]], footer: str) -> Image.Image:
    """tiles: (label, colour key, tags); a header_key of None draws the header grey (nothing in view)."""
    img = Image.new("RGB", SIZE, (235, 230, 220))
    d = ImageDraw.Draw(img)
    d.rectangle([0, 0, SIZE[0], 22], fill=color(header_key) if header_key else (120, 120, 120))
    d.text((4, 5), header[:36], fill=(255, 255, 255))
    for i, (label, key, tags) in enumerate(list(tiles)[:12]):
        x, y = 6 + (i % 3) * 72, 30 + (i // 3) * 44
        d.rectangle([x, y, x + 66, y + 38], fill=color(key), outline=(30, 30, 30))
        d.text((x + 3, y + 4), label[:11], fill=(255, 255, 255))
        d.text((x + 3, y + 20), tags[:11], fill=(255, 255, 210))
    d.rectangle([0, SIZE[1] - 22, SIZE[0], SIZE[1]], fill=(40, 40, 40))
    d.text((4, SIZE[1] - 17), footer[:36], fill=(255, 255, 255))
    return img
