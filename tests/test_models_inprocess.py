"""In-process SAM3 and metric depth on tiny random checkpoints of the real transformers classes (no network).

The checkpoints are built here (``novaplan_core.models.tiny``: the same ``Sam3VideoModel`` /
``Sam3Model`` / ``DepthAnythingForDepthEstimation`` classes, a CLIP tokenizer and image-processor
settings made locally), written with ``save_pretrained`` and loaded through the adapters as a real
checkpoint is. Their outputs are random, so these tests check contracts, batching, device and
dtype handling and the error paths, run on frames of the simulated world.
"""

from __future__ import annotations

import json
import subprocess
import sys

import numpy as np
import pytest

EXTRA = "the models extra (torch, transformers) is not installed: pip install -e '.[models]'"
torch = pytest.importorskip("torch", reason=EXTRA)
pytest.importorskip("transformers", reason=EXTRA)

from novaplan_core.backends.protocols import InstanceMasks, MetricDepth, Segmenter, TrackedMasks  # noqa: E402
from novaplan_core.backends.registry import make_imaginer, make_segmenter  # noqa: E402
from novaplan_core.config import LearnedModelsConfig, NovaPlanConfig  # noqa: E402
from novaplan_core.errors import ConfigError, NovaPlanError  # noqa: E402
from novaplan_core.models.depth import LearnedDepthImaginer, TransformersDepthEstimator  # noqa: E402
from novaplan_core.models.runtime import ModelCache, resolve_device  # noqa: E402
from novaplan_core.models.sam3 import Sam3Segmenter  # noqa: E402
from novaplan_core.models.tiny import (  # noqa: E402
    SAM3_TINY_IMAGE,
    save_tiny_depth_anything,
    save_tiny_sam3,
)
from novaplan_core.perception.segmenters import PaletteSegmenter  # noqa: E402

H, W = 480, 640
CFG = LearnedModelsConfig(torch_threads=1, sam3_score_threshold=0.0)
"""One CPU thread (the test machine's cores are shared) and every query kept (the random model scores ~0.25)."""


@pytest.fixture(scope="module")
def ckpts(tmp_path_factory):
    root = tmp_path_factory.mktemp("tiny_models")
    return {
        "sam3_video": save_tiny_sam3(root / "sam3_video"),
        "sam3": save_tiny_sam3(root / "sam3", video=False),
        "sam3_video_blind": save_tiny_sam3(root / "sam3_video_blind", detection_threshold=1.0),
        "depth": save_tiny_depth_anything(root / "depth"),
        "depth_relative": save_tiny_depth_anything(root / "depth_relative", metric=False),
    }


@pytest.fixture(scope="module")
def rollout():
    """One clean rendered 41-frame 640x480 rollout of the simulated world and its start observation."""
    from novaplan_core.sim.video_model import FlawRates, SimVideoModel
    from novaplan_core.sim.world import SimWorld
    from novaplan_core.types import Proposal

    world = SimWorld(0)
    proposal = Proposal(action="Pick up the blue block and place it on the red block.", track_object="blue block",
                        target_object="red block")
    r = SimVideoModel(world, FlawRates.none()).generate(world.copy_data(), proposal, seed=0)
    return r, world.observe()


@pytest.fixture(scope="module")
def video_seg(ckpts):
    return Sam3Segmenter(ckpts["sam3_video"], CFG)


def _check_instances(found: InstanceMasks, prompt: str) -> None:
    n = len(found)
    assert found.prompt == prompt
    assert found.masks.shape == (n, H, W) and found.masks.dtype == np.bool_
    assert found.scores.shape == (n,) and found.scores.dtype == np.float32
    assert np.all((found.scores >= 0) & (found.scores <= 1)) and np.all(np.diff(found.scores) <= 0)
    assert found.masks.any(axis=(1, 2)).all()  # no empty instance
    for m, (x0, y0, x1, y1) in zip(found.masks, found.boxes_xyxy):
        ys, xs = np.nonzero(m)
        assert (x0, y0, x1, y1) == (xs.min(), ys.min(), xs.max(), ys.max())


def test_tiny_checkpoints_are_the_real_classes(ckpts):
    for name, model_type in (("sam3_video", "sam3_video"), ("sam3", "sam3"), ("depth", "depth_anything")):
        cfg = json.loads((ckpts[name] / "config.json").read_text())
        assert cfg["model_type"] == model_type
        assert (ckpts[name] / "model.safetensors").is_file()
    assert json.loads((ckpts["depth"] / "config.json").read_text())["depth_estimation_type"] == "metric"


