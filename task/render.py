"""Draw a Scene as the robot's egocentric picture (PIL, deterministic: same scene, same pixels).

The corridor is drawn in one-point perspective: floor, two side walls, and at its end either a
lit exit or, for a dead end, a brick wall. Lanes and depths are fixed places on the floor, and a
thing's size falls with its distance, so "near", "mid" and "far" read from size and height in
the picture. Cues are big and high-contrast on purpose (tiny models learn from scratch at 112 px):

- a person is legs, a shirt and a head. The head shows which way they face: a face with two eyes
  (toward the robot), all hair (away), or a profile with hair at the back (left/right);
- a walking person has spread legs and a white chevron on the shirt pointing where they go
  (down = toward the robot, up = away, left, right); a standing person has neither;
- a box is orange with a dark cross; a side opening is a dark doorway in a wall.

The scene's `style` only changes colours and small offsets (never a lane or a depth).
"""

from __future__ import annotations

import io
import random

from PIL import Image, ImageDraw

from task.scenes import Box, Person, Scene

HORIZON = 0.40  # screen y of the vanishing point (fractions of the image side)
FLOOR_K, CEILING_K = 0.60, 0.40  # floor y = HORIZON + FLOOR_K / z, ceiling y = HORIZON - CEILING_K / z
HALF_WIDTH = 0.5  # corridor half-width (world units at z = 1 fill the picture)
LANE_WIDTH = HALF_WIDTH / 1.5
DEPTH_Z = {0: 1.4, 1: 2.4, 2: 4.0}  # distance of each depth row
WALL_Z = {1: 3.0, 2: 5.5}  # distance of the dead-end wall for dead_end = 1, 2
OPEN_END_Z = 12.0
OPENING_Z = (1.55, 2.15)  # side openings lie between the near and mid rows
PERSON_H, BOX_H = 0.55, 0.30
SUPERSAMPLE = 2  # draw at 2x, then downsample: smooth edges, still deterministic

SKIN, HAIR, WHITE, DARK = (240, 200, 160), (40, 30, 25), (255, 255, 255), (25, 25, 30)
SHIRTS = [(40, 90, 220), (30, 160, 70), (150, 50, 180), (210, 40, 60), (20, 150, 160), (90, 90, 100)]
BOX_FILL, BOX_EDGE = (235, 140, 30), (90, 50, 10)
BRICK, EXIT_LIGHT, DOORWAY = (150, 60, 45), (235, 235, 205), (15, 15, 40)


def _jitter(rgb, rng: random.Random, amount: int = 12):
    return tuple(max(0, min(255, c + rng.randint(-amount, amount))) for c in rgb)


class _Canvas:
    """World -> pixel helpers for one picture of side `size` (already supersampled)."""

    def __init__(self, size: int):
        self.size = size
        self.image = Image.new("RGB", (size, size))
        self.draw = ImageDraw.Draw(self.image)

    def px(self, x: float, y: float) -> tuple[float, float]:
        return x * self.size, y * self.size

    @staticmethod
    def floor_y(z: float) -> float:
        return HORIZON + FLOOR_K / z

    @staticmethod
    def ceiling_y(z: float) -> float:
        return HORIZON - CEILING_K / z

    @staticmethod
    def x_at(offset: float, z: float) -> float:
        return 0.5 + offset / z

    def quad(self, points, fill):
        self.draw.polygon([self.px(x, y) for x, y in points], fill=fill)


