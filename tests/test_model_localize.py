"""Where the demo's object and destination are now, from a calibrated camera's images (retarget/localize.py): the
camera's geometry, the match of the demo's patch in the current frame, and a look-alike that stood still."""

from __future__ import annotations

import numpy as np
import pytest
from sim_fixtures import needs_libero

from contextflow.retarget.localize import OBJECT_RADIUS_M, Camera, demo_points, displacement, find
from contextflow.protocol.images import pad_pixels
from contextflow.robots.libero import LAYOUT as LIBERO


def camera(size: int = 64) -> Camera:
    """A pinhole 0.8 m above and 0.6 m behind the table's centre (0, 0, 0.9), looking at it; y to the right."""
    f = 0.5 * size / np.tan(np.radians(22.5))
    centre = np.array([-0.6, 0.0, 0.9 + 0.8])
    z = (np.array([0.0, 0.0, 0.9]) - centre) / np.linalg.norm(np.array([0.0, 0.0, 0.9]) - centre)
    x = np.array([0.0, 1.0, 0.0])
    rot = np.stack([x, np.cross(z, x), z], 1)  # camera axes as columns: x right, y down, z forward
    k = np.array([[f, 0, size / 2], [0, f, size / 2], [0, 0, 1]])
    return Camera(k @ np.hstack([rot.T, -rot.T @ centre[:, None]]), (size, size))


