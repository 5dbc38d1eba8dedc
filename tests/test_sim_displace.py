"""Objects moved away from where a LIBERO layout puts them (sim_clients/displace.py), in real LIBERO scenes:
the distance asked, a direction fixed by the seed, collision-free, settled, and reported."""

from __future__ import annotations

import numpy as np
import pytest

from sim_fixtures import needs_libero

from contextflow.sim_clients.displace import CLEARANCE_M, Move, parse_range

pytestmark = needs_libero


@pytest.fixture(scope="module")
def bowl_env():
    """LIBERO-Spatial 3: the bowl rests on the cookie box (it moves with it), beside a second bowl and the plate."""
    from contextflow.sim_clients.libero import LiberoEnv

    env = LiberoEnv("libero_spatial", 3, image_size=(64, 64), render=False)
    yield env
    env.close()


def positions(env) -> dict[str, np.ndarray]:
    return {n: env.body_pose(n)[0] for n in env.raw.objects_dict}


def test_the_target_moves_the_asked_distance_clear_of_the_others_and_what_it_rests_on_comes_along(bowl_env):
    env = bowl_env
    env.move = None
    env.reset(2)
    before = positions(env)
    env.move = Move(target_cm=(10.0, 10.0), seed=3)
    env.reset(2)
    after = positions(env)
    report = env.moved.as_dict()["target"]
    assert report["bodies"] == ["akita_black_bowl_1", "cookies_1"]
    assert report["distance_cm"] == pytest.approx(10.0)
    for name in report["bodies"]:
        moved = after[name] - before[name]
        assert np.hypot(*moved[:2]) == pytest.approx(0.10, abs=0.01)  # settled where it was put
        assert abs(moved[2]) < 0.01
    np.testing.assert_allclose(report["settled_cm"][:2], report["shift_cm"], atol=1.0)
    for name, pos in after.items():  # everything else stayed, and nothing is near the moved bowl
        if name not in report["bodies"]:
            assert np.linalg.norm(pos - before[name]) < 0.01
            assert np.linalg.norm(pos[:2] - after["akita_black_bowl_1"][:2]) >= CLEARANCE_M - 0.005
    env.move = None


def test_the_direction_is_fixed_by_seed_and_episode_and_the_destination_moves_too(bowl_env):
    env = bowl_env

    def shifts(move: Move, episode: int) -> dict:
        env.move = move
        env.reset(episode)
        out = {role: r["shift_cm"] for role, r in env.moved.as_dict().items()}
        env.move = None
        return out

    one = shifts(Move(target_cm=(10, 10), seed=1), 0)
    assert shifts(Move(target_cm=(10, 10), seed=1), 0) == one
    assert shifts(Move(target_cm=(10, 10), seed=2), 0) != one
    both = shifts(Move(target_cm=(5, 5), destination_cm=(8, 8), seed=1), 1)
    assert set(both) == {"target", "destination"}
    assert np.hypot(*both["destination"]) == pytest.approx(8.0, abs=0.01)
    env.reset(0)
    assert env.moved is None  # no move: the layout as LIBERO has it


def test_distances_parse_as_cm_or_ranges_and_bad_ones_name_what_is_expected():
    assert parse_range("10") == (10.0, 10.0) and parse_range("0:15") == (0.0, 15.0) and parse_range(None) == (0, 0)
    for bad in ("abc", "5:2", "-1", "1:2:3", "80"):
        with pytest.raises(ValueError, match="distance in cm"):
            parse_range(bad)
    assert not Move().active and Move(destination_cm=(0, 3)).active


def test_aloha_cannot_move_objects_and_refuses_a_move_naming_the_flag():
    pytest.importorskip("gym_aloha", reason="needs the [sim] extra (gym-aloha, dm-control, mujoco)")
    from contextflow.sim_clients.displace import use_move
    from contextflow.sim_clients.sims import get_sim

    env = get_sim("aloha").make_env("aloha", "transfer_cube", (64, 64), render=False)
    try:
        with pytest.raises(ValueError, match="--move-target/--move-destination: the aloha driver does not move"):
            use_move(env, Move(target_cm=(5, 5)), "aloha")
    finally:
        env.close()


def test_the_cameras_calibration_puts_an_object_where_the_image_shows_it():
    """LiberoEnv.camera_projection (what the localizer is given, as a robot's calibration) against the pixels the
    segmentation says show the object: the target's centre projects inside its own silhouette."""
    from contextflow.sim_clients.libero import SEG_TARGET, LiberoEnv

    env = LiberoEnv("libero_object", 7, image_size=(64, 64), render_size=64)
    try:
        env.reset(0)
        seg = env.labels()["seg.image"]
        h = env.camera_projection("image") @ np.append(env.body_pose(env.target_and_destination()[0])[0], 1)
        u, v = h[:2] / h[2]
        ys, xs = np.nonzero(seg == SEG_TARGET)
        assert abs(u - xs.mean()) < 1.5 and abs(v - ys.mean()) < 1.5
        assert seg[int(round(v)), int(round(u))] == SEG_TARGET
    finally:
        env.close()
