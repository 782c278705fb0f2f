"""``write_report``: a run folder's evaluations -> ``index.html`` + PNG figures.

The page is self-contained (every figure embedded as a base64 data URI, no scripts, no
network); the same PNGs are written beside it for use elsewhere.
"""

from __future__ import annotations

import base64
import re
from html import escape
from pathlib import Path

from activegeo import __version__
from activegeo.data.dataset import GeoDataset
from activegeo.geometry.viewpoints import ViewpointGrid
from activegeo.report import figures
from activegeo.report.gallery import FAIL_IOU, draw_strip, join_episodes, select
from activegeo.report.results import Evaluation, gallery_source, group_key, load_evaluations
from activegeo.utils.io import atomic_write_text, read_json

# every PNG name write_report makes
STALE_PATTERNS = ("accuracy-vs-views-*.png", "iou-per-step-*.png", "views-*.png", "improved-ep*.png",
                  "failed-ep*.png")
CSS = """
body { font-family: system-ui, sans-serif; margin: 24px auto; max-width: 1320px; color: #222; }
h1 { margin-bottom: 4px; } h2 { border-bottom: 1px solid #ccc; padding-bottom: 3px; margin-top: 32px; }
.meta { color: #555; font-size: 14px; line-height: 1.5; }
table { border-collapse: collapse; font-size: 14px; }
th, td { padding: 4px 10px; border-bottom: 1px solid #e4e4e4; text-align: right; }
th.name, td.name, td.src { text-align: left; } td.src { color: #777; font-size: 12px; }
tr.group th { text-align: left; background: #f0f3f7; }
tr.oracle td { color: #777; font-style: italic; }
.figs { display: flex; flex-wrap: wrap; gap: 12px; }
figure { margin: 0 0 10px 0; } figcaption { font-size: 13px; color: #555; max-width: 1100px; }
img { max-width: 100%; border: 1px solid #eee; }
"""


def _safe(name: str) -> str:
    """A file-name-safe form of an evaluation or group name."""
    return re.sub(r"[^A-Za-z0-9_-]+", "", name.replace("+", "")) or "x"


def _data_root(run_dir: Path, evals: list[Evaluation]) -> Path | None:
    """RUN_DIR/data, else the data folder the first evaluation names (if it exists)."""
    if (run_dir / "data").is_dir():
        return run_dir / "data"
    for e in evals:
        data = e.metrics.get("config", {}).get("data")
        if data and Path(data).is_dir():
            return Path(data)
    return None


def _img(path: Path, alt: str) -> str:
    data = base64.b64encode(path.read_bytes()).decode("ascii")
    return f'<img src="data:image/png;base64,{data}" alt="{escape(alt)}" data-file="{escape(path.name)}">'


def _figure(path: Path, caption: str) -> str:
    return f"<figure>{_img(path, path.stem)}<figcaption>{caption}</figcaption></figure>"


def _num(x, digits: int = 3) -> str:
    return "—" if x is None else f"{float(x):.{digits}f}"


def metrics_table(evals: list[Evaluation]) -> str:
    """HTML table: a header row per split/prompt group, then one row per evaluation; the
    best non-oracle mIoU of a group in bold."""
    rows = ["<table><tr><th class='name'>policy</th><th>mIoU ± se</th><th>Acc@.25</th>"
            "<th>Acc@.50</th><th>Avg. Views</th><th>flown (°)</th><th>episodes</th><th class='name'>source</th></tr>"]
    groups = sorted({e.group for e in evals}, key=group_key)
    for g in groups:
        members = [e for e in evals if e.group == g]
        methods = {e.metrics["miou"] for e in members if e.kind != "oracle"}
        best = max(methods) if len(methods) > 1 else None  # nothing to single out in a tie of all
        rows.append(f"<tr class='group'><th colspan='8'>{escape(figures.group_name(g))}</th></tr>")
        for e in members:
            m = e.metrics
            miou = f"{_num(m['miou'])} ± {_num(m.get('miou_se'))}"
            if e.kind != "oracle" and m["miou"] == best:
                miou = f"<b>{miou}</b>"
            told = "GT" in e.label or "ground truth" in e.label
            name = e.label + (" (uses ground truth)" if e.kind == "oracle" and not told else "")
            rows.append(
                f"<tr class='eval {e.kind}' data-eval='{escape(e.name)}'><td class='name'>{escape(name)}</td>"
                f"<td>{miou}</td><td>{_num(m['acc25'])}</td><td>{_num(m['acc50'])}</td>"
                f"<td>{float(m['avg_views']):.2f}</td><td>{_num(m.get('avg_flown_deg'), 0)}</td>"
                f"<td>{int(m['episodes'])}</td>"
                f"<td class='src'>eval/{escape(e.name)}/metrics.json</td></tr>")
    rows.append("</table>")
    return "\n".join(rows)


