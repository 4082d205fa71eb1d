"""Tiny presets and the loader: they build offline, load back like hub checkouts, and behave like
the real pair where the product depends on it (prompt lengths, vocabularies, entropy spread)."""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from PIL import Image
from safetensors.torch import load_file

from models import loading, tiny
from models.distributions import entropy, tempered_entropy, tempered_logprobs

CHAT = [{"role": "user", "content": [{"type": "image"},
                                     {"type": "text", "text": "Where should the robot go?"}]}]


def _image(size=(112, 112), seed=0) -> Image.Image:
    pixels = np.random.default_rng(seed).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
    return Image.fromarray(pixels)


def _encode(path, chat=CHAT, image=None):
    processor = loading.load_processor(path)
    text = processor.apply_chat_template(chat, tokenize=False, add_generation_prompt=True)
    return processor, processor(text=[text], images=[image or _image()], return_tensors="pt")


def _random_text_entropy(model, n_text_tokens: int, seed: int = 7) -> torch.Tensor:
    """Tempered (T=2) entropy per position on random ordinary tokens (not the calibration batch)."""
    # Many short sequences: positions within one random sequence are strongly correlated.
    ids = torch.randint(0, n_text_tokens, (16, 32), generator=torch.Generator().manual_seed(seed))
    with torch.no_grad():
        return tempered_entropy(model(input_ids=ids).logits, tiny.MASK_TEMPERATURE).flatten()


@pytest.mark.parametrize(
    ("fixture", "processor_cls", "model_cls", "image_tokens"),
    [
        ("tiny_teacher", "Qwen3VLProcessorNoVideo", "Qwen3VLForConditionalGeneration", 64),
        ("tiny_student", "Qwen2_5_VLProcessorNoVideo", "Qwen2_5_VLForConditionalGeneration", 16),
    ],
)
def test_reload_and_forward_with_image(request, fixture, processor_cls, model_cls, image_tokens):
    path = request.getfixturevalue(fixture)
    model = loading.load_model(path)
    processor, enc = _encode(path)
    assert type(processor).__name__ == processor_cls and type(model).__name__ == model_cls
    assert not model.training and model.dtype == torch.float32
    # 112x112: Qwen3-VL upscales to its 64-token minimum; Qwen2.5-VL gives 8x8 patches / 2x2 = 16.
    assert int((enc["input_ids"] == model.config.image_token_id).sum()) == image_tokens
    assert enc["pixel_values"].shape[0] == image_tokens * 4
    with torch.no_grad():
        logits = model(**enc).logits
    assert logits.shape == (1, enc["input_ids"].shape[1], model.config.get_text_config().vocab_size)
    assert torch.isfinite(logits).all()
    # Sampling works and stops on the generation config's ids.
    out = model.generate(**enc, max_new_tokens=4, do_sample=True)
    assert out.shape[1] <= enc["input_ids"].shape[1] + 4



@pytest.mark.parametrize(("fixture", "stock"), [("tiny_teacher", "Qwen3VLProcessor"), ("tiny_student", "Qwen2_5_VLProcessor")])
def test_saved_processor_has_the_hub_layout(request, tmp_path, fixture, stock):
    """A processor sopd saves (every training checkpoint's) is written as the hub checkouts are:
    preprocessor_config.json naming the stock processor, which vLLM and AutoProcessor resolve,
    and it loads back into the same prompts."""
    path = request.getfixturevalue(fixture)
    processor = loading.load_processor(path)
    processor.save_pretrained(tmp_path)
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "chat_template.jinja", "preprocessor_config.json", "tokenizer.json", "tokenizer_config.json"]
    assert json.loads((tmp_path / "preprocessor_config.json").read_text())["processor_class"] == stock
    (tmp_path / "config.json").write_bytes((path / "config.json").read_bytes())
    _, original = _encode(path)
    again, enc = _encode(tmp_path)
    assert type(again).__name__ == f"{stock}NoVideo"
    assert torch.equal(enc["input_ids"], original["input_ids"]) and torch.equal(enc["pixel_values"], original["pixel_values"])
    with pytest.raises(ValueError, match="local folder only"):
        processor.save_pretrained(tmp_path, push_to_hub=True)

