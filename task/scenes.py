"""Social-navigation scenes as facts, the rules that map them to an action, and the five-part
reference answer written from those facts.

The robot looks down a corridor. Space ahead is a grid of three lanes (left -1, centre 0,
right 1) by three depths (near 0, mid 1, far 2). What stands at near or mid depth matters;
the far row is seen but never changes the action (a distractor a good model learns to ignore).

A scene holds people (each with a lane, a depth, a facing and whether it moves), formations
(a conversation group: people standing face to face; a queue: people standing one behind the
other, all facing the same side), boxes, an optional wall across the corridor (a dead end) and
side openings. The rules below are tried in order; the first that applies decides:

1. `yield_to_crossing`: someone crosses the corridor at near or mid depth -> Stop.
2. `way_closed`: a wall at mid depth (dead end), or all three lanes blocked -> turn toward an
   open side (the right when both are open: keep right), else Stop.
3. `centre_blocked`: the centre lane is blocked -> pass on the right if it is free (keep right),
   else on the left. Blocked means: a box, a person standing or walking toward the robot, or a
   formation's space (a group's space spans every lane between its members, so walking between
   two people talking to each other is not allowed; a queue's space spans its lanes, so cutting
   through it is not allowed).
4. `keep_going`: otherwise -> Move Forward (a person walking away ahead is followed, not
   overtaken; things far away do not matter yet).

Everything a rule reads is drawn in the picture (see task/render.py), so the action is
decidable from the image alone.
"""

from __future__ import annotations

from dataclasses import dataclass, field

from task.answer import Answer

LANES = (-1, 0, 1)
DEPTHS = (0, 1, 2)
NEAR_DEPTHS = (0, 1)  # the depths that matter
FACINGS = ("toward", "away", "left", "right")  # toward = facing the robot
SIDES = ("left", "right")
LANE_WORD = {-1: "on the left", 0: "in the centre", 1: "on the right"}
DEPTH_WORD = {0: "near", 1: "", 2: "far"}
SIDE_OF = {-1: "left", 1: "right"}
NUMBER = {2: "two", 3: "three"}


@dataclass(frozen=True)
class Person:
    """One person: where, which way they face, and whether they walk (in the facing direction)."""

    lane: int
    depth: int
    facing: str = "toward"
    moving: bool = False

    def __post_init__(self):
        _check_cell(self.lane, self.depth)
        if self.facing not in FACINGS:
            raise ValueError(f"facing {self.facing!r}: choose one of {FACINGS}")

    @property
    def crossing(self) -> bool:
        return self.moving and self.facing in SIDES

    @property
    def blocks(self) -> bool:
        """Standing still or walking toward the robot: in the way. Walking away: followed."""
        return not self.crossing and not (self.moving and self.facing == "away")


@dataclass(frozen=True)
class Formation:
    """A conversation group ("group") or a queue ("queue") standing across lanes at one depth.

    group: two or three people; the outer members face inward (toward each other).
    queue: two or three people in adjacent lanes, all facing `toward_side` (the head of the
    queue is on that side).
    """

    kind: str
    lanes: tuple[int, ...]
    depth: int
    toward_side: str = "left"  # queues only

    def __post_init__(self):
        if self.kind not in ("group", "queue"):
            raise ValueError(f"formation kind {self.kind!r}: group or queue")
        if not 2 <= len(self.lanes) <= 3 or len(set(self.lanes)) != len(self.lanes):
            raise ValueError(f"a {self.kind} has two or three members in distinct lanes, got {self.lanes}")
        for lane in self.lanes:
            _check_cell(lane, self.depth)
        if self.kind == "queue" and list(sorted(self.lanes)) != list(range(min(self.lanes), max(self.lanes) + 1)):
            raise ValueError(f"a queue stands in adjacent lanes, got {self.lanes}")
        if self.toward_side not in SIDES:
            raise ValueError(f"toward_side {self.toward_side!r}: left or right")

    @property
    def space(self) -> tuple[int, ...]:
        """The lanes nobody should walk through: every lane from the first member to the last."""
        return tuple(range(min(self.lanes), max(self.lanes) + 1))

    def members(self) -> list[Person]:
        """The people to draw, with the facing the formation implies."""
        lanes = sorted(self.lanes)
        if self.kind == "queue":
            return [Person(lane, self.depth, self.toward_side) for lane in lanes]
        mid = sum(lanes) / len(lanes)
        return [Person(lane, self.depth, "right" if lane < mid else "left" if lane > mid else "toward") for lane in lanes]