def _header(run_dir: Path, data_root: Path | None, evals: list[Evaluation]) -> str:
    manifest = read_json(data_root / "manifest.json") if data_root and (data_root / "manifest.json").is_file() else None
    if manifest is None:
        dataset = f"dataset at {escape(str(data_root))} (no manifest)" if data_root else "dataset not found"
    elif manifest.get("generator"):
        gen = manifest["generator"]
        dataset = (f"SynthGeo preset <b>{escape(str(gen.get('preset')))}</b> (seed {escape(str(gen.get('seed')))}) "
                   f"at {escape(str(data_root))}")
    else:
        dataset = f"real data at {escape(str(data_root))}"
    per_split: dict[str, int] = {}
    for e in evals:
        per_split[e.split] = max(per_split.get(e.split, 0), int(e.metrics["episodes"]))
    episodes = ", ".join(f"{escape(s)}: {n} episodes" for s, n in per_split.items())
    return (f"<p class='meta'>Run folder <code>{escape(str(run_dir))}</code> · {dataset}<br>"
            f"{len(evals)} evaluations ({episodes}); every number is read from "
            f"<code>eval/&lt;name&gt;/metrics.json</code> and <code>episodes.jsonl</code>, written by "
            f"<code>activegeo eval</code> (at most 7 observations, SPEC §10). Avg. Views counts the "
            f"initial view. The oracle chooses with the ground truth: a reference, not a method. "
            f"ActiveGeo {escape(__version__)}.</p>")


def _histograms(evals: list[Evaluation], grid: ViewpointGrid | None, out: Path) -> str:
    shown = [e for e in evals if e.kind in ("learned", "oracle") and e.metrics.get("view_histograms")]
    if not shown:
        return "<p>No learned or oracle policy took a second view.</p>"
    parts = []
    for e in shown:
        m = len(next(iter(e.metrics["view_histograms"].values())))
        g = grid if grid is not None and grid.num_views == m else None
        if g is None and m == ViewpointGrid().num_views:
            g = ViewpointGrid()
        if g is None:
            parts.append(f"<p>{escape(e.label)}: {m} viewpoints do not fit a known ring layout.</p>")
            continue
        path = figures.view_histogram_figure(e, g, out / f"views-{_safe(e.name)}.png")
        parts.append(_figure(path, f"{escape(e.label)} ({escape(figures.group_name(e.group))})"))
    return "<div class='figs'>" + "\n".join(parts) + "</div>"


