"""Videos and contact sheets for people (sim_clients/video.py): a contact sheet has a row per trial framed by its
outcome; ALOHA's videos are rendered at their own size, not the model's images scaled up."""

from __future__ import annotations

import os

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from contextflow.sim_clients.video import contact_sheet, moments  # noqa: E402


def test_a_contact_sheet_has_a_row_per_trial_framed_green_or_red(tmp_path):
    import imageio.v2 as imageio

    film = {"top": [np.full((40, 50, 3), k, np.uint8) for k in range(30)]}
    frames = moments(film, "top", 6)
    assert [int(f[0, 0, 0]) for f in frames] == [0, 5, 11, 17, 23, 29]  # first and last included
    path = contact_sheet([("trial 0", frames, True), ("trial 1", frames[:3], False)], tmp_path / "s.png")
    sheet = imageio.imread(path)
    assert sheet.shape == (2 * (40 + 8), 150 + 6 * (50 + 8), 3)
    assert tuple(sheet[1, 151]) == (40, 180, 60) and tuple(sheet[48 + 1, 151]) == (200, 40, 40)
    assert int(sheet[4 + 20, 150 + 4 + 58 + 25, 0]) == 5  # the second moment of the first trial, inside its frame


def test_alohas_videos_are_rendered_at_their_size():
    pytest.importorskip("gym_aloha")
    from contextflow.protocol import resize_with_pad
    from contextflow.sim_clients.aloha import make_aloha_env

    env = make_aloha_env("pick_place/banana/left", image_size=(64, 64), cameras=("top", "left_wrist"), seed=0)
    try:
        env.reset(0)
        view = env.view(256)
        assert set(view) == {"top", "left_wrist"} and view["top"].shape == (256, 256, 3)
        scaled = resize_with_pad(env.render("top"), 256, 256)
        # a 256 px render has detail a 64 px one scaled up lacks: sharper edges
        sharp = lambda img: np.abs(np.diff(img.astype(int), axis=1)).mean()  # noqa: E731
        assert sharp(view["top"]) > 1.2 * sharp(scaled)
    finally:
        env.close()