@dataclass(frozen=True)
class Box:
    lane: int
    depth: int

    def __post_init__(self):
        _check_cell(self.lane, self.depth)


@dataclass(frozen=True)
class Scene:
    """Everything in view. `dead_end` is the depth of a wall across the corridor (None: open)."""

    people: tuple[Person, ...] = ()
    formations: tuple[Formation, ...] = ()
    boxes: tuple[Box, ...] = ()
    dead_end: int | None = None
    openings: tuple[str, ...] = ()  # side corridors: "left", "right"
    style: int = 0  # colours and jitter of the drawing only; never read by a rule

    def __post_init__(self):
        if self.dead_end not in (None, 1, 2):
            raise ValueError(f"dead_end {self.dead_end!r}: None, 1 (mid) or 2 (far)")
        if any(s not in SIDES for s in self.openings):
            raise ValueError(f"openings {self.openings!r}: left and/or right")
        cells = [(t.lane, t.depth) for t in self.things()]
        if len(cells) != len(set(cells)):
            raise ValueError(f"two things share a cell: {sorted(cells)}")
        if self.dead_end is not None and any(d >= self.dead_end for _, d in cells):
            raise ValueError(f"something stands behind the wall at depth {self.dead_end}")

    def things(self) -> list:
        """Every drawn object with a cell: people, formation members, boxes."""
        return [*self.people, *(m for f in self.formations for m in f.members()), *self.boxes]

    def lane_blocked(self, lane: int) -> bool:
        """Something at near or mid depth in `lane` that the robot may not walk through."""
        return (any(b.lane == lane and b.depth in NEAR_DEPTHS for b in self.boxes)
                or any(p.lane == lane and p.depth in NEAR_DEPTHS and p.blocks for p in self.people)
                or any(lane in f.space and f.depth in NEAR_DEPTHS for f in self.formations))

    def blocker(self, lane: int):
        """What blocks `lane` (the nearest first), or None."""
        found = [b for b in self.boxes if b.lane == lane and b.depth in NEAR_DEPTHS]
        found += [p for p in self.people if p.lane == lane and p.depth in NEAR_DEPTHS and p.blocks]
        found += [f for f in self.formations if lane in f.space and f.depth in NEAR_DEPTHS]
        return min(found, key=lambda t: t.depth) if found else None


def _check_cell(lane: int, depth: int) -> None:
    if lane not in LANES or depth not in DEPTHS:
        raise ValueError(f"cell (lane {lane}, depth {depth}): lanes are {LANES}, depths {DEPTHS}")


# ---------------------------------------------------------------------------------------------
# The rules, in the order they are tried
# ---------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Decision:
    """The action, the rule that chose it, and the words of the answer that depend on it."""

    action: str
    rule: str
    prediction: str
    reasoning: str
    explanation: str
    focus: object = field(default=None, compare=False)  # the thing the decision is about


def yield_to_crossing(scene: Scene) -> Decision | None:
    """Someone walks across the corridor at near or mid depth: stop and let them pass."""
    crossing = [p for p in scene.people if p.crossing and p.depth in NEAR_DEPTHS]
    if not crossing:
        return None
    p = min(crossing, key=lambda q: q.depth)
    return Decision("Stop", "yield_to_crossing", "the person will cross my path.",
                    "someone is crossing in front of me.", "I wait until the person has passed.", p)


def way_closed(scene: Scene) -> Decision | None:
    """A wall at mid depth, or all lanes blocked: turn to an open side (right first), else stop."""
    walled = scene.dead_end == 1
    if not walled and not all(scene.lane_blocked(lane) for lane in LANES):
        return None
    what = "the way ahead ends" if walled else "every lane ahead is blocked"
    prediction = "the wall will not move." if walled else _prediction(scene.blocker(0))
    for side in ("right", "left"):
        if side in scene.openings:
            return Decision(f"Turn {side.capitalize()}", "way_closed", prediction,
                            f"{what} and the {side} doorway is open.", f"I turn {side} through the doorway.")
    return Decision("Stop", "way_closed", prediction, f"{what} and there is no doorway.", "I stop: there is no way through.")


