"""The teacher's answers in bulk from its checkpoint, with vLLM in this process (`sopd teacher
label --engine vllm`), answer for answer what the served teacher's `/v1/generate` gives.

Same prompt: rendered as the teacher service renders it (its processor and chat template:
`models.chat.template_chat`), handed to vLLM as token ids with one placeholder per image, each
image resized first by the teacher's own image processor (`models.vllm_engine.resized_like`, so
vLLM's vision tower sees the service's pixels), and the ids vLLM expanded checked against the
service's expansion (`PromptMismatch`). Same decoding rule: greedy, the vision placeholders and
`<|im_start|>` never generated, stopped by the generation config's EOS ids (the EOS kept as the
answer's last token). Same confidence: the mean log-prob of the answer's tokens under the raw
logits (vLLM's `raw_logprobs`, temperature 1).

It knows nothing of journals or output files: sopd/label.py hands it prompts a chunk at a time and
keeps each chunk's answers before the next one starts.
"""

from __future__ import annotations

import types
from collections.abc import Sequence
from pathlib import Path

from models import vllm_engine
from models.chat import template_chat
from models.loading import load_processor, model_info
from models.sampling import eos_ids
from models.special_tokens import forbidden_answer_ids
from protocol.schema import GeneratedAnswer, Message
from student_worker.data import DataError, Record
from student_worker.rollout import teacher_messages
from teacher_server.images import decode_image

DEFAULT_MAX_NEW_TOKENS = 512  # the served teacher's default --max-new-tokens, the server engine's answer length
MAX_IMAGE_PIXELS = 16_777_216  # the served teacher's default bomb guard (`sopd teacher serve --max-image-pixels`)


def generation_eos(model_dir: Path, tokenizer) -> tuple[int, ...]:
    """The EOS ids the served teacher stops at (`models.sampling.eos_ids`), read without loading the weights."""
    from transformers import AutoConfig, GenerationConfig

    try:
        generation = GenerationConfig.from_pretrained(str(model_dir))
    except OSError:  # no generation_config.json: what from_pretrained derives from the model's config
        generation = GenerationConfig.from_model_config(AutoConfig.from_pretrained(str(model_dir)))
    return eos_ids(types.SimpleNamespace(generation_config=generation), tokenizer)


class VllmTeacher:
    """The teacher's model folder in vLLM, answering rendered records greedily."""

    def __init__(self, model_dir: str | Path, settings: vllm_engine.VllmSettings, *, max_images: int = 1, seed: int = 0):
        self.model_dir = Path(model_dir)
        self.name = str(model_dir)
        info = model_info(self.model_dir)
        self.is_vision, self.image_token_id = info["is_vl"], info["image_token_id"]
        self.processor = load_processor(self.model_dir)
        self.tokenizer = getattr(self.processor, "tokenizer", self.processor)
        self.eos_ids = generation_eos(self.model_dir, self.tokenizer)
        self.allowed_ids = vllm_engine.allowed_ids(info["vocab_size"], forbidden_answer_ids(self.tokenizer))
        self.llm = vllm_engine.load_llm(self.model_dir, settings, seed=seed, max_images=max_images if self.is_vision else 0,
                                        logprobs_mode="raw_logprobs")

    def render(self, record: Record) -> tuple[dict, list[int]]:
        """(vLLM's prompt, the ids the served teacher would decode from) of one record."""
        messages, blobs = teacher_messages(record)
        images = [decode_image(blobs[p.sha256], max_pixels=MAX_IMAGE_PIXELS, param=f"images[{i}]")
                  for i, p in enumerate(_image_parts(messages))]
        if images and not self.is_vision:
            raise DataError(f"{record.source}: the record has images, and the teacher {self.name} is a text-only model")
        text = self.processor.apply_chat_template(template_chat(messages, vision=self.is_vision), add_generation_prompt=True, tokenize=False)
        ids = self.tokenizer(text, add_special_tokens=False)["input_ids"]
        if not images:
            return {"prompt_token_ids": ids}, ids
        image_processor = self.processor.image_processor
        merge = image_processor.merge_size ** 2
        counts = iter(int(grid.prod()) // merge for grid in image_processor(images=images, return_tensors="pt")["image_grid_thw"])
        expanded = [t for t in ids for _ in range(next(counts) if t == self.image_token_id else 1)]
        return vllm_engine.vllm_prompt(ids, images, self.image_token_id, image_processor), expanded

    def answer(self, records: Sequence[Record], max_new_tokens: int) -> list[GeneratedAnswer]:
        """Each record's greedy answer, all in one `generate` call (vLLM batches them)."""
        rendered = [self.render(r) for r in records]
        params = vllm_engine.sampling_params(seed=None, temperature=0.0, top_p=1.0, max_tokens=max_new_tokens, eos_ids=self.eos_ids,
                                             allowed_ids=self.allowed_ids)
        samples = vllm_engine.generate(self.llm, [prompt for prompt, _ in rendered], [params] * len(rendered))
        answers = []
        for record, (_, expected), sample in zip(records, rendered, samples):
            if sample.prompt_ids != expected:
                raise vllm_engine.PromptMismatch(f"{record.source}: vLLM expanded the prompt to {len(sample.prompt_ids)} ids, "
                                                 f"the teacher's processor to {len(expected)}")
            tokens = sample.token_ids
            stop = bool(tokens) and tokens[-1] in self.eos_ids
            answers.append(GeneratedAnswer(
                token_ids=tokens, text=self.tokenizer.decode(tokens[:-1] if stop else tokens),
                finish_reason="stop" if stop else "length",
                mean_logprob=sum(sample.logprobs) / len(sample.logprobs) if sample.logprobs else 0.0))
        return answers


def _image_parts(messages: list[Message]) -> list:
    return [p for m in messages if isinstance(m.content, list) for p in m.content if p.type == "image"]
