"""One way to load a Qwen-VL or text-only model and its processor, offline and without torchvision.

Works the same for a `sopd models tiny` folder, a real hub checkout (Qwen3-VL-8B, Qwen2.5-VL-3B:
preprocessor_config.json, tokenizer files, chat_template.jinja or chat_template.json) and a hub id
(resolved by `from_pretrained`; offline only when it is in the local cache).

Why not `AutoProcessor`: the stock Qwen-VL processors insist on a video processor, which needs
torchvision (broken beside the CPU torch here), and `AutoProcessor` on our folders returns only the
tokenizer. The processors below are the stock ones minus the video part, with the PIL image
processor; they save in the hub's layout, so what sopd writes loads in vLLM and transformers too.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from transformers import (
    AutoConfig,
    AutoModelForCausalLM,
    AutoTokenizer,
    Qwen2_5_VLForConditionalGeneration,
    Qwen2_5_VLProcessor,
    Qwen2VLForConditionalGeneration,
    Qwen2VLImageProcessorPil,
    Qwen2VLProcessor,
    Qwen3VLForConditionalGeneration,
    Qwen3VLProcessor,
)
from transformers.utils import cached_file

DTYPES = ("auto", "float32", "bfloat16", "float16")


def _without_video(base: type) -> type:
    """`base` (a stock Qwen-VL processor) for text + images only: no video processor, so no
    torchvision. ProcessorMixin takes its sub-processors from the `__init__` signature, so leaving
    `video_processor` out of it is what drops the video part (`base.__init__` gets None for it)."""

    def __init__(self, image_processor=None, tokenizer=None, chat_template=None, **kwargs):
        base.__init__(self, image_processor, tokenizer, None, chat_template=chat_template, **kwargs)

    name = f"{base.__name__}NoVideo"
    return type(name, (base,), {"__init__": __init__, "save_pretrained": _save_like_the_hub(base),
                                "__module__": __name__, "__qualname__": name,
                                "__doc__": f"{base.__name__} without the video processor."})


def _save_like_the_hub(base: type):
    """`save_pretrained` writing a hub checkout's layout: tokenizer files, chat_template.jinja and
    preprocessor_config.json naming the stock `base` processor, as `sopd models tiny` writes it.
    ProcessorMixin's own writes processor_config.json naming this class (`...NoVideo`) with the
    image processor alone: vLLM (`LLM(DIR)`, its OpenAI server) then fails on every checkpoint
    training writes ("Can't load video processor"). From preprocessor_config.json it builds the
    stock processor, video part included, as for a hub checkout; `load_processor` reads either."""

    def save_pretrained(self, save_directory, push_to_hub: bool = False, **kwargs) -> list[str]:
        if push_to_hub:
            raise ValueError(f"{type(self).__name__}.save_pretrained writes a local folder only (push_to_hub=False)")
        folder = Path(save_directory)
        folder.mkdir(parents=True, exist_ok=True)
        files = [*self.tokenizer.save_pretrained(folder), *self.image_processor.save_pretrained(folder)]
        config = folder / "preprocessor_config.json"
        data = json.loads(config.read_text())
        data["processor_class"] = base.__name__
        config.write_text(json.dumps(data, indent=2, sort_keys=True) + "\n")
        return [str(f) for f in files]

    return save_pretrained


Qwen3VLProcessorNoVideo = _without_video(Qwen3VLProcessor)
Qwen2_5_VLProcessorNoVideo = _without_video(Qwen2_5_VLProcessor)
Qwen2VLProcessorNoVideo = _without_video(Qwen2VLProcessor)

# model_type -> (processor class, model class) for the vision-language families we load.
VL_FAMILIES: dict[str, tuple[type, type]] = {
    "qwen3_vl": (Qwen3VLProcessorNoVideo, Qwen3VLForConditionalGeneration),
    "qwen2_5_vl": (Qwen2_5_VLProcessorNoVideo, Qwen2_5_VLForConditionalGeneration),
    "qwen2_vl": (Qwen2VLProcessorNoVideo, Qwen2VLForConditionalGeneration),
}


def _optional_file(path: str | Path, name: str) -> Path | None:
    """A file of a local folder or a hub repo (from the cache when offline), or None if absent."""
    found = cached_file(str(path), name, _raise_exceptions_for_missing_entries=False,
                        _raise_exceptions_for_connection_errors=False)
    return Path(found) if found else None


def read_chat_template(path: str | Path) -> str | None:
    """The folder's chat template: chat_template.jinja (transformers 5 layout) or
    chat_template.json (older hub checkouts, e.g. Qwen2.5-VL-3B)."""
    if (jinja := _optional_file(path, "chat_template.jinja")) is not None:
        return jinja.read_text()
    if (legacy := _optional_file(path, "chat_template.json")) is not None:
        return json.loads(legacy.read_text())["chat_template"]
    return None


def load_processor(path: str | Path, revision: str | None = None):
    """The processor of a Qwen-VL folder (tokenizer + PIL image processor + chat template), or,
    for a text-only model, its tokenizer (carrying the chat template)."""
    model_type = AutoConfig.from_pretrained(str(path), revision=revision).model_type
    tokenizer = AutoTokenizer.from_pretrained(str(path), revision=revision)
    # Also on the tokenizer, so `processor.tokenizer.apply_chat_template` renders the same prompt.
    tokenizer.chat_template = read_chat_template(path) or tokenizer.chat_template
    if model_type not in VL_FAMILIES:
        return tokenizer
    processor_cls, _ = VL_FAMILIES[model_type]
    # Reads patch/merge/pixel bounds/mean/std from preprocessor_config.json, whichever image
    # processor class the folder names (the hub names the torchvision one).
    image_processor = Qwen2VLImageProcessorPil.from_pretrained(str(path), revision=revision)
    return processor_cls(image_processor=image_processor, tokenizer=tokenizer,
                         chat_template=tokenizer.chat_template)


def _torch_dtype(dtype: str):
    import torch

    if dtype not in DTYPES:
        raise ValueError(f"unknown dtype {dtype!r}: choose one of {DTYPES}")
    return "auto" if dtype == "auto" else getattr(torch, dtype)


def resolve_device(device: str) -> str:
    """`auto` -> `cuda` when CUDA is available, else `cpu`; any other name as given (cpu, cuda, cuda:1).
    The default of every command's --device (serve, train, eval)."""
    import torch

    return ("cuda" if torch.cuda.is_available() else "cpu") if device == "auto" else device


