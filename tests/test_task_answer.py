"""The five-part answer: formatter/parser round trips and the parser on messy text."""

import pytest

from task.answer import ACTIONS, Answer, find_actions, format_answer, normalise_action, parse_answer


@pytest.mark.parametrize("action", ACTIONS)
def test_format_then_parse_round_trips_every_action(action):
    answer = Answer("two people talking on the left", "they will keep talking", "the centre is clear",
                    action, "I keep my distance")
    text = format_answer(answer)
    assert text.splitlines()[3] == f"Action: {action}."
    parsed = parse_answer(text)
    assert parsed.ok and parsed.action == action and parsed.problems == ()
    assert parsed.parts == {"perception": "two people talking on the left.", "prediction": "they will keep talking.",
                            "reasoning": "the centre is clear.", "action": f"{action}.",
                            "explanation": "I keep my distance."}


@pytest.mark.parametrize("label, action", [
    ("MF", "Move Forward"), ("mfl", "Move Forward Left"), ("MFR.", "Move Forward Right"),
    ("TL", "Turn Left"), ("tr", "Turn Right"), ("STOP!", "Stop"),
    ("move forward-left", "Move Forward Left"), ("Move  forward  right", "Move Forward Right"),
    ("turn to the left", "Turn Left"), ("dance", None), ("Move Forward and Stop", None),
])
def test_normalise_action_labels(label, action):
    assert normalise_action(label) == action


@pytest.mark.parametrize("text, action", [
    # each abbreviation, in a header with markdown and a trailing explanation
    ("**Perception**: a box.\n**Action**: MFR, because the right is free.", "Move Forward Right"),
    ("Perception: a person.\nAction: mfl (the left is clear)\nExplanation: pass left.", "Move Forward Left"),
    ("action - MF\nexplanation: nothing ahead", "Move Forward"),
    ("4. Action: TL\n5. Explanation: the way ends.", "Turn Left"),
    ("Action: tr.", "Turn Right"),
    # lower case, all on one line, text before and after
    ("Sure! perception: a wall. prediction: none. reasoning: closed. action: stop. explanation: wait. Hope this helps.", "Stop"),
    # the first action phrase of the Action part wins over later ones and over other parts
    ("Reasoning: I cannot turn left.\nAction: Move forward, then stop if needed.", "Move Forward"),
    # no Action header: a single action named anywhere is taken
    ("The robot should move forward and slightly to the right.", "Move Forward Right"),
])
def test_parser_on_messy_text(text, action):
    assert parse_answer(text).action == action


@pytest.mark.parametrize("text, problem", [
    ("", "names no action"),
    ("I see a corridor.", "names no action"),
    ("Action: dance with the people", "names none of"),
    ("Either turn left or turn right.", "several actions"),
    ("Perception: a person.\nAction:", "names no action"),  # an empty Action part is not a part
])
def test_unparseable_text_says_why_and_does_not_raise(text, problem):
    parsed = parse_answer(text)
    assert not parsed.ok and parsed.action is None
    assert any(problem in p for p in parsed.problems), parsed.problems


def test_missing_parts_are_reported_but_the_action_still_reads():
    parsed = parse_answer("Action: Stop.")
    assert parsed.action == "Stop"
    assert set(parsed.problems) == {"no perception part", "no prediction part", "no reasoning part", "no explanation part"}
    assert parsed.part("perception") == ""


def test_find_actions_reads_longest_first_and_answer_checks_its_action():
    assert find_actions("move forward left then move forward") == ["Move Forward Left", "Move Forward"]
    with pytest.raises(ValueError, match="unknown action 'Jump'"):
        Answer("p", "p", "r", "Jump", "e")
