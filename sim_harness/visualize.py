"""Pictures for people: an observation with each listed object's name drawn at its projected centre."""

from __future__ import annotations

from PIL import Image, ImageDraw, ImageFont

from .env import Observation


def labelled(obs: Observation, scale: int = 2) -> Image.Image:
    image = Image.fromarray(obs.rgb)
    if scale > 1:
        image = image.resize((image.width * scale, image.height * scale), Image.NEAREST)
    draw = ImageDraw.Draw(image)
    font = ImageFont.load_default(size=10 * scale)
    w, h = image.size
    for obj in obs.objects:
        x, y = obj.point[0] / 1000 * w, obj.point[1] / 1000 * h
        r = 2 * scale
        draw.ellipse((x - r, y - r, x + r, y + r), fill=(255, 255, 0), outline=(0, 0, 0))
        left, top, right, bottom = draw.textbbox((x + 3 * scale, y - 6 * scale), obj.name, font=font)
        draw.rectangle((left - 2, top - 1, right + 2, bottom + 2 * scale), fill=(0, 0, 0))
        draw.text((x + 3 * scale, y - 6 * scale), obj.name, fill=(255, 255, 255), font=font)
    return image
