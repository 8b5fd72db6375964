"""Single-frame CPU benchmark of the shape model: encoder + tip predictor + full greedy decoding, and the
decoding alone with and without the key/value cache, measured in the same run on the same frames
(interleaved, so load from other processes hits both alike)."""

from __future__ import annotations

import os
import time
from pathlib import Path

import numpy as np
import torch

from model.checkpoint import load_checkpoint


def _frames(data: Path | None, count: int, size: int) -> list[np.ndarray]:
    if data is not None:
        from model.shape.frame_cache import load_frame_cache  # cv2 and scipy

        cache = load_frame_cache([data], size, 23)
        index = np.linspace(0, len(cache) - 1, min(count, len(cache))).astype(int)
        return [cache.images[i].numpy() for i in index]
    from model.shape.synthetic_curves import random_polyline, render_frame

    rng = np.random.default_rng(0)
    return [render_frame(rng, random_polyline(rng, size), size) for _ in range(count)]


def _stats(times_s: list[float]) -> dict:
    ms = np.asarray(times_s) * 1000.0
    return {"median": float(np.median(ms)), "p95": float(np.percentile(ms, 95)), "mean": float(ms.mean())}


def run_benchmark(checkpoint: Path, *, data: Path | None = None, frames: int = 50, threads: int = 2) -> dict:
    from model.shape.predictor import ShapePredictor  # cv2 and scipy

    torch.set_num_threads(threads)
    model, document = load_checkpoint(checkpoint)
    if document["model"] != "splineformer":
        raise ValueError(f"{checkpoint} holds a {document['model']!r} model, not a SplineFormer")
    size = model.config.image_size_px
    images = _frames(data, frames, size)
    predictor = ShapePredictor(model, document)
    tensors = [predictor.preprocess(image)[None] for image in images]  # (1, 1, S, S) each
    full, cached, uncached, api, tokens, cached_max, uncached_max = [], [], [], [], [], [], []
    with torch.inference_mode():
        for x in tensors[:3]:  # warm-up
            model.generate(x)
            model.generate_uncached(x)
        for x, image in zip(tensors, images, strict=True):
            start = time.perf_counter()
            generation = model.generate(x)
            full.append(time.perf_counter() - start)
            tokens.append(int(generation.lengths[0]))
            memory, _ = model.encode(x)
            first, _ = model.tip(x)
            start = time.perf_counter()
            model.decode_greedy(first, memory, use_cache=True)
            cached.append(time.perf_counter() - start)
            start = time.perf_counter()
            model.decode_greedy(first, memory, use_cache=False)
            uncached.append(time.perf_counter() - start)
            start = time.perf_counter()
            model.decode_greedy(first, memory, use_cache=True, ignore_eos=True)
            cached_max.append(time.perf_counter() - start)
            start = time.perf_counter()
            model.decode_greedy(first, memory, use_cache=False, ignore_eos=True)
            uncached_max.append(time.perf_counter() - start)
            start = time.perf_counter()
            predictor.predict(image)
            api.append(time.perf_counter() - start)
    latency = _stats(full)
    return {
        "checkpoint": str(checkpoint),
        "device": "cpu",
        "threads": threads,
        "frames": len(images),
        "image_size_px": size,
        "tokens_mean": float(np.mean(tokens)),
        "fps": 1000.0 / latency["mean"],
        "latency_ms": latency,
        "decode_cached_ms": _stats(cached),
        "decode_uncached_ms": _stats(uncached),
        "cache_speedup": float(np.median(uncached) / np.median(cached)),
        "max_tokens": model.config.max_tokens,
        "decode_cached_max_tokens_ms": _stats(cached_max),
        "decode_uncached_max_tokens_ms": _stats(uncached_max),
        "cache_speedup_max_tokens": float(np.median(uncached_max) / np.median(cached_max)),
        "load_average_1min": float(os.getloadavg()[0]),
        "predictor_ms": _stats(api),
    }


STAGES = ("preprocess", "encoder", "tip_cnn", "decoder_loop", "refinement", "image_check", "predict_batch")


def _stage_times(predictor, pair: list[np.ndarray]) -> dict[str, float]:
    """One bi-planar frame pair through the predictor's stages, each timed (s); then predict_batch whole."""
    from model.shape.bspline import tokens_to_curve
    from model.shape.predictor import DEFAULT_REFINE
    from model.shape.refine import refine_tokens
    from model.shape.validity import judge

    model, times = predictor.model, {}
    clock = time.perf_counter()
    batch = torch.stack([predictor.preprocess(image) for image in pair])  # (2, 1, S, S)
    times["preprocess"], clock = time.perf_counter() - clock, time.perf_counter()
    memory, _ = model.encode(batch)
    times["encoder"], clock = time.perf_counter() - clock, time.perf_counter()
    first, _, _ = model.tip.predict(batch)
    times["tip_cnn"], clock = time.perf_counter() - clock, time.perf_counter()
    tokens, lengths, _ = model.decode_greedy(first, memory)
    times["decoder_loop"] = time.perf_counter() - clock
    times["refinement"] = times["image_check"] = 0.0
    for i in range(len(pair)):
        gray, own = batch[i, 0].numpy(), tokens[i, : int(lengths[i])].float().numpy()
        size = (gray.shape[1], gray.shape[0])
        clock = time.perf_counter()
        refined = refine_tokens(gray, own, DEFAULT_REFINE)
        times["refinement"] += time.perf_counter() - clock
        clock = time.perf_counter()
        judge(gray, tokens_to_curve(own, size), tokens_to_curve(refined, size), DEFAULT_REFINE)
        times["image_check"] += time.perf_counter() - clock
    clock = time.perf_counter()
    predictor.predict_batch(pair, attention=False)
    times["predict_batch"] = time.perf_counter() - clock
    return times


def stage_timings(checkpoint: Path, *, frames: list[np.ndarray] | None = None, pairs: int = 20,
                  threads: int = 1) -> dict:
    """Per-stage time (median ms, both planes in one batch) of the float model and of the fast path
    (model/shape/fast_path.py), interleaved frame by frame in one run, and their ratios (float / fast)."""
    from model.shape.predictor import ShapePredictor

    torch.set_num_threads(threads)
    predictors = {"float": ShapePredictor.load(checkpoint), "fast": ShapePredictor.load(checkpoint, fast=True)}
    size = predictors["float"].image_size_px
    frames = frames if frames is not None else _frames(None, 2 * pairs, size)
    frame_pairs = [list(frames[i : i + 2]) for i in range(0, len(frames) - 1, 2)]
    times: dict[str, dict[str, list[float]]] = {name: {stage: [] for stage in STAGES} for name in predictors}
    with torch.inference_mode():
        for index, pair in enumerate(frame_pairs[:2] + frame_pairs):  # the first two again as warm-up
            for name, predictor in predictors.items():
                for stage, seconds in _stage_times(predictor, pair).items():
                    if index >= 2:
                        times[name][stage].append(seconds)
    out = {name: {stage: float(np.median(values) * 1e3) for stage, values in by.items()} for name, by in times.items()}
    out["ratio"] = {stage: out["float"][stage] / max(out["fast"][stage], 1e-9) for stage in STAGES}
    out.update(threads=threads, pairs=len(frame_pairs), image_size_px=size, load_average_1min=os.getloadavg()[0])
    return out
