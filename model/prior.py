"""The demo's path as the action prior (`ModelConfig.action_prior="demo_path"`): the model predicts a correction.

Why (docs/RESULTS.md, 2026-12-22, "the demo's path as the action prior"): LIBERO's initial states move the objects
by 1-2 cm, and replaying the demo's own actions in the evaluation trials succeeds far more often on the held-out
tasks than any trained checkpoint, which close 2-9 cm off the object there. Cue channels fed to the action tokens
were ignored (RESULTS 2026-12-17 to 2026-12-21), because on the training data the task and the images already tell
the model where to go. So the demo enters the output instead: for each observation the demo row whose state is
nearest (`align`: the hand's position, its rotation and the fingers, in robot units) is found, and the prior chunk
is the demo's normalized actions from that row on. The flow head models the chunk minus the prior; sampling adds it
back. Copying the demo from where the robot is now is then what an untrained correction does, and training only
has to learn the difference.

The same function serves training and sampling (the demo batch's subsampled, normalized rows, as `DemoCache`
keeps them for a session), so the cached, uncached and training paths agree. The alignment is stateless: the
gripper's fingers tell the approach from the carry, the rotation a turn in place (LIBERO's expert turns the hand
first), the hand's position the rest. With no model at all this prior (`demo_track`) succeeds on 67/80 = 83.8% of
the held-out trials at 20 per task (docs/RESULTS.md). Serving can move the path to where the demo's objects are now
(model/retarget.py, model/sampling.py `retarget`) and align and track it differently (`dwell_m`, `hand_m`).

Which state dims are the hand, its rotation and the fingers, which action dims move the hand and by how much, and
over how many rows the prior tracks back, is the robot's layout (robots/layout.py), stored with the checkpoint
(ModelConfig.robot): a model without one has no action prior. A joint-space robot (JointLayout: ALOHA's arms, absolute
joint targets) aligns on where its grippers are (each arm's gripper frame from its joints by the robot's kinematics,
and the grippers' opening, GRIPPER_WEIGHT_M per unit of travel) and
needs no tracking back: a joint target already is where the demo's path is.
"""

from __future__ import annotations

import hashlib
import threading
from collections import OrderedDict

import numpy as np
import torch

from ..robots import JointLayout, Layout, RobotLayout

ACTION_PRIORS = ("none", "demo_path", "demo_track")  # ModelConfig.action_prior
FINGER_WEIGHT = 2.0  # a finger's travel (~4 cm) outweighs a few cm of hand position: the phase decides first
ROT_WEIGHT_M = 0.1  # metres per radian of the hand's rotation: a demo that turns the hand in place is not skipped
GRIPPER_WEIGHT_M = 0.08  # joint robots: a gripper's full travel (0..1) counts as 8 cm (as FINGER_WEIGHT's ~4 cm x 2)


def _rotation(axis_angle: torch.Tensor) -> torch.Tensor:
    """[..., 3] axis-angle -> [..., 3, 3] rotation matrices (Rodrigues)."""
    theta = axis_angle.norm(dim=-1, keepdim=True)
    k = axis_angle / theta.clamp(min=1e-8)
    zero = torch.zeros_like(k[..., 0])
    cross = torch.stack([zero, -k[..., 2], k[..., 1], k[..., 2], zero, -k[..., 0], -k[..., 1], k[..., 0], zero],
                        -1).unflatten(-1, (3, 3))
    eye = torch.eye(3, dtype=axis_angle.dtype, device=axis_angle.device)
    s, c = torch.sin(theta)[..., None], torch.cos(theta)[..., None]
    return eye + s * cross + (1 - c) * cross @ cross


def _rotation_cost(relative: torch.Tensor) -> torch.Tensor:
    """[..., 3, 3] relative rotations -> the squared cost of their angle, ROT_WEIGHT_M metres per radian (by the
    angle itself: an axis-angle's wrap at pi does not matter)."""
    cos = ((relative.diagonal(dim1=-2, dim2=-1).sum(-1) - 1) / 2).clamp(-1.0, 1.0)
    return 2 * (1 - cos) * ROT_WEIGHT_M ** 2  # ~ (angle * ROT_WEIGHT_M)^2 for small angles


