"""One self-contained HTML page reviewing a scene's answers (`demo --out OUT` -> OUT/report.html,
`eval SCENE --field F --report OUT.html`).

Contents: the scene's overview picture and facts; a summary table (one row per instruction: threshold, points,
regions, best region's score, part name and grasp target, and with ground truth IoU, precision, recall, hit/miss); per
instruction its picture, its similarity histogram with the threshold marked, its regions with their part names,
scores and targets, and the ground-truth metrics when known. Every image is inline (JPEG/PNG data URIs); no scripts, no
external resources. `hit` = the best region lies on the target part (eval's `correct`); `target` = its grasp
contact lies on an acceptable part (eval's `target_hit`).
"""
from __future__ import annotations

import base64
import html
import io
import time
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import OvafError
from ..io_utils import atomic_path
from ..io_checks import check_writable
from ..query.result import QueryResult
from ..scene.store import SceneStore

PICTURE_SIZE = (1280, 720)   # rendered like `render` (one renderer size per process)
INLINE_WIDTH = 960           # pictures are inlined at this width (JPEG)
JPEG_QUALITY = 85
HISTOGRAM_BINS = 128

_CSS = """
body{font-family:system-ui,-apple-system,'Segoe UI',sans-serif;margin:24px auto;max-width:1040px;color:#222;
background:#fafafa}h1{font-size:1.6em}h2{font-size:1.25em;margin-top:2em;border-top:1px solid #ddd;padding-top:1em}
table{border-collapse:collapse;margin:0.6em 0}td,th{border:1px solid #ccc;padding:3px 8px;text-align:left;
font-size:0.92em}th{background:#eee}td.num{text-align:right;font-variant-numeric:tabular-nums}
img{max-width:100%;height:auto;display:block;margin:0.5em 0;border:1px solid #ccc}
.hit{color:#137333;font-weight:600}.miss{color:#b3261e;font-weight:600}.note{color:#666;font-size:0.9em}
.row{display:flex;gap:16px;flex-wrap:wrap;align-items:flex-start}.row>div{flex:1 1 300px}
"""


def data_uri(img: np.ndarray, fmt: str = "jpeg", width: int | None = INLINE_WIDTH) -> str:
    """An RGB uint8 image as a data: URI (JPEG or PNG), scaled down to `width` pixels when wider."""
    import cv2

    img = np.ascontiguousarray(img[..., :3])
    if width and img.shape[1] > width:
        h = max(1, round(img.shape[0] * width / img.shape[1]))
        img = cv2.resize(img, (width, h), interpolation=cv2.INTER_AREA)
    ext, params = (".jpg", [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY]) if fmt == "jpeg" else (".png", [])
    ok, buf = cv2.imencode(ext, img[..., ::-1], params)
    if not ok:
        raise OvafError(f"could not encode a {fmt} image for the report")
    return f"data:image/{fmt};base64,{base64.b64encode(buf.tobytes()).decode('ascii')}"


def histogram_png(res: QueryResult, width: int = 520, height: int = 220) -> str:
    """The similarity histogram (log counts) with the threshold as a vertical line, as a PNG data URI."""
    import matplotlib

    matplotlib.use("Agg", force=False)
    from matplotlib.figure import Figure

    from ..query.threshold import histogram

    s = np.asarray(res.scores, np.float32)
    counts, edges = histogram(s, HISTOGRAM_BINS)
    fig = Figure(figsize=(width / 100, height / 100), dpi=100)
    ax = fig.add_subplot(111)
    centres = 0.5 * (edges[:-1] + edges[1:])
    above = centres >= res.threshold
    w = float(edges[1] - edges[0]) if len(edges) > 1 else 0.01
    ax.bar(centres[~above], counts[~above], width=w, color="#8a8f98", log=True)
    ax.bar(centres[above], counts[above], width=w, color="#ff5a00", log=True)
    if np.isfinite(res.threshold):
        ax.axvline(res.threshold, color="#b3261e", lw=1.5, ls="--", label=f"threshold {res.threshold:.3f} ({res.mode})")
        ax.legend(loc="upper left", fontsize=8, frameon=False)
    ax.set_xlabel("similarity", fontsize=8)
    ax.set_ylabel("points", fontsize=8)
    ax.tick_params(labelsize=7)
    fig.tight_layout(pad=0.4)
    buf = io.BytesIO()
    fig.savefig(buf, format="png")
    return f"data:image/png;base64,{base64.b64encode(buf.getvalue()).decode('ascii')}"