def test_teacher_and_student_render_different_prompts(tiny_teacher, tiny_student):
    _, teacher = _encode(tiny_teacher)
    _, student = _encode(tiny_student)
    image_id = loading.model_info(tiny_teacher)["image_token_id"]
    assert image_id == loading.model_info(tiny_student)["image_token_id"]
    counts = [int((enc["input_ids"] == image_id).sum()) for enc in (teacher, student)]
    assert counts == [64, 16]
    assert teacher["input_ids"].shape[1] != student["input_ids"].shape[1]
    # 448x448 flips the order (196 vs 256): the counts come from the patch sizes, not a constant.
    _, teacher = _encode(tiny_teacher, image=_image((448, 448)))
    _, student = _encode(tiny_student, image=_image((448, 448)))
    assert [int((e["input_ids"] == image_id).sum()) for e in (teacher, student)] == [196, 256]


def test_chat_templates():
    teacher, student = tiny.build_tokenizer("teacher"), tiny.build_tokenizer("student")
    text_only = [{"role": "user", "content": "Stop?"}]
    assert teacher.apply_chat_template(text_only, tokenize=False, add_generation_prompt=True) == (
        "<|im_start|>user\nStop?<|im_end|>\n<|im_start|>assistant\n")
    assert student.apply_chat_template(text_only, tokenize=False, add_generation_prompt=True) == (
        "<|im_start|>system\nYou are a helpful assistant.<|im_end|>\n"
        "<|im_start|>user\nStop?<|im_end|>\n<|im_start|>assistant\n")
    chat = [{"role": "system", "content": [{"type": "text", "text": "Be brief."}]},
            {"role": "user",
             "content": [{"type": "image"}, {"type": "text", "text": "A?"}, {"type": "image"}]},
            {"role": "assistant", "content": [{"type": "text", "text": "Left."}]}]
    expected = ("<|im_start|>system\nBe brief.<|im_end|>\n<|im_start|>user\n"
                "Picture 1: <|vision_start|><|image_pad|><|vision_end|>A?"
                "Picture 2: <|vision_start|><|image_pad|><|vision_end|><|im_end|>\n"
                "<|im_start|>assistant\nLeft.<|im_end|>\n")
    for tokenizer in (teacher, student):
        assert tokenizer.apply_chat_template(chat, tokenize=False, add_vision_id=True) == expected


def test_parameter_counts_per_size(tiny_teacher, tiny_student):
    ranges = {"xs": (0.15e6, 0.6e6), "s": (3e6, 8e6), "m": (20e6, 45e6)}
    tokenizer = tiny.build_tokenizer("teacher")
    for size, (low, high) in ranges.items():
        for role in tiny.ROLES:
            config = tiny.build_config(role, size, tokenizer, "tiny")
            cls = (loading.VL_FAMILIES[config.model_type])[1]
            with torch.device("meta"):  # shapes only: counting m costs nothing
                count = sum(p.numel() for p in cls(config).parameters())
            assert low <= count <= high, (role, size, count)
    for path in (tiny_teacher, tiny_student):
        model = loading.load_model(path)
        preset = json.loads((path / "sopd_preset.json").read_text())
        assert preset["num_parameters"] == sum(p.numel() for p in model.parameters())


def test_wide_preset_has_the_real_text_widths():
    """`wide` = the hub configs' text widths (Qwen2.5-VL-3B, Qwen3-VL-8B) with few layers; shapes only."""
    tokenizer = tiny.build_tokenizer("teacher")
    real = {  # (hidden, heads, kv heads, MLP, head_dim, layers kept) of the hub checkouts' text models
        "student": (2048, 16, 2, 11008, 128, 4),
        "teacher": (4096, 32, 8, 12288, 128, 2),
    }
    counts = {}
    for role, (hidden, heads, kv_heads, mlp, head_dim, layers) in real.items():
        config = tiny.build_config(role, "wide", tokenizer, "tiny")
        text = config.get_text_config()
        assert (text.hidden_size, text.num_attention_heads, text.num_key_value_heads, text.intermediate_size,
                getattr(text, "head_dim", None) or text.hidden_size // text.num_attention_heads,
                text.num_hidden_layers) == (hidden, heads, kv_heads, mlp, head_dim, layers), role
        assert sum(text.rope_parameters["mrope_section"]) == head_dim // 2
        assert config.vision_config.out_hidden_size == hidden
        with torch.device("meta"):
            counts[role] = sum(p.numel() for p in loading.VL_FAMILIES[config.model_type][1](config).parameters())
    assert 300e6 <= counts["student"] <= 330e6 and 380e6 <= counts["teacher"] <= 420e6, counts
    # The other sizes keep one width for both roles.
    assert tiny.size_preset("student", "s") == tiny.size_preset("teacher", "s") == tiny.PRESETS["s"]


