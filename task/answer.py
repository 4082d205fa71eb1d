"""The five-part answer: MUSON's six actions, the formatter, and a tolerant parser.

An answer reads

    Perception: a person walking toward me in the centre.
    Prediction: the person will come closer.
    Reasoning: the centre is blocked and the right side is free.
    Action: Move Forward Right.
    Explanation: I pass the person on the right.

The parser accepts what models and annotators actually write: any case, markdown bold or numbered
headers ("**Action**:", "4. Action -"), abbreviations (MF, MFL, MFR, TL, TR), hyphens
("move forward-left"), and text before, between and after the parts. It never raises on model
output: it says what it could not find.
"""

from __future__ import annotations

import re
from dataclasses import dataclass, field

ACTIONS = ("Move Forward", "Move Forward Left", "Move Forward Right", "Stop", "Turn Left", "Turn Right")
ABBREVIATIONS = {"MF": "Move Forward", "MFL": "Move Forward Left", "MFR": "Move Forward Right",
                 "TL": "Turn Left", "TR": "Turn Right"}
PARTS = ("perception", "prediction", "reasoning", "action", "explanation")

# The question every converted and synthetic prompt asks (short: tiny tokenizers pay per token).
QUESTION = "What should the robot do? Answer with Perception, Prediction, Reasoning, Action and Explanation."

_FILLER = r"(?:(?:and|to|the|its|slightly|a|bit|little|towards?) )*"  # "forward and slightly to the right"
# Phrases for each action on normalised text (lower case, words separated by one space), longest
# first so "move forward left" is never read as "move forward".
_ACTION_PATTERNS = [
    ("Move Forward Left", r"(?:move|go|walk) (?:forward|ahead|straight) " + _FILLER + r"left|forward left|mfl"),
    ("Move Forward Right", r"(?:move|go|walk) (?:forward|ahead|straight) " + _FILLER + r"right|forward right|mfr"),
    ("Move Forward", r"(?:move|go|walk|keep (?:moving|going)) (?:forward|ahead|straight)|mf"),
    ("Turn Left", r"turn (?:to the )?left|tl"),
    ("Turn Right", r"turn (?:to the )?right|tr"),
    ("Stop", r"stop|halt"),
]
_ACTION_RE = re.compile(r"\b(?:" + "|".join(f"(?P<a{i}>{p})" for i, (_, p) in enumerate(_ACTION_PATTERNS)) + r")\b")
# A part header: at a line start or after a sentence end, an optional list number or bullet,
# optional markdown emphasis, the name, a separator.
_HEADER_RE = re.compile(
    r"(?im)(?:^|(?<=[.!?;]))[ \t]*(?:[-*#>]+[ \t]*|\d+[.)][ \t]*)?[*_]{0,2}[ \t]*(" + "|".join(PARTS) + r")[ \t]*[*_]{0,2}[ \t]*[:\-–—][*_]{0,2}[ \t]*"
)


def _normalise(text: str) -> str:
    return " ".join(re.sub(r"[^a-z0-9]+", " ", text.lower()).split())


def find_actions(text: str) -> list[str]:
    """Every action mentioned in `text`, in order (canonical names)."""
    out = []
    for m in _ACTION_RE.finditer(_normalise(text)):
        out.append(next(_ACTION_PATTERNS[i][0] for i in range(len(_ACTION_PATTERNS)) if m.group(f"a{i}")))
    return out


def normalise_action(text: str) -> str | None:
    """The canonical action named by a short label ("mfl", "Move forward-left.", "TURN RIGHT"), or
    None when the label is not exactly one action."""
    found = _ACTION_RE.fullmatch(_normalise(text))
    return find_actions(text)[0] if found else None


@dataclass(frozen=True)
class Answer:
    """One five-part answer; `action` is one of ACTIONS."""

    perception: str
    prediction: str
    reasoning: str
    action: str
    explanation: str

    def __post_init__(self):
        if self.action not in ACTIONS:
            raise ValueError(f"unknown action {self.action!r}: choose one of {ACTIONS}")


def format_answer(answer: Answer) -> str:
    """The answer as five lines "Part: text" (the action ends with a full stop)."""
    lines = []
    for name in PARTS:
        text = getattr(answer, name).strip()
        if name == "action" or not text.endswith((".", "!", "?")):
            text = text.rstrip(".") + "."
        lines.append(f"{name.capitalize()}: {text}")
    return "\n".join(lines)


@dataclass(frozen=True)
class ParsedAnswer:
    """What the parser found: the parts' texts, the action, and what is missing."""

    parts: dict[str, str] = field(default_factory=dict)  # part name -> text, only parts found
    action: str | None = None
    problems: tuple[str, ...] = ()  # why the action (or a part) could not be read

    @property
    def ok(self) -> bool:
        """True when the action was read (the part texts may still be missing)."""
        return self.action is not None

    def part(self, name: str) -> str:
        return self.parts.get(name, "")


def parse_answer(text: str) -> ParsedAnswer:
    """Split a five-part answer into its parts and read the action.

    The action is the first action phrase in the Action part; with no Action part, the action
    phrases anywhere in the text if they all name the same action. Anything else is unparseable
    (`action` None, `problems` saying why).
    """
    if not isinstance(text, str):
        return ParsedAnswer(problems=(f"expected text, got {type(text).__name__}",))
    parts: dict[str, str] = {}
    headers = list(_HEADER_RE.finditer(text))
    for h, nxt in zip(headers, headers[1:] + [None]):
        name = h.group(1).lower()
        body = text[h.end() : nxt.start() if nxt else len(text)].strip().strip("*_").strip()
        if name not in parts and body:  # the first occurrence of a part wins
            parts[name] = body
    problems = [f"no {name} part" for name in PARTS if name not in parts]
    if "action" in parts:
        found = find_actions(parts["action"])
        action = found[0] if found else None
        if action is None:
            problems.append(f"the action part {parts['action'][:60]!r} names none of {', '.join(ACTIONS)}")
    else:
        named = set(find_actions(text))
        action = named.pop() if len(named) == 1 else None
        if action is None:
            problems.append("the text names " + ("several actions" if named else "no action"))
    return ParsedAnswer(parts=parts, action=action, problems=tuple(problems))