def test_sam3_segments_a_rendered_frame_one_mask_per_instance(ckpts, rollout, video_seg):
    r, _ = rollout
    assert isinstance(video_seg, Segmenter)
    (found,) = video_seg.segment(r.frames[:1], "blue block")
    _check_instances(found, "blue block")
    assert 1 <= len(found) <= 5  # the tiny detector has 5 queries, all kept at threshold 0
    assert video_seg.image_size == SAM3_TINY_IMAGE


def test_sam3_batches_give_the_frames_own_results(rollout, video_seg):
    r, _ = rollout
    frames = r.frames[[0, 20, 40]]
    batched = video_seg.segment(frames, "red block")
    assert len(batched) == 3
    for k in range(3):
        (alone,) = video_seg.segment(frames[k:k + 1], "red block")
        _check_instances(batched[k], "red block")
        np.testing.assert_allclose(batched[k].scores, alone.scores, atol=1e-4)
        assert len(batched[k]) == len(alone)


def test_sam3_video_tracks_a_rendered_41_frame_rollout(rollout, video_seg):
    r, _ = rollout
    tracked = video_seg.track(r.frames, "blue block")
    assert isinstance(tracked, TrackedMasks)
    n = len(tracked)
    assert 1 <= n <= 2  # the tiny tracker holds at most 2 objects
    assert tracked.masks.shape == (41, n, H, W) and tracked.masks.dtype == np.bool_
    assert tracked.scores.dtype == np.float32 and np.all(np.diff(tracked.scores) <= 0)
    assert len(set(tracked.object_ids.tolist())) == n
    masks = video_seg.masks(r.frames, "blue block")
    assert masks.shape == (41, H, W) and masks.dtype == np.bool_ and masks.any()


def test_sam3_detector_only_checkpoint_tracks_frame_by_frame(ckpts, rollout):
    r, _ = rollout
    seg = Sam3Segmenter(ckpts["sam3"], CFG)
    assert not seg.is_video
    tracked = seg.track(r.frames[:4], "blue block")
    assert len(tracked) == 1 and tracked.masks.shape == (4, 1, H, W)
    assert seg.masks(r.frames[:4], "blue block").shape == (4, H, W)


def test_a_prompt_matching_nothing_is_an_empty_result(ckpts, rollout):
    r, _ = rollout
    strict = LearnedModelsConfig(torch_threads=1, sam3_score_threshold=1.0)  # no score exceeds 1
    seg = Sam3Segmenter(ckpts["sam3"], strict)
    found = seg.segment(r.frames[:2], "purple giraffe")
    assert [len(f) for f in found] == [0, 0] and found[0].masks.shape == (0, H, W)
    masks = seg.masks(r.frames[:3], "purple giraffe")
    assert masks.shape == (3, H, W) and not masks.any()
    blind = Sam3Segmenter(ckpts["sam3_video_blind"], CFG)  # its tracker starts no track below score 1
    tracked = blind.track(r.frames[:5], "purple giraffe")
    assert len(tracked) == 0 and tracked.masks.shape == (5, 0, H, W)
    assert not blind.masks(r.frames[:5], "purple giraffe").any()
    strict_video = Sam3Segmenter(ckpts["sam3_video"], strict)  # tracks start, none scores 1: all dropped
    assert len(strict_video.track(r.frames[:3], "purple giraffe")) == 0


def test_the_model_is_loaded_once_and_reused(ckpts):
    cache = ModelCache()
    a = Sam3Segmenter(ckpts["sam3"], CFG, cache=cache)
    b = Sam3Segmenter(ckpts["sam3"], CFG, cache=cache)
    assert cache.loads == 1 and a._m is b._m
    Sam3Segmenter(ckpts["sam3"], LearnedModelsConfig(torch_threads=1, dtype="bfloat16"), cache=cache)
    assert cache.loads == 2  # another dtype is another model