def _gripper_frames(rows: torch.Tensor, layout: JointLayout) -> torch.Tensor:
    """[..., K] joint rows in align_dims order -> [..., arms, 4, 4]: each arm's gripper frame by the robot's forward
    kinematics. Joint angles say the pose ambiguously (near the wrist's singularity its two roll joints trade off,
    and MuJoCo's soft limits let a demo's rolls pass +-pi where a rollout's stop at it), so a joint robot is aligned
    on where its grippers are."""
    from ..retarget.joints import kinematics_of

    state = np.zeros((*rows.shape[:-1], layout.state_dim))
    state[..., list(layout.align_dims)] = rows.double().cpu().numpy()
    return torch.from_numpy(kinematics_of(layout.name).fk(state)).to(rows.device, torch.float32)


_PATH_FRAMES: "OrderedDict[bytes, torch.Tensor]" = OrderedDict()  # a demo path's gripper frames, by its rows' bytes
_PATH_FRAMES_KEPT = 64  # paths (~50 KB each at 400 rows): the sessions a server serves at once, and then some
_PATH_FRAMES_LOCK = threading.Lock()


def _path_frames(rows: torch.Tensor, layout: JointLayout) -> torch.Tensor:
    """`_gripper_frames` of a batch of paths' rows [B, N, K], each path's computed once (a served path is aligned on
    at every request: ~8 ms of forward kinematics for 400 rows, against microseconds to hash them)."""
    out = []
    for b in range(rows.shape[0]):
        key = hashlib.blake2b(rows[b].detach().float().cpu().numpy().tobytes(), digest_size=16).digest()
        with _PATH_FRAMES_LOCK:
            frames = _PATH_FRAMES.get(key)
            if frames is not None:
                _PATH_FRAMES.move_to_end(key)
        if frames is None:
            frames = _gripper_frames(rows[b], layout)
            with _PATH_FRAMES_LOCK:
                _PATH_FRAMES[key] = frames
                while len(_PATH_FRAMES) > _PATH_FRAMES_KEPT:
                    _PATH_FRAMES.popitem(last=False)
        out.append(frames.to(rows.device))
    return torch.stack(out)


def _squared_distance(rows: torch.Tensor, now: torch.Tensor, layout: Layout | None) -> torch.Tensor:
    """[B, N]: each path row's squared distance from the robot now (see `align`)."""
    if isinstance(layout, JointLayout):
        frames, here = _path_frames(rows, layout), _gripper_frames(now, layout)[:, None]  # [B, N | 1, arms, 4, 4]
        pos = ((frames[..., :3, 3] - here[..., :3, 3]) ** 2).sum(-1)
        rot = _rotation_cost(frames[..., :3, :3].transpose(-1, -2) @ here[..., :3, :3])
        g = list(layout.gripper_columns)
        grippers = (((rows[..., g] - now[:, None, g]) * GRIPPER_WEIGHT_M) ** 2).sum(-1)
        return (pos + rot).sum(-1) + grippers
    pos = ((rows[..., :3] - now[:, None, :3]) ** 2).sum(-1)
    fingers = (((rows[..., 6:] - now[:, None, 6:]) * FINGER_WEIGHT) ** 2).sum(-1)
    relative = _rotation(rows[..., 3:6]).transpose(-1, -2) @ _rotation(now[:, 3:6])[:, None]
    return pos + fingers + _rotation_cost(relative)


def align(rows: torch.Tensor, now: torch.Tensor, dwell_m: float = 0.0, layout: Layout | None = None) -> torch.Tensor:
    """The demo row nearest the robot now: rows [B, N, K] and now [B, K] in robot units, the layout's align dims in
    path order (a hand layout's: columns 0-2 the hand's position, 3-5 its axis-angle, 6 on the fingers; rows past
    the demo's end are +inf) -> long [B] (the first of ties). Distance: the hand's position (metres), its rotation
    (the angle between the two, ROT_WEIGHT_M metres per radian, so the axis-angle's wrap at pi does not matter) and
    the fingers (FINGER_WEIGHT); for a JointLayout each arm's gripper frame so (`_gripper_poses`) and the grippers'
    opening (GRIPPER_WEIGHT_M). With
    `dwell_m` > 0 the answer moves on from the nearest row through the run of rows that follow it within dwell_m of
    the same distance: where the demo held still (the fingers closing on an object) every such row fits the robot
    equally, and the first of them would replay the wait for ever."""
    rows, now = rows.float(), now.float()
    past = torch.isinf(rows[..., 0])
    rows = rows.masked_fill(past[..., None], 0.0)
    dist = _squared_distance(rows, now, layout).masked_fill(past, float("inf"))
    j = dist.argmin(1)
    if dwell_m <= 0:
        return j
    d = dist.clamp(min=0).sqrt()
    near = d <= d.gather(1, j[:, None]) + dwell_m  # [B, N]
    after = torch.arange(rows.shape[1], device=rows.device)[None] >= j[:, None]
    run = torch.cumprod((near | ~after).long(), 1) * after  # 1 on j and the unbroken run of near rows after it
    return j + run.sum(1).clamp(min=1) - 1  # a row at +inf distance (nothing near) keeps the nearest