def test_tying_like_the_real_models(tiny_teacher, tiny_student):
    teacher, student = loading.load_model(tiny_teacher), loading.load_model(tiny_student)
    embed = lambda m: m.get_input_embeddings().weight  # noqa: E731
    assert teacher.lm_head.weight.data_ptr() != embed(teacher).data_ptr()
    assert student.lm_head.weight.data_ptr() == embed(student).data_ptr()
    assert not loading.model_info(tiny_teacher)["tie_word_embeddings"]
    assert loading.model_info(tiny_student)["tie_word_embeddings"]


def test_tiny_vocabularies_identical(tiny_teacher, tiny_student):
    teacher = loading.load_processor(tiny_teacher).tokenizer
    student = loading.load_processor(tiny_student).tokenizer
    assert (tiny_teacher / "tokenizer.json").read_bytes() == (tiny_student / "tokenizer.json").read_bytes()
    assert teacher.get_vocab() == student.get_vocab()
    assert {i: (t.content, t.special) for i, t in teacher.added_tokens_decoder.items()} == {
        i: (t.content, t.special) for i, t in student.added_tokens_decoder.items()}
    assert 1000 <= len(teacher) <= 2000
    text = "The robot should move left: 2 people are in the corridor."
    assert teacher(text).input_ids == student(text).input_ids
    assert teacher.decode(teacher(text).input_ids) == text
    for token in ("<|endoftext|>", "<|im_start|>", "<|im_end|>", "<|vision_start|>", "<|vision_end|>",
                  "<|image_pad|>", "<|video_pad|>", "<think>", "</think>"):
        assert len(teacher(token).input_ids) == 1, token
    assert teacher.eos_token == "<|im_end|>" and teacher.pad_token == "<|endoftext|>"


def _vocab_digest_code() -> str:
    return ("import hashlib, json; from models.tiny import build_tokenizer; "
            "t = build_tokenizer('student'); "
            "print(hashlib.sha256(json.dumps(sorted(t.get_vocab().items())).encode()).hexdigest())")


def test_tiny_vocabulary_is_the_same_in_another_process():
    # Teacher and student are built by separate commands: the BPE must not depend on hash order.
    here = hashlib.sha256(json.dumps(sorted(tiny.build_tokenizer("teacher").get_vocab().items())).encode())
    env = {**os.environ, "PYTHONHASHSEED": "12345"}
    there = subprocess.run([sys.executable, "-c", _vocab_digest_code()], env=env, check=True,
                           capture_output=True, text=True).stdout.split()[-1]
    assert there == here.hexdigest()


def test_seed_determinism(tmp_path):
    def weights(seed, name):
        folder = tiny.build_tiny("teacher", tmp_path / name, size="xs", seed=seed)
        return load_file(folder / "model.safetensors")

    first, again, other = weights(0, "a"), weights(0, "b"), weights(1, "c")
    assert first.keys() == again.keys() == other.keys()
    assert all(torch.equal(first[k], again[k]) for k in first)
    assert not torch.equal(first["lm_head.weight"], other["lm_head.weight"])


