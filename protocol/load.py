"""A replica's load from its Prometheus samples: one formula for `/metrics` text and zenoh `stats`."""

from __future__ import annotations

import re
from collections.abc import Iterable

Sample = tuple[str, dict[str, str], float]  # (name, labels, value)

_LINE = re.compile(r'^([a-zA-Z_:][a-zA-Z0-9_:]*)(?:\{(.*)\})?\s+(\S+)')
_LABEL = re.compile(r'(\w+)="((?:[^"\\]|\\.)*)"')


def parse_metrics(text: str) -> list[Sample]:
    """The samples of a Prometheus text exposition (comments skipped)."""
    out = []
    for line in text.splitlines():
        m = _LINE.match(line)
        if m and not line.startswith("#"):
            out.append((m.group(1), dict(_LABEL.findall(m.group(2) or "")), float(m.group(3))))
    return out


def load(samples: Iterable[Sample]) -> dict:
    """queue depth, requests answered and failed, answer tokens scored (the service's counters)."""
    out = {"queue_depth": 0, "requests_ok": 0, "requests_failed": 0, "answer_tokens": 0}
    for name, labels, value in samples:
        if name == "sopd_queue_depth":
            out["queue_depth"] = int(value)
        elif name == "sopd_requests_total":
            out["requests_ok" if labels.get("code") == "ok" else "requests_failed"] += int(value)
        elif name == "sopd_answer_tokens_total":
            out["answer_tokens"] = int(value)
    return out
