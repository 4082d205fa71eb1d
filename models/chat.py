"""One chat conversion for both sides: protocol messages -> the chat format of HF chat templates.

The teacher renders a score request's messages and the student renders the same messages (built
from its record, see `student_worker.rollout.teacher_messages`) with their own processors; this
is the one place that says how a message becomes what `apply_chat_template` reads, so the two
renderings cannot drift apart. Images become `{"type": "image"}` placeholders: each processor
expands them to its own number of image tokens.
"""

from __future__ import annotations

from protocol.schema import Message


def template_chat(messages: list[Message], vision: bool) -> list[dict]:
    """[{"role", "content"}] for `processor.apply_chat_template`.

    vision: a vision-language template takes content as a list of parts (`{"type": "image"}`,
    `{"type": "text", "text": ...}`); a text-only template takes one string per message (a text-only
    model is never given images: its callers refuse them first).
    """
    chat = []
    for m in messages:
        if isinstance(m.content, str):
            content = [{"type": "text", "text": m.content}] if vision else m.content
        elif vision:
            content = [{"type": "image"} if p.type == "image" else {"type": "text", "text": p.text} for p in m.content]
        else:
            content = "".join(p.text for p in m.content if p.type == "text")
        chat.append({"role": m.role, "content": content})
    return chat
