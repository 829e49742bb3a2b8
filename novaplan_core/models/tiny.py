"""Tiny randomly initialised checkpoints of the real model classes, written like real ones (tests, ``bench models``).

Each ``save_tiny_*`` builds a few-layer configuration of the same transformers classes the
adapters load (``Sam3VideoModel`` / ``Sam3Model``, ``DepthAnythingForDepthEstimation``), with a
tokenizer or image processor made here (nothing is downloaded), and ``save_pretrained``s it to a
directory that the adapters then load exactly as they load facebook/sam3 or Depth Anything V2.
Their outputs are random: they test contracts, shapes and error paths, not quality.
"""

from __future__ import annotations

import json
import string
from pathlib import Path

from novaplan_core.models.runtime import require_torch

SAM3_TINY_IMAGE = 112
"""Input side of the tiny SAM3, pixels (8 x 8 patches of 14)."""
SAM3_TINY_PATCH = 14
SAM3_TINY_HIDDEN = 128
"""Width of the tiny SAM3's FPN, DETR, mask decoder and tracker. The tracker splits each object
pointer into memory-width (64) tokens, so it must be a multiple of 64 above 64."""
SAM3_TINY_VIT = 32
"""Width of the tiny SAM3's ViT backbone and text encoder."""
DEPTH_TINY_IMAGE = 70
"""Input side of the tiny Depth Anything, pixels (5 x 5 patches of 14)."""


def tiny_clip_tokenizer():
    """A CLIP BPE tokenizer over lower-case letters (each word spelt out), ids 0 and 1 for start and end."""
    _, tf = require_torch("a tiny checkpoint")
    vocab = {"<|startoftext|>": 0, "<|endoftext|>": 1}
    for c in string.ascii_lowercase:
        vocab[c] = len(vocab)
        vocab[c + "</w>"] = len(vocab)
    return tf.CLIPTokenizer(vocab=vocab, merges=[])


def _sam3_detector_config(score_free: bool = False):
    _, tf = require_torch("a tiny checkpoint")
    s, p, h, v = SAM3_TINY_IMAGE, SAM3_TINY_PATCH, SAM3_TINY_HIDDEN, SAM3_TINY_VIT
    g = s // p
    backbone = tf.Sam3ViTConfig(hidden_size=v, num_hidden_layers=2, num_attention_heads=4, intermediate_size=2 * v,
                                image_size=s, patch_size=p, window_size=4, global_attn_indexes=[1],
                                pretrain_image_size=s)
    vision = tf.Sam3VisionConfig(backbone_config=backbone, fpn_hidden_size=h,
                                 backbone_feature_sizes=[[4 * g, 4 * g], [2 * g, 2 * g], [g, g]])
    text = {"vocab_size": 64, "hidden_size": v, "intermediate_size": 2 * v, "projection_dim": v,
            "num_hidden_layers": 1, "num_attention_heads": 4, "max_position_embeddings": 32, "hidden_act": "gelu",
            "bos_token_id": 0, "eos_token_id": 1, "pad_token_id": 1}
    small = {"hidden_size": h, "num_layers": 1, "num_attention_heads": 4, "intermediate_size": 2 * h}
    return tf.Sam3Config(
        vision_config=vision, text_config=text,
        geometry_encoder_config=tf.Sam3GeometryEncoderConfig(**small),
        detr_encoder_config=tf.Sam3DETREncoderConfig(**small),
        detr_decoder_config=tf.Sam3DETRDecoderConfig(**small, num_queries=5),
        mask_decoder_config=tf.Sam3MaskDecoderConfig(hidden_size=h, num_upsampling_stages=3, num_attention_heads=4),
    )


