"""Stage 2: the expert-token VLM.

* :mod:`~coworld_rl.models.vlm.model` — :class:`ExpertVLM` (Qwen3-VL with four expert-token groups)
  and its "VLM only" planner.
* :mod:`~coworld_rl.models.vlm.text` — the driving prompt, the offline tokenizer, the image patch
  layout and the token sequence with expert placeholders.
* :mod:`~coworld_rl.models.vlm.stage2` — the Stage 2 objective and its teacher-target cache.
"""

from coworld_rl.models.vlm.model import GROUPS, ExpertTokens, ExpertVLM, VLMConfig, VLMPlanner, build_vlm, load_planner
from coworld_rl.models.vlm.stage2 import Stage2LossConfig, Stage2Model, TargetCache
from coworld_rl.models.vlm.text import (
    TextTokenizer,
    batch_prompts,
    build_sequences,
    driving_prompt,
    patchify_images,
    tokenizer_corpus,
)

__all__ = [
    "GROUPS",
    "ExpertTokens",
    "ExpertVLM",
    "Stage2LossConfig",
    "Stage2Model",
    "TargetCache",
    "TextTokenizer",
    "VLMConfig",
    "VLMPlanner",
    "batch_prompts",
    "build_sequences",
    "build_vlm",
    "driving_prompt",
    "load_planner",
    "patchify_images",
    "tokenizer_corpus",
]
