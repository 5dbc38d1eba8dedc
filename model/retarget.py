"""The demo's path moved to where the objects are now (the retargeting of docs/RESULTS.md "Objects moved").

A pick-and-place demo is grasp *that* object, put it *there*: its approach and grasp are relative to the object, its
carry and place relative to the destination. Given how far each moved since the demo (`d_obj`, `d_dest`, metres,
robot frame), the path that `model/prior.py` aligns to and tracks is shifted per row, the way MimicGen maps
object-centric segments (rigidly, translation only: LIBERO's moves keep the objects' yaw):

    rows:   start ... descent | grasp, close, lift | carry ... | place descent, release ... end
    shift:  0 -> d_obj (ramp) |       d_obj        | d_obj -> d_dest (ramp) |      d_dest

The phases come from the demo itself: the first gripper close and the next open (the gripper command), and the
hand's height around them (a descent starts where the hand leaves its hover height, a lift ends where it is back
up: DESCENT_FRACTION of the way). Shifting the path's states moves what the prior aligns to and tracks; the ramps'
per-row steps are added to the hand's actions too, so the open-loop rows between replans already head there.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..robots import RobotLayout

DESCENT_FRACTION = 0.6  # of the height between hover and grasp (or carry and place): where a descent starts


def _phase_rows(z: torch.Tensor, shut: torch.Tensor, valid: torch.Tensor) -> tuple[int, int, int, int]:
    """One demo's (descent start, first close, lift end, place-descent start) rows: z [N] the hand's height, shut [N]
    where the gripper command closes the gripper, valid [N] rows inside the demo. A demo that never closes is all
    approach: the shift ramps in over the whole demo."""
    n = int(valid.sum())
    closed = shut[:n].nonzero()
    if len(closed) == 0:
        return n - 1, n, n, n
    close = int(closed[0])
    opened = (~shut[close:n]).nonzero()
    release = close + int(opened[0]) if len(opened) else n
    hover = float(z[:close + 1].max())
    zc = float(z[close])
    above = (z[:close + 1] >= zc + DESCENT_FRACTION * (hover - zc)).nonzero()
    descent = int(above[-1]) if len(above) else 0
    carry = z[close:release]
    top = float(carry.max()) if len(carry) else zc
    up = (carry >= zc + DESCENT_FRACTION * (top - zc)).nonzero()
    lift = close + int(up[0]) if len(up) else release
    zr = float(z[min(release, n - 1)])
    high = (z[lift:release + 1] >= zr + DESCENT_FRACTION * (top - zr)).nonzero()
    place = lift + int(high[-1]) if len(high) else release
    return descent, close, lift, max(place, lift)


def shift_schedule(n_rows: int, phases: tuple[int, int, int, int], d_obj: torch.Tensor,
                   d_dest: torch.Tensor) -> torch.Tensor:
    """[n_rows, 3] the shift of every path row (see the module docstring)."""
    descent, _, lift, place = phases
    k = torch.arange(n_rows, dtype=torch.float32, device=d_obj.device)[:, None]
    ramp_in = (k / max(descent, 1)).clamp(0, 1)
    blend = ((k - lift) / max(place - lift, 1)).clamp(0, 1)
    return torch.where(k <= lift, ramp_in * d_obj, d_obj + blend * (d_dest - d_obj))


def retarget(path: torch.Tensor, d_obj: torch.Tensor, d_dest: torch.Tensor, stats,
             layout: RobotLayout) -> torch.Tensor:
    """A `prior.demo_path` path [B, N, K + P] of `layout` (the checkpoint's ModelConfig.robot) moved by what moved: d_obj, d_dest [B, 3] (metres, along the hand's position dims). Rows
    past the demo's end (+inf states) stay as they are."""
    k = len(layout.align_dims)
    out = path.clone()
    hand_dims = [k + d for d in layout.hand_action]
    # the gripper's dim among the real ones (a model's path pads its actions to pad_dim)
    grip = stats.unnormalize_dims(path[..., k:], "actions", [layout.gripper_action])[..., 0]
    shut = layout.closed(grip)
    scale = stats.scale_dims("actions", list(layout.hand_action), path.device)
    for b in range(path.shape[0]):
        valid = torch.isfinite(path[b, :, 0])
        phases = _phase_rows(path[b, :, 2], shut[b], valid)  # path column 2: the hand's height
        shift = shift_schedule(path.shape[1], phases, d_obj[b].float(), d_dest[b].float())
        n = int(valid.sum())
        out[b, :n, :3] += shift[:n]
        step = torch.diff(shift[:n], dim=0, append=shift[n - 1:n])  # what each row's action must add
        out[b, :n, hand_dims] += step / layout.step_m / scale
    return out


def retargeted(cache, d_obj: np.ndarray, d_dest: np.ndarray, stats,  # noqa: ANN001, ANN201 (a DemoCache)
               layout: RobotLayout):
    """A session's DemoCache with its demo's path (of `layout`, the checkpoint's) moved by how far the object (d_obj)
    and the destination (d_dest, metres [3]) moved since the demo; the encoded demo itself is shared, not copied."""
    if cache.path is None:
        raise ValueError("retargeted: this model has no action prior, so no demo path to move")
    move = lambda d: torch.as_tensor(np.asarray(d, np.float32), device=cache.path.device)[None]  # noqa: E731
    return dataclasses.replace(cache, path=retarget(cache.path, move(d_obj), move(d_dest), stats, layout))
