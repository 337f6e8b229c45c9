"""DenseVLAD speed per stage and backend, with an in-run matmul yardstick; fidelity to VLFeat.

    python benchmarks/bench_vlad.py [--repeats 5] [--fidelity] [--skip-reference-backend]

Speed: a real 640x480 image (the Tokyo 24/7 day image). Stages: decode + gray, dense SIFT
(all four scales), RootSIFT, VLAD assignment + aggregation, PCA (4096-D, fitted on random
vectors: only its cost matters). The yardstick is one float32 matmul of (number of
descriptors x 128) by (128 x 128) measured in the same run. The torch backend (the default)
is timed at 1 and 2 torch threads (its scale workers follow ``torch.get_num_threads()``); it
fuses RootSIFT, assignment and aggregation into its dense SIFT blocks, so only dense SIFT alone
and the whole encode are timed for it.
``encode_many`` is timed on 16 Gardens Point images: torch batched at 1 and 2 threads, opencv
on 2 threads and 2 processes. Peak memory is measured in fresh processes (imports alone, one
image, one batch of 8), not in this benchmark process.

Fidelity (``--fidelity``): cosine of our 16384-D vectors to the VLFeat reference vectors for
the Tokyo pair and all 300 Gardens Point frames, and Recall@1/@5 of both (night_right vs
day_right / day_left, tolerance 2 frames).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED, machine, matmul_yardstick, median_time, table  # noqa: E402

from nightday.io import read_rgb, resize_max_side, rgb_to_gray_matlab  # noqa: E402
from nightday.vlad import DenseVLAD, DenseVLADConfig, PCAWhitening, Vocabulary, dense_sift, rootsift, vlad_aggregate  # noqa: E402


def stage_times(backend: str, path: Path, repeats: int) -> dict[str, float]:
    """Per-stage medians of the numpy/OpenCV backends (the torch backend fuses its stages)."""
    vocabulary = Vocabulary.torii15()
    config = DenseVLADConfig(backend=backend)  # type: ignore[arg-type]
    gray = decode(path)
    feats = dense_sift(gray, config.sift, config.backend)
    x = rootsift(feats.descriptors)
    v = vlad_aggregate(x, vocabulary)
    pca = _pca()
    reps = repeats if backend == "opencv" else 1
    times = {
        "decode + gray": median_time(lambda: decode(path), reps),
        "dense SIFT (4 scales)": median_time(lambda: dense_sift(gray, config.sift, config.backend), reps),
        "RootSIFT": median_time(lambda: rootsift(feats.descriptors), reps),
        "VLAD assign + aggregate": median_time(lambda: vlad_aggregate(x, vocabulary), reps),
        "PCA 16384 -> 4096": median_time(lambda: pca.transform(v), reps),
    }
    encoder = DenseVLAD(config, pca=pca)
    times["DenseVLAD.encode (path -> 4096-D)"] = median_time(lambda: encoder.encode(path), reps)
    times["descriptors"] = float(len(feats))
    return times


def decode(path: Path) -> np.ndarray:
    return rgb_to_gray_matlab(resize_max_side(read_rgb(path), 640)).astype(np.float32) / 255.0


def _pca() -> PCAWhitening:
    cached = getattr(_pca, "cached", None)
    if cached is None:
        cached = PCAWhitening(4096).fit(np.random.default_rng(0).standard_normal((4097, 16384)).astype(np.float32))
        _pca.cached = cached  # type: ignore[attr-defined]
    return cached


def torch_times(path: Path, repeats: int) -> dict[str, dict[str, float]]:
    """The torch backend at 1 and 2 torch threads: dense SIFT alone, and the whole encode."""
    import torch

    from nightday.vlad._torch import dense_sift_torch

    gray = torch.from_numpy(decode(path))[None]
    encoder = DenseVLAD(DenseVLADConfig(backend="torch"), pca=_pca())
    saved = torch.get_num_threads()
    out: dict[str, dict[str, float]] = {}
    try:
        for threads in (1, 2):
            torch.set_num_threads(threads)
            with torch.no_grad():
                sift = median_time(lambda: dense_sift_torch(gray), repeats)
            out[f"torch, {threads} thread(s)"] = {
                "decode + gray": median_time(lambda: decode(path), repeats),
                "dense SIFT (4 scales)": sift,
                "DenseVLAD.encode (path -> 4096-D)": median_time(lambda: encoder.encode(path), repeats),
            }
    finally:
        torch.set_num_threads(saved)
    return out


# getrusage's ru_maxrss survives exec on Linux: a child forked from this (multi-GB, PCA-fitting)
# process reports this process's peak. VmHWM belongs to the new address space, so it is the child's own.
_PEAK = "print(int([l.split()[1] for l in open('/proc/self/status') if l.startswith('VmHWM')][0]) / 1024)"


def fresh_process_peak_mb(paths: list[Path] | None, backend: str = "torch") -> float:
    """Peak RSS (MiB) of a fresh Python process that encodes ``paths`` as one ``encode_many`` call.

    ``None``: the process only imports what encoding imports (the baseline to subtract).
    """
    import subprocess

    code = "import torch, cv2, numpy; from nightday.vlad import DenseVLAD, DenseVLADConfig; "
    if paths is not None:
        code += (f"e = DenseVLAD(DenseVLADConfig(backend={backend!r})); "
                 f"e.encode_many({[str(p) for p in paths]!r}, workers=1, progress=False); ")
    out = subprocess.run([sys.executable, "-c", code + _PEAK], capture_output=True, text=True, check=True).stdout
    return float(out.strip().splitlines()[-1])


def fidelity() -> dict[str, object]:
    ref_dir = SHARED / "fixtures" / "vlfeat_reference"
    out: dict[str, object] = {}
    with np.load(ref_dir / "tokyo247_pair.npz") as tokyo:
        encoder = DenseVLAD()
        for name in ("day", "night"):
            v = encoder.encode(np.round(tokyo[f"{name}_gray"] * 255).astype(np.uint8))
            out[f"tokyo_{name}_cosine"] = float(v @ tokyo[f"{name}_vlad"] / np.linalg.norm(tokyo[f"{name}_vlad"]))
    with np.load(ref_dir / "gardens_point_vlad.npz") as gp:
        names, ref = list(gp["names"]), gp["vlad"].astype(np.float32)
    start = time.perf_counter()
    ours = DenseVLAD().encode_many([SHARED / "datasets" / "gardens_point" / n for n in names], progress=False)
    out["gardens_point_encode_seconds"] = round(time.perf_counter() - start, 1)
    cos = (ours * ref).sum(1) / np.linalg.norm(ref, axis=1) / np.linalg.norm(ours, axis=1)
    out["gardens_point_cosine_median"] = float(np.median(cos))
    out["gardens_point_cosine_min"] = float(cos.min())
    out["recall"] = {}
    for label, vectors in (("nightday", ours), ("vlfeat", ref)):
        by = {n: v for n, v in zip(names, vectors)}
        for db in ("day_right", "day_left"):
            q = np.stack([by[f"night_right/Image{i:03d}.jpg"] for i in range(100)])
            r = np.stack([by[f"{db}/Image{i:03d}.jpg"] for i in range(100)])
            order = np.argsort(((q[:, None] - r[None]) ** 2).sum(-1), axis=1)
            ok = np.abs(order - np.arange(100)[:, None]) <= 2
            out["recall"][f"{label} vs {db}"] = {"R@1": float(ok[:, 0].mean()), "R@5": float(ok[:, :5].any(1).mean())}  # type: ignore[index]
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--fidelity", action="store_true")
    parser.add_argument("--skip-reference-backend", action="store_true")
    args = parser.parse_args()
    path = SHARED / "datasets" / "tokyo247_pair" / "day_database.png"
    print(f"machine: {machine()}\nimage: {path.name} (640x480)\n")
    results = torch_times(path, args.repeats)
    results["opencv"] = stage_times("opencv", path, args.repeats)
    if not args.skip_reference_backend:
        results["opencv-sift"] = stage_times("opencv-sift", path, 1)
    n = int(results["opencv"]["descriptors"])
    yard_s, gflops = matmul_yardstick(n, repeats=args.repeats)
    stages = [k for k in results["opencv"] if k != "descriptors"]
    rows = [[s] + [f"{results[b][s] * 1000:.1f}" if s in results[b] else "(fused)" for b in results] for s in stages]
    rows.append(["encode / yardstick"] + [f"{results[b]['DenseVLAD.encode (path -> 4096-D)'] / yard_s:.2f}x"
                                          for b in results])
    print(table(rows, ["stage [ms, median]"] + list(results)))
    print(f"\nyardstick: float32 matmul ({n} x 128) @ (128 x 128): {yard_s * 1000:.1f} ms ({gflops:.0f} GFLOP/s)")
    images = sorted((SHARED / "datasets" / "gardens_point" / "night_right").glob("*.jpg"))[:16]
    import torch

    saved = torch.get_num_threads()
    rates = {}
    for label, backend, workers, parallel, threads in (
        ("torch, batched, 1 thread", "torch", 1, "thread", 1),
        ("torch, batched, 2 threads", "torch", 2, "thread", 2),
        ("opencv, 2 threads", "opencv", 2, "thread", saved),
        ("opencv, 2 processes", "opencv", 2, "process", saved),
    ):
        encoder = DenseVLAD(DenseVLADConfig(backend=backend))  # type: ignore[arg-type]
        torch.set_num_threads(threads)
        seconds = median_time(lambda e=encoder, w=workers, p=parallel: e.encode_many(
            images, workers=w, progress=False, parallel=p), 3, 1)
        rates[label] = len(images) / seconds
        print(f"encode_many 16 Gardens Point images (640x360), {label}: {seconds:.2f} s ({rates[label]:.1f} img/s)")
    torch.set_num_threads(saved)
    print(f"batched torch throughput, 2 threads / 1 thread: "
          f"{rates['torch, batched, 2 threads'] / rates['torch, batched, 1 thread']:.2f}x")
    base = fresh_process_peak_mb(None)
    one = fresh_process_peak_mb([path])
    batch = fresh_process_peak_mb(images[:8])
    print(f"peak memory, fresh process: imports only {base:.0f} MiB; encoding one 640x480 image {one:.0f} MiB "
          f"(+{one - base:.0f}); a batch of 8 640x360 images {batch:.0f} MiB (+{batch - base:.0f})")
    if args.fidelity:
        print(json.dumps(fidelity(), indent=2))


if __name__ == "__main__":
    main()
