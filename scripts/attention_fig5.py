"""Figure like the paper's Fig. 5: a synthetic frame with a person, the expanded square box and
the attention map A overlaid; writes docs/attention_fig5.png.

    .venv/bin/python scripts/attention_fig5.py [--seed 4] [--t-s 4.0] [--alpha-e 1.5] [--out docs/attention_fig5.png]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
import torch

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from drone_agent.data.synth import SceneStream  # noqa: E402
from drone_agent.perception.activity import ActivityConfig  # noqa: E402
from drone_agent.perception.attention import attention_map  # noqa: E402
from drone_agent.perception.crops import expand_square  # noqa: E402


def pick_person(seed: int, t_s: float, min_h_px: float = 40.0):
    """The first frame at or after t_s (0.5 s steps) with a fully visible person >= min_h_px tall."""
    stream = SceneStream(seed)
    for k in range(120):
        frame = stream.advance_to(t_s + 0.5 * k)
        people = [lb for lb in frame.labels if not lb.lost and not lb.occluded and "Lying" not in lb.actions]
        if people:
            best = max(people, key=lambda lb: lb.xyxy[3] - lb.xyxy[1])
            if best.xyxy[3] - best.xyxy[1] >= min_h_px:
                return frame, best
    raise SystemExit(f"no person of {min_h_px} px in 60 s of stream {seed}")


DEFAULTS = ActivityConfig(feat_channels=1)  # the model's default crop settings


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seed", type=int, default=4)
    p.add_argument("--t-s", type=float, default=4.0)
    p.add_argument("--alpha-e", type=float, default=DEFAULTS.alpha_e)
    p.add_argument("--crop-size", type=int, default=DEFAULTS.crop_size)
    p.add_argument("--out", default=str(ROOT / "docs" / "attention_fig5.png"))
    args = p.parse_args(argv)

    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure
    from matplotlib.patches import Rectangle

    frame, person = pick_person(args.seed, args.t_s)
    rgb = frame.image[:, :, ::-1]
    box = torch.tensor([person.xyxy], dtype=torch.float64)
    square = expand_square(box, args.alpha_e)
    sx0, sy0, sx1, sy1 = square[0].tolist()
    side = int(round(sx1 - sx0))
    fine = attention_map(box, square, side, DEFAULTS.sigma_scale)[0, 0].numpy()   # 1 px cells
    coarse = attention_map(box, square, args.crop_size, DEFAULTS.sigma_scale)[0, 0].numpy()  # the model's grid

    fig = Figure(figsize=(13, 4.6))
    FigureCanvasAgg(fig)
    ax0, ax1, ax2 = fig.subplots(1, 3, gridspec_kw={"width_ratios": [2.2, 1, 1]})
    ax0.imshow(rgb)
    ax0.imshow(fine, extent=(sx0, sx1, sy1, sy0), cmap="jet", alpha=0.45, vmin=0, vmax=1)
    x0, y0, x1, y1 = person.xyxy
    ax0.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="lime", lw=1.5, label="person box"))
    ax0.add_patch(Rectangle((sx0, sy0), sx1 - sx0, sy1 - sy0, fill=False, ec="yellow", lw=1.5, ls="--",
                            label=f"expanded square, alpha_e = {args.alpha_e}"))
    h, w = rgb.shape[:2]
    ax0.set_xlim(0, w)
    ax0.set_ylim(h, 0)
    ax0.set_title(f"synthetic frame (seed {args.seed}, t = {frame.stamp_s:.1f} s), person: {', '.join(person.actions)}", fontsize=10)
    ax0.legend(loc="lower right", fontsize=8)
    ax0.axis("off")
    pad = 2.0 * (sx1 - sx0)
    cx, cy = (sx0 + sx1) / 2, (sy0 + sy1) / 2
    zx0, zx1 = int(max(cx - pad, 0)), int(min(cx + pad, w))
    zy0, zy1 = int(max(cy - pad, 0)), int(min(cy + pad, h))
    ax1.imshow(rgb[zy0:zy1, zx0:zx1], extent=(zx0, zx1, zy1, zy0))
    ax1.imshow(fine, extent=(sx0, sx1, sy1, sy0), cmap="jet", alpha=0.5, vmin=0, vmax=1)
    ax1.add_patch(Rectangle((x0, y0), x1 - x0, y1 - y0, fill=False, ec="lime", lw=1.5))
    ax1.add_patch(Rectangle((sx0, sy0), sx1 - sx0, sy1 - sy0, fill=False, ec="yellow", lw=1.5, ls="--"))
    ax1.set_xlim(zx0, zx1)
    ax1.set_ylim(zy1, zy0)
    ax1.set_title("zoom: A = 1 in the box, Gaussian outside", fontsize=10)
    ax1.axis("off")
    im = ax2.imshow(coarse, cmap="jet", vmin=0, vmax=1)
    for (r, c), v in np.ndenumerate(coarse):
        ax2.text(c, r, f"{v:.2f}", ha="center", va="center", fontsize=6, color="white" if v < 0.5 else "black")
    ax2.set_title(f"A on the {args.crop_size}x{args.crop_size} crop grid", fontsize=10)
    ax2.set_xticks([])
    ax2.set_yticks([])
    fig.colorbar(im, ax=ax2, fraction=0.046)
    fig.tight_layout()
    out = Path(args.out)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(str(out), dpi=110)
    print(f"wrote {out} (person {person.track_id}, box {tuple(round(v, 1) for v in person.xyxy)}, square side {side} px)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
