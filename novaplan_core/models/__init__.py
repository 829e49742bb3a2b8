"""In-process learned perception on torch (the ``models`` extra): SAM3 segmentation and metric monocular depth.

Nothing here imports torch or transformers at module import time: the default install has
neither, and every adapter imports them when it is built (``runtime.require_torch``), raising a
``ConfigError`` that names the extra when they are missing. Weights are read from a local
directory only (``local_files_only=True``); nothing is downloaded at run time.

- ``runtime``: device and dtype choice, the weights-directory check, the per-process model cache.
- ``sam3``: ``Sam3Segmenter``, text prompt -> instance masks (``Sam3Model``), and masks propagated
  over a rollout's frames (``Sam3VideoModel``), as the paper uses SAM3.
- ``depth``: ``TransformersDepthEstimator`` (Depth Anything V2 metric), metric depth with a validity
  mask, and ``LearnedDepthImaginer``, which gives simulated rollouts the model's depth instead.
- ``tiny``: tiny randomly initialised checkpoints of the same model classes (tests, ``bench models``).
"""