def scene(cam: Camera, objects: list[tuple[np.ndarray, tuple[int, int, int]]], seed: int = 0) -> np.ndarray:
    """A table (smooth random texture) with coloured discs of 4 cm radius at the given robot-frame points."""
    rng = np.random.default_rng(seed)
    size = cam.size[0]
    base = rng.uniform(150, 190, (size // 8 + 1, size // 8 + 1, 3)).repeat(8, 0).repeat(8, 1)[:size, :size]
    img = base.copy()
    v, u = np.mgrid[:size, :size] + 0.5  # pixel centres
    for point, colour in objects:
        cu, cv = cam.project(point)
        r = 0.04 * cam.pixels_per_m(point)
        disc = (u - cu) ** 2 + (v - cv) ** 2 <= r * r
        ring = ((u - cu) ** 2 + (v - cv) ** 2 <= (0.5 * r) ** 2)
        img[disc] = colour
        img[ring] = np.array(colour) * 0.5
    return np.clip(img, 0, 255).astype(np.uint8)


def test_a_pixel_back_projects_onto_the_plane_it_came_from():
    cam = camera()
    for point in ([0.0, 0.0, 0.9], [0.1, -0.2, 0.95], [-0.15, 0.12, 0.9]):
        point = np.array(point)
        np.testing.assert_allclose(cam.on_plane(cam.project(point), point[2]), point, atol=1e-9)
    half = Camera(pad_pixels(64, 64, 32, 32) @ cam.projection, (32, 32))  # the server's resize of a calibration
    np.testing.assert_allclose(half.project(np.array([0.1, 0.1, 0.9])), cam.project(np.array([0.1, 0.1, 0.9])) / 2)


def test_the_demos_grasp_and_release_points_come_from_the_gripper_command():
    state = np.zeros((10, 8))
    state[:, 0] = np.arange(10)
    actions = -np.ones((10, 7))
    actions[3:7, -1] = 1.0
    grasp, release = demo_points(state, actions, LIBERO)
    assert grasp[0] == 3 and release[0] == 7
    assert demo_points(state, -np.ones((10, 7)), LIBERO) is None


def test_the_object_is_found_where_it_moved_and_the_destination_where_it_stayed():
    cam = camera()
    red, blue, green = (200, 40, 40), (40, 60, 200), (40, 160, 60)
    obj, dest, other = np.array([0.0, -0.1, 0.92]), np.array([0.05, 0.15, 0.92]), np.array([-0.12, 0.05, 0.92])
    moved = obj + [0.06, -0.08, 0.0]
    demo = scene(cam, [(obj, red), (dest, blue), (other, green)])
    now = scene(cam, [(moved, red), (dest, blue), (other, green)])
    d_obj, d_dest = displacement(demo, now, cam, obj, dest + [0, 0, 0.1])
    assert np.linalg.norm(d_obj[:2] - [0.06, -0.08]) < 0.01  # within a cm
    assert np.linalg.norm(d_dest[:2]) < 0.01
    assert d_obj[2] == d_dest[2] == 0.0


def test_a_look_alike_that_stood_still_is_not_taken_for_the_object_that_moved():
    cam = camera()
    red = (200, 40, 40)
    obj, twin = np.array([0.0, -0.05, 0.92]), np.array([0.0, 0.05, 0.92])  # the twin is nearer than where obj went
    moved = obj + [0.0, -0.2, 0.0]
    demo = scene(cam, [(obj, red), (twin, red)])
    now = scene(cam, [(moved, red), (twin, red)])
    found = find(demo, now, cam, obj, 0.035)
    assert np.linalg.norm(found[:2] - moved[:2]) < 0.015
    still = find(demo, demo, cam, obj, 0.035)  # nothing moved: the object is where the demo had it
    assert np.linalg.norm(still[:2] - obj[:2]) < 0.01


def test_a_look_alike_is_passed_over_though_a_neighbour_came_to_stand_beside_it():
    """The object left the plate its patch shows; its twin stood still, but something new beside it makes its window
    only partly like the demo's. The hard still-standing rule (0.5 off above 0.85 alike) took the twin here."""
    cam = camera()
    red, green, blue = (200, 40, 40), (40, 160, 60), (40, 60, 200)
    obj, twin, moved, plate, newcomer = (np.array([x, y, 0.92]) for x, y in
                                         ((0.035, -0.096), (0.018, 0.08), (-0.029, -0.1), (0.025, -0.026), (-0.029, 0.134)))
    demo = scene(cam, [(obj, red), (twin, red), (plate, blue)])
    now = scene(cam, [(moved, red), (twin, red), (plate, blue), (newcomer, green)])
    found = find(demo, now, cam, obj, OBJECT_RADIUS_M)
    assert np.linalg.norm(found[:2] - moved[:2]) < 0.015


def test_the_search_radius_is_metres_on_the_table_not_pixels_over_the_points_scale():
    """Moved 0.45 m away along the view, the object is 0.27 m off in pixels over the pixels per metre at the demo's
    position (perspective shrinks the far table): beyond SEARCH_RADIUS_M, so it is not taken (once it was: a match
    near the horizon sent the hand 0.9 m away)."""
    from contextflow.retarget.localize import SEARCH_RADIUS_M

    cam = camera()
    red = (200, 40, 40)
    obj = np.array([0.1, 0.0, 0.92])
    far = obj + [0.45, 0.0, 0.0]
    assert np.linalg.norm(cam.project(far) - cam.project(obj)) / cam.pixels_per_m(obj) < SEARCH_RADIUS_M
    found = find(scene(cam, [(obj, red)]), scene(cam, [(far, red)]), cam, obj, OBJECT_RADIUS_M)
    assert np.linalg.norm(found[:2] - obj[:2]) <= SEARCH_RADIUS_M


def test_a_point_outside_the_picture_is_left_where_it_was():
    cam = camera()
    far = np.array([0.0, 3.0, 0.9])
    img = scene(cam, [])
    np.testing.assert_array_equal(find(img, img, cam, far, 0.035), far)


def test_a_match_at_the_edge_of_the_search_is_still_found_where_it_is():
    """The best match next to the search radius's border has a neighbour outside it (-inf): no sub-pixel
    parabola through it (before: NaN, and the prior then aligned to row -1); the estimate is the object's place
    (0.3 cm off today, a pixel is ~1.5 cm there)."""
    from contextflow.retarget import localize

    cam = camera()
    red = (200, 40, 40)
    obj = np.array([0.0, -0.1, 0.92])
    far = obj + [0.0, localize.SEARCH_RADIUS_M - 0.005, 0.0]
    demo = scene(cam, [(obj, red)])
    found = find(demo, scene(cam, [(far, red)]), cam, obj, 0.035)
    assert np.linalg.norm(found[:2] - far[:2]) < 0.01, found


@needs_libero
@pytest.mark.timeout(600)
def test_in_real_libero_scenes_the_moved_object_and_its_destination_are_found_within_2_cm():
    """LIBERO-Object's milk task (held out from training), the expert's demo (the first init state from 45 it
    solves, as contextflow-eval picks it) and its calibration; the first frames of init states 20-29 with the milk
    moved 10 cm (move seed 11): the object's and the destination's estimates within 2 cm of the sim's true shift
    since the demo in >= 8 of 10 (today 10 of 10, all within 1 cm). Resets and renders only, no rollout."""
    from contextflow.retarget.localize import DemoView
    from contextflow.robots.libero import LAYOUT
    from contextflow.server.retargeting import _refuse_unseen
    from contextflow.sim_clients.displace import Move, Unplaceable
    from contextflow.sim_clients.evaluate import expert_demo
    from contextflow.sim_clients.sims import get_sim

    spec = get_sim("libero")
    task = spec.resolve_task("libero_object", "milk")
    env = spec.make_env("libero_object", task, (64, 64), render=True, render_size=128, fast_render=True)
    try:
        demo, index = expert_demo(spec, env, 45, 7, task)
        view = DemoView.of(demo.to_wire(), tuple(env.cameras), LAYOUT)
        _refuse_unseen(view)  # the server takes this calibration (its grasp point in front of the camera)
        env.reset(index)
        target, destination = env.target_and_destination()
        start = {body: env.body_pose(body)[0] for body in (target, destination)}
        env.move = Move(target_cm=(10.0, 10.0), seed=11)
        errors = []
        for init in range(20, 30):
            try:
                env.reset(init)
            except Unplaceable:
                continue
            d_obj, d_dest = view.locate(env.observation()["images"])
            errors.append([np.linalg.norm(d[:2] - (env.body_pose(body)[0] - start[body])[:2])
                           for d, body in ((d_obj, target), (d_dest, destination))])
    finally:
        env.close()
    errors = np.array(errors)  # [trials, (object, destination)] metres
    assert len(errors) == 10, "every init state 20-29 takes the 10 cm move"
    within = (errors < 0.02).sum(0)
    assert within[0] >= 8 and within[1] >= 8, np.round(100 * errors, 1)


def test_the_still_standing_score_is_computed_where_the_search_looks_and_nowhere_else():
    """retarget/localize.py `_static` over the search's bounding box only (2x faster at 128 px) gives, there, the
    very numbers of the whole image's computation (the demo's windows wrapping at the edges as np.roll's)."""
    from contextflow.retarget.localize import _static

    rng = np.random.default_rng(0)
    demo, now = rng.random((40, 48, 3)), rng.random((40, 48, 3))
    whole = _static(demo, now, 7, 7, 2)
    inside = np.zeros(whole.shape, bool)
    inside[3:20, 30:] = True  # touching the right edge, where the wrap matters
    part = _static(demo, now, 7, 7, 2, inside)
    np.testing.assert_array_equal(part[3:20, 30:], whole[3:20, 30:])
    assert (part[:3] == -1).all() and (part[20:] == -1).all() and (part[:, :30] == -1).all()
    assert (_static(demo, now, 7, 7, 2, np.zeros_like(inside)) == -1).all()


def pen_scene(cam: Camera, centre: np.ndarray, yaw: float, seed: int = 0) -> np.ndarray:
    """A table with a 16 cm x 2 cm bar whose last quarter is red (a pen and its cap), turned by `yaw` about +z."""
    rng = np.random.default_rng(seed)
    size = cam.size[0]
    img = rng.uniform(150, 190, (size // 8 + 1, size // 8 + 1, 3)).repeat(8, 0).repeat(8, 1)[:size, :size]
    v, u = np.mgrid[:size, :size] + 0.5
    xy = cam.on_plane(np.stack([u, v], -1), float(centre[2]))[..., :2] - centre[:2]
    c, s = np.cos(yaw), np.sin(yaw)
    along, across = xy[..., 0] * c + xy[..., 1] * s, -xy[..., 0] * s + xy[..., 1] * c
    bar = (np.abs(along) <= 0.08) & (np.abs(across) <= 0.01)
    img[bar] = (235, 235, 235)
    img[bar & (along > 0.04)] = (210, 30, 30)
    return img.astype(np.uint8)


@pytest.mark.parametrize("yaw", [-0.2, 0.15])
def test_a_turned_object_is_read_turned_and_placed_along_its_length(yaw):
    """retarget/localize.py `turn`: the demo's larger patch turned about the vertical finds the object's turn, and
    where along its length it now lies, though the grasp's own patch (on a uniform part) slid along it."""
    from contextflow.retarget.localize import localization, turn

    cam = camera(128)
    grasp = np.array([0.0, -0.02, 0.92])  # on the white part, 2 cm from the bar's centre
    demo = pen_scene(cam, np.array([0.0, 0.0, 0.92]), 0.0)
    moved = np.array([0.05, 0.07, 0.92])
    now = pen_scene(cam, moved, yaw)
    truth = moved[:2] + np.array([[np.cos(yaw), -np.sin(yaw)], [np.sin(yaw), np.cos(yaw)]]) @ (grasp[:2] - 0.0)
    slid = truth + 0.03 * np.array([np.cos(yaw), np.sin(yaw)])  # 3 cm along the bar
    got, at = turn(demo, now, cam, grasp, np.array([*slid, 0.92]))
    assert abs(got - yaw) < 0.05  # this camera sees the table obliquely: x (depth) is foreshortened
    assert np.linalg.norm(at[:2] - truth) < 0.012
    plain = localization(demo, now, cam, grasp, grasp + [0, 0, 0.1])
    turned = localization(demo, now, cam, grasp, grasp + [0, 0, 0.1], turned=True)
    assert plain.yaw == 0.0 and abs(turned.yaw - yaw) < 0.05
    assert np.linalg.norm(turned.d_obj[:2] - (truth - grasp[:2])) < 0.012
