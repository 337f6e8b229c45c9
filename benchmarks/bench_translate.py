"""ToDayGAN generator and training cost on this machine, against an in-run matmul yardstick.

    python benchmarks/bench_translate.py [--repeats 3] [--ngf 64] [--device cpu]

Prints: generator parameters (one encoder + one decoder, what a translation uses) and GFLOP per
forward at 256 and 512 px (counted with torch.utils.flop_counter, 2 FLOP per multiply-add);
forward time at 256 and 512 in fp32 and bf16 autocast; one full training iteration at 256 px
(both directions, cycle loss, three-view discriminators, both updates) with its counted FLOP; each
as a fraction of the float32 matmul rate (torch.mm 2048 x 2048) measured in the same run; peak memory.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch
from torch.utils.flop_counter import FlopCounterMode

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import machine, median_time, peak_rss_mb, table  # noqa: E402

from nightday.translate import TRAIN_PRESETS, ComboGenerator, GeneratorConfig, Trainer  # noqa: E402


def count_flops(fn) -> float:  # type: ignore[no-untyped-def]
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return float(counter.get_total_flops())


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--ngf", type=int, default=64)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--skip-train", action="store_true")
    args = parser.parse_args()
    device = torch.device(args.device)
    sync = torch.cuda.synchronize if device.type == "cuda" else (lambda: None)
    print(f"machine: {machine()}, torch {torch.__version__}, threads {torch.get_num_threads()}, device {device}\n")
    a = torch.randn(2048, 2048, device=device)
    mm_s = median_time(lambda: (a @ a, sync()), args.repeats + 2)
    mm_rate = 2 * 2048**3 / mm_s
    print(f"yardstick: float32 torch.mm 2048x2048: {mm_s * 1000:.1f} ms = {mm_rate / 1e9:.0f} GFLOP/s\n")

    g = ComboGenerator(GeneratorConfig(ngf=args.ngf)).to(device).eval()
    print(f"generator ngf={args.ngf}: {g.num_parameters() / 1e6:.2f} M parameters per translation "
          f"(encoder + decoder), {sum(p.numel() for p in g.parameters()) / 1e6:.2f} M in all 2 domains")
    rows = []
    for size in (256, 512):
        x = torch.rand(1, 3, size, size, device=device) * 2 - 1
        with torch.inference_mode():
            flops = count_flops(lambda x=x: g(x, 1, 0))
            for precision in ("fp32", "bf16"):
                def run(x: torch.Tensor = x, precision: str = precision) -> None:
                    ctx = (torch.autocast(device.type, dtype=torch.bfloat16) if precision == "bf16"
                           else contextlib.nullcontext())
                    with ctx:
                        g(x, 1, 0)
                    sync()
                seconds = median_time(run, args.repeats)
                rows.append([f"forward {size}x{size} {precision}", f"{flops / 1e9:.1f}", f"{seconds:.3f}",
                             f"{flops / seconds / 1e9:.0f}", f"{flops / seconds / mm_rate:.0%}"])
    if not args.skip_train:
        from PIL import Image

        with tempfile.TemporaryDirectory() as tmp:
            for domain in ("day", "night"):
                Path(tmp, domain).mkdir()
                for i in range(2):
                    Image.fromarray(np.random.default_rng(i).integers(0, 255, (286, 286, 3), dtype=np.uint8)).save(
                        Path(tmp, domain, f"{i}.png"))
            config = dataclasses.replace(TRAIN_PRESETS["todaygan"], generator=GeneratorConfig(ngf=args.ngf),
                                         sample_every=0, log_every=0, pool_size=2)
            trainer = Trainer(config, [Path(tmp, "day")], [Path(tmp, "night")], Path(tmp, "run"), device=device,
                              progress=False)
            day = torch.rand(1, 3, 256, 256) * 2 - 1
            night = torch.rand(1, 3, 256, 256) * 2 - 1
            flops = count_flops(lambda: trainer.train_step(day, night))
            seconds = median_time(lambda: (trainer.train_step(day, night), sync()), args.repeats)
            rows.append(["train iteration 256 (G+D, both dirs)", f"{flops / 1e9:.1f}", f"{seconds:.3f}",
                         f"{flops / seconds / 1e9:.0f}", f"{flops / seconds / mm_rate:.0%}"])
    print(table(rows, ["measurement", "GFLOP", "median s", "GFLOP/s", "of matmul rate"]))
    print(f"\npeak memory (RSS): {peak_rss_mb():.0f} MiB")
    if device.type == "cuda":
        print(f"peak CUDA memory: {torch.cuda.max_memory_allocated() / 2**20:.0f} MiB")


if __name__ == "__main__":
    main()
