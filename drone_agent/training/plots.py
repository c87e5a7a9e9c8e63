"""Precision-recall curves of an evaluation as PNG files (matplotlib, Agg canvas, no pyplot state)."""

from __future__ import annotations

from pathlib import Path

from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

# results["pr_curves"] group (= file suffix) and the figure's title
_GROUPS: tuple[tuple[str, str], ...] = (
    ("det30", "Person detection, IoU 0.3"),
    ("det", "Person detection, IoU 0.5"),
    ("det_centre", "Person detection, centre inside the person's box"),
    ("primary", "Primary actions, IoU 0.5"),
    ("secondary", "Secondary actions, IoU 0.5"),
)


def _label(name: str) -> str:
    return {"all": "all heights", "small": "< 16 px", "medium": "16-32 px", "large": ">= 32 px"}.get(name, name)


def save_pr_curves(results: dict, out_dir, stem: str) -> list[Path]:
    """One PNG per curve group present in ``results["pr_curves"]``: ``<stem>_pr_<group>.png``.

    Curves are COCO's 101-point interpolated precision; the legend gives each curve's AP.
    Returns the paths written (groups without any curve, e.g. actions of a detector-only model,
    or IoU 0.3, which only a COCO folder's evaluation has, are skipped).
    """
    curves = results["pr_curves"]
    recall = curves["recall"]
    bands = ("small", "medium", "large")
    ap_of = {
        "det": {"all": results["det_ap50"], **{b: results[f"det_ap50_{b}"] for b in bands}},
        "det30": {"all": results.get("det_ap30"), **{b: results.get(f"det_ap30_{b}") for b in bands}},
        "det_centre": {"all": results.get("det_ap_centre")},
        "primary": results.get("primary_ap") or {},
        "secondary": results.get("secondary_ap") or {},
    }
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for group, title in _GROUPS:
        series = curves.get(group) or {}
        series = {k: v for k, v in series.items() if ap_of[group].get(k) is not None}
        if not series:
            continue
        fig = Figure(figsize=(6, 4.5), dpi=100)
        FigureCanvasAgg(fig)
        ax = fig.add_subplot(1, 1, 1)
        for name, precision in series.items():
            ax.plot(recall, precision, label=f"{_label(name)} ({100 * ap_of[group][name]:.1f})")
        ax.set(xlim=(0, 1), ylim=(0, 1.02), xlabel="recall", ylabel="precision", title=f"{title} - {results.get('model', '')}")
        ax.grid(True, alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
        path = out_dir / f"{stem}_pr_{group}.png"
        fig.savefig(path)
        written.append(path)
    return written