def cpu_threads(requested: int, *, share: int = 1) -> int:
    """torch intra-op threads for a process that computes on the CPU: `requested` when > 0, else
    $OMP_NUM_THREADS when set, else the cores divided by `share` (the processes that split them),
    at least 1. A teacher and a trainer on one machine must split its cores: two OpenMP teams as
    wide as the machine made both 2-3x slower on 2 cores (teacher_server/local.py)."""
    if requested > 0:
        return requested
    if os.environ.get("OMP_NUM_THREADS", "").isdigit() and int(os.environ["OMP_NUM_THREADS"]) > 0:
        return int(os.environ["OMP_NUM_THREADS"])
    return max(1, (os.cpu_count() or 1) // share)


def load_model(path: str | Path, dtype: str = "auto", device: str = "cpu", revision: str | None = None):
    """The model of a Qwen-VL or causal-LM folder, in eval mode, on `device`.

    dtype "auto" keeps the stored dtype (float32 for tiny presets, bfloat16 for the real models).
    """
    model_type = AutoConfig.from_pretrained(str(path), revision=revision).model_type
    model_cls = VL_FAMILIES[model_type][1] if model_type in VL_FAMILIES else AutoModelForCausalLM
    model = model_cls.from_pretrained(str(path), dtype=_torch_dtype(dtype), revision=revision)
    return model.to(device).eval()


def model_info(path: str | Path) -> dict[str, Any]:
    """What other components need to know about a model folder without loading its weights."""
    config = AutoConfig.from_pretrained(str(path))
    text = config.get_text_config()
    is_vl = config.model_type in VL_FAMILIES
    info = {
        "model_type": config.model_type,
        "is_vl": is_vl,
        "vocab_size": text.vocab_size,  # rows of the output head (>= the tokenizer's size)
        "hidden_size": text.hidden_size,
        "num_hidden_layers": text.num_hidden_layers,
        "max_position_embeddings": text.max_position_embeddings,
        "tie_word_embeddings": bool(getattr(config, "tie_word_embeddings", False)),
        "image_token_id": getattr(config, "image_token_id", None) if is_vl else None,
        "video_token_id": getattr(config, "video_token_id", None) if is_vl else None,
        "vision_start_token_id": getattr(config, "vision_start_token_id", None) if is_vl else None,
        "vision_end_token_id": getattr(config, "vision_end_token_id", None) if is_vl else None,
        "patch_size": config.vision_config.patch_size if is_vl else None,
        "spatial_merge_size": config.vision_config.spatial_merge_size if is_vl else None,
    }
    if (preset := _optional_file(path, "sopd_preset.json")) is not None:
        info["preset"] = json.loads(preset.read_text())
    return info
