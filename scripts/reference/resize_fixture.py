#!/usr/bin/env python3
"""Pillow's BICUBIC resize of procedural images, for ogd's bit-exact resize test.

Both sides generate the input from the same formula (pixel = (7x + 13y + 50c + 3((x*y) mod 31)) mod 256),
so no image needs committing; the fixture holds the FNV-1a-64 hash and the first row of each output.
    pip install pillow && python3 scripts/reference/resize_fixture.py
"""
import json
import pathlib

from PIL import Image


def procedural(w, h):
    data = bytes((7 * x + 13 * y + 50 * c + 3 * ((x * y) % 31)) % 256 for y in range(h) for x in range(w) for c in range(3))
    return Image.frombytes("RGB", (w, h), data)


def fnv1a64(b):
    h = 0xCBF29CE484222325
    for x in b:
        h = ((h ^ x) * 0x100000001B3) & 0xFFFFFFFFFFFFFFFF
    return f"{h:016x}"


CASES = [((97, 61), (50, 40)), ((97, 61), (130, 90)), ((972, 1079), (448, 448)), ((1920, 1080), (1792, 896)),
         ((800, 600), (448, 448)), ((640, 480), (640, 448)), ((300, 200), (448, 200))]

out = []
for (w, h), (ow, oh) in CASES:
    r = procedural(w, h).resize((ow, oh), Image.BICUBIC).tobytes()
    out.append({"in": [w, h], "out": [ow, oh], "fnv1a64": fnv1a64(r), "first_row": list(r[: ow * 3])})
path = pathlib.Path(__file__).resolve().parents[2] / "tests" / "fixtures" / "pil_bicubic.json"
path.write_text(json.dumps(out))
print(f"wrote {len(out)} cases to {path}")