def render_pictures(store: SceneStore, results: list[QueryResult]) -> tuple[np.ndarray | None, list, str | None]:
    """(overview, one picture per result, why not) rendered headlessly; (None, [None...], reason) without EGL."""
    from .offscreen import render_image

    w, h = PICTURE_SIZE
    try:
        overview = render_image(store, None, w, h, view="auto")[0]
        return overview, [render_image(store, r, w, h, view="auto", targets="gripper", layout="inset")[0]
                          for r in results], None
    except OvafError as exc:
        return None, [None] * len(results), str(exc)


def _e(x: Any) -> str:
    return html.escape(str(x), quote=True)


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * float(x):.1f}"


def _hit(ok: bool | None) -> str:
    if ok is None:
        return "–"
    return '<span class="hit">hit</span>' if ok else '<span class="miss">miss</span>'


def build_html(store: SceneStore, results: list[QueryResult], truth: list[dict | None] | None = None,
               pictures: list[np.ndarray | None] | None = None, overview: np.ndarray | None = None,
               summary: dict | None = None, title: str | None = None, note: str | None = None) -> str:
    """The page's HTML. truth[i]: eval's per-query entry for results[i] (None: no ground truth);
    summary: eval's scene-level metrics (mIoU etc.)."""
    truth = truth or [None] * len(results)
    pictures = pictures or [None] * len(results)
    cloud = store.cloud()
    title = title or f"ovaf report: {store.name}"
    out = ["<!DOCTYPE html>", '<html lang="en"><head><meta charset="utf-8">',
           '<meta name="viewport" content="width=device-width, initial-scale=1">',
           f"<title>{_e(title)}</title><style>{_CSS}</style></head><body>", f"<h1>{_e(title)}</h1>",
           f'<p class="note">scene <b>{_e(store.name)}</b> ({_e(store.path)}), {len(cloud):,} points, voxel '
           f'{store.voxel * 100:.1f} cm, {len(store.frame_records)} frames; {len(results)} instructions; written '
           f'{time.strftime("%Y-%m-%d %H:%M UTC", time.gmtime())}</p>']
    if note:
        out.append(f'<p class="note">{_e(note)}</p>')
    out.append("<h2>Scene</h2>")
    if overview is not None:
        out.append(f'<img id="overview" alt="overview of {_e(store.name)}" src="{data_uri(overview)}">')
    if summary:
        out.append("<table><tr><th>mIoU</th><th>mPrec</th><th>mRec</th><th>accuracy</th><th>targets on part</th>"
                   "<th>queries</th></tr><tr>" + "".join(
                       f'<td class="num">{v}</td>' for v in (
                           f"{summary.get('mIoU', 0):.1f}", f"{summary.get('mPrec', 0):.1f}",
                           f"{summary.get('mRec', 0):.1f}", f"{summary.get('accuracy', 0):.2f}",
                           f"{summary.get('target_accuracy', 0):.2f}", summary.get("n_queries", 0))) + "</tr></table>")
    gt = any(t is not None for t in truth)
    out.append("<h2>Summary</h2><table><tr><th>#</th><th>instruction</th><th>threshold</th><th>points</th>"
               "<th>regions</th><th>best score mass</th><th>best part</th><th>best target</th>"
               + ("<th>IoU</th><th>precision</th><th>recall</th><th>region</th><th>target</th>" if gt else "") + "</tr>")
    for i, (res, t) in enumerate(zip(results, truth)):
        best = res.regions[0] if res.regions else None
        tg = best.target if best is not None else None
        row = [f'<td class="num">{i + 1}</td>', f'<td><a href="#q{i + 1}">{_e(res.query)}</a></td>',
               f'<td class="num">{res.threshold:.3f} ({_e(res.mode)})</td>', f'<td class="num">{len(res.selected)}</td>',
               f'<td class="num">{len(res.regions)}</td>',
               f'<td class="num">{best.score:.3f}</td>' if best is not None else "<td>–</td>",
               f'<td class="part">{_e(best.part or "?")}</td>' if best is not None else "<td>–</td>",
               f"<td>{_e(tg.affordance or '?')} ({_e(tg.scenefun3d_label)})</td>" if tg is not None else "<td>–</td>"]
        if gt:
            row += ([f'<td class="num">{_pct(t["iou"])}</td>', f'<td class="num">{_pct(t["precision"])}</td>',
                     f'<td class="num">{_pct(t["recall"])}</td>', f"<td>{_hit(t['correct'])}</td>",
                     f"<td>{_hit(t.get('target_hit'))}</td>"] if t is not None else ["<td>–</td>"] * 5)
        out.append("<tr>" + "".join(row) + "</tr>")
    out.append("</table>")
    for i, (res, t, pic) in enumerate(zip(results, truth, pictures)):
        out.append(f'<h2 id="q{i + 1}">{i + 1}. {_e(res.query)}</h2>')
        if pic is not None:
            out.append(f'<img class="answer" alt="answer to {_e(res.query)}" src="{data_uri(pic)}">')
        out.append('<div class="row"><div>')
        out.append(f'<img class="histogram" alt="similarity histogram" src="{histogram_png(res)}">')
        out.append(f'<p class="note">threshold {res.threshold:.4f} ({_e(res.mode)}), {len(res.selected)} of '
                   f'{len(res.scores):,} points selected; {res.timing_ms.get("total", 0):.1f} ms</p>')
        if t is not None:
            dist = t.get("target_distance")
            out.append(f"<p>IoU <b>{_pct(t['iou'])}</b>, precision {_pct(t['precision'])}, recall "
                       f"{_pct(t['recall'])}; best region {_hit(t['correct'])}; grasp target {_hit(t.get('target_hit'))}"
                       + (f" ({100 * dist:.1f} cm from the part)" if dist is not None else "") + "</p>")
        out.append("</div><div><table><tr><th>rank</th><th>part</th><th>points</th><th>score mass</th><th>target</th>"
                   "<th>contact (m)</th><th>width</th></tr>")
        for rank, reg in enumerate(res.regions):
            g = reg.target
            cells = [f'<td class="num">{rank + 1}</td>', f'<td class="part">{_e(reg.part or "?")}</td>',
                     f'<td class="num">{len(reg.point_indices)}</td>',
                     f'<td class="num">{reg.score:.3f}</td>']
            if g is not None:
                p = g.position
                cells += [f"<td>{_e(g.affordance or '?')}</td>",
                          f'<td class="num">{p[0]:.3f}, {p[1]:.3f}, {p[2]:.3f}</td>',
                          f'<td class="num">{100 * g.width:.1f} cm</td>']
            else:
                cells += ["<td>–</td>"] * 3
            out.append("<tr>" + "".join(cells) + "</tr>")
        if not res.regions:
            out.append('<tr><td colspan="7">no region</td></tr>')
        out.append("</table></div></div>")
    out.append("</body></html>")
    return "\n".join(out)


def write_report(path: str | Path, store: SceneStore, results: list[QueryResult], truth: list[dict | None] | None = None,
                 summary: dict | None = None, pictures: list[np.ndarray | None] | None = None,
                 overview: np.ndarray | None = None, render: bool = True, force: bool = False,
                 title: str | None = None) -> Path:
    """Write the report page atomically; renders the pictures that are not given (unless render=False)."""
    path = check_writable(path, force)
    note = None
    if render and (pictures is None or overview is None):
        ov, pics, why = render_pictures(store, results)
        overview = overview if overview is not None else ov
        pictures = pictures if pictures is not None else pics
        if why:
            note = f"pictures unavailable: {why}"
    page = build_html(store, results, truth, pictures, overview, summary, title, note)
    with atomic_path(path) as tmp:
        tmp.write_text(page, encoding="utf-8")
    return path
