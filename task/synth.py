"""`sopd data synth`: a synthetic social-navigation data set with a known answer for every picture.

How a scene is made: the action is drawn first (from the `muson` or `uniform` balance), then a
core that the rules map to that action (task/scenes.py), then up to MAX_DISTRACTORS extra things
(people, boxes, formations, openings, a far wall), each kept only if the rules still give the
same action. Every scene is checked with `decide` before it is written, so the label is always
what the rules say about the picture.

Actions are assigned by quota (largest remainder) and then shuffled with the seed, so a data set
of n scenes holds the balance exactly, up to rounding. Scene i is drawn from its own RNG seeded
by (seed, i), so scenes can be made lazily (`scene_at`) and tested without rendering.
"""

from __future__ import annotations

import argparse
import json
import random
import sys
from collections import Counter
from pathlib import Path

from task.answer import ACTIONS, QUESTION, format_answer
from task.scenes import LANES, Box, Formation, Person, Scene, decide, reference_answer

# MUSON's action frequencies (of 10,110 samples); they sum to 99.3%, so they are normalised.
MUSON_BALANCE = {"Move Forward": 54.0, "Move Forward Right": 23.0, "Move Forward Left": 15.0,
                 "Stop": 5.5, "Turn Right": 1.0, "Turn Left": 0.8}
BALANCES = ("muson", "uniform")
MAX_DISTRACTORS = 3


def balance_weights(balance: str) -> dict[str, float]:
    if balance == "muson":
        total = sum(MUSON_BALANCE.values())
        return {a: MUSON_BALANCE[a] / total for a in ACTIONS}
    if balance == "uniform":
        return {a: 1 / len(ACTIONS) for a in ACTIONS}
    raise ValueError(f"unknown balance {balance!r}: choose one of {BALANCES}")


def action_plan(n: int, balance: str, seed: int) -> list[str]:
    """n actions in the balance's proportions (largest remainder), in a seeded random order."""
    weights = balance_weights(balance)
    exact = {a: n * w for a, w in weights.items()}
    counts = {a: int(v) for a, v in exact.items()}
    for a in sorted(ACTIONS, key=lambda a: (counts[a] - exact[a], ACTIONS.index(a)))[: n - sum(counts.values())]:
        counts[a] += 1
    plan = [a for a in ACTIONS for _ in range(counts[a])]
    random.Random(f"plan:{seed}:{balance}:{n}").shuffle(plan)
    return plan


# ---------------------------------------------------------------------------------------------
# Cores: the smallest scene the rules map to each action
# ---------------------------------------------------------------------------------------------


def _blocker(rng: random.Random, lane: int, depth: int) -> object:
    """Something that blocks `lane` at `depth`: a box, a standing or an oncoming person."""
    kind = rng.choice(("box", "standing", "oncoming"))
    if kind == "box":
        return Box(lane, depth)
    return Person(lane, depth, "toward", moving=kind == "oncoming")


def _core(rng: random.Random, action: str) -> Scene:
    depth = rng.choice((0, 1))
    if action == "Move Forward":
        extra = rng.random()
        if extra < 0.3:
            return Scene(people=(Person(0, depth, "away", moving=True),))
        if extra < 0.45:
            return Scene(dead_end=2, openings=tuple(s for s in ("left", "right") if rng.random() < 0.4))
        return Scene()
    if action in ("Move Forward Right", "Move Forward Left"):
        side = -1 if action.endswith("Right") else 1  # the formation leans away from the free side
        choice = rng.random()
        if choice < 0.25:
            core = Scene(formations=(Formation("group", (0, side), depth),))
        elif choice < 0.4:
            core = Scene(formations=(Formation("queue", (0, side), depth, "left" if side < 0 else "right"),))
        else:
            things = [_blocker(rng, 0, depth)]
            if action.endswith("Left"):
                things.append(_blocker(rng, 1, rng.choice((0, 1))))
            core = _scene_of(things)
        return core
    if action == "Stop":
        choice = rng.random()
        if choice < 0.5:
            return Scene(people=(Person(rng.choice(LANES), depth, rng.choice(("left", "right")), moving=True),))
        if choice < 0.75:
            return Scene(dead_end=1)
        if choice < 0.9:
            return Scene(formations=(Formation("group", (-1, 1), depth),))
        return _scene_of([_blocker(rng, lane, rng.choice((0, 1))) for lane in LANES])
    side = "right" if action == "Turn Right" else "left"
    openings = ("left", "right") if side == "right" and rng.random() < 0.3 else (side,)
    if rng.random() < 0.7:
        return Scene(dead_end=1, openings=openings)
    return Scene(formations=(Formation("group", (-1, 1), 0),), openings=openings)


def _scene_of(things: list, **kw) -> Scene:
    return Scene(people=tuple(t for t in things if isinstance(t, Person)),
                 boxes=tuple(t for t in things if isinstance(t, Box)), **kw)


def _distractor(rng: random.Random, scene: Scene) -> Scene | None:
    """`scene` with one more random thing, or None when it does not fit."""
    lane, depth = rng.choice(LANES), rng.choice((0, 1, 2, 2))
    kind = rng.random()
    people, boxes, formations = list(scene.people), list(scene.boxes), list(scene.formations)
    openings, dead_end = set(scene.openings), scene.dead_end
    if kind < 0.45:
        facing = rng.choice(("toward", "toward", "away", "left", "right"))
        people.append(Person(lane, depth, facing, moving=facing != "toward" or rng.random() < 0.5))
    elif kind < 0.65:
        boxes.append(Box(lane, depth))
    elif kind < 0.78:
        first = rng.choice((-1, 0))
        lanes = (first, first + 1)
        if rng.random() < 0.5:
            formations.append(Formation("group", lanes, depth))
        else:
            formations.append(Formation("queue", lanes, depth, rng.choice(("left", "right"))))
    elif kind < 0.92:
        openings.add(rng.choice(("left", "right")))
    elif dead_end is None:
        dead_end = 2
    try:
        return Scene(people=tuple(people), formations=tuple(formations), boxes=tuple(boxes),
                     dead_end=dead_end, openings=tuple(sorted(openings)), style=scene.style)
    except ValueError:  # a shared cell, or something behind the wall
        return None


