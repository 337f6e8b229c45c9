"""Approximate faiss indexes on real DenseVLAD vectors: recall of exact search's top-1, bytes, queries/s.

    python benchmarks/bench_search.py [--references 100000] [--queries 1000] [--synthetic 1000000]
                                      [--cache runs/bench_search]

Real vectors (the issue asks for 10^4-10^5 of them; the shared data holds 302 photos): every
Gardens Point frame (day_left, day_right, night_right) and the Tokyo 24/7 pair, in three
versions (as taken, gamma 0.6, mirrored), each encoded by nightday's dense RootSIFT with the
Torii vocabulary; then the DenseVLAD of many *sub-windows* of each photo. A window's VLAD is
aggregated from the descriptors whose centres fall inside it (on a 16 x 16 grid of cells,
through an integral image of per-cell residual sums), so it is the DenseVLAD of that crop up
to descriptors straddling its border; the whole-window vector is checked equal to
``DenseVLAD().encode_raw`` of the photo. PCA-whitening to 4096-D is fitted on the first 6000
vectors, as ``nightday index`` fits it on references. Queries are other windows of the same
photos (held out from the references).

Each index is a :class:`nightday.retrieve.ReferenceIndex`; recall@1 / recall@10 is the share of
queries whose exact (flat) nearest reference is the index's first / among its first ten.
Bytes per reference are faiss's serialised index size over the count (what must be in memory);
"+ rerank 100" rows re-rank the first 100 candidates with the float32 vectors, which
``ReferenceIndex.load(mmap=True)`` leaves on disk. The synthetic part adds
10^6 Gaussian 4096-D vectors to the compressed index straight through faiss (a flat index of
them would need 16 GiB, more than this machine can hold beside the rest), for memory and
queries/s only.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED, machine, peak_rss_mb, table  # noqa: E402

from nightday.retrieve import ReferenceIndex  # noqa: E402
from nightday.vlad import DenseVLAD, PCAWhitening, Vocabulary, dense_sift, rootsift  # noqa: E402
from nightday.vlad._vlad import _accumulate  # noqa: E402

CELLS = 16
#: Candidates a compressed index hands to exact re-ranking (``ReferenceIndex(rerank=...)``); the
#: float32 vectors it reads can stay on disk (``ReferenceIndex.load(mmap=True)``), so the index in
#: memory is the compressed codes.
RERANK = 100
PCA_SAMPLES = 6000

#: (label, kind, factory, nprobe): the exact baseline, the uncompressed approximate ones, then
#: compressed ones at 1/8 of flat's bytes or less (flat: 16 KiB per 4096-D reference).
INDEXES: list[tuple[str, str, str | None, tuple[int, ...]]] = [
    ("flat (exact)", "flat", None, ()),
    ("IVF512,Flat", "factory", "IVF512,Flat", (16,)),
    ("HNSW32", "hnsw", None, ()),
    ("IVF512,SQ4", "factory", "IVF512,SQ4", (16, 64)),
    ("IVF1024,SQ4", "factory", "IVF1024,SQ4", (8, 16)),
    ("IVF512,PQ256", "factory", "IVF512,PQ256", (16,)),
    ("IVF512,PQ1024", "factory", "IVF512,PQ1024", (16, 64)),
]


def sources() -> list[tuple[str, np.ndarray]]:
    """The real photos, each as taken, gamma 0.6 and mirrored: ``(name, gray float32 in [0, 1])``."""
    encoder = DenseVLAD()
    paths = sorted((SHARED / "datasets" / "gardens_point").glob("*/*.jpg"))
    paths += sorted((SHARED / "datasets" / "tokyo247_pair").glob("*.*"))
    out = []
    for path in paths:
        if path.suffix.lower() not in (".jpg", ".jpeg", ".png"):
            continue
        gray = encoder.gray(path)
        out += [(str(path), gray), (f"{path}:gamma0.6", np.float32(gray) ** np.float32(0.6)),
                (f"{path}:mirror", np.ascontiguousarray(gray[:, ::-1]))]
    return out


class Windows:
    """Integral image of per-cell VLAD residual sums of one photo: any cell-aligned window's VLAD."""

    def __init__(self, gray: np.ndarray, vocabulary: Vocabulary) -> None:
        features = dense_sift(gray, DenseVLAD().config.sift)
        rows = rootsift(features.descriptors)
        assign = vocabulary.assign(rows)
        h, w = gray.shape
        cx = np.minimum((features.keypoints[:, 0] / w * CELLS).astype(np.int64), CELLS - 1)
        cy = np.minimum((features.keypoints[:, 1] / h * CELLS).astype(np.int64), CELLS - 1)
        k, d = vocabulary.num_centers, vocabulary.dim
        slot = (cy * CELLS + cx) * k + assign
        sums = np.zeros((CELLS * CELLS * k, d), np.float64)
        counts = np.zeros(CELLS * CELLS * k, np.int64)
        _accumulate(sums, counts, rows, slot)  # DenseVLAD's own residual-sum step, per (cell, centre)
        residual = sums - counts[:, None] * vocabulary.centers.astype(np.float64)[np.tile(np.arange(k), CELLS * CELLS)]
        grid = residual.reshape(CELLS, CELLS, k * d)
        self.integral = np.zeros((CELLS + 1, CELLS + 1, k * d), np.float64)
        self.integral[1:, 1:] = grid.cumsum(0).cumsum(1)
        self.k, self.d = k, d

    def vlad(self, y0: int, x0: int, y1: int, x1: int) -> np.ndarray:
        """Intra-normalised, L2-normalised VLAD of cells ``[y0, y1) x [x0, x1)``."""
        i = self.integral
        v = (i[y1, x1] - i[y0, x1] - i[y1, x0] + i[y0, x0]).reshape(self.k, self.d)
        norms = np.linalg.norm(v, axis=1, keepdims=True)
        v = np.where(norms > 0, v / np.maximum(norms, 1e-12), 0.0).ravel()
        total = np.linalg.norm(v)
        return (v / total if total > 0 else v).astype(np.float32)


