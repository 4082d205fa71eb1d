"""`models.vllm_engine.resized_like`: an image handed to vLLM is first resized exactly as sopd's own
(PIL) image processor resizes it, so vLLM's processor, which resizes with another filter but
leaves an image of the target size alone, gives the trainer's pixels. Needs no vLLM."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from PIL import Image

from models.loading import load_processor
from models.vllm_engine import resized_like, vllm_prompt


@pytest.mark.parametrize("fixture", ["tiny_teacher", "tiny_student"])
def test_resized_like_is_the_processors_own_resize(request, fixture):
    processor = load_processor(request.getfixturevalue(fixture)).image_processor
    for size in ((42, 28), (100, 37), (640, 480), (56, 56)):
        image = Image.fromarray(np.random.default_rng(1).integers(0, 256, (size[1], size[0], 3), dtype=np.uint8))
        resized = resized_like(image, processor)
        unit = processor.patch_size * processor.merge_size
        assert resized.width % unit == 0 and resized.height % unit == 0
        assert processor.size["shortest_edge"] <= resized.width * resized.height <= processor.size["longest_edge"]
        original, again = (processor(images=[im], return_tensors="pt") for im in (image, resized))
        assert torch.equal(original["image_grid_thw"], again["image_grid_thw"])
        assert torch.equal(original["pixel_values"], again["pixel_values"]), size  # the processor had nothing left to resize
        assert resized_like(resized, processor) is resized


def test_vllm_prompt_collapses_placeholders_and_resizes_with_the_processor(tiny_student):
    processor = load_processor(tiny_student).image_processor
    image = Image.new("RGB", (30, 20))
    prompt = vllm_prompt([1, 7, 7, 7, 2], [image], image_token_id=7, image_processor=processor)
    assert prompt["prompt_token_ids"] == [1, 7, 2]
    assert prompt["multi_modal_data"]["image"].size == resized_like(image, processor).size != image.size
    assert vllm_prompt([1, 7, 2], [image], image_token_id=7)["multi_modal_data"]["image"] is image  # without it: as given
