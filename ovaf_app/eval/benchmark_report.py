"""The benchmark's report: the Markdown tables (scenes, test seeds, AP), the plots and the lead over the fusion
baseline, from the report dict `run_benchmark` builds (eval/benchmark.py)."""
from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from ..io_utils import atomic_path
from .benchmark import FUSION_GAPS, METHOD_NAMES


def layout_seed_table(report: dict[str, Any]) -> list[str]:
    """Markdown lines of the test-seed section (empty when no scene has one)."""
    rows = [s for s in report["scenes"] if s.get("test_seeds")]
    if not rows:
        return []
    lines = ["## Test layout seeds (never tuned on)", "",
             "Mean ± std over layouts the method was never tuned on (the table above is dev layout seed 0). "
             "Lead: full field minus the 2D-to-3D fusion baseline as published, per layout.", "",
             "| scene | seeds | full mIoU | full Acc. | full Grasp | no part cut mIoU | weak regions kept mIoU | "
             "fusion (as published) mIoU | fusion Acc. | lead (mIoU) |", "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|"]

    def cell(summ: dict, key: str, fmt: str) -> str:
        return (f"{summ[key + '_mean']:{fmt}} ± {summ[key + '_std']:{fmt}}" if key + "_mean" in summ else "-")

    for s in rows:
        t = s["test_seeds"]
        full, fus = t["summary"].get("full", {}), t["summary"].get("fusion_no_segment_prior", {})
        uncut = t["summary"].get("no_part_cut", {})
        weak = t["summary"].get("weak_regions_kept", {})
        lead = t["lead_over_fusion"]
        lines.append(f"| {s['scene']} | {', '.join(map(str, t['seeds']))} | {cell(full, 'mIoU', '.1f')} | "
                     f"{cell(full, 'accuracy', '.2f')} | {cell(full, 'target_accuracy', '.2f')} | "
                     f"{cell(uncut, 'mIoU', '.1f')} | {cell(weak, 'mIoU', '.1f')} | "
                     f"{cell(fus, 'mIoU', '.1f')} | {cell(fus, 'accuracy', '.2f')} | "
                     f"{lead['mean']:+.1f} ± {lead['std']:.1f} |")
    return lines + [""]


def markdown_table(report: dict[str, Any]) -> str:
    scenes = [s["scene"] for s in report["scenes"]]
    head = "| Method | " + " | ".join(f"{s} mIoU | {s} mPrec | {s} mRec | {s} Acc. | {s} Grasp" for s in scenes) + " |"
    sep = "|---|" + "---:|" * (5 * len(scenes))
    rows = [head, sep]
    methods = list(report["scenes"][0]["methods"]) if report["scenes"] else []
    for m in methods:
        cells = []
        for s in report["scenes"]:
            r = s["methods"].get(m)
            cells += ([f"{r['mIoU']:.1f}", f"{r['mPrec']:.1f}", f"{r['mRec']:.1f}", f"{r['accuracy']:.2f}",
                       f"{r['target_accuracy']:.2f}" if "target_accuracy" in r else "-"] if r else ["-"] * 5)
        rows.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
    lines = ["# ovaf benchmark", "", "mIoU / mPrec / mRec in percent, instruction accuracy 0..1 "
             "(best region > 50 % on an acceptable part), grasp: the best region's grasp target lies on an "
             "acceptable part (within 1.5 voxels), 0..1. Default simulated-perception noise.", "", *rows, ""]
    lines += ap_table(report)
    spread = [s for s in report["scenes"] if s.get("seeds")]
    if spread:
        lines += ["## Seed spread of the full field", "",
                  "| scene | seeds | mIoU mean ± std | accuracy mean ± std | per seed mIoU | mean - fusion (no prior) |",
                  "|---|---:|---:|---:|---|---:|"]
        for s in spread:
            sd, fus = s["seeds"], s["methods"].get("fusion_no_segment_prior")
            gap = f"{sd['mIoU_mean'] - fus['mIoU']:+.1f}" if fus else "-"
            lines.append(f"| {s['scene']} | {len(sd['seeds'])} | {sd['mIoU_mean']:.1f} ± {sd['mIoU_std']:.1f} | "
                         f"{sd['accuracy_mean']:.2f} ± {sd['accuracy_std']:.2f} | "
                         f"{' / '.join(f'{v:.1f}' for v in sd['mIoU'])} | {gap} |")
        lines.append("")
    lines += layout_seed_table(report)
    gaps = [s for s in report["scenes"] if s.get("fusion_gaps")]
    if gaps:
        lines += ["## Lead over the 2D-to-3D fusion baseline (mIoU points)", "",
                  "The baseline as ConceptFusion/OpenScene-style methods publish it has no segment prior; "
                  "the last two rows give it the engine's segment prior too (the stricter comparison).", "",
                  "| comparison | " + " | ".join(s["scene"] for s in gaps) + " |", "|---|" + "---:|" * len(gaps)]
        for name, method, base in FUSION_GAPS:
            cells = [f"{s['fusion_gaps'][name]:+.1f}" if name in s["fusion_gaps"] else "-" for s in gaps]
            lines.append(f"| {METHOD_NAMES.get(method, method)} - {METHOD_NAMES.get(base, base)} | "
                         + " | ".join(cells) + " |")
        lines.append("")
    ceil = [s for s in report["scenes"] if s.get("text_ceiling", {}).get("n")]
    if ceil:
        lines += ["## Text ceiling", "", "Instructions whose nearest label description among the scene's real parts "
                  "(Sentence-BERT) names a target part. For the rest the affordance head prefers another part before "
                  "any field is involved (the visual head rescues a few).", ""]
        for s in ceil:
            tc = s["text_ceiling"]
            miss = [f"\"{r['query']}\" -> {r['nearest']}" for r in tc["queries"] if not r["names_target"]]
            lines.append(f"- {s['scene']}: {tc['names_target']} / {tc['n']} ({tc['names_target'] / tc['n']:.2f})"
                         + (f"; misses: {'; '.join(miss)}" if miss else ""))
        lines.append("")
    for s in report["scenes"]:
        if s.get("noise_curve"):
            lines += [f"## Robustness ({s['scene']}): mIoU vs perception noise", "",
                      "| noise | " + " | ".join(k for k in s["noise_curve"][0] if k != "noise") + " |",
                      "|---:|" + "---:|" * (len(s["noise_curve"][0]) - 1)]
            lines += ["| " + " | ".join(f"{v:g}" if k == "noise" else f"{v:.1f}" for k, v in r.items()) + " |"
                      for r in s["noise_curve"]]
            lines.append("")
    return "\n".join(lines)


