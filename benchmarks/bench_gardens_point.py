"""Gardens Point night-to-day retrieval: every preprocessing and translator on one split, plus search speed.

    python benchmarks/bench_gardens_point.py [--queries validation|demo|all|train] [--translator FILE ...]

Queries: night_right frames of the chosen split (validation 050-069 by default: recipes are chosen
on it; the shipped translator trained on 000-049), against all 100 frames of day_right (condition
change) and of day_left (condition + viewpoint change); correct when |query - reference| <= 2
frames. Variants: raw night, histogram-equalised night, non-local means (h=5, h=10), Gaussian blur,
non-local means followed by a highlight clip (180, 200),
the shipped translators and every ``--translator`` given, each with and without dual evaluation
(and with ``--csls K`` also with the hubness reduction ``Localizer.localize(csls_k=K)``, which
re-ranks the same query vectors, read back from a cache: its rows have no queries/s).
``--queries fold1`` / ``fold2`` score the validation blocks of the retrieval example's other folds
(000-019, 020-039) for translators trained with its ``--fold 1`` / ``--fold 2``; the shipped
translators trained on those frames, so their rows are left out there.
``--queries train`` queries night_right 000-049, the frames every fold-0 translator (the shipped
one included) trained on: a translator's training fit, to set against its validation score,
never a number to choose a recipe by.
``--queries untrained`` queries night_right 000-069, every frame outside the demo queries: 70
queries to choose what trains nothing by (a preprocessing, ``--csls``); the translators' rows are
left out, since they trained on 000-049.
Because a split of 20 queries moves Recall@1 by 0.05 a query, each row also shows a bootstrap 95 %
interval of its Recall@1 and its paired count against the best classical row of the same
references: queries it gets right that the best classical gets wrong (+) and the reverse (-),
and the reference that most of its misses retrieve at rank 1 (a hub, such as day frame 055 on the
validation split, which draws the misses of the classical rows and of the translators alike).
``--pca-dim 99`` fits a PCA-whitening on each side's 100 references (the Localizer fits one only on
more references than ``pca_dim``, so ``--pca-dim 4096`` is the same as none here).
Then faiss search time of 1000 queries against 7000 and 70000 references (4096-D; exact vs IVF vs
HNSW, with the approximate indexes' recall of the exact top-1), next to a numpy matmul search,
and the whole ``Localizer.localize`` call around the exact index without and with ``csls_k=3``.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from _common import SHARED, machine, median_time, peak_rss_mb, positives_of, table  # noqa: E402

from nightday.retrieve import Localizer, QueryBank, ReferenceIndex, recall_at_n  # noqa: E402
from nightday.translate import Translator  # noqa: E402
from nightday.vlad import DenseVLAD, DenseVLADConfig  # noqa: E402

GP = SHARED / "datasets" / "gardens_point"


FRAMES = {"validation": range(50, 70), "demo": range(70, 100), "all": range(0, 100),
          # the retrieval example's fold-0 training frames: a translator's training fit, not a score
          "train": range(0, 50),
          # the validation blocks of examples/train_gardens_point_retrieval.py --fold 1 / --fold 2
          "fold1": range(0, 20), "fold2": range(20, 40),
          # every frame but the demo queries: for choices that train nothing (classical rows, --csls)
          "untrained": range(0, 70)}
#: Splits holding frames the shipped translators trained on: their rows are left out there.
FOLD_SPLITS = {"fold1", "fold2", "untrained"}


def _minutes(path: Path) -> str:
    """Training minutes recorded in a translator checkpoint (0.1.0's record or the retrieval example's)."""
    from nightday.translate._checkpoint import read_metadata

    extra = read_metadata(path).get("extra", {})
    record = extra.get("training_record") or {}
    seconds = record.get("seconds")
    if seconds is None:
        return ""
    previous = (extra.get("train_config") or {}).get("init_generator")
    return f"{float(seconds) / 60:.1f}" + (" + init" if previous else "")


def retrieval(max_side: int | None, queries_split: str, translators: list[Path],
              pca_dim: int | None = None, csls: int = 0, online: bool = False) -> list[list[str]]:
    import tempfile

    from nightday.translate import PRETRAINED

    query_frames = list(FRAMES[queries_split])
    queries = [GP / "night_right" / f"Image{i:03d}.jpg" for i in query_frames]
    query_names = [f"night_right/{q.name}" for q in queries]
    encoder = DenseVLAD(DenseVLADConfig(max_side=max_side))
    named = [("GAN-only (gardens-point-gan)", PRETRAINED["gardens-point-gan"].path),
             ("shipped (gardens-point)", PRETRAINED["gardens-point"].path)]
    if queries_split in FOLD_SPLITS:
        # The shipped translators trained on night_right 000-049: scoring them on a fold's
        # validation block would score them on their own training frames.
        named = []
    named += [(str(p), p) for p in translators]
    preprocess: list[tuple[str, dict[str, object], str]] = [
        ("raw night", {}, ""),
        ("histogram-equalised night", {"equalize": "night"}, ""),
        ("non-local means h=5", {"denoise": "nlm", "denoise_strength": 5.0}, ""),
        ("non-local means h=10", {"denoise": "nlm", "denoise_strength": 10.0}, ""),
        ("Gaussian blur sigma=1", {"denoise": "gaussian", "denoise_strength": 1.0}, ""),
        ("non-local means h=5, highlights clipped at 180",
         {"denoise": "nlm", "denoise_strength": 5.0, "clip_highlights": 180}, ""),
        ("non-local means h=5, highlights clipped at 200",
         {"denoise": "nlm", "denoise_strength": 5.0, "clip_highlights": 200}, ""),
    ]
    for label, path in named:
        preprocess.append((f"translated: {label}", {"translator": Translator.from_checkpoint(path, device="cpu")},
                           _minutes(path)))
    rows: list[list[str]] = []
    for db in ("day_right", "day_left"):
        side_rows: list[list[str]] = []
        hits: list[np.ndarray] = []
        classical: list[bool] = []
        ref_frames = list(range(100))
        positives = positives_of(query_frames, ref_frames)
        refs = [GP / db / f"Image{i:03d}.jpg" for i in ref_frames]
        names = [f"{db}/{p.name}" for p in refs]
        encoder.pca = None  # each side fits its own whitening (with --pca-dim)
        index = Localizer(encoder, pca_dim=pca_dim, progress=False).build(refs, names=names)
        for label, options, minutes in preprocess:
            modes = [(0, False), *([(csls, False)] if csls else []), *([(csls, True)] if csls and online else [])]
            for dual, (csls_k, banked) in [(d, m) for d in (False, True) for m in modes]:
                if not csls_k:  # a plain row encodes all its views; its CSLS rows re-rank them, read back
                    cache = tempfile.TemporaryDirectory() if csls else None
                loc = Localizer(encoder, pca_dim=pca_dim, progress=False, **options)  # type: ignore[arg-type]
                loc.index = index
                start = time.perf_counter()
                cache_dir = cache.name if cache is not None else None
                if banked:  # online: one query a call, in frame order, hubness over the ones before it
                    bank = QueryBank()
                    results = [loc.localize([q], k=5, dual=dual, csls_k=csls_k, names=[n], cache_dir=cache_dir,
                                            csls_bank=bank)[0] for q, n in zip(queries, query_names)]
                else:
                    results = loc.localize(queries, k=5, dual=dual, csls_k=csls_k, names=query_names,
                                           cache_dir=cache_dir)
                seconds = time.perf_counter() - start
                ranked = np.array([[names.index(r) for r in res.references] for res in results])
                rec = recall_at_n(ranked, positives, ns=(1, 5))
                side_rows.append([db, label + (" + dual" if dual else "")
                                  + (f" + CSLS {csls_k}{' online' if banked else ''}" if csls_k else ""),
                                  f"{rec[1]:.2f}", f"{rec[5]:.2f}",
                                  "" if csls_k else f"{len(queries) / seconds:.2f}", minutes])
                hits.append(np.array([r[0] in pos for r, pos in zip(ranked, positives)]))
                side_rows[-1].append(_hub(ranked[:, 0], hits[-1], refs))
                classical.append("translator" not in options)
                print("  ".join(side_rows[-1]), file=sys.stderr, flush=True)
        best = max((i for i in range(len(hits)) if classical[i]), key=lambda i: int(hits[i].sum()))
        for row, hit in zip(side_rows, hits):
            low, high = bootstrap_interval(hit)
            row[3:3] = [f"{low:.2f}-{high:.2f}", f"+{int((hit & ~hits[best]).sum())} / -{int((~hit & hits[best]).sum())}"]
        rows += side_rows
    return rows


def _hub(top1: np.ndarray, hit: np.ndarray, refs: list[Path]) -> str:
    """The reference that most of a row's misses retrieve at rank 1, as ``"Image055 5/8"``
    (a hub: one reference that draws many queries); empty when every query is right."""
    misses = top1[~hit]
    if len(misses) == 0:
        return ""
    values, counts = np.unique(misses, return_counts=True)
    return f"{refs[int(values[counts.argmax()])].stem} {int(counts.max())}/{len(misses)}"


def bootstrap_interval(hits: np.ndarray, resamples: int = 10000, seed: int = 0) -> tuple[float, float]:
    """95 % percentile bootstrap interval of the mean of per-query hits (resampling the queries)."""
    rng = np.random.default_rng(seed)
    means = hits[rng.integers(0, len(hits), (resamples, len(hits)))].mean(axis=1)
    return float(np.quantile(means, 0.025)), float(np.quantile(means, 0.975))


class _GivenVectors:
    """An encoder that returns given vectors: image ``i`` holds its row number in two pixels."""

    def __init__(self, vectors: np.ndarray) -> None:
        self.vectors = vectors

    @staticmethod
    def images(count: int) -> list[np.ndarray]:
        out = []
        for i in range(count):
            image = np.zeros((2, 2, 3), np.uint8)
            image[:, :, 0], image[:, :, 1] = i // 256, i % 256
            out.append(image)
        return out

    def encode(self, image: np.ndarray) -> np.ndarray:
        return self.vectors[int(image[0, 0, 0]) * 256 + int(image[0, 0, 1])]

    def encode_many(self, images: list, workers: int | None = None, progress: bool | None = None) -> np.ndarray:
        return np.stack([self.encode(im) for im in images])


def search_speed() -> list[list[str]]:
    rng = np.random.default_rng(0)
    dim, nq = 4096, 1000
    centres = rng.standard_normal((500, dim)).astype(np.float32)
    rows = []
    for n in (7000, 70000):
        refs = centres[rng.integers(0, 500, n)] + 0.5 * rng.standard_normal((n, dim)).astype(np.float32)
        queries = refs[rng.integers(0, n, nq)] + 0.3 * rng.standard_normal((nq, dim)).astype(np.float32)
        names = [str(i) for i in range(n)]
        exact = ReferenceIndex(dim)
        exact.add(refs, names)
        exact.search(queries[:1], 1)
        t_exact = median_time(lambda e=exact, q=queries: e.search(q, 10), 3, 0)
        truth = exact.search(queries, 1).indices[:, 0]
        sq = (refs * refs).sum(1)
        t_numpy = median_time(lambda s=sq, q=queries, r=refs: np.argpartition(s[None] - 2 * q @ r.T, 10, axis=1), 3, 0)
        rows.append([str(n), "faiss IndexFlatL2 (exact)", f"{t_exact:.2f}", "", "1.00"])
        rows.append([str(n), "numpy matmul + argpartition (exact)", f"{t_numpy:.2f}", "", "1.00"])
        # the Localizer around the exact index (vectors given), without and with the hubness reduction
        localizer = Localizer(_GivenVectors(queries), pca_dim=None, progress=False)
        localizer.index = exact
        images = _GivenVectors.images(nq)
        for csls in (0, 3):
            t = median_time(lambda c=csls, loc=localizer, im=images: loc.localize(im, k=10, dual=False, csls_k=c),
                            3, 0)
            rows.append([str(n), f"Localizer.localize, exact{f' + CSLS {csls}' if csls else ''} "
                                 f"({t / t_exact:.1f}x the index search)", f"{t:.2f}", "",
                         "(re-ranked)" if csls else "1.00"])
        # online: one query a call, plain and each against a bank of 1000 earlier queries (fixed here);
        # 50 calls timed, given per 1000 queries
        bank = QueryBank(update=False)
        bank.add(queries)
        for banked in (None, bank):
            t_one = median_time(lambda loc=localizer, b=banked, im=images: [
                loc.localize([q], k=10, dual=False, csls_k=3 if b is not None else 0, csls_bank=b) for q in im[:50]],
                3, 0) * nq / 50
            rows.append([str(n), "Localizer.localize one query at a time"
                         + (f" + CSLS 3, {len(bank)}-query bank" if banked is not None else "")
                         + f" ({t_one / t_exact:.1f}x the index search)", f"{t_one:.2f}", "",
                         "(re-ranked)" if banked is not None else "1.00"])
        for kind in ("ivf", "hnsw"):
            index = ReferenceIndex(dim, kind=kind, nprobe=16)  # type: ignore[arg-type]
            index.add(refs, names)
            start = time.perf_counter()
            index.search(queries[:1], 1)
            build = time.perf_counter() - start
            t = median_time(lambda i=index, q=queries: i.search(q, 10), 3, 0)
            found = index.search(queries, 10).indices
            rec = recall_at_n(found, [[i] for i in truth], ns=(1, 10))
            rows.append([str(n), f"faiss {kind}", f"{t:.2f}", f"{build:.1f}", f"{rec[1]:.2f} (R@10 {rec[10]:.2f})"])
    return rows


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--max-side", type=int, default=640,
                        help="DenseVLAD's resize cap (640: the reference setting; Gardens Point night frames are 640x360)")
    parser.add_argument("--queries", choices=sorted(FRAMES), default="validation",
                        help="night_right frames queried: validation 050-069 (default; recipes are chosen on it), "
                             "demo 070-099, all, train 000-049 (the fold-0 training frames: a translator's training fit, "
                             "not a score), or the validation block of the example's --fold 1 (000-019) or "
                             "--fold 2 (020-039), or untrained 000-069 (to choose what trains nothing by), where the "
                             "shipped translators' rows are left out (they trained on those frames)")
    parser.add_argument("--translator", action="append", type=Path, default=[],
                        help="also evaluate this translator checkpoint (repeatable)")
    parser.add_argument("--pca-dim", type=int, default=0,
                        help="PCA-whitening fitted on each side's 100 references when below 100, e.g. 99 "
                             "(0: none, the validation setting and the Localizer's default here)")
    parser.add_argument("--csls", type=int, default=0, metavar="K",
                        help="also score every row with Localizer.localize(csls_k=K), the hubness reduction over the "
                             "split's queries (0: off)")
    parser.add_argument("--csls-online", action="store_true",
                        help="with --csls: also score every row online, the queries one at a time in frame order, "
                             "each re-ranked with a QueryBank of the ones before it (Localizer.localize(csls_bank=...))")
    parser.add_argument("--skip-search", action="store_true")
    parser.add_argument("--skip-retrieval", action="store_true")
    args = parser.parse_args()
    print(f"machine: {machine()}\n")
    if not args.skip_retrieval:
        print(f"queries: night_right frames {args.queries} ({FRAMES[args.queries].start:03d}-"
              f"{FRAMES[args.queries].stop - 1:03d}), references: all 100 frames, DenseVLAD max_side {args.max_side}, "
              f"PCA-whitening {args.pca_dim or 'none'}\n")
        print(table(retrieval(args.max_side, args.queries, args.translator, args.pca_dim or None, args.csls,
                              args.csls_online),
                    ["references", "variant", "R@1", "R@1 95% CI", "vs best classical", "R@5", "queries/s",
                     "training min", "misses' top-1"]))
        print("\nvs best classical: queries this row retrieves correctly at rank 1 and the best classical row "
              "(highest R@1 without a translator) does not (+), and the reverse (-).\n"
              "misses' top-1: the reference most of the row's wrong queries retrieve at rank 1, and how many "
              "of them do (a hub draws several).")
    if not args.skip_search:
        print("\nsearch: 1000 queries, k=10, 4096-D (synthetic clustered vectors)")
        print(table(search_speed(), ["references", "method", "search s", "build s", "recall@1 of exact top-1"]))
    print(f"\npeak memory (RSS): {peak_rss_mb():.0f} MiB")


if __name__ == "__main__":
    main()
