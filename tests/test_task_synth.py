"""Synthetic scenes: each rule on hand-built scenes, the balance, determinism, the written data set."""

import hashlib
import json
from collections import Counter

import pytest

from student_worker.data import load_records
from task.answer import ACTIONS, format_answer, parse_answer
from task.render import png_bytes, render
from task.scenes import Box, Formation, Person, Scene, decide, reference_answer
from task.synth import MUSON_BALANCE, action_plan, balance_weights, scene_at, synthesize

ONCOMING = dict(facing="toward", moving=True)


def _decide(scene):
    d = decide(scene)
    return d.rule, d.action


# ---- rule 1: yield to crossing people ----------------------------------------------------------


def test_yield_to_someone_crossing_near_or_mid_but_not_far():
    assert _decide(Scene(people=(Person(-1, 1, "right", moving=True),))) == ("yield_to_crossing", "Stop")
    assert _decide(Scene(people=(Person(0, 0, "left", moving=True),), dead_end=1, openings=("left",))) == ("yield_to_crossing", "Stop")
    assert _decide(Scene(people=(Person(0, 2, "left", moving=True),))) == ("keep_going", "Move Forward")  # far: not yet
    assert _decide(Scene(formations=(Formation("queue", (-1, 0), 1, "left"),)))[0] != "yield_to_crossing"  # standing, not crossing


# ---- rule 2: the way ahead is closed ---------------------------------------------------------


def test_dead_end_turns_toward_the_open_side_right_first_else_stops():
    assert _decide(Scene(dead_end=1, openings=("left",))) == ("way_closed", "Turn Left")
    assert _decide(Scene(dead_end=1, openings=("right",))) == ("way_closed", "Turn Right")
    assert _decide(Scene(dead_end=1, openings=("left", "right"))) == ("way_closed", "Turn Right")  # keep right
    assert _decide(Scene(dead_end=1)) == ("way_closed", "Stop")
    assert _decide(Scene(dead_end=2, openings=("left",))) == ("keep_going", "Move Forward")  # the wall is still far


def test_all_lanes_blocked_is_a_closed_way_and_a_talking_pair_blocks_the_lane_between_them():
    blocked = Scene(boxes=(Box(-1, 0), Box(1, 1)), people=(Person(0, 1, "toward"),))
    assert _decide(blocked) == ("way_closed", "Stop")
    # two people talking across the corridor: walking between them is not allowed
    talk = Scene(formations=(Formation("group", (-1, 1), 1),), openings=("left",))
    assert _decide(talk) == ("way_closed", "Turn Left")
    # the same two places, but two strangers facing the robot: the centre is free
    strangers = Scene(people=(Person(-1, 1, "toward"), Person(1, 1, "toward")), openings=("left",))
    assert _decide(strangers) == ("keep_going", "Move Forward")


# ---- rule 3: the centre is blocked -------------------------------------------------------------


def test_centre_blocked_passes_on_the_right_when_free_else_left():
    assert _decide(Scene(boxes=(Box(0, 0),))) == ("centre_blocked", "Move Forward Right")
    assert _decide(Scene(people=(Person(0, 1, **ONCOMING),))) == ("centre_blocked", "Move Forward Right")
    assert _decide(Scene(people=(Person(0, 1, **ONCOMING), Person(1, 0, **ONCOMING)))) == ("centre_blocked", "Move Forward Left")
    # the right-lane walker is far away, so the right is free again
    assert _decide(Scene(people=(Person(0, 1, **ONCOMING), Person(1, 2, **ONCOMING)))) == ("centre_blocked", "Move Forward Right")


def test_keep_out_of_a_group_and_do_not_cut_a_queue():
    group = Scene(formations=(Formation("group", (-1, 0), 0),))
    assert _decide(group) == ("centre_blocked", "Move Forward Right")
    assert "group" in decide(group).explanation
    queue = Scene(formations=(Formation("queue", (0, 1), 1, "right"),))
    assert _decide(queue) == ("centre_blocked", "Move Forward Left")
    assert "queue" in decide(queue).explanation
    # a group leaning right leaves only the left
    assert _decide(Scene(formations=(Formation("group", (0, 1), 1),))) == ("centre_blocked", "Move Forward Left")


# ---- rule 4: keep going ------------------------------------------------------------------------


def test_keep_going_follows_a_walker_going_the_same_way_and_ignores_far_things():
    follow = Scene(people=(Person(0, 0, "away", moving=True),))
    assert _decide(follow) == ("keep_going", "Move Forward")
    assert decide(follow).explanation == "I follow the person ahead."
    far = Scene(boxes=(Box(-1, 0),), people=(Person(-1, 2, "right", moving=True),), formations=(Formation("group", (0, 1), 2),))
    assert _decide(far) == ("keep_going", "Move Forward")
    # standing still with the back turned is in the way (only walking away is followed)
    assert _decide(Scene(people=(Person(0, 0, "away", moving=False),))) == ("centre_blocked", "Move Forward Right")