def demo_path(state: torch.Tensor, state_mask: torch.Tensor, actions: torch.Tensor, action_mask: torch.Tensor,
              stats, layout: Layout) -> torch.Tensor:
    """A demo batch's rows (normalized, [B, N, P], with masks) -> its path f32 [B, N3, K + P]: per action row the
    state at the same moment in robot units (the layout's K align dims, in path order: hand position, rotation,
    fingers; +inf past the demo's end, so `align` never picks it), then the normalized action (past the end: the
    last valid one, so a chunk running off the demo holds it). State rows map to action rows in proportion: both
    are uniform subsamplings of one episode. Computed once per demo (a session's DemoCache keeps it). `layout`: the
    checkpoint's (ModelConfig.robot)."""
    n3 = actions.shape[1]
    steps = torch.arange(n3, device=actions.device)
    last = action_mask.long().sum(1).clamp(min=1) - 1  # [B]
    n_states = state_mask.long().sum(1).clamp(min=1)
    at = torch.round(torch.minimum(steps[None], last[:, None]).float() * (n_states - 1)[:, None].float()
                     / last[:, None].clamp(min=1).float()).long()  # [B, N3] state row of each action row
    rows = stats.unnormalize_dims(torch.gather(state, 1, at[..., None].expand(-1, -1, state.shape[-1])), "state",
                                  list(layout.align_dims))
    rows = rows.masked_fill((steps[None] > last[:, None])[..., None], float("inf"))
    idx = torch.minimum(steps[None], last[:, None])
    acts = torch.gather(actions.float(), 1, idx[..., None].expand(-1, -1, actions.shape[-1]))
    return torch.cat([rows, acts], -1)


def prior_chunk(path: torch.Tensor, now: torch.Tensor, stats, horizon: int, track: bool = False,
                dwell_m: float = 0.0, hand_m: float | None = None, *, layout: Layout) -> torch.Tensor:
    """The prior [B, H, P] (normalized, the head's units): the demo's actions from the path row aligned to the
    normalized state `now` [B, P] on. path: `demo_path`'s (of the same layout), one row per observation. With
    `track` ("demo_track") the first `layout.track_rows` rows also carry the hand back by its offset from the
    aligned row (on `layout.hand_action`, `hand_m` metres per unit: unset, `layout.action_m`), so the prior follows
    the demo's path instead of drifting beside it; a JointLayout's absolute joint targets need no such carry."""
    k = len(layout.align_dims)
    hand = stats.unnormalize_dims(now, "state", list(layout.align_dims))
    j = align(path[..., :k], hand, dwell_m, layout)
    steps = torch.arange(horizon, device=path.device)
    idx = (j[:, None] + steps[None]).clamp(max=path.shape[1] - 1)  # the path's padded rows repeat the last action
    prior = torch.gather(path[..., k:], 1, idx[..., None].expand(-1, -1, path.shape[-1] - k))
    if not track or not isinstance(layout, RobotLayout):
        return prior
    rows = torch.arange(len(j), device=path.device)
    offset = path[rows, j, :3] - hand[:, :3]  # metres: path columns 0-2 are the hand's position
    dims, n = list(layout.hand_action), layout.track_rows
    step = offset / (layout.action_m if hand_m is None else hand_m) / n / stats.scale_dims("actions", dims, path.device)
    prior = prior.clone()
    prior[:, :n, dims] += step[:, None]
    return prior