def _corridor(c: _Canvas, scene: Scene, rng: random.Random) -> None:
    floor, ceiling = _jitter((190, 180, 160), rng), _jitter((70, 70, 80), rng)
    walls = {"left": _jitter((130, 135, 150), rng), "right": _jitter((150, 150, 135), rng)}
    end_z = WALL_Z[scene.dead_end] if scene.dead_end else OPEN_END_Z
    c.quad([(0, 0), (1, 0), (1, HORIZON), (0, HORIZON)], ceiling)
    c.quad([(0, 1), (1, 1), (1, HORIZON), (0, HORIZON)], floor)
    # The far end: the dead-end wall, or a lit exit; then the two side walls over the corners.
    xl, xr = c.x_at(-HALF_WIDTH, end_z), c.x_at(HALF_WIDTH, end_z)
    yt, yb = c.ceiling_y(end_z), c.floor_y(end_z)
    c.quad([(xl, yt), (xr, yt), (xr, yb), (xl, yb)], BRICK if scene.dead_end else EXIT_LIGHT)
    if scene.dead_end:  # mortar lines: the wall reads as a wall, not as a big box
        for i in range(1, 4):
            y = yt + (yb - yt) * i / 4
            c.draw.line([c.px(xl, y), c.px(xr, y)], fill=(95, 35, 25), width=max(1, c.size // 112))
    for side, sign in (("left", -1), ("right", 1)):
        edge = 0.0 if sign < 0 else 1.0
        x_end = c.x_at(sign * HALF_WIDTH, end_z)
        c.quad([(edge, -0.01), (x_end, yt), (x_end, yb), (edge, 1.01)], walls[side])
        if side in scene.openings:
            z0, z1 = OPENING_Z
            x0, x1 = c.x_at(sign * HALF_WIDTH, z0), c.x_at(sign * HALF_WIDTH, z1)
            c.quad([(x0, c.ceiling_y(z0) * 0.7 + HORIZON * 0.3), (x1, c.ceiling_y(z1) * 0.7 + HORIZON * 0.3),
                    (x1, c.floor_y(z1)), (x0, c.floor_y(z0))], DOORWAY)


def _chevron(c: _Canvas, cx: float, cy: float, r: float, direction: str) -> None:
    """A thick white chevron centred at (cx, cy) pointing toward/away/left/right."""
    tip, back = {"toward": ((0, 1), (0, -1)), "away": ((0, -1), (0, 1)),
                 "left": ((-1, 0), (1, 0)), "right": ((1, 0), (-1, 0))}[direction]
    perp = (tip[1], tip[0])
    points = [(cx + back[0] * r + perp[0] * r, cy + back[1] * r + perp[1] * r),
              (cx + tip[0] * r, cy + tip[1] * r),
              (cx + back[0] * r - perp[0] * r, cy + back[1] * r - perp[1] * r)]
    c.draw.line([c.px(x, y) for x, y in points], fill=WHITE, width=max(2, int(r * c.size * 0.6)), joint="curve")


def _person(c: _Canvas, p: Person, rng: random.Random) -> None:
    z = DEPTH_Z[p.depth]
    x = c.x_at(p.lane * LANE_WIDTH + rng.uniform(-0.12, 0.12) * LANE_WIDTH, z)
    y = c.floor_y(z)
    h = PERSON_H / z
    w = 0.42 * h
    shirt = rng.choice(SHIRTS)
    legs = 0.18 * w if p.moving else 0.06 * w
    lw = max(2, int(0.14 * w * c.size))
    for dx in (-legs - 0.12 * w, legs + 0.12 * w):
        c.draw.line([c.px(x + dx * 0.3, y - 0.42 * h), c.px(x + dx, y)], fill=DARK, width=lw)
    c.draw.rectangle([c.px(x - w / 2, y - 0.80 * h), c.px(x + w / 2, y - 0.40 * h)], fill=shirt)
    r = 0.12 * h
    hx, hy = x, y - 0.80 * h - r * 0.9
    box = [c.px(hx - r, hy - r), c.px(hx + r, hy + r)]
    if p.facing == "away":
        c.draw.ellipse(box, fill=HAIR)
    elif p.facing == "toward":
        c.draw.ellipse(box, fill=SKIN)
        c.draw.chord(box, 180, 360, fill=HAIR)  # hair on top
        for ex in (-0.4, 0.4):
            er = 0.16 * r
            c.draw.ellipse([c.px(hx + ex * r - er, hy + 0.2 * r - er), c.px(hx + ex * r + er, hy + 0.2 * r + er)], fill=DARK)
    else:  # profile: skin toward the facing side, hair at the back, one eye, a nose
        sign = -1 if p.facing == "left" else 1
        c.draw.ellipse(box, fill=SKIN)
        c.draw.pieslice(box, 90, 270, fill=HAIR) if sign > 0 else c.draw.pieslice(box, -90, 90, fill=HAIR)
        er = 0.16 * r
        ex = hx + sign * 0.5 * r
        c.draw.ellipse([c.px(ex - er, hy - er), c.px(ex + er, hy + er)], fill=DARK)
        c.quad([(hx + sign * r * 0.9, hy - 0.2 * r), (hx + sign * r * 1.35, hy + 0.15 * r), (hx + sign * r * 0.9, hy + 0.3 * r)], SKIN)
    if p.moving:
        _chevron(c, x, y - 0.60 * h, 0.14 * h, p.facing)


def _box(c: _Canvas, b: Box, rng: random.Random) -> None:
    z = DEPTH_Z[b.depth]
    x = c.x_at(b.lane * LANE_WIDTH + rng.uniform(-0.1, 0.1) * LANE_WIDTH, z)
    y = c.floor_y(z)
    h, w = BOX_H / z, 0.75 * LANE_WIDTH / z
    lw = max(2, int(0.08 * w * c.size))
    rect = [c.px(x - w / 2, y - h), c.px(x + w / 2, y)]
    c.draw.rectangle(rect, fill=BOX_FILL, outline=BOX_EDGE, width=lw)
    c.draw.line([c.px(x - w / 2, y - h), c.px(x + w / 2, y)], fill=BOX_EDGE, width=lw)
    c.draw.line([c.px(x - w / 2, y), c.px(x + w / 2, y - h)], fill=BOX_EDGE, width=lw)


def render(scene: Scene, size: int = 112) -> Image.Image:
    """The scene as an RGB picture of `size` x `size` pixels."""
    if size < 32:
        raise ValueError(f"size {size}: at least 32 pixels")
    rng = random.Random(f"style:{scene.style}")
    c = _Canvas(size * SUPERSAMPLE)
    _corridor(c, scene, rng)
    for thing in sorted(scene.things(), key=lambda t: (-t.depth, t.lane)):  # far first: near ones overlap them
        (_box if isinstance(thing, Box) else _person)(c, thing, rng)
    return c.image.resize((size, size), Image.Resampling.LANCZOS)


def png_bytes(scene: Scene, size: int = 112) -> bytes:
    """PNG bytes of `render(scene, size)`; no metadata, so equal scenes give equal bytes."""
    buf = io.BytesIO()
    render(scene, size).save(buf, format="PNG", compress_level=6)
    return buf.getvalue()