def make_scene(rng: random.Random, action: str) -> Scene:
    """A scene the rules map to `action`: its core plus distractors that keep the action."""
    core = _core(rng, action)
    scene = Scene(people=core.people, formations=core.formations, boxes=core.boxes,
                  dead_end=core.dead_end, openings=core.openings, style=rng.randrange(1 << 30))
    if decide(scene).action != action:
        raise AssertionError(f"the core for {action} decides {decide(scene).action}: {scene}")
    for _ in range(rng.randint(0, MAX_DISTRACTORS)):
        candidate = _distractor(rng, scene)
        if candidate is not None and decide(candidate).action == action:
            scene = candidate
    return scene


def scene_at(index: int, action: str, seed: int) -> Scene:
    """Scene `index` of a data set with this seed (its own RNG: independent of the others)."""
    return make_scene(random.Random(f"scene:{seed}:{index}"), action)


# ---------------------------------------------------------------------------------------------
# Writing the data set
# ---------------------------------------------------------------------------------------------


def synthesize(out: str | Path, n: int, seed: int = 0, size: int = 112, balance: str = "muson",
               unlabelled: int = 0, split: float = 0.8) -> dict:
    """Write OUT/images/*.png, OUT/train.jsonl, OUT/test.jsonl (and OUT/unlabelled.jsonl);
    returns the summary also written to OUT/synth.json."""
    from task.convert import chat_record, write_split  # one record format and split for every data set

    if n < 1 or unlabelled < 0:
        raise ValueError(f"--n must be >= 1 and --unlabelled >= 0 (got {n}, {unlabelled})")
    from task.render import png_bytes

    out = Path(out)
    (out / "images").mkdir(parents=True, exist_ok=True)
    records, rules = [], Counter()
    for i, action in enumerate(action_plan(n, balance, seed)):
        scene = scene_at(i, action, seed)
        decision = decide(scene)
        assert decision.action == action, (i, action, decision)
        rules[decision.rule] += 1
        name = f"images/scene_{i:06d}.png"
        (out / name).write_bytes(png_bytes(scene, size))
        records.append(chat_record(f"scene_{i:06d}", name, QUESTION, format_answer(reference_answer(scene)), action))
    counts = write_split(records, out, split=split, seed=seed)
    unlabelled_plan = action_plan(unlabelled, balance, seed + 1) if unlabelled else []
    prompts = []
    for j, action in enumerate(unlabelled_plan):
        name = f"images/unlabelled_{j:06d}.png"
        (out / name).write_bytes(png_bytes(scene_at(n + j, action, seed), size))
        prompts.append(chat_record(f"unlabelled_{j:06d}", name, QUESTION, None, None))
    if prompts:
        with (out / "unlabelled.jsonl").open("w", encoding="utf-8") as fh:
            fh.writelines(json.dumps(r) + "\n" for r in prompts)
    summary = {"n": n, "seed": seed, "size": size, "balance": balance, "unlabelled": unlabelled, **counts,
               "actions": dict(Counter(r["action"] for r in records)), "rules": dict(rules)}
    (out / "synth.json").write_text(json.dumps(summary, indent=2) + "\n")
    return summary


def _run(args: argparse.Namespace) -> int:
    try:
        summary = synthesize(args.out, args.n, seed=args.seed, size=args.size, balance=args.balance,
                             unlabelled=args.unlabelled, split=args.split)
    except ValueError as e:  # bad sizes or balance: say which, no traceback
        print(f"error: {e}", file=sys.stderr)
        return 2
    actions = ", ".join(f"{a} {summary['actions'].get(a, 0)}" for a in ACTIONS)
    print(f"{summary['n']} scenes ({actions}) -> {args.out}/train.jsonl ({summary['train']}), "
          f"test.jsonl ({summary['test']})" + (f", unlabelled.jsonl ({args.unlabelled})" if args.unlabelled else ""))
    return 0


def add_cli(subparsers) -> argparse.ArgumentParser:
    """Register `synth` on the `sopd data` subparsers."""
    p = subparsers.add_parser("synth", help="render synthetic social-navigation scenes with rule-derived answers",
                              description=__doc__.split("\n\n")[0], formatter_class=argparse.RawDescriptionHelpFormatter,
                              epilog="exit codes:\n  0  written\n  2  a wrong size, count or balance")
    p.add_argument("--out", required=True, type=Path, help="output folder (created)")
    p.add_argument("--n", required=True, type=int, help="labelled scenes (split into train/test)")
    p.add_argument("--seed", type=int, default=0, help="same seed, same files (default 0)")
    p.add_argument("--size", type=int, default=112, help="image side in pixels (default 112)")
    p.add_argument("--balance", choices=BALANCES, default="muson",
                   help="action frequencies: muson (MF 54%%, MFR 23%%, MFL 15%%, Stop 5.5%%, TR 1%%, TL 0.8%%) or uniform")
    p.add_argument("--unlabelled", type=int, default=0, metavar="M",
                   help="also write M prompts without answers to unlabelled.jsonl (for on-policy distillation)")
    p.add_argument("--split", type=float, default=0.8, help="train fraction (default 0.8)")
    p.set_defaults(func=_run)
    return p
