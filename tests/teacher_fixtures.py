"""Helpers shared by the teacher-side tests (test_engine, test_http, test_query_cli).

- `Reference`: the in-process ground truth, written from the model's public API only:
  `log_softmax(model(prompt + answer).logits / T)` over the full vocabulary, in float64, with the
  prompt built by the processor itself (`apply_chat_template` + `processor(text, images)`).
- `assert_matches_reference`: every reply field against that reference.
- `raw_frame` / `frame_parts`: a binary request frame written from the layout documented in
  protocol/codec.py (not with the codec), so tests can send frames the client would refuse to build.
- images: random PNGs, a PNG whose header declares huge dimensions, a big compressible PNG.
- `build_text_lm`: a tiny text-only Qwen2 causal LM with the tiny tokenizer.
"""

from __future__ import annotations

import base64
import hashlib
import io
import json
import struct
import zlib
from pathlib import Path

import numpy as np
import torch
from PIL import Image
from safetensors.numpy import save as st_save

from models.loading import load_model, load_processor

# ---------------------------------------------------------------------------------------------
# Images
# ---------------------------------------------------------------------------------------------


def sha(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def png_bytes(h: int, w: int, seed: int = 0) -> bytes:
    rng = np.random.default_rng(seed)
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (h, w, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def solid_png(h: int, w: int) -> bytes:
    """A real image of h*w pixels that compresses to a few KB."""
    buf = io.BytesIO()
    Image.new("RGB", (w, h), (200, 30, 30)).save(buf, "PNG", optimize=True)
    return buf.getvalue()


def bomb_png(width: int = 100_000, height: int = 100_000) -> bytes:
    """A 1x1 PNG whose IHDR is patched to declare width x height (CRC fixed): a decompression bomb
    as far as any decoder that trusts the header is concerned."""
    buf = io.BytesIO()
    Image.new("RGB", (1, 1), (0, 0, 0)).save(buf, "PNG")
    data = bytearray(buf.getvalue())
    assert data[12:16] == b"IHDR"
    struct.pack_into(">II", data, 16, width, height)
    struct.pack_into(">I", data, 29, zlib.crc32(bytes(data[12:29])) & 0xFFFFFFFF)
    return bytes(data)


def decode(data: bytes) -> Image.Image:
    return Image.open(io.BytesIO(data)).convert("RGB")


# ---------------------------------------------------------------------------------------------
# Messages
# ---------------------------------------------------------------------------------------------


def user(text: str, *image_hashes: str, images_first: bool = True) -> dict:
    """A user turn: images (by hash) then text, or text then images."""
    if not image_hashes:
        return {"role": "user", "content": text}
    imgs = [{"type": "image", "sha256": h} for h in image_hashes]
    txt = [{"type": "text", "text": text}]
    return {"role": "user", "content": imgs + txt if images_first else txt + imgs}


def message_hashes(messages: list[dict]) -> list[str]:
    return [p["sha256"] for m in messages if not isinstance(m["content"], str) for p in m["content"] if p["type"] == "image"]


# ---------------------------------------------------------------------------------------------
# The in-process reference
# ---------------------------------------------------------------------------------------------


class Reference:
    """Ground truth straight from the model: no engine code is used."""

    def __init__(self, model_dir: str | Path):
        self.model = load_model(str(model_dir), dtype="float32", device="cpu")
        self.processor = load_processor(str(model_dir))
        self.tokenizer = getattr(self.processor, "tokenizer", self.processor)
        self.is_vision = hasattr(self.model.config, "vision_config")
        self.vocab_size = self.model.get_output_embeddings().weight.shape[0]

    def hf_chat(self, messages: list[dict]) -> list[dict]:
        chat = []
        for m in messages:
            c = m["content"]
            if isinstance(c, str):
                chat.append({"role": m["role"], "content": c})
            elif self.is_vision:
                chat.append({"role": m["role"], "content": [{"type": "image"} if p["type"] == "image" else {"type": "text", "text": p["text"]} for p in c]})
            else:
                chat.append({"role": m["role"], "content": "".join(p["text"] for p in c)})
        return chat

    def prompt(self, messages: list[dict], images: dict[str, bytes]) -> dict[str, torch.Tensor]:
        """The processor's own encoding of the rendered chat (input_ids [1, P] and vision inputs)."""
        text = self.processor.apply_chat_template(self.hf_chat(messages), add_generation_prompt=True, tokenize=False)
        pics = [decode(images[h]) for h in message_hashes(messages)]
        if pics:
            return dict(self.processor(text=[text], images=pics, return_tensors="pt"))
        if self.is_vision:
            return dict(self.processor(text=[text], return_tensors="pt"))
        return dict(self.tokenizer([text], return_tensors="pt"))

    @torch.no_grad()
    def logprobs(self, messages: list[dict], images: dict[str, bytes], answer: list[int], temperature: float) -> np.ndarray:
        """[L, V] float64: position i = log_softmax(logits / T) at prompt_len + i - 1."""
        enc = self.prompt(messages, images)
        pl = enc["input_ids"].shape[1]
        ans = torch.tensor([answer], dtype=enc["input_ids"].dtype)
        kw = {"input_ids": torch.cat([enc["input_ids"], ans], 1)}
        kw["attention_mask"] = torch.ones_like(kw["input_ids"])
        if "mm_token_type_ids" in enc:  # Qwen3-VL: the answer is text
            mm = enc["mm_token_type_ids"]
            kw["mm_token_type_ids"] = torch.cat([mm, torch.zeros((1, len(answer)), dtype=mm.dtype)], 1)
        for key in ("pixel_values", "image_grid_thw"):
            if key in enc:
                kw[key] = enc[key]
        logits = self.model(**kw).logits[0].double()
        z = logits[pl - 1 : pl - 1 + len(answer)] / temperature
        return torch.log_softmax(z, dim=-1).numpy()


def logsumexp(x: np.ndarray, axis: int = -1) -> np.ndarray:
    m = np.max(x, axis=axis, keepdims=True)
    m = np.where(np.isfinite(m), m, 0.0)
    return (m + np.log(np.sum(np.exp(x - m), axis=axis, keepdims=True))).squeeze(axis)


def assert_matches_reference(scores, ref: np.ndarray, answer: list[int], top_k: int, *, atol: float = 1e-4, topk_rtol: float = 0.0) -> None:
    """`scores`: an AnswerScores (or anything with its fields); ref: [L, V] float64 log-probs.

    `topk_rtol` loosens only the top-k log-probs (float16 on the wire)."""
    L, V = ref.shape
    rows = np.arange(L)
    assert L == len(answer)
    assert scores.sampled_logprob.shape == (L,), scores.sampled_logprob.shape
    np.testing.assert_allclose(scores.sampled_logprob, ref[rows, answer], atol=atol, rtol=0, err_msg="sampled_logprob")
    entropy = -(np.exp(ref) * ref).sum(-1)
    np.testing.assert_allclose(scores.entropy, entropy, atol=atol, rtol=0, err_msg="entropy")
    assert (np.asarray(scores.entropy) >= 0).all()
    if top_k == 0:
        assert scores.topk_ids.shape == (L, 0) and scores.topk_logprobs.shape == (L, 0)
        np.testing.assert_allclose(scores.tail_logprob, 0.0, atol=1e-6, err_msg="tail with k=0 is log(1)")
        return
    assert scores.topk_ids.shape == (L, top_k) and scores.topk_logprobs.shape == (L, top_k)
    order = np.argsort(-ref, axis=1, kind="stable")
    sorted_ref = np.take_along_axis(ref, order, 1)
    ids = np.asarray(scores.topk_ids).astype(np.int64)
    got = np.asarray(scores.topk_logprobs, dtype=np.float64)
    tol = atol + topk_rtol * np.abs(sorted_ref[:, :top_k])
    assert (np.abs(got - sorted_ref[:, :top_k]) <= tol).all(), f"topk_logprobs: max err {np.abs(got - sorted_ref[:, :top_k]).max()}"
    # The ids carry the log-probs the reply claims for them (robust to ties between ids) ...
    assert ((ids >= 0) & (ids < V)).all()
    assert (np.abs(ref[rows[:, None], ids] - sorted_ref[:, :top_k]) <= tol).all(), "topk_ids do not hold the top-k log-probs"
    for i in range(L):
        assert len(set(ids[i].tolist())) == top_k, f"row {i}: repeated ids {ids[i]}"
        # ... and are exactly the reference's top-k set wherever the k-th and (k+1)-th are not tied.
        if top_k < V and sorted_ref[i, top_k - 1] - sorted_ref[i, top_k] > 1e-3:
            assert set(ids[i].tolist()) == set(order[i, :top_k].tolist()), f"row {i}: top-k set differs"
    tail = logsumexp(sorted_ref[:, top_k:]) if top_k < V else np.full(L, -np.inf)
    np.testing.assert_allclose(scores.tail_logprob, tail, atol=atol, rtol=0, err_msg="tail_logprob")


# ---------------------------------------------------------------------------------------------
# Raw wire bodies (written from the documented layout, not with protocol.codec)
# ---------------------------------------------------------------------------------------------

FRAME_PREFIX = struct.Struct("<4sHBBI")  # magic, version, kind, flags, header length


def raw_frame(header: dict, tensors: dict[str, np.ndarray], *, magic: bytes = b"SOPD", version: int = 1, kind: int = 1) -> bytes:
    head = json.dumps(header).encode()  # Python's json writes NaN / Infinity literals
    body = st_save({k: np.ascontiguousarray(v) for k, v in tensors.items()}) if tensors else b""
    return FRAME_PREFIX.pack(magic, version, kind, 0, len(head)) + head + body


def frame_parts(answers: list[list[int]], messages: list[dict], images: list[bytes] = (), **fields) -> tuple[dict, dict]:
    """(header, tensors) of a score request frame: answers concatenated + answer_lengths, image.i bytes."""
    header = {"version": 1, "request_id": "raw", "messages": messages, "images": [sha(b) for b in images], "temperature": 1.0, "top_k": 4, "logprobs_dtype": "float32"}
    header.update(fields)
    flat = [t for a in answers for t in a]
    tensors = {"answers": np.asarray(flat, dtype=np.int32), "answer_lengths": np.asarray([len(a) for a in answers], dtype=np.int32)}
    for i, b in enumerate(images):
        tensors[f"image.{i}"] = np.frombuffer(b, dtype=np.uint8)
    return header, tensors


def json_body(answers: list[list[int]], messages: list[dict], images: list[bytes] = (), **fields) -> dict:
    body = {"messages": messages, "answers": answers, "images": [{"sha256": sha(b), "data": base64.b64encode(b).decode()} for b in images], "temperature": 1.0, "top_k": 4, "logprobs_dtype": "float32"}
    body.update(fields)
    return body


# ---------------------------------------------------------------------------------------------
# A text-only causal LM teacher
# ---------------------------------------------------------------------------------------------


def build_text_lm(out: Path, seed: int = 0) -> Path:
    """A tiny random Qwen2ForCausalLM with the tiny teacher tokenizer and its chat template."""
    from transformers import Qwen2Config, Qwen2ForCausalLM

    from models.tiny import build_tokenizer

    tok = build_tokenizer("teacher")
    ids = tok.convert_tokens_to_ids
    cfg = Qwen2Config(
        vocab_size=-(-len(tok) // 64) * 64, hidden_size=64, intermediate_size=128, num_hidden_layers=2,
        num_attention_heads=4, num_key_value_heads=2, max_position_embeddings=1024, tie_word_embeddings=False,
        pad_token_id=ids("<|endoftext|>"), eos_token_id=ids("<|im_end|>"), bos_token_id=ids("<|endoftext|>"),
    )
    torch.manual_seed(seed)
    model = Qwen2ForCausalLM(cfg).eval()
    with torch.no_grad():
        model.model.norm.weight.fill_(20.0)  # sharper than uniform, so top-k, tail and entropy all matter
    model.save_pretrained(out)
    tok.save_pretrained(out)
    return out