def test_device_and_dtype_handling(ckpts, rollout):
    r, _ = rollout
    assert resolve_device("auto") == ("cuda" if torch.cuda.is_available() else "cpu")
    seg = Sam3Segmenter(ckpts["sam3"], LearnedModelsConfig(torch_threads=1, dtype="bfloat16", sam3_score_threshold=0.0))
    assert seg.dtype == torch.bfloat16 and next(seg._m.model.parameters()).dtype == torch.bfloat16
    (found,) = seg.segment(r.frames[:1], "blue block")
    _check_instances(found, "blue block")
    est = TransformersDepthEstimator(ckpts["depth"], LearnedModelsConfig(torch_threads=1, dtype="bfloat16"))
    d = est.predict(r.frames[:1])
    assert d.depth_m.dtype == np.float32 and d.valid.dtype == np.bool_
    with pytest.raises(ConfigError, match="float16 needs a CUDA device"):
        Sam3Segmenter(ckpts["sam3"], LearnedModelsConfig(dtype="float16", device="cpu"))
    if not torch.cuda.is_available():
        with pytest.raises(ConfigError, match="sees no CUDA device"):
            Sam3Segmenter(ckpts["sam3"], LearnedModelsConfig(device="cuda"))
    with pytest.raises(ConfigError, match="model device 'tpu'"):
        LearnedModelsConfig(device="tpu")


def test_metric_depth_of_rendered_frames(ckpts, rollout):
    r, obs = rollout
    est = TransformersDepthEstimator(ckpts["depth"], CFG)
    one = est.predict(r.frames[:1], obs.intrinsics)
    assert isinstance(one, MetricDepth)
    assert one.depth_m.shape == (1, H, W) and one.depth_m.dtype == np.float32 and one.valid.shape == (1, H, W)
    assert np.isfinite(one.depth_m).all() and (one.depth_m >= 0).all()
    assert np.all(one.depth_m[one.valid] < est.max_depth_m) and one.valid.mean() > 0.5
    holes = one.with_holes()
    assert np.isnan(holes[~one.valid]).all() and np.array_equal(holes[one.valid], one.depth_m[one.valid])
    batch = est.predict(r.frames[:5])
    assert batch.depth_m.shape == (5, H, W)
    np.testing.assert_allclose(batch.depth_m[:1], one.depth_m, atol=1e-3)  # batching does not change a frame's answer
    served = est.estimate_depth(r.frames[:2], obs.depth, obs.intrinsics)  # what ServiceImaginer asks
    assert served.shape == (2, H, W) and served.dtype == np.float32


def test_learned_depth_replaces_the_simulated_depth_and_is_calibrated_as_before(ckpts, rollout):
    from novaplan_core.perception.depth_calibration import calibrate_depth
    from novaplan_core.sim.world import SimWorld

    r, obs = rollout
    est = TransformersDepthEstimator(ckpts["depth"], CFG)
    world = SimWorld(0)
    imaginer = make_imaginer("sim", "transformers", world, depth_weights=str(ckpts["depth"]), models=CFG)
    assert isinstance(imaginer, LearnedDepthImaginer)
    live = imaginer.imagine(world.observe(), world.copy_data(), r.proposal, 0, num_frames=41, fps=16, rollout_id=0)
    assert live.depth.shape == (41, H, W) and live.depth.dtype == np.float32
    np.testing.assert_allclose(live.depth[0], est.estimate(live.frames[:1], obs.intrinsics)[0], atol=1e-3,
                               equal_nan=True)
    # the calibration takes it like any generated depth: a metric fit, or a typed error for a random model
    try:
        cal = calibrate_depth(live.depth[0], obs.depth, NovaPlanConfig().depth)
        assert np.isfinite(cal.s) and np.isfinite(cal.t)
    except NovaPlanError as exc:
        assert "calibration" in str(exc) or "RANSAC" in str(exc)


@pytest.mark.parametrize("make,bad,match", [
    ("sam3", "missing", "no such directory"),
    ("sam3", "depth", "model_type 'depth_anything'"),
    ("sam3", "empty", "no config.json"),
    ("depth", "sam3", "model_type 'sam3'"),
    ("depth", "depth_relative", "inverse depth"),
])
def test_a_missing_or_wrong_weights_directory_is_one_line(ckpts, tmp_path, make, bad, match):
    path = {"missing": tmp_path / "nowhere", "empty": tmp_path}.get(bad) or ckpts[bad]
    cls = Sam3Segmenter if make == "sam3" else TransformersDepthEstimator
    with pytest.raises(ConfigError, match=match) as err:
        cls(path, CFG)
    assert "\n" not in str(err.value) and "expected" in str(err.value)


