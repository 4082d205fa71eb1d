"""The distilled student as a robot's policy: one image (+ optional text) in, the five-part answer
and its action out.

Transport-free, like the teacher's engine: `prepare` renders a request with the student's own
processor and chat template into the prompt the trainer's records have (the image, then the
task's question unless the caller asks another: task/convert.py and task/synth.py write records
that way), and `run` answers a batch of prepared prompts in ONE greedy `generate` call (the
rollouts' left-padded batch and decoding rule, as `sopd eval` answers), then parses each answer
with the task's parser. It knows nothing of HTTP, queues or batching windows:
sopd/student_serve.py queues requests and calls `run` on its one device thread.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

from models.loading import load_model, load_processor
from models.special_tokens import forbidden_answer_ids
from student_worker.data import Record
from student_worker.rollout import StudentPrompt, render_prompt, tokenizer_of
from student_worker.student import eos_and_pad
from student_worker.task_eval import greedy_answers
from task.answer import QUESTION, ParsedAnswer, parse_answer


@dataclass(frozen=True)
class PolicyConfig:
    model: str  # the student folder: a checkpoint's model or a `sopd models tiny` preset
    device: str = "cpu"
    dtype: str = "auto"  # "auto" keeps the stored dtype (models/loading.py)
    max_new_tokens: int = 256  # above the five-part answer's length, or a cut answer parses as no action


@dataclass(frozen=True)
class Decision:
    """One request's answer: the text, what the parser read from it, and how its batch ran."""

    text: str
    parsed: ParsedAnswer
    answer_tokens: int  # EOS included
    batch_size: int  # prompts in the `generate` call that produced it
    compute_s: float  # that call's time (render excluded: `prepare` runs before the queue)


class StudentPolicy:
    """The student model and processor, in eval mode, answering greedily."""

    def __init__(self, config: PolicyConfig):
        self.config = config
        self.model = load_model(config.model, dtype=config.dtype, device=config.device)
        self.processor = load_processor(config.model)
        self.tokenizer = tokenizer_of(self.processor)
        self.eos_ids, self.pad_id = eos_and_pad(self.model, self.tokenizer)  # the rollouts' own
        # vision placeholders and <|im_start|> are never generated (models/special_tokens.py)
        self.suppress_ids = tuple(sorted(forbidden_answer_ids(self.tokenizer)))
        self.name = str(config.model)

    def prepare(self, image: bytes, text: str | None = None) -> StudentPrompt:
        """The student's prompt for one image file's bytes and a question (default the task's)."""
        content = [{"type": "image"}, {"type": "text", "text": text or QUESTION}]
        record = Record(index=0, prompt=[{"role": "user", "content": content}], reference=None, images=(), source="request")
        return render_prompt(record, self.processor, image_bytes=(image,))

    def run(self, prompts: list[StudentPrompt]) -> list[Decision]:
        """Greedy answers to `prompts`, all in one `generate` call, each parsed."""
        t0 = time.perf_counter()
        answers = greedy_answers(self.model, prompts, self.config.max_new_tokens, self.eos_ids, self.pad_id, self.suppress_ids)
        dt = time.perf_counter() - t0
        texts = [self.tokenizer.decode(ids, skip_special_tokens=True) for ids in answers]
        return [Decision(text, parse_answer(text), len(ids), len(prompts), dt) for text, ids in zip(texts, answers)]
