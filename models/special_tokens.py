"""Which token ids may stand in an answer: one rule for the student's sampler and the teacher's check.

An answer is what the assistant says after the generation prompt. Two kinds of special token must
never be in one:

- vision placeholders (`<|vision_start|>`, `<|vision_end|>`, `<|vision_pad|>`, `<|image_pad|>`,
  `<|video_pad|>`): the model's forward counts them against the image features it was given, so
  one sampled `<|image_pad|>` crashes the forward ("Image features and image tokens do not match");
- `<|im_start|>`: it opens a new chat turn, so an answer holding it would forge a role header that
  the teacher's template then reads as structure.

Everything else is legal: EOS (`<|im_end|>`, `<|endoftext|>`, which ends every answer), the
grounding tokens (`<|box_start|>`, `<|object_ref_start|>`, ...), tool-call tags and `<think>`
are text a real assistant may produce.
"""

from __future__ import annotations

VISION_TOKENS = ("<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>")
TURN_TOKENS = ("<|im_start|>",)
FORBIDDEN_IN_ANSWERS = VISION_TOKENS + TURN_TOKENS


def forbidden_answer_ids(tokenizer) -> dict[int, str]:
    """{id: token} of the tokens in FORBIDDEN_IN_ANSWERS that this tokenizer has."""
    out = {}
    for token in FORBIDDEN_IN_ANSWERS:
        ids = tokenizer.convert_tokens_to_ids([token])
        tid = ids[0] if ids else None
        if tid is not None and tid != tokenizer.unk_token_id:
            out[int(tid)] = token
    return out
