"""The demo's path moved to where the objects are now (the retargeting of docs/RESULTS.md "Objects moved").

A pick-and-place demo is grasp *that* object, put it *there*: its approach and grasp are relative to the object, its
carry and place relative to the destination. Given how far each moved since the demo (`d_obj`, `d_dest`, metres,
robot frame), the path that `model/prior.py` aligns to and tracks is shifted per row, the way MimicGen maps
object-centric segments (rigidly, translation only: LIBERO's moves keep the objects' yaw):

    rows:   start ... descent | grasp, close, lift | carry ... | place descent, release ... end
    shift:  0 -> d_obj (ramp) |       d_obj        | d_obj -> d_dest (ramp) |      d_dest

The phases and the shift of each row are retarget/segments.py's (one schedule for a hand's path here and an arm's
gripper path, retarget/joints.py). Shifting the path's states moves what the prior aligns to and tracks; the ramps'
per-row steps are added to the hand's actions too, so the open-loop rows between replans already head there.
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from ..retarget.joints import kinematics_of, retarget_joints
from ..retarget.segments import phase_rows, shift_schedule
from ..robots import JointLayout, Layout, RobotLayout

def retarget(path: torch.Tensor, d_obj: torch.Tensor, d_dest: torch.Tensor, stats,
             layout: Layout, yaw: float = 0.0, reach: list[float] | None = None) -> torch.Tensor:
    """A `prior.demo_path` path [B, N, K + P] of `layout` (the checkpoint's ModelConfig.robot) moved by what moved:
    d_obj, d_dest [B, 3] (metres, along the hand's position dims), and for a joint robot turned by how far the object
    turned (`yaw`, radians about +z; retarget/joints.py). Rows past the demo's end (+inf states) stay as they are.
    `reach`, for a joint robot: appended with each path's farthest miss of a moved gripper frame (metres: IK's)."""
    if isinstance(layout, JointLayout):
        return _retarget_joints(path, d_obj, d_dest, stats, layout, yaw, reach)
    if yaw:
        raise ValueError("retarget: turning the demo with its object is for joint robots (a hand robot's delta "
                         "actions are moved, not turned)")
    k = len(layout.align_dims)
    out = path.clone()
    hand_dims = [k + d for d in layout.hand_action]
    # the gripper's dim among the real ones (a model's path pads its actions to pad_dim)
    grip = stats.unnormalize_dims(path[..., k:], "actions", [layout.gripper_action])[..., 0]
    shut = layout.closed(grip)
    scale = stats.scale_dims("actions", list(layout.hand_action), path.device)
    for b in range(path.shape[0]):
        valid = torch.isfinite(path[b, :, 0])
        n = int(valid.sum())
        phases = phase_rows(path[b, :, 2].cpu().numpy(), shut[b].cpu().numpy(), n)  # path column 2: the height
        shift = torch.from_numpy(shift_schedule(path.shape[1], phases, d_obj[b].float().cpu().numpy(),
                                                d_dest[b].float().cpu().numpy())).to(path.device)
        out[b, :n, :3] += shift[:n]
        step = torch.diff(shift[:n], dim=0, append=shift[n - 1:n])  # what each row's action must add
        out[b, :n, hand_dims] += step / layout.step_m / scale
    return out


def _retarget_joints(path: torch.Tensor, d_obj: torch.Tensor, d_dest: torch.Tensor, stats,
                     layout: JointLayout, yaw: float = 0.0, reach: list[float] | None = None) -> torch.Tensor:
    """`retarget` for a joint-space robot: the grasping arm's gripper path moved and back to joints by the robot's
    IK (retarget/joints.py), its states by the same joint change; the path's actions change by exactly that change
    (normalized), so unmoved rows and the other arm stay bit for bit the demo's."""
    k, dims = len(layout.align_dims), list(layout.align_dims)
    d = layout.action_dim
    out = path.clone()
    scale = stats.scale_dims("actions", list(range(d))).numpy().astype(np.float64)
    for b in range(path.shape[0]):
        valid = torch.isfinite(path[b, :, 0])
        n = int(valid.sum())
        rows = path[b, :n].double().cpu().numpy()
        states = np.zeros((n, layout.state_dim))
        states[:, dims] = rows[:, :k]
        actions = stats.unnormalize_dims(path[b, :n, k:k + d], "actions", list(range(d))).double().cpu().numpy()
        moved = retarget_joints(actions, layout, kinematics_of(layout.name), d_obj[b].double().cpu().numpy(),
                                d_dest[b].double().cpu().numpy(), states=states, yaw=yaw)
        if reach is not None:
            reach.append(moved.ik_error_m)
        if moved.arm is None:
            continue
        change = torch.from_numpy((moved.actions - actions) / scale).to(path)
        out[b, :n, k:k + d] += change
        out[b, n:, k:k + d] += change[-1]  # past the end a chunk holds the last action: the moved one
        out[b, :n, :k] = torch.from_numpy(moved.states[:, dims]).to(path)
    return out


def retargeted(cache, d_obj: np.ndarray, d_dest: np.ndarray, stats,  # noqa: ANN001, ANN201 (a DemoCache)
               layout: Layout, yaw: float = 0.0, reach: list[float] | None = None):
    """A session's DemoCache with its demo's path (of `layout`, the checkpoint's) moved by how far the object (d_obj)
    and the destination (d_dest, metres [3]) moved since the demo, and turned by how far the object turned (`yaw`,
    joint robots); the encoded demo itself is shared, not copied. `reach`: as `retarget`'s."""
    if cache.path is None:
        raise ValueError("retargeted: this model has no action prior, so no demo path to move")
    move = lambda d: torch.as_tensor(np.asarray(d, np.float32), device=cache.path.device)[None]  # noqa: E731
    return dataclasses.replace(cache, path=retarget(cache.path, move(d_obj), move(d_dest), stats, layout, yaw,
                                                    reach))