def centre_blocked(scene: Scene) -> Decision | None:
    """The centre lane is blocked: pass on the right if it is free (keep right), else on the left."""
    if not scene.lane_blocked(0):
        return None
    focus = scene.blocker(0)
    side = "right" if not scene.lane_blocked(1) else "left"  # way_closed ran first: one side is free
    why = {"group": "keep out of the group's space", "queue": "not cut the queue"}.get(
        getattr(focus, "kind", ""), "go around it" if isinstance(focus, Box) else "pass the person")
    return Decision(f"Move Forward {side.capitalize()}", "centre_blocked", _prediction(focus),
                    f"the centre is blocked and the {side} is clear.",
                    f"I move to the {side} to {why}.", focus)


def keep_going(scene: Scene) -> Decision:
    """Nothing in the way at near or mid depth: move forward (following anyone walking away)."""
    ahead = [p for p in scene.people if p.lane == 0 and p.moving and p.facing == "away" and p.depth in NEAR_DEPTHS]
    if ahead:
        return Decision("Move Forward", "keep_going", "the person ahead will keep walking away.",
                        "the person ahead walks my way.", "I follow the person ahead.", ahead[0])
    return Decision("Move Forward", "keep_going", "nobody will enter my path.", "the centre is clear.",
                    "I keep going forward.")


RULES = (yield_to_crossing, way_closed, centre_blocked, keep_going)


def decide(scene: Scene) -> Decision:
    """The first rule of RULES that applies."""
    for rule in RULES:
        decision = rule(scene)
        if decision is not None:
            return decision
    raise AssertionError("keep_going always applies")


def _prediction(thing) -> str:
    if isinstance(thing, Formation):
        return "the group will keep talking." if thing.kind == "group" else "the queue will stay in place."
    if isinstance(thing, Person):
        return "the person will come closer." if thing.moving else "the person will stay there."
    return "the box will not move."


# ---------------------------------------------------------------------------------------------
# The reference answer
# ---------------------------------------------------------------------------------------------


def _where(lane_or_lanes, depth: int) -> str:
    if isinstance(lane_or_lanes, tuple):
        lanes = sorted(lane_or_lanes)
        words = [LANE_WORD[lane].split()[-1] for lane in lanes]
        where = "across the corridor" if len(lanes) == 3 else f"across the {words[0]} and {words[1]}"
    else:
        where = LANE_WORD[lane_or_lanes]
    return f"{DEPTH_WORD[depth]} {where}".strip()


def _describe(thing) -> str:
    if isinstance(thing, Box):
        return f"a box {_where(thing.lane, thing.depth)}"
    if isinstance(thing, Formation):
        who = f"{NUMBER[len(thing.lanes)]} people talking" if thing.kind == "group" else (
            f"a line of {NUMBER[len(thing.lanes)]} facing {thing.toward_side}")
        return f"{who} {_where(thing.lanes, thing.depth)}"
    if thing.crossing:
        doing = f"crossing to the {thing.facing}"
    elif thing.moving:
        doing = "walks toward me" if thing.facing == "toward" else "walks away"
    else:
        doing = "standing"
    return f"a person {doing} {_where(thing.lane, thing.depth)}"


def perception(scene: Scene) -> str:
    """What is in view, nearest first, then the walls."""
    things = sorted([*scene.people, *scene.formations, *scene.boxes],
                    key=lambda t: (t.depth, getattr(t, "lane", None) if not isinstance(t, Formation) else min(t.lanes)))
    parts = [_describe(t) for t in things]
    if scene.dead_end is not None:
        parts.append("a wall ahead" if scene.dead_end == 1 else "a wall far ahead")
    parts += [f"a doorway on the {side}" for side in sorted(scene.openings)]
    return ", ".join(parts) if parts else "an empty corridor"


def reference_answer(scene: Scene) -> Answer:
    """The five-part answer a careful robot would give for `scene`."""
    d = decide(scene)
    return Answer(perception=perception(scene), prediction=d.prediction, reasoning=d.reasoning,
                  action=d.action, explanation=d.explanation)