def test_scene_validation_names_the_problem():
    with pytest.raises(ValueError, match="two things share a cell"):
        Scene(boxes=(Box(0, 0),), people=(Person(0, 0),))
    with pytest.raises(ValueError, match="behind the wall"):
        Scene(boxes=(Box(0, 1),), dead_end=1)
    with pytest.raises(ValueError, match="adjacent lanes"):
        Formation("queue", (-1, 1), 0)
    with pytest.raises(ValueError, match="facing 'up'"):
        Person(0, 0, "up")


def test_reference_answer_is_written_from_the_facts():
    scene = Scene(formations=(Formation("group", (-1, 0), 0),), boxes=(Box(1, 2),), openings=("left",))
    a = reference_answer(scene)
    assert a.perception == "two people talking near across the left and centre, a box far on the right, a doorway on the left"
    assert a.action == "Move Forward Right" and a.prediction == "the group will keep talking."
    assert a.reasoning == "the centre is blocked and the right is clear."


# ---- the data set ------------------------------------------------------------------------------


def test_muson_balance_within_two_points_on_2000_scenes_as_decided_by_the_rules():
    n = 2000
    decided = Counter(decide(scene_at(i, a, seed=0)).action for i, a in enumerate(action_plan(n, "muson", seed=0)))
    target = balance_weights("muson")
    for action in ACTIONS:
        assert abs(decided[action] / n - target[action]) < 0.02, (action, decided[action] / n, target[action])
    assert abs(target["Move Forward"] - MUSON_BALANCE["Move Forward"] / 99.3) < 1e-12
    assert set(Counter(action_plan(60, "uniform", 0)).values()) == {10}


def test_every_scene_is_labelled_by_the_rules_and_distractors_appear():
    plan = action_plan(300, "uniform", seed=5)
    scenes = [scene_at(i, a, seed=5) for i, a in enumerate(plan)]
    assert [decide(s).action for s in scenes] == plan
    assert sum(len(s.things()) >= 2 for s in scenes) > 100  # not only bare cores
    assert {decide(s).rule for s in scenes} == {"yield_to_crossing", "way_closed", "centre_blocked", "keep_going"}


def test_same_seed_same_bytes_and_the_output_loads(tmp_path):
    a = synthesize(tmp_path / "a", n=12, seed=4, size=64, unlabelled=3)
    synthesize(tmp_path / "b", n=12, seed=4, size=64, unlabelled=3)

    def digest(root):
        return {p.relative_to(root).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*")) if p.is_file()}

    files = digest(tmp_path / "a")
    assert files == digest(tmp_path / "b") and len(files) == 12 + 3 + 4  # PNGs, 3 JSONL, synth.json
    synthesize(tmp_path / "c", n=12, seed=5, size=64, unlabelled=3)
    assert digest(tmp_path / "c") != files
    train = load_records(tmp_path / "a" / "train.jsonl")
    assert (len(train), a["test"]) == (10, 2)
    for record, line in zip(train, (tmp_path / "a" / "train.jsonl").read_text().splitlines()):
        assert parse_answer(record.reference).action == json.loads(line)["action"]
    prompts = load_records(tmp_path / "a" / "unlabelled.jsonl")
    assert len(prompts) == 3 and all(r.reference is None for r in prompts)
    assert render(scene_at(0, "Stop", 1), 64).size == (64, 64)
    assert png_bytes(scene_at(0, "Stop", 1), 64) == png_bytes(scene_at(0, "Stop", 1), 64)


def test_sopd_data_synth_cli(tmp_path, capsys):
    from sopd.cli import main

    assert main(["data", "synth", "--out", str(tmp_path), "--n", "10", "--balance", "uniform", "--size", "48"]) == 0
    assert "10 scenes" in capsys.readouterr().out
    assert json.loads((tmp_path / "synth.json").read_text())["balance"] == "uniform"


def test_answers_fit_the_default_generation_budget_with_the_tiny_tokenizer():
    from models.tiny_tokenizer import build_tokenizer

    tokenizer = build_tokenizer("student")
    lengths = [len(tokenizer(format_answer(reference_answer(scene_at(i, a, seed=0))))["input_ids"])
               for i, a in enumerate(action_plan(200, "uniform", seed=0))]
    assert 40 < sum(lengths) / len(lengths) < 110 and max(lengths) < 160  # `sopd eval` default: 256 new tokens