def _gallery(source: Evaluation | None, ds: GeoDataset | None, out: Path, max_gallery: int) -> str:
    if source is None:
        return "<p>No learned or oracle policy was evaluated, so there is no gallery.</p>"
    if ds is None:
        return "<p>The dataset was not found, so there is no gallery.</p>"
    improved, failed = select(join_episodes(source, ds), max_gallery)
    html = [f"<p>Episodes of <b>{escape(source.label)}</b> ({escape(figures.group_name(source.group))}). "
            "Satellite: ground truth green (dashed), the box after step s coloured and numbered s; the prompt "
            "(cyan: point +, box dashed) on the initial view; views framed in their step's colour.</p>"]
    for title, items, tag in (("Most improved (final − first IoU)", improved, "improved"),
                              (f"Failed (final IoU &lt; {FAIL_IOU})", failed, "failed")):
        html.append(f"<h3>{title}</h3>")
        if not items:
            html.append("<p>None.</p>")
        for item in items:
            path = draw_strip(item, ds, source.prompt, out / f"{tag}-ep{item.episode.episode}.png")
            html.append(_figure(path, f"episode {item.episode.episode}: IoU {item.row['ious'][0]:.3f} → "
                                      f"{item.row['ious'][-1]:.3f} in {len(item.row['views'])} views"))
    return "\n".join(html)


def write_report(run_dir: Path, out: Path | None = None, max_gallery: int = 6) -> Path:
    """Write ``index.html`` and its PNGs to ``out`` (default ``RUN_DIR/report``) -> index path.

    A missing or empty ``RUN_DIR/eval`` raises UserError naming it.
    """
    run_dir = Path(run_dir)
    evals = load_evaluations(run_dir)
    out = Path(out) if out is not None else run_dir / "report"
    out.mkdir(parents=True, exist_ok=True)
    data_root = _data_root(run_dir, evals)
    source = gallery_source(evals)
    # one split is opened: the gallery's (its manifest also gives the viewpoint grid)
    ds = GeoDataset(data_root, (source or evals[0]).split) if data_root is not None else None

    accuracy = []
    for split in dict.fromkeys(e.split for e in evals):
        path = figures.accuracy_vs_views([e for e in evals if e.split == split],
                                         out / f"accuracy-vs-views-{_safe(split)}.png")
        accuracy.append(_figure(path, escape(split)))
    steps = []
    for g in sorted({e.group for e in evals}, key=group_key):
        path = figures.iou_per_step_figure([e for e in evals if e.group == g],
                                           out / f"iou-per-step-{_safe(g[0])}-{_safe(g[1])}.png")
        steps.append(_figure(path, escape(figures.group_name(g))))

    body = [
        "<h1>ActiveGeo report</h1>", _header(run_dir, data_root, evals),
        "<h2>1. Metrics</h2>", metrics_table(evals),
        "<h2>2. Accuracy vs views</h2>",
        "<p class='meta'>One point per evaluation, one figure per split; GRPO runs of one prompt setting "
        "(λ = view cost) are joined in order of λ. Marker: o baseline, ▲ learned, ★ oracle.</p>",
        *accuracy,
        "<h2>3. Where the policies look (steps 2 and 3)</h2>",
        "<p class='meta'>Viewpoint grid seen from above: ring r at radius r (ring 1, the highest "
        "elevation, innermost), north up, azimuth clockwise; marker area and colour = share of the episodes that took that "
        "step; the three most chosen views are labelled id: share.</p>",
        _histograms(evals, ds.grid if ds is not None else None, out),
        "<h2>4. IoU per step</h2>",
        "<p class='meta'>mIoU after each observation over the episodes still running at that step.</p>",
        "<div class='figs'>" + "\n".join(steps) + "</div>",
        "<h2>5. Gallery</h2>", _gallery(source, ds, out, max_gallery),
    ]
    page = ("<!DOCTYPE html>\n<html lang='en'><head><meta charset='utf-8'><title>ActiveGeo report</title>"
            f"<style>{CSS}</style></head><body>\n" + "\n".join(body) + "\n</body></html>\n")
    index = out / "index.html"
    atomic_write_text(index, page)
    _remove_stale(out, set(re.findall(r'data-file="([^"]+)"', page)))
    return index


def _remove_stale(out: Path, keep: set[str]) -> None:
    """Delete report PNGs of an earlier run that this page no longer shows (only names this
    module writes, so other files in ``--out`` are left alone)."""
    for pattern in STALE_PATTERNS:
        for path in out.glob(pattern):
            if path.name not in keep:
                path.unlink()