def test_weights_without_safetensors_are_refused(ckpts, tmp_path):
    (tmp_path / "config.json").write_text((ckpts["sam3"] / "config.json").read_text())
    (tmp_path / "pytorch_model.bin").write_bytes(b"not loaded: pickled weights are never read")
    with pytest.raises(ConfigError, match="no model.safetensors"):
        Sam3Segmenter(tmp_path, CFG)


def test_registry_reads_the_environment_and_keeps_the_palette_default(ckpts, monkeypatch):
    assert make_segmenter("palette") is None
    monkeypatch.delenv("NOVAPLAN_SAM3_WEIGHTS", raising=False)
    with pytest.raises(ConfigError, match=r"--segmenter-weights DIR \(or \$NOVAPLAN_SAM3_WEIGHTS\) is required"):
        make_segmenter("sam3")
    monkeypatch.setenv("NOVAPLAN_SAM3_WEIGHTS", str(ckpts["sam3"]))
    assert isinstance(make_segmenter("sam3", models=CFG), Sam3Segmenter)
    with pytest.raises(ConfigError, match="unknown segmenter backend"):
        make_segmenter("grounded-sam")


def test_cli_exit_2_with_one_line_for_a_missing_weights_directory(tmp_path):
    missing = tmp_path / "no_sam3_here"
    res = subprocess.run([sys.executable, "-m", "app.cli", "run", "--segmenter", "sam3", "--segmenter-weights",
                          str(missing), "--runs-dir", str(tmp_path)], capture_output=True, text=True, timeout=300)
    assert res.returncode == 2, res.stderr
    lines = [ln for ln in res.stderr.splitlines() if ln.startswith("novaplan: error:")]
    assert len(lines) == 1 and str(missing) in lines[0] and "expected a SAM3 checkpoint" in lines[0]


def test_palette_segmenter_keeps_the_pipeline_masks(rollout):
    from novaplan_core.perception.segmentation import masks_video

    r, _ = rollout
    pal = PaletteSegmenter()
    assert isinstance(pal, Segmenter)
    np.testing.assert_array_equal(pal.masks(r.frames, "blue block"), masks_video(r.frames, "blue block"))
    (found,) = pal.segment(r.frames[:1], "blue block")
    assert len(found) == 1 and found.masks[0].sum() > 200  # one blue block in view, hundreds of pixels
    tracked = pal.track(r.frames, "blue block")
    assert tracked.masks.shape == (41, 1, H, W)


@pytest.mark.slow
def test_one_simulated_step_with_sam3_sets_the_rollout_aside_with_a_reason(ckpts, tmp_path):
    """Random SAM3 masks through the loop to grounding: the rollout is set aside with a typed reason, no crash."""
    import dataclasses

    from novaplan_core.planning.loop import EpisodeRunner
    from novaplan_core.sim.tasks import make_task
    from novaplan_core.sim.world import SimWorld
    from novaplan_core.supervisor import Decision

    seen: list[str] = []

    class PickThenAbort:
        def decide(self, request):
            seen.append(request.kind)
            if request.kind == "choose_rollout":
                if seen.count("choose_rollout") == 1:
                    return Decision("pick", rollout_id=request.payload["rollout_ids"][0], note="test: ground it")
                return Decision("abort", note="test: one grounding is enough")
            if request.kind == "approve_motion":
                return Decision("reject", note="test: never execute random masks")
            return request.default

    cfg = NovaPlanConfig()
    cfg = dataclasses.replace(cfg, planner=dataclasses.replace(cfg.planner, rollouts_per_proposal=1))
    seg = make_segmenter("sam3", str(ckpts["sam3_video"]), CFG)
    runner = EpisodeRunner(SimWorld(0), make_task("block_stacking", 0), PickThenAbort(), cfg, runs_root=tmp_path,
                           seed=0, segmenter=seg)
    res = runner.run(max_steps=1)
    events = [json.loads(x) for x in (runner.log.dir / "events.jsonl").read_text().splitlines()]
    scored = next(e for e in events if e["kind"] == "rollouts_scored")
    assert all(s["reason"] for s in scored["scores"])  # each candidate carries why it scored as it did
    failed = [e for e in events if e["kind"] == "grounding_failed"]
    rejected = [e for e in events if e["kind"] == "decision_made" and e.get("action") == "reject"]
    assert failed or rejected, [e["kind"] for e in events]
    if failed:
        assert failed[0]["error"].split(":")[0] in {"TrackingError", "GraspError", "IKError", "CalibrationError",
                                                    "PerceptionError"}
    assert res.error is not None and "aborted" in res.error  # our abort, not a crash

