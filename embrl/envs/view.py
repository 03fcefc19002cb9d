"""The observation image both symbolic domains draw with pillow: a header naming where the robot stands, up to
twelve labelled tiles for what it sees, and a footer naming what it holds."""

from __future__ import annotations

import hashlib
from typing import Optional, Sequence, Tuple

from PIL import Image, ImageDraw

SIZE = (224, 224)


def color(name: str) -> Tuple[int, int, int]:
    """A stable colour per name (same object type, same colour in every frame)."""
    h = hashlib.md5(name.encode()).digest()
    return (60 + h[0] % 160, 60 + h[1] % 160, 60 + h[2] % 160)


def draw_view(header: Optional[str], tiles: Sequence[Tuple[str, str, str]], footer: str, columns: int = 3,
              background: Tuple[int, int, int] = (235, 230, 220)) -> Image.Image:
    """header None = nowhere yet; tiles are (colour key, first line, second line)."""
    img = Image.new("RGB", SIZE, background)
    d = ImageDraw.Draw(img)
    d.rectangle([0, 0, SIZE[0], 22], fill=color(header) if header else (120, 120, 120))
    d.text((4, 5), (header or "start: nothing in view")[:36], fill=(255, 255, 255))
    width = (SIZE[0] - 6) // columns
    chars = max(4, width // 6)
    for i, (key, line1, line2) in enumerate(tiles[:12]):
        x, y = 6 + (i % columns) * width, 30 + (i // columns) * 44
        d.rectangle([x, y, x + width - 6, y + 38], fill=color(key), outline=(30, 30, 30))
        d.text((x + 3, y + 4), line1[:chars], fill=(255, 255, 255))
        d.text((x + 3, y + 20), line2[:chars], fill=(255, 255, 210))
    d.rectangle([0, SIZE[1] - 22, SIZE[0], SIZE[1]], fill=(40, 40, 40))
    d.text((4, SIZE[1] - 17), footer[:36], fill=(255, 255, 255))
    return img
