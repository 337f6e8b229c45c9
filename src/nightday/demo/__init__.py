"""``nightday demo``: the whole pipeline on the shipped Gardens Point subset.

Night queries (``night_right`` frames 070-099) are localized against day references
(``day_right`` 050-099) with DenseVLAD on: the raw night images, histogram-equalised
ones, non-local-means-denoised ones, the same with highlights clipped at 200 (the best
classical preprocessing on the validation frames), translations by
the shipped retrieval-aware translator (``Translator.pretrained("gardens-point")``,
trained on frames 000-049 and chosen on 050-069, so it never saw these queries), the same
with dual evaluation, and the GAN-only translator of 0.1.0 for comparison. A retrieval is
correct when the reference frame is within 2 of the query frame. Every number is measured
in the run; an HTML report shows the queries, translations and retrievals.

Example:
    >>> from nightday.demo import demo_data_dir
    >>> data = demo_data_dir()
    >>> len(list((data / "night_right").glob("*.jpg"))), len(list((data / "day_right").glob("*.jpg")))
    (30, 50)

    :func:`run_demo` runs the whole comparison (``nightday demo`` on the command line).
"""

from __future__ import annotations

import base64
import html
import io
import json
import logging
import os
import tempfile
import time
from dataclasses import dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

__all__ = ["run_demo", "DemoReport", "VariantResult", "demo_data_dir", "TOLERANCE", "CSLS_K"]

logger = logging.getLogger(__name__)

#: A retrieval is correct when |query frame - reference frame| <= TOLERANCE.
TOLERANCE = 2
#: The hubness reduction of rows (h) and (i): ``Localizer.localize(csls_k=CSLS_K)``.
CSLS_K = 3


def demo_data_dir() -> Path:
    """The folder of the shipped demo images and translator.

    Example:
        >>> sorted(p.name for p in demo_data_dir().iterdir() if p.is_dir())
        ['day_right', 'night_right']
    """
    with resources.as_file(resources.files("nightday.demo").joinpath("data")) as path:
        return Path(path)


def _frame(path: Path) -> int:
    return int(path.stem.replace("Image", ""))


@dataclass
class VariantResult:
    """Recall of one query variant, with its per-query top references.

    Example:
        >>> v = VariantResult("raw", {1: 0.5, 5: 1.0}, seconds=0.1, top=[["day_right/a.jpg"]], correct=[False])
        >>> v.recall[1], v.correct
        (0.5, [False])
    """

    name: str
    recall: dict[int, float]
    seconds: float
    top: list[list[str]] = field(default_factory=list)
    correct: list[bool] = field(default_factory=list)