def random_windows(rng: np.random.Generator, count: int) -> list[tuple[int, int, int, int]]:
    """Cell-aligned windows covering 1/4 to all of the photo's width and height."""
    out = []
    for _ in range(count):
        hh, ww = rng.integers(CELLS // 4, CELLS + 1, size=2)
        y0, x0 = rng.integers(0, CELLS - hh + 1), rng.integers(0, CELLS - ww + 1)
        out.append((int(y0), int(x0), int(y0 + hh), int(x0 + ww)))
    return out


def real_vectors(n_refs: int, n_queries: int, cache: Path, dim: int = 4096,
                 seed: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """``(references, queries)``: PCA-whitened DenseVLADs of real photo windows (cached as .npy)."""
    refs_path, queries_path = cache / f"refs_{n_refs}_{dim}.npy", cache / f"queries_{n_queries}_{dim}.npy"
    if refs_path.is_file() and queries_path.is_file():
        return np.load(refs_path, mmap_mode="r"), np.load(queries_path)
    cache.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    photos = sources()
    order = rng.permutation(len(photos))
    per_photo = max(20, -(-n_refs // len(photos)) + -(-n_queries // len(photos)))
    samples = min(PCA_SAMPLES, max(dim + dim // 2, 1))
    vocabulary = Vocabulary.torii15()
    encoder = DenseVLAD()
    refs = np.lib.format.open_memmap(refs_path.with_suffix(".partial.npy"), "w+", np.float32, (n_refs, dim))
    queries = np.zeros((n_queries, dim), np.float32)
    pca: PCAWhitening | None = None
    raw_buffer: list[np.ndarray] = []
    done_refs = done_queries = 0
    start = time.perf_counter()
    name, gray = photos[0]  # the whole window of a photo is its DenseVLAD
    whole = Windows(gray, vocabulary).vlad(0, 0, CELLS, CELLS)
    cosine = float(whole @ encoder.encode_raw((gray * 255).round().astype(np.uint8)))
    print(f"check: whole-window VLAD vs DenseVLAD().encode_raw of {name}: cosine {cosine:.6f}")
    for count, p in enumerate(order):
        name, gray = photos[p]
        windows = Windows(gray, vocabulary)
        raws = np.stack([windows.vlad(*w) for w in random_windows(rng, per_photo)])
        if pca is None:
            raw_buffer.append(raws)
            if sum(len(b) for b in raw_buffer) < samples and count < len(order) - 1:
                continue
            stacked = np.concatenate(raw_buffer)
            pca = PCAWhitening(dim).fit(stacked)
            raws, raw_buffer = stacked, []
        projected = pca.transform(raws)
        n_q = min(len(projected) // 10 + 1, n_queries - done_queries)
        queries[done_queries : done_queries + n_q] = projected[:n_q]
        done_queries += n_q
        n_r = min(len(projected) - n_q, n_refs - done_refs)
        refs[done_refs : done_refs + n_r] = projected[n_q : n_q + n_r]
        done_refs += n_r
        if (count + 1) % 50 == 0:
            print(f"  {count + 1}/{len(order)} photos, {done_refs} references, {time.perf_counter() - start:.0f} s")
        if done_refs >= n_refs and done_queries >= n_queries:
            break
    refs.flush()
    del refs
    if done_refs < n_refs or done_queries < n_queries:
        raise SystemExit(f"only {done_refs} references / {done_queries} queries from {len(photos)} photos")
    refs_path.with_suffix(".partial.npy").replace(refs_path)
    np.save(queries_path, queries)
    return np.load(refs_path, mmap_mode="r"), queries


def measure(refs: np.ndarray, queries: np.ndarray, only: list[str] | None = None) -> list[list[str]]:
    import faiss

    names = [str(i) for i in range(len(refs))]
    rows: list[list[str]] = []
    truth: np.ndarray | None = None
    flat_qps = 1.0
    for label, kind, factory, nprobes in INDEXES:
        if only and label not in only and kind != "flat":
            continue
        index = ReferenceIndex(refs.shape[1], kind=kind, factory=factory)  # type: ignore[arg-type]
        index.add(np.asarray(refs), names)
        t0 = time.perf_counter()
        index.search(queries[:10], 10)  # builds (and trains) the faiss index
        build = time.perf_counter() - t0
        per_ref = index.index_bytes() / len(refs)
        settings = [(n, 0) for n in nprobes or (0,)]
        if per_ref < 4 * refs.shape[1]:  # compressed: also re-rank its first 100 candidates exactly
            settings += [(n, RERANK) for n in nprobes or (0,)]
        for nprobe, rerank in settings:
            index.rerank = rerank  # the same trained index throughout
            if nprobe:  # visiting more inverted lists
                index.nprobe = nprobe
                faiss.extract_index_ivf(index._faiss).nprobe = nprobe
            t0 = time.perf_counter()
            found = index.search(queries, 10).indices
            qps = len(queries) / (time.perf_counter() - t0)
            if truth is None:
                truth, flat_qps = found[:, 0], qps
            r1 = float(np.mean(found[:, 0] == truth))
            r10 = float(np.mean([t in row for t, row in zip(truth, found)]))
            flat_bytes = 4 * refs.shape[1]
            rows.append([label + (f" nprobe {nprobe}" if nprobe else "") + (f" + rerank {rerank}" if rerank else ""),
                         f"{per_ref:,.0f}",
                         f"1/{flat_bytes / per_ref:.0f}" if per_ref < flat_bytes else "1",
                         f"{r1:.3f}", f"{r10:.3f}", f"{qps:,.0f}", f"{qps / flat_qps:.1f}x", f"{build:.0f}"])
            print("  " + " | ".join(rows[-1]), flush=True)
        del index
    return rows


def synthetic(n: int, factory: str, nprobe: int, queries: int = 1000, chunk: int = 50_000) -> list[str]:
    """A factory index over ``n`` Gaussian 4096-D unit vectors, straight through faiss: bytes, RSS, queries/s."""
    import faiss

    rng = np.random.default_rng(1)

    def batch(m: int) -> np.ndarray:
        x = rng.standard_normal((m, 4096), dtype=np.float32)
        return x / np.linalg.norm(x, axis=1, keepdims=True)

    index = faiss.index_factory(4096, factory)
    index.train(batch(chunk))
    for start in range(0, n, chunk):
        index.add(batch(min(chunk, n - start)))
    faiss.extract_index_ivf(index).nprobe = nprobe
    q = batch(queries)
    t0 = time.perf_counter()
    index.search(q, 10)
    qps = queries / (time.perf_counter() - t0)
    per_ref = faiss.serialize_index(index).nbytes / n
    return [f"{factory} nprobe {nprobe}", f"{n:,}", f"{per_ref:,.0f}", f"{per_ref * n / 2**30:.2f}",
            f"{n * 4096 * 4 / 2**30:.1f}", f"{qps:,.0f}", f"{peak_rss_mb():,.0f}"]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--references", type=int, default=100_000)
    parser.add_argument("--queries", type=int, default=1000)
    parser.add_argument("--synthetic", type=int, default=1_000_000, help="synthetic references (0: skip)")
    parser.add_argument("--synthetic-factory", default="IVF1024,SQ4")
    parser.add_argument("--pca-dim", type=int, default=4096, help="PCA-whitening dimension (4096 as DenseVLAD)")
    parser.add_argument("--cache", type=Path, default=Path("runs/bench_search"))
    parser.add_argument("--only", nargs="*", default=None, help="index labels to measure (flat always runs)")
    args = parser.parse_args()
    print(f"machine: {machine()}")
    t0 = time.perf_counter()
    refs, queries = real_vectors(args.references, args.queries, args.cache, args.pca_dim)
    print(f"{len(refs):,} real references, {len(queries):,} queries, {args.pca_dim}-D ({time.perf_counter() - t0:.0f} s)\n")
    rows = measure(refs, queries, args.only)
    header = ["index", "bytes/ref", "vs flat", "recall@1", "recall@10", "queries/s", "vs flat", "build s"]
    print(f"\nreal DenseVLAD windows, {len(refs):,} references x {args.pca_dim}-D, {len(queries)} queries, k=10")
    print(table(rows, header))
    if args.synthetic:
        row = synthetic(args.synthetic, args.synthetic_factory, 8)
        print(f"\nsynthetic Gaussian unit vectors, {args.synthetic:,} x 4096-D (memory and speed only)")
        print(table([row], ["index", "references", "bytes/ref", "index GiB", "flat would be GiB", "queries/s",
                            "peak RSS MiB"]))


if __name__ == "__main__":
    main()
