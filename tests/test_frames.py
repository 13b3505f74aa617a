"""The one image rule (`geometry.frames`): what the policy sees at inference is what the GFM
pretraining clips, the feature cache and the budget calibration resize to."""

from __future__ import annotations

import numpy as np
import torch

from adageovln.geometry.frames import gfm_frames, resize_frames, rgb_to_float
from adageovln.policy.processor import Processor, ProcessorConfig
from adageovln.policy.tokenizer import build_compact_tokenizer
from adageovln.training.geometry_clips import resize_clip


def _rgb(n: int, h: int = 45, w: int = 60) -> np.ndarray:
    return np.random.default_rng(0).integers(0, 256, (n, h, w, 3), dtype=np.uint8)


def test_the_processor_and_the_training_pipelines_resize_alike():
    processor = Processor(ProcessorConfig(image_size=(64, 96)), build_compact_tokenizer(["go"], 128))
    size = processor.config.gfm_image_size
    frames = _rgb(3)
    served = torch.stack([processor.preprocess(f)[0] for f in frames])
    assert torch.equal(served, gfm_frames(frames, size))
    images, _, _ = resize_clip(frames, np.ones(frames.shape[:3], np.float32), np.tile(np.eye(3), (3, 1, 1)), size)
    assert torch.equal(images, served)


def test_a_batch_resizes_as_its_frames_and_the_same_size_is_kept():
    frames = rgb_to_float(_rgb(2))
    assert frames.shape == (2, 3, 45, 60) and 0 <= float(frames.min()) and float(frames.max()) <= 1
    batched = resize_frames(frames, (28, 42))
    assert torch.equal(batched, torch.stack([resize_frames(f, (28, 42)) for f in frames]))
    assert resize_frames(frames, (45, 60)) is frames