def test_cached_tiny_is_keyed_by_every_preset_source(tmp_path):
    """The cache folder's version changes with any file the preset is built from (the tokenizer
    module and the calibration maths included), so a change there never reuses a stale model."""
    names = {p.name for p in tiny.preset_sources()}
    assert {"tiny.py", "tiny_tokenizer.py", "distributions.py"} <= names
    shutil.copytree(Path(tiny.__file__).parent, tmp_path / "models")
    code = ("import sys; from pathlib import Path; from models import tiny; v = [tiny._preset_version()]\n"
            f"assert Path(tiny.__file__).resolve().parent == Path({str(tmp_path / 'models')!r}).resolve(), tiny.__file__\n"
            "for name in sys.argv[1:]:\n"
            "    path = Path(tiny.__file__).parent / name; path.write_text(path.read_text() + '# edited\\n')\n"
            "    v.append(tiny._preset_version())\n"
            "print(' '.join(v))")
    env = {**os.environ, "PYTHONPATH": f"{tmp_path}{os.pathsep}{os.environ.get('PYTHONPATH', '')}"}
    # cwd: `python -c` puts the working directory first on sys.path, ahead of PYTHONPATH
    out = subprocess.run([sys.executable, "-c", code, "tiny_tokenizer.py", "distributions.py"], env=env,
                         cwd=tmp_path, check=True, capture_output=True, text=True).stdout.split()
    assert out[0] == tiny._preset_version()  # same sources, same key
    assert len(set(out)) == 3, out  # each edit gives a new key
    folder = tiny.cached_tiny("student", "xs", cache_dir=tmp_path / "cache")
    assert folder.name.endswith(out[0]) and tiny.cached_tiny("student", "xs", cache_dir=tmp_path / "cache") == folder


@pytest.mark.parametrize("fixture", ["tiny_teacher", "tiny_student", "tiny_teacher_s", "tiny_student_s"])
def test_tempered_entropy_straddles_tau(request, fixture):
    path = request.getfixturevalue(fixture)
    model = loading.load_model(path)
    first_added = loading.load_processor(path).tokenizer.convert_tokens_to_ids("<|endoftext|>")
    entropy = _random_text_entropy(model, n_text_tokens=first_added)
    above = float((entropy > tiny.MASK_TAU).float().mean())
    # Calibrated to 0.4 on another batch; the teacher's spread is what the mask sees.
    low, high = (0.2, 0.6) if "teacher" in fixture else (0.1, 0.8)
    assert low <= above <= high, above
    # Spread, not a spike at tau: clearly peaked and clearly flat positions both exist.
    assert float(entropy.min()) < 1.0 and float(entropy.max()) > 2.0


def test_qwen_vocabulary(qwen_vocab_teacher):
    info = loading.model_info(qwen_vocab_teacher)
    assert info["vocab_size"] == 151936 and info["max_position_embeddings"] == 262144
    teacher = loading.load_processor(qwen_vocab_teacher).tokenizer
    assert teacher("Hello world").input_ids == [9707, 1879]
    expected = {"<|endoftext|>": 151643, "<|im_start|>": 151644, "<|im_end|>": 151645,
                "<|vision_start|>": 151652, "<|vision_end|>": 151653, "<|image_pad|>": 151655,
                "<|video_pad|>": 151656, "<tool_call>": 151657, "<|file_sep|>": 151664,
                "<think>": 151667, "</think>": 151668}
    assert {t: teacher.convert_tokens_to_ids(t) for t in expected} == expected
    assert len(teacher) == 151669 and info["image_token_id"] == 151655
    # The student's (Qwen2.5) vocabulary is the teacher's minus the four Qwen3 additions.
    student = tiny.build_tokenizer("student", "qwen")
    assert len(student) == 151665
    assert student.get_vocab().items() <= teacher.get_vocab().items()
    assert set(teacher.get_vocab()) - set(student.get_vocab()) == {
        "<tool_response>", "</tool_response>", "<think>", "</think>"}
    # And the model runs with an image and the calibrated head.
    model = loading.load_model(qwen_vocab_teacher)
    _, enc = _encode(qwen_vocab_teacher)
    with torch.no_grad():
        assert model(**enc).logits.shape[-1] == 151936
    above = float((_random_text_entropy(model, 151643) > tiny.MASK_TAU).float().mean())
    assert 0.2 <= above <= 0.6, above