@dataclass
class DemoReport:
    """What ``nightday demo`` measured.

    Example:
        >>> report = DemoReport(["night_right/q.jpg"], ["day_right/r.jpg"],
        ...                     [VariantResult("(a) raw", {1: 1.0, 5: 1.0}, 0.25)], seconds=1.0)
        >>> report.to_dict()["variants"]
        [{'name': '(a) raw', 'recall@1': 1.0, 'recall@5': 1.0, 'seconds': 0.25}]
    """

    queries: list[str]
    references: list[str]
    variants: list[VariantResult]
    seconds: float
    out_dir: Path | None = None
    translator: str = ""

    def table(self) -> str:
        """A plain-text table like the paper's (Recall@1 / Recall@5).

        Example:
            >>> report = DemoReport([], [], [VariantResult("(a) raw", {1: 0.6, 5: 0.93}, 0.5)], seconds=1.0)
            >>> print(report.table().splitlines()[-1])
            (a) raw                                              0.60   0.93       0.5
        """
        width = max([50, *(len(v.name) for v in self.variants)])
        lines = [f"{'variant':<{width}} {'R@1':>6} {'R@5':>6} {'time [s]':>9}", "-" * (width + 24)]
        for v in self.variants:
            lines.append(f"{v.name:<{width}} {v.recall[1]:>6.2f} {v.recall[5]:>6.2f} {v.seconds:>9.1f}")
        return "\n".join(lines)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready summary.

        Example:
            >>> import json
            >>> report = DemoReport(["q.jpg"], ["r.jpg", "s.jpg"], [], seconds=2.04, translator="gardens-point")
            >>> summary = json.loads(json.dumps(report.to_dict()))
            >>> summary["queries"], summary["references"], summary["tolerance_frames"], summary["seconds"]
            (1, 2, 2, 2.0)
        """
        return {"queries": len(self.queries), "references": len(self.references), "tolerance_frames": TOLERANCE,
                "translator": self.translator, "seconds": round(self.seconds, 1),
                "variants": [{"name": v.name, "recall@1": v.recall[1], "recall@5": v.recall[5],
                              "seconds": round(v.seconds, 2)} for v in self.variants]}


def _thumb(image: Any, width: int = 160) -> str:
    from PIL import Image

    from nightday.io import read_rgb

    img = Image.fromarray(read_rgb(image))
    img = img.resize((width, max(1, round(img.height * width / img.width))), Image.Resampling.BILINEAR)
    buf = io.BytesIO()
    img.save(buf, format="JPEG", quality=80)
    return "data:image/jpeg;base64," + base64.b64encode(buf.getvalue()).decode()


def run_demo(out_dir: str | os.PathLike[str] | None = None, quick: bool = False, workers: int | None = None,
             progress: bool | None = None, checkpoint: str | os.PathLike[str] | None = None) -> DemoReport:
    """Run the demo and (optionally) write ``report.html`` and ``results.json`` to ``out_dir``.

    Args:
        out_dir: where to write the report (``None``: no files).
        quick: use 8 queries and 25 references (for CI).
        workers: encoding threads (default: all cores).
        progress: progress bars (default: on a terminal).
        checkpoint: another translator to evaluate (any ``Translator.from_checkpoint`` input;
            default: ``Translator.pretrained("gardens-point")``).

    Returns:
        The :class:`DemoReport`.

    Raises:
        OutputError: ``out_dir`` cannot be a folder to write in (checked before the demo runs).

    Example:
        >>> report = run_demo(quick=True, progress=False)  # about 15 s on 2 cores
        >>> len(report.queries), len(report.variants), report.translator
        (8, 9, 'gardens-point')
        >>> report.variants[0].name, 0 <= report.variants[0].recall[1] <= report.variants[0].recall[5] <= 1
        ('(a) DenseVLAD, raw night images', True)
    """
    from nightday._checks import check_workers
    from nightday.io import check_output
    from nightday.retrieve import Localizer, equalize_histogram, recall_at_n
    from nightday.translate import Translator
    from nightday.vlad import DenseVLAD, DenseVLADConfig

    check_workers(workers)  # before the output check makes out_dir
    if out_dir is not None:
        check_output(out_dir, file=False)
    start = time.perf_counter()
    data = demo_data_dir()
    queries = sorted((data / "night_right").glob("*.jpg"))
    references = sorted((data / "day_right").glob("*.jpg"))
    if quick:
        queries = queries[::3][:8]
        references = [r for r in references if any(abs(_frame(r) - _frame(q)) <= 6 for q in queries)]
    ref_names = [f"day_right/{p.name}" for p in references]
    query_names = [f"night_right/{p.name}" for p in queries]
    positives = [[j for j, r in enumerate(references) if abs(_frame(r) - _frame(q)) <= TOLERANCE] for q in queries]

    # The images are already 480x270. No PCA: a whitening fitted on a few dozen
    # references hurts (measured on this subset: Recall@1 0.60 without, 0.40 with).
    encoder = DenseVLAD(DenseVLADConfig(max_side=None))
    base = Localizer(encoder, pca_dim=None, workers=workers, progress=progress)
    t0 = time.perf_counter()
    index = base.build(references, names=ref_names)
    logger.info("encoded %d references in %.1f s", len(references), time.perf_counter() - t0)
    if checkpoint is not None:
        translator, translator_name = Translator.from_checkpoint(checkpoint, device="cpu"), Path(checkpoint).name
    else:
        translator, translator_name = Translator.pretrained("gardens-point", device="cpu"), "gardens-point"
    gan = Translator.pretrained("gardens-point-gan", device="cpu")

    def make(**options: Any) -> Localizer:
        return Localizer(encoder, pca_dim=None, workers=workers, progress=progress, **options)

    clipped = make(denoise="nlm", clip_highlights=200)
    translated = make(translator=translator)
    variants = [
        ("(a) DenseVLAD, raw night images", make(), False, 0),
        ("(b) DenseVLAD, histogram-equalised night", make(equalize="night"), False, 0),
        ("(c) DenseVLAD, non-local-means denoised night", make(denoise="nlm"), False, 0),
        # the best classical row on the validation frames 050-069 (bench_gardens_point.py)
        ("(d) DenseVLAD, NLM + highlights clipped at 200", clipped, False, 0),
        (f"(e) translated ({translator_name})", translated, False, 0),
        (f"(f) translated ({translator_name}) + dual", translated, True, 0),
        ("(g) GAN-only translator of 0.1.0", make(translator=gan), False, 0),
        # hubness reduction over the 30 queries, re-ranking the vectors of (d) and (e) read back from the cache;
        # CSLS_K was chosen on night_right 000-069 (bench_gardens_point.py --queries untrained --csls 3)
        (f"(h) NLM + clip 200 + hubness reduction (CSLS {CSLS_K})", clipped, False, CSLS_K),
        (f"(i) translated ({translator_name}) + hubness reduction (CSLS {CSLS_K})", translated, False, CSLS_K),
    ]
    results: list[VariantResult] = []
    with tempfile.TemporaryDirectory(prefix="nightday-demo-queries-") as cache:
        for name, localizer, dual, csls_k in variants:
            localizer.index = index
            t0 = time.perf_counter()
            found = localizer.localize(queries, k=5, dual=dual, names=query_names, cache_dir=cache,
                                       csls_k=csls_k)
            seconds = time.perf_counter() - t0
            ranked = np.array([[ref_names.index(r) for r in res.references] for res in found])
            recall = recall_at_n(ranked, positives, ns=(1, 5))
            correct = [int(row[0]) in set(pos) for row, pos in zip(ranked, positives)]
            results.append(VariantResult(name, recall, seconds, [res.references for res in found], correct))
    report = DemoReport(query_names, ref_names, results, time.perf_counter() - start, None,
                        translator=translator_name)
    if out_dir is not None:
        out = Path(out_dir)
        out.mkdir(parents=True, exist_ok=True)
        (out / "results.json").write_text(json.dumps(report.to_dict(), indent=2))
        _write_html(out / "report.html", report, queries, references, translator, equalize_histogram)
        report.out_dir = out
    return report


def _write_html(path: Path, report: DemoReport, queries: list[Path], references: list[Path], translator: Any,
                equalize: Any) -> None:
    from nightday.io import read_rgb

    by_name = {f"day_right/{p.name}": p for p in references}
    rows = []
    for qi, query in enumerate(queries):
        rgb = read_rgb(query)
        cells = [f"<td><img src='{_thumb(rgb)}'><br>{html.escape(report.queries[qi])}</td>",
                 f"<td><img src='{_thumb(equalize(rgb))}'><br>equalised</td>",
                 f"<td><img src='{_thumb(translator.translate(rgb))}'><br>translated</td>"]
        for v in report.variants:
            top = v.top[qi][0]
            colour = "#2a2" if v.correct[qi] else "#c22"
            cells.append(f"<td style='border:3px solid {colour}'><img src='{_thumb(by_name[top])}'><br>"
                         f"{html.escape(v.name[:3])} {html.escape(top)}</td>")
        rows.append("<tr>" + "".join(cells) + "</tr>")
    table = "".join(
        f"<tr><td>{html.escape(v.name)}</td><td>{v.recall[1]:.2f}</td><td>{v.recall[5]:.2f}</td></tr>"
        for v in report.variants)
    header = "".join(f"<th>top-1 {html.escape(v.name[:3])}</th>" for v in report.variants)
    path.write_text(f"""<!doctype html><html><head><meta charset="utf-8"><title>nightday demo</title>
<style>body{{font-family:sans-serif;margin:2em}} td{{text-align:center;font-size:11px;padding:3px}}
table.r td{{font-size:14px;padding:4px 12px}}</style></head><body>
<h1>nightday demo: night-to-day retrieval on Gardens Point</h1>
<p>{len(report.queries)} night queries against {len(report.references)} day references; correct when the
retrieved frame is within {TOLERANCE} frames. Translator: {html.escape(report.translator)}
(trained on frames 000-049, chosen on 050-069; the queries are 070-099). Measured in this run
({report.seconds:.0f} s).</p>
<table class="r"><tr><th>variant</th><th>Recall@1</th><th>Recall@5</th></tr>{table}</table>
<h2>Queries</h2><table><tr><th>night query</th><th>equalised</th><th>translated</th>{header}</tr>
{''.join(rows)}</table></body></html>""", encoding="utf-8")
