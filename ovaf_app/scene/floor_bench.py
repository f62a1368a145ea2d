"""Floor figures: `floor_points`, `floor_peak_rss_mb`, `floor_train_s`, `floor_mIoU`, and cost against points.

Synthetic floors of N = 1, 2, 4, 8 rooms (`OVAF_BENCH_FLOOR_ROOMS`, e.g. "1,2"; quick: 1, 2 at 12 frames a
room, 320 px, 50 training steps), test seed 100, each run through `ovaf batch`'s stages (ingest, train with labelling, eval) in
child processes with one torch thread, so every stage's time and peak RSS are its own. The keys are the
largest floor's; `floor_peak_rss_mb` is the largest peak of its ingest and label+train processes.
`floor_cost` lists every N, and `floor_cost.png` (beside the bench JSON) plots seconds and peak RSS per stage
against points.
"""
from __future__ import annotations

import os
import tempfile
from pathlib import Path

SEED = 100


def _plot(rows: list[dict], out: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    pts = [r["points"] / 1e6 for r in rows]
    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 4))
    for stage in ("ingest", "train", "eval"):
        a.plot(pts, [r["seconds"].get(stage, 0.0) for r in rows], "o-", label=stage if stage != "train" else "label + train")
        b.plot(pts, [r["stage_peak_rss_mb"].get(stage, 0.0) for r in rows], "o-", label=stage if stage != "train" else "label + train")
    for ax, yl in ((a, "seconds"), (b, "peak RSS (MB)")):
        ax.set_xlabel("floor points (millions)")
        ax.set_ylabel(yl)
        ax.grid(alpha=0.3)
        ax.legend()
        for r, x in zip(rows, pts):
            ax.annotate(f"{r['rooms']} rooms", (x, ax.get_ylim()[0]), fontsize=7, rotation=90, va="bottom")
    fig.suptitle("ovaf cost against scene size (synthetic floors, one torch thread)")
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def run(quick: bool = False) -> dict:
    from ..batch import BatchOptions, parse_source, process_source

    rooms = [int(x) for x in os.environ.get("OVAF_BENCH_FLOOR_ROOMS", "1,2" if quick else "1,2,4,8").split(",") if x]
    env = {"OVAF_SYNTHETIC_FRAMES": "12", "OVAF_SYNTHETIC_WIDTH": "320"} if quick else {}
    opts = BatchOptions(threads=1, env=env, keyframes=os.environ.get("OVAF_BENCH_FLOOR_KEYFRAMES") or None,
                        max_steps=50 if quick else None)
    rows = []
    with tempfile.TemporaryDirectory(prefix="ovaf-floor-bench-") as tmp:
        for n in rooms:
            r = process_source(parse_source(f"synthetic:floor:{SEED}:{n}"), tmp, vars(opts))
            if r["status"] != "ok":
                return {"floor_error": f"{n} rooms: {r['error']}"}
            rows.append({"rooms": n, "points": r.get("points"), "frames": r.get("frames"), "seconds": r["seconds"],
                         "stage_peak_rss_mb": r["stage_peak_rss_mb"], "train_s": r.get("train_s"),
                         "mIoU": r.get("mIoU"), "accuracy": r.get("accuracy"), "n_queries": r.get("n_queries")})
    big = rows[-1]
    out = {"floor_rooms": big["rooms"], "floor_points": big["points"], "floor_frames": big["frames"],
           "floor_peak_rss_mb": max(big["stage_peak_rss_mb"].get(s, 0.0) for s in ("ingest", "train")),
           "floor_train_s": big["train_s"], "floor_label_train_process_s": big["seconds"].get("train"),
           "floor_ingest_s": big["seconds"].get("ingest"), "floor_mIoU": big["mIoU"],
           "floor_accuracy": big["accuracy"], "floor_cost": rows}
    out_dir = Path(os.environ.get("OVAF_BENCH_OUT", "out"))
    try:
        out_dir.mkdir(parents=True, exist_ok=True)
        _plot(rows, out_dir / "floor_cost.png")
        out["floor_cost_plot"] = str(out_dir / "floor_cost.png")
    except OSError as exc:
        out["floor_cost_plot_error"] = str(exc)
    return out
