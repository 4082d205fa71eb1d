"""The distilled student as a policy on vLLM's async engine (`sopd student serve --engine vllm`).

The hf engine (student_worker/policy.py) answers a batch in one `generate` call: a frame that
arrives while a batch decodes waits for all of it, and each token is one step of the whole
batch. Here each request is its own generation on vLLM's `AsyncLLM` (`models.vllm_engine.
load_async_llm`), continuously batched: it joins the running batch at the next step and leaves
it at its EOS. The answers are the hf engine's: the same rendering (the student's processor and
chat template, the task's question by default), one placeholder per image handed to vLLM with
the image resized by the student's own image processor (`resized_like`) and the expansion vLLM
made checked against the processor's count; greedy; the vision placeholders and `<|im_start|>`
never generated; stopped by the generation config's EOS ids; parsed by the task's parser.

Transport-free like `StudentPolicy`: sopd/student_serve.py awaits `act` from its request handler.
"""

from __future__ import annotations

import itertools
import time
from dataclasses import dataclass

from models import vllm_engine
from models.chat import template_chat
from models.loading import load_processor, model_info
from models.special_tokens import forbidden_answer_ids
from sopd.label_vllm import generation_eos
from student_worker.data import Record
from student_worker.policy import Decision, PolicyConfig
from student_worker.rollout import teacher_messages
from task.answer import QUESTION, parse_answer
from teacher_server.images import decode_image


@dataclass(frozen=True)
class VllmPrompt:
    prompt: dict  # vLLM's: token ids with one placeholder per image, the image as multi-modal data
    length: int  # the prompt's length once each placeholder is expanded, as the student's processor counts it


class VllmStudentPolicy:
    """The student folder on vLLM's async engine, answering each request greedily as it comes."""

    def __init__(self, config: PolicyConfig, settings: vllm_engine.VllmSettings, *, max_image_pixels: int = 16_777_216):
        self.config, self.name, self.max_image_pixels = config, str(config.model), max_image_pixels
        info = model_info(config.model)
        self.image_token_id = info["image_token_id"]
        self.processor = load_processor(config.model)
        self.tokenizer = self.processor.tokenizer
        self.eos_ids = generation_eos(config.model, self.tokenizer)
        self.params = vllm_engine.sampling_params(
            seed=None, temperature=0.0, top_p=1.0, max_tokens=config.max_new_tokens, eos_ids=self.eos_ids, logprobs=False,
            allowed_ids=vllm_engine.allowed_ids(info["vocab_size"], forbidden_answer_ids(self.tokenizer)))
        self.engine = vllm_engine.load_async_llm(config.model, settings, max_images=1)
        self.ids = itertools.count()
        self.in_flight = 0  # requests inside the engine now

    def prepare(self, image: bytes, text: str | None = None) -> VllmPrompt:
        """The student's prompt for one image file's bytes and a question (default the task's)."""
        content = [{"type": "image"}, {"type": "text", "text": text or QUESTION}]
        record = Record(index=0, prompt=[{"role": "user", "content": content}], reference=None, images=(), source="request")
        messages, _ = teacher_messages(record, (image,))
        chat_text = self.processor.apply_chat_template(template_chat(messages, True), add_generation_prompt=True, tokenize=False)
        ids = self.tokenizer(chat_text, add_special_tokens=False)["input_ids"]
        ip = self.processor.image_processor
        resized = vllm_engine.resized_like(decode_image(image, max_pixels=self.max_image_pixels, param="image"), ip)
        expanded = (resized.height // ip.patch_size) * (resized.width // ip.patch_size) // ip.merge_size**2
        return VllmPrompt(vllm_engine.vllm_prompt(ids, [resized], self.image_token_id), len(ids) - 1 + expanded)

    async def act(self, prompt: VllmPrompt) -> Decision:
        """One request's greedy answer, parsed; `batch_size` is the requests in the engine when it
        went in (itself included)."""
        t0 = time.perf_counter()
        self.in_flight += 1
        batch = self.in_flight
        final = None
        try:
            async for out in self.engine.generate(prompt.prompt, self.params, request_id=f"act-{next(self.ids)}"):
                final = out
        finally:
            self.in_flight -= 1
        if len(final.prompt_token_ids) != prompt.length:
            raise vllm_engine.PromptMismatch(f"vLLM expanded the prompt to {len(final.prompt_token_ids)} ids, the student's processor to {prompt.length}")
        tokens = list(final.outputs[0].token_ids)
        text = self.tokenizer.decode(tokens, skip_special_tokens=True)
        return Decision(text, parse_answer(text), len(tokens), batch, time.perf_counter() - t0)

    def shutdown(self) -> None:
        self.engine.shutdown()