def ap_table(report: dict[str, Any]) -> list[str]:
    """Markdown lines: mIoU beside the SceneFun3D benchmark's instance AP / AP50 / AP25 (eval/ap.py)."""
    scenes = [s for s in report["scenes"] if any("AP" in r for r in s["methods"].values())]
    if not scenes:
        return []
    lines = ["## Instance AP (SceneFun3D affordance-grounding definition)", "",
             "Regions as instances, confidence 1 / (1 + rank); AP over IoU 0.50-0.90, AP50, AP25, in percent.", "",
             "| Method | " + " | ".join(f"{s['scene']} mIoU | {s['scene']} AP | {s['scene']} AP50 | {s['scene']} AP25"
                                      for s in scenes) + " |", "|---|" + "---:|" * (4 * len(scenes))]
    for m in scenes[0]["methods"]:
        cells = []
        for s in scenes:
            r = s["methods"].get(m) or {}
            cells += [f"{r[k]:.1f}" if k in r else "-" for k in ("mIoU", "AP", "AP50", "AP25")]
        lines.append(f"| {METHOD_NAMES.get(m, m)} | " + " | ".join(cells) + " |")
    return lines + [""]


def _savefig(fig, path: Path) -> None:
    with atomic_path(path) as tmp:
        fig.savefig(tmp, format="png", dpi=110, bbox_inches="tight")


def plots(report: dict[str, Any], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written = []
    for s in report["scenes"]:
        ms = s["methods"]
        shown = [m for m in ("full", "fusion", "object_level") if m in ms]
        if shown:
            qs = [q["query"] for q in ms[shown[0]]["queries"]]
            fig, ax = plt.subplots(figsize=(max(6, 0.45 * len(qs)), 4))
            w = 0.8 / len(shown)
            for k, m in enumerate(shown):
                ax.bar(np.arange(len(qs)) + k * w, [100 * q["iou"] for q in ms[m]["queries"]], w,
                       label=METHOD_NAMES.get(m, m))
            ax.set_xticks(np.arange(len(qs)) + 0.4 - w / 2, qs, rotation=60, ha="right", fontsize=7)
            ax.set_ylabel("IoU (%)"); ax.set_title(f"{s['scene']}: per-query IoU"); ax.legend(fontsize=7)
            p = out / f"{s['scene']}_per_query_iou.png"; _savefig(fig, p); plt.close(fig); written.append(p)
        if s.get("noise_curve"):
            fig, ax = plt.subplots(figsize=(5, 3.5))
            xs = [r["noise"] for r in s["noise_curve"]]
            for k in [k for k in s["noise_curve"][0] if k != "noise"]:
                ax.plot(xs, [r[k] for r in s["noise_curve"]], "o-", label=METHOD_NAMES.get(k, k))
            ax.set_xlabel("perception noise (x default)"); ax.set_ylabel("mIoU (%)")
            ax.set_title(f"{s['scene']}: robustness"); ax.legend(fontsize=7)
            p = out / f"{s['scene']}_noise_curve.png"; _savefig(fig, p); plt.close(fig); written.append(p)
        if s.get("_hist"):
            q, scores, thr = s["_hist"]
            fig, ax = plt.subplots(figsize=(5, 3.5))
            ax.hist(scores[np.isfinite(scores)], bins=128, log=True, color="grey")
            ax.axvline(thr, color="red", label=f"threshold {thr:.3f}")
            ax.set_xlabel("similarity"); ax.set_ylabel("points"); ax.set_title(f"{s['scene']}: '{q}'"); ax.legend()
            p = out / f"{s['scene']}_histogram.png"; _savefig(fig, p); plt.close(fig); written.append(p)
    return written


def fusion_gaps(scene: dict[str, Any]) -> dict[str, float]:
    """FUSION_GAPS for one scene's report (those whose two methods ran), plus the seed mean's lead."""
    ms = scene["methods"]
    gaps = {name: ms[m]["mIoU"] - ms[b]["mIoU"] for name, m, b in FUSION_GAPS if m in ms and b in ms}
    if scene.get("seeds") and "fusion_no_segment_prior" in ms:
        gaps["full_seed_mean_vs_fusion"] = scene["seeds"]["mIoU_mean"] - ms["fusion_no_segment_prior"]["mIoU"]
    return gaps