def _sam3_video_config(detector, score_threshold: float):
    _, tf = require_torch("a tiny checkpoint")
    s, p, h = SAM3_TINY_IMAGE, SAM3_TINY_PATCH, SAM3_TINY_HIDDEN
    g = s // p
    tracker = tf.Sam3TrackerVideoConfig(
        vision_config=detector.vision_config.to_dict(),
        prompt_encoder_config={"hidden_size": h, "image_size": s, "patch_size": p, "mask_input_channels": 4},
        mask_decoder_config={"hidden_size": h, "mlp_dim": 2 * h, "num_hidden_layers": 1, "num_attention_heads": 4,
                             "iou_head_hidden_dim": h},
        memory_attention_hidden_size=h, memory_attention_num_layers=1, memory_attention_feed_forward_hidden_size=2 * h,
        memory_attention_rope_feat_sizes=[g, g], memory_encoder_hidden_size=h, memory_encoder_output_channels=64,
        mask_downsampler_embed_dim=h, memory_fuser_embed_dim=h, memory_fuser_intermediate_dim=2 * h,
        memory_fuser_num_layers=1, image_size=s, num_maskmem=3,
    )
    return tf.Sam3VideoConfig(
        detector_config=detector.to_dict(), tracker_config=tracker.to_dict(), low_res_mask_size=4 * g,
        hotstart_delay=0, max_num_objects=2,
        score_threshold_detection=score_threshold, new_det_thresh=score_threshold,
    )


def _write_sam3_preprocessor(out: Path) -> None:
    """The image-processor settings a SAM3 checkpoint carries (written as JSON: its class needs torchvision)."""
    cfg = {"image_processor_type": "Sam3ImageProcessor", "do_resize": True, "do_rescale": True,
           "do_normalize": True, "rescale_factor": 1 / 255, "image_mean": [0.5, 0.5, 0.5],
           "image_std": [0.5, 0.5, 0.5], "size": {"height": SAM3_TINY_IMAGE, "width": SAM3_TINY_IMAGE}}
    (out / "preprocessor_config.json").write_text(json.dumps(cfg, indent=2))


def save_tiny_sam3(out: str | Path, *, video: bool = True, detection_threshold: float = 0.0, seed: int = 0) -> Path:
    """Write a tiny random SAM3 checkpoint (``sam3_video`` with the tracker, or ``sam3``) to ``out``.

    Args:
        detection_threshold: the video model's detection and new-track thresholds (0: every query
            is a detection, so the random model always starts tracks).
    """
    torch, tf = require_torch("a tiny checkpoint")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    detector = _sam3_detector_config()
    model = (tf.Sam3VideoModel(_sam3_video_config(detector, detection_threshold)) if video
             else tf.Sam3Model(detector))
    model.eval().save_pretrained(str(out))
    tiny_clip_tokenizer().save_pretrained(str(out))
    _write_sam3_preprocessor(out)
    return out


def save_tiny_depth_anything(out: str | Path, *, metric: bool = True, max_depth: int = 20, seed: int = 0) -> Path:
    """Write a tiny random Depth Anything (metric head unless ``metric`` is False) with its DPT image processor to ``out``."""
    torch, tf = require_torch("a tiny checkpoint")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(seed)
    backbone = tf.Dinov2Config(image_size=DEPTH_TINY_IMAGE, patch_size=14, hidden_size=32, num_hidden_layers=4,
                               num_attention_heads=4, intermediate_size=64, out_indices=[1, 2, 3, 4],
                               reshape_hidden_states=False)
    cfg = tf.DepthAnythingConfig(backbone_config=backbone, reassemble_hidden_size=32, neck_hidden_sizes=[8, 16, 32, 32],
                                 fusion_hidden_size=16, head_hidden_size=8,
                                 depth_estimation_type="metric" if metric else "relative", max_depth=max_depth)
    tf.DepthAnythingForDepthEstimation(cfg).eval().save_pretrained(str(out))
    processor = tf.DPTImageProcessorPil(
        size={"height": DEPTH_TINY_IMAGE, "width": DEPTH_TINY_IMAGE}, keep_aspect_ratio=True, ensure_multiple_of=14,
        do_pad=False, image_mean=[0.485, 0.456, 0.406], image_std=[0.229, 0.224, 0.225])
    processor.save_pretrained(str(out))
    return out
