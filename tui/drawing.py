"""What the arm and the joint plot look like on a braille canvas (pure: model + angles in, dots out).

Side view: the vertical plane the arm lies in (the plane of its base angle), horizontal axis the
signed distance from the base axis along that plane, vertical axis z. Top view: x, y seen from above.
Each configuration is projected onto its own plane, so a ghosted target compares shape with shape.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import numpy as np

from shared.arm import ArmModel
from tui.canvas import BrailleCanvas, Viewport

ARM_LAYERS = ("frame", "target", "arm", "joint")
JOINT_COLOURS = 4
PLOT_LAYERS = ("frame", *(f"j{i + 1}" for i in range(JOINT_COLOURS)))


def joint_points(model: ArmModel, q: Sequence[float]) -> np.ndarray:
    """Base-frame origins of the DH frames 0..4 (base, shoulder, elbow, wrist, tool): (5, 3) m."""
    return model.frames(np.asarray(q, dtype=float))[:, :3, 3]


def side_points(model: ArmModel, q: Sequence[float]) -> list[tuple[float, float]]:
    frames = model.frames(np.asarray(q, dtype=float))
    direction = frames[1, :3, 0]  # x of frame 1 is horizontal, along the arm's plane (alpha1 = 90°)
    horizontal = direction[:2] / max(float(np.hypot(*direction[:2])), 1e-12)
    return [(float(p[:2] @ horizontal), float(p[2])) for p in frames[:, :3, 3]]


def top_points(model: ArmModel, q: Sequence[float]) -> list[tuple[float, float]]:
    return [(float(p[0]), float(p[1])) for p in joint_points(model, q)]


def _extent(model: ArmModel) -> float:
    return float(model.a.sum() + 0.02)


def draw_side(
    canvas: BrailleCanvas, model: ArmModel, measured: Sequence[float] | None, target: Sequence[float] | None
) -> None:
    reach = _extent(model)
    d1 = float(model.d[0])
    view = Viewport(canvas, (-reach, reach), (min(0.0, d1 - reach), d1 + reach))
    canvas.line(*view(-reach, 0.0), *view(reach, 0.0), "frame")  # the floor
    canvas.line(*view(0.0, 0.0), *view(0.0, d1 * 0.2), "frame")
    _draw_chain(canvas, view, side_points, model, measured, target)


def draw_top(
    canvas: BrailleCanvas, model: ArmModel, measured: Sequence[float] | None, target: Sequence[float] | None
) -> None:
    reach = _extent(model)
    view = Viewport(canvas, (-reach, reach), (-reach, reach))
    cx, cy = view(0.0, 0.0)
    canvas.circle(cx, cy, max(view.scale * float(model.a[0] + 0.015), 1.5), "frame")
    for x, y in ((reach, 0.0), (0.0, reach)):  # the x and y axes, short ticks
        canvas.line(cx, cy, *view(x * 0.15, y * 0.15), "frame")
    _draw_chain(canvas, view, top_points, model, measured, target)


def _draw_chain(canvas, view, project, model, measured, target) -> None:
    for q, layer in ((target, "target"), (measured, "arm")):
        if q is None:
            continue
        points = [view(*p) for p in project(model, q)]
        canvas.polyline(points, layer)
        if layer == "arm":
            for x, y in points[1:]:
                for dx, dy in ((0, 0), (1, 0), (0, 1), (1, 1)):
                    canvas.dot(x + dx - 0.5, y + dy - 0.5, "joint")


def plot_range(model: ArmModel) -> tuple[float, float]:
    """Degrees shown by the plot: every joint's range, rounded out to 45°."""
    lo = math.floor(math.degrees(float(model.lower.min())) / 45.0) * 45.0
    hi = math.ceil(math.degrees(float(model.upper.max())) / 45.0) * 45.0
    return lo, hi


def draw_plot(
    canvas: BrailleCanvas,
    stamps: np.ndarray,
    angles_deg: np.ndarray,
    window: float,
    y_range: tuple[float, float],
) -> None:
    """Joint angles (N, 4) in degrees at `stamps` (N,) s; the right edge is the newest stamp."""
    lo, hi = y_range
    w, h = canvas.dot_width - 1, canvas.dot_height - 1
    if w <= 0 or h <= 0:
        return
    zero_y = h - (0.0 - lo) / (hi - lo) * h
    for x in range(0, w + 1, 3):
        canvas.dot(x, zero_y, "frame")
    if len(stamps) == 0:
        return
    newest = float(stamps[-1])
    keep = stamps >= newest - window
    xs = w - (newest - stamps[keep]) / window * w
    ys = h - (np.clip(angles_deg[keep], lo, hi) - lo) / (hi - lo) * h
    # one sample per dot column is all the canvas can show (the newest always among them)
    _, first = np.unique(np.rint(xs[::-1]), return_index=True)
    pick = np.sort(len(xs) - 1 - first)
    for j in range(min(angles_deg.shape[1], JOINT_COLOURS)):
        canvas.polyline(np.column_stack([xs[pick], ys[pick, j]]), f"j{j + 1}")