def test_load_processor_from_hub_layout(tiny_student, tmp_path):
    # A Qwen2.5-VL-3B checkout names the torchvision image processor and keeps its chat template in
    # chat_template.json; both must still load (PIL processor, template on processor + tokenizer).
    hub = shutil.copytree(tiny_student, tmp_path / "hub")
    template = (hub / "chat_template.jinja").read_text()
    (hub / "chat_template.jinja").unlink()
    (hub / "chat_template.json").write_text(json.dumps({"chat_template": template}))
    (hub / "preprocessor_config.json").write_text(json.dumps({
        "min_pixels": 3136, "max_pixels": 12845056, "patch_size": 14, "temporal_patch_size": 2,
        "merge_size": 2, "image_mean": [0.48145466, 0.4578275, 0.40821073],
        "image_std": [0.26862954, 0.26130258, 0.27577711],
        "image_processor_type": "Qwen2_5_VLImageProcessor", "processor_class": "Qwen2_5_VLProcessor"}))
    processor, enc = _encode(hub)
    assert type(processor.image_processor).__name__ == "Qwen2VLImageProcessorPil"
    assert processor.chat_template == processor.tokenizer.chat_template == template
    assert int((enc["input_ids"] == processor.image_token_id).sum()) == 16


def test_text_only_model(tmp_path):
    from transformers import Qwen2Config, Qwen2ForCausalLM

    tokenizer = tiny.build_tokenizer("student")
    config = Qwen2Config(vocab_size=1216, hidden_size=32, intermediate_size=64, num_hidden_layers=1,
                         num_attention_heads=2, num_key_value_heads=1)
    Qwen2ForCausalLM(config).save_pretrained(tmp_path)
    tokenizer.save_pretrained(tmp_path)
    processor = loading.load_processor(tmp_path)
    assert processor.chat_template == tiny.QWEN25_VL_CHAT_TEMPLATE
    assert not hasattr(processor, "image_processor")
    model = loading.load_model(tmp_path, dtype="bfloat16")
    assert type(model).__name__ == "Qwen2ForCausalLM" and model.dtype == torch.bfloat16 and not model.training
    assert loading.model_info(tmp_path)["is_vl"] is False
    with pytest.raises(ValueError, match="dtype"):
        loading.load_model(tmp_path, dtype="int8")


def test_cli_builds_a_preset(tmp_path, capsys):
    parser = argparse.ArgumentParser(prog="sopd models")
    tiny.add_cli(parser.add_subparsers(dest="command"))
    args = parser.parse_args(
        ["tiny", "--role", "student", "--out", str(tmp_path / "s"), "--size", "xs", "--seed", "3"])
    assert args.func(args) == 0
    preset = json.loads((tmp_path / "s" / "sopd_preset.json").read_text())
    assert {k: preset[k] for k in ("role", "size", "vocab", "seed")} == {
        "role": "student", "size": "xs", "vocab": "tiny", "seed": 3}
    assert "qwen2_5_vl student" in capsys.readouterr().out
    with pytest.raises(SystemExit):
        parser.parse_args(["tiny", "--role", "critic", "--out", str(tmp_path)])


def test_tempered_entropy_is_finite_with_masked_logits():
    """A -inf logit (a suppressed row) has p = 0 and adds nothing: not 0 * -inf = NaN."""
    z = torch.tensor([[0.0, 0.0, float("-inf")], [1.0, 2.0, 3.0]])
    h = tempered_entropy(z, 2.0)
    assert torch.isfinite(h).all()
    assert h[0].item() == pytest.approx(np.log(2.0), abs=1e-6)  # two equal bins left
    lp = torch.log_softmax(z[1] / 2.0, -1)
    assert h[1].item() == pytest.approx(float(-(lp.exp() * lp).sum()), abs=1e-6)
    assert tempered_logprobs(z.bfloat16(), 2.0).dtype == torch.float32
    assert entropy(torch.log(torch.tensor([1.0, 0.0]))).item() == 0.0



@pytest.mark.parametrize("role", ["teacher", "student"])
def test_forbidden_answer_ids_name_the_vision_and_turn_tokens(role):
    from models.special_tokens import forbidden_answer_ids

    tok = tiny.build_tokenizer(role)
    forbidden = forbidden_answer_ids(tok)
    assert sorted(forbidden.values()) == sorted(["<|vision_start|>", "<|vision_end|>", "<|vision_pad|>", "<|image_pad|>", "<|video_pad|>", "<|im_start|>"])
    for tid, token in forbidden.items():
        assert tok.convert_ids_to_tokens(tid) == token
    assert tok.eos_token_id not in forbidden and tok.convert_tokens_to_ids("<|im_end|>") not in forbidden
