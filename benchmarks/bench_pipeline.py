"""End-to-end throughput of the command line: `nightday index` and `nightday localize`, 1 and 2 processes.

    python benchmarks/bench_pipeline.py [--references 1000] [--queries 200] [--memory-references 10000]
                                        [--work runs/bench_pipeline]

References: windows of the Gardens Point day frames (day_left and day_right, 200 photos, four
640x352-pixel crops at different offsets of the photo scaled to 648 wide, and their mirror
images) written as JPEG files, so the commands read real files as a user's would. Queries: the 100
night_right frames and their mirror images. Each command is timed as a fresh process (imports included,
as a user runs it); `index` also under `torchrun --nproc_per_node 2` (gloo); `localize translated`
also rerun as is (its query vectors then come from ``INDEX/query_cache``) and with ``--no-cache``,
the in-run reference of what the cache saves. Peak memory is the command's own
maximum resident set (``wait4``), measured for `index` of ``--memory-references`` small
(192x108) windows, where the vectors, not the images, dominate.
"""

from __future__ import annotations

import argparse
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
from PIL import Image

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED, machine, table  # noqa: E402

GP = SHARED / "datasets" / "gardens_point"


def write_references(folder: Path, count: int, size: tuple[int, int] = (640, 352)) -> Path:
    """``count`` JPEG windows of the day frames (offsets x mirror), cycling over the photos."""
    if folder.is_dir() and len(list(folder.glob("*.jpg"))) == count:
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    photos = sorted(GP.glob("day_*/*.jpg"))
    offsets = [(0, 0), (0, 8), (8, 0), (8, 8)]
    for i in range(count):
        photo, variant = photos[i % len(photos)], i // len(photos)
        image = Image.open(photo).convert("RGB")
        dx, dy = offsets[variant % len(offsets)]
        scale = (size[0] + 8) / image.width  # room for the 8-pixel offsets inside the photo
        image = image.resize((size[0] + 8, max(size[1] + 8, round(image.height * scale))), Image.Resampling.BICUBIC)
        window = image.crop((dx, dy, dx + size[0], dy + size[1]))
        if (variant // len(offsets)) % 2:
            window = window.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        window.save(folder / f"{photo.parent.name}_{photo.stem}_{variant:02d}.jpg", quality=92)
    return folder


def write_queries(folder: Path, count: int) -> Path:
    if folder.is_dir() and len(list(folder.glob("*.jpg"))) == count:
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    photos = sorted((GP / "night_right").glob("*.jpg"))
    for i in range(count):
        image = Image.open(photos[i % len(photos)]).convert("RGB")
        if (i // len(photos)) % 2:
            image = image.transpose(Image.Transpose.FLIP_LEFT_RIGHT)
        image.save(folder / f"night_{i:04d}.jpg", quality=92)
    return folder


def timed(command: list[str], env: dict[str, str] | None = None) -> tuple[float, float]:
    """Wall seconds and peak RSS (MiB, the process's own) of one command, which must succeed."""
    start = time.perf_counter()
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, **(env or {})})
    _, status, usage = os.wait4(process.pid, 0)
    seconds = time.perf_counter() - start
    out, err = process.stdout.read() if process.stdout else "", process.stderr.read() if process.stderr else ""
    if os.waitstatus_to_exitcode(status) != 0:
        raise SystemExit(f"{' '.join(command)} failed:\n{out[-2000:]}\n{err[-3000:]}")
    return seconds, usage.ru_maxrss / 1024.0


def nightday(*args: str) -> list[str]:
    return [sys.executable, "-m", "nightday.cli", *args, "--no-progress"]


def torchrun(processes: int, *args: str) -> list[str]:
    return [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={processes}",
            "-m", "nightday.cli", *args, "--no-progress"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--references", type=int, default=1000)
    parser.add_argument("--queries", type=int, default=200)
    parser.add_argument("--memory-references", type=int, default=10_000, help="0: skip the memory run")
    parser.add_argument("--work", type=Path, default=Path("runs/bench_pipeline"))
    parser.add_argument("--no-torchrun", dest="torchrun", action="store_false", help="skip the 2-process index")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    work = args.work
    refs = write_references(work / "references", args.references)
    queries = write_queries(work / "queries", args.queries)
    rows = []
    runs = [("index, 1 process", "index_1", nightday("index", str(refs), "--out", str(work / "index_1")))]
    if args.torchrun:
        runs.append(("index, torchrun 2 processes (1 thread each)", "index_2",
                     torchrun(2, "index", str(refs), "--out", str(work / "index_2"))))
    for label, folder, command in runs:
        shutil.rmtree(work / folder, ignore_errors=True)
        seconds, rss = timed(command)
        rows.append([label, f"{args.references}", f"{seconds:.1f}", f"{args.references / seconds:.2f}",
                     f"{rss:,.0f}" if "torchrun" not in label else ""])
        print("  " + " | ".join(rows[-1]), flush=True)
    same = args.torchrun and np.allclose(np.load(work / "index_1" / "vectors.npy"),
                                         np.load(work / "index_2" / "vectors.npy"), atol=1e-5)
    from nightday.translate import PRETRAINED

    shipped = str(PRETRAINED["gardens-point"].path)
    for label, extra in (("localize raw", []), ("localize translated", ["--checkpoint", shipped]),
                         ("localize translated, rerun (query cache)", ["--checkpoint", shipped]),
                         ("localize translated, --no-cache", ["--checkpoint", shipped, "--no-cache"]),
                         ("localize translated + dual", ["--checkpoint", shipped, "--dual"])):
        seconds, rss = timed(nightday("localize", str(queries), "--index", str(work / "index_1"),
                                      "--pairs", str(work / "pairs.txt"), "--poses-out", str(work / "poses.txt"),
                                      "--device", "cpu", *extra))
        rows.append([label, f"{args.queries}", f"{seconds:.1f}", f"{args.queries / seconds:.2f}", f"{rss:,.0f}"])
        print("  " + " | ".join(rows[-1]), flush=True)
    print("\nend to end, fresh processes (imports included)"
          + (f"; index 1 process == torchrun 2 processes: {same}" if args.torchrun else ""))
    print(table(rows, ["command", "images", "seconds", "images/s", "peak RSS MiB"]))
    if args.memory_references:
        small = write_references(work / f"references_{args.memory_references}", args.memory_references, (192, 108))
        shutil.rmtree(work / "index_memory", ignore_errors=True)
        seconds, rss = timed(nightday("index", str(small), "--out", str(work / "index_memory")))
        print(f"\nnightday index of {args.memory_references:,} references (192x108 windows, PCA to 4096): "
              f"{seconds:.0f} s, peak RSS {rss:,.0f} MiB")


if __name__ == "__main__":
    main()
