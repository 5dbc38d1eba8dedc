"""In-context sampler invariants, the task split and normalization stats."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch

from contextflow.datasets import DatasetError, EpisodeStore, open_dataset
from contextflow.model import NormStats, get_config
from contextflow.model.policy import ContextFlowPolicy
from contextflow.protocol import DemoSpec, subsample_episode
from contextflow.train.data import select_episodes
from contextflow.train.sampler import InContextSampler, collate
from contextflow.train.split import PAPER_UNSEEN, load_split
from contextflow.train.stats import compute_norm_stats
from train_fixtures import make_episode, write_lerobot

pytest.importorskip("pyarrow")

H = 6
SPEC = DemoSpec(frames=4, states=16, actions=16)


@pytest.fixture(scope="module")
def store(tmp_path_factory):
    eps = [make_episode(0, k, 9 + 3 * k, task="put the bowl on the plate") for k in range(3)]  # a paper unseen task
    eps += [make_episode(1, k, 8 + k) for k in range(2)]
    eps += [make_episode(2, 0, 7, task="the lonely task")]  # a task with a single episode
    root = write_lerobot(tmp_path_factory.mktemp("ds") / "ds", eps, version="v3.0", episodes_per_file=4)
    return EpisodeStore(open_dataset(root), (16, 16))


def tiny_policy(stats) -> ContextFlowPolicy:
    """The tiny model at the store's 16x16 images and this file's horizon and demo spec."""
    cfg = get_config("tiny")
    cfg = cfg.replace(action_horizon=H, demo_frames=SPEC.frames, demo_states=SPEC.states, demo_actions=SPEC.actions,
                      vision=cfg.vision.__class__(image_size=(16, 16), patch=8, width=32, depth=1, mlp=64, heads=2))
    return ContextFlowPolicy(cfg, stats)


def test_demo_is_another_episode_of_the_same_task(store):
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=3)
    self_demos = set()
    for k in range(300):
        ep, t, demo = sampler.plan(k)
        assert store.episodes[demo].task == store.episodes[ep].task
        assert 0 <= t < store.episodes[ep].length
        if store.episodes[ep].task == "the lonely task":
            assert demo == ep
            self_demos.add(ep)
        else:
            assert demo != ep
    assert self_demos == {5}
    assert sampler.single_episode_tasks == ["the lonely task"]
    s = next(sampler.sample(k) for k in range(300) if sampler.plan(k)[0] == 5)
    assert s.demo_is_self


def test_sample_is_a_pure_function_of_its_number(store):
    a = InContextSampler(store, list(range(6)), H, SPEC, seed=1)
    b = InContextSampler(store, list(range(6)), H, SPEC, seed=1)
    for k in (0, 7, 123):
        sa, sb = a.sample(k), b.sample(k)
        assert (sa.episode, sa.frame, sa.demo_episode) == (sb.episode, sb.frame, sb.demo_episode)
        np.testing.assert_array_equal(sa.observation["images"]["image"], sb.observation["images"]["image"])
    plans = [a.plan(k) for k in range(50)]
    assert plans != [InContextSampler(store, list(range(6)), H, SPEC, seed=2).plan(k) for k in range(50)]


def test_observation_chunk_and_mask_at_the_episode_end(store):
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=0)
    seen_end = False
    for k in range(200):
        s = sampler.sample(k)
        full = store.episode(s.episode)
        n, t = full.num_steps, s.frame
        np.testing.assert_array_equal(s.observation["state"], full.state[t])
        np.testing.assert_array_equal(s.observation["images"]["wrist_image"], full.images["wrist_image"][t])
        assert s.observation["prompt"] == full.prompt
        assert s.actions.shape == (H, full.actions.shape[1])
        valid = min(H, n - t)
        np.testing.assert_array_equal(s.action_mask, np.arange(H) < valid)
        np.testing.assert_array_equal(s.actions[:valid], full.actions[t : t + valid])
        np.testing.assert_array_equal(s.actions[valid:], np.repeat(full.actions[-1:], H - valid, 0))
        seen_end |= valid < H
    assert seen_end


def test_demo_is_protocol_subsampled(store):
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=0)
    s = sampler.sample(4)
    want = subsample_episode(store.reader.episode(s.demo_episode, (16, 16)), SPEC)
    assert s.demo.content_hash() == want.content_hash()
    assert s.demo.images["image"].shape == (4, 16, 16, 3) and s.demo.state.shape == (16, 8)


def test_samples_share_a_demo_in_groups(store):
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=5, samples_per_demo=3)
    for g in range(20):
        plans = [sampler.plan(3 * g + m) for m in range(3)]
        demos = {d for _, _, d in plans}
        assert len(demos) == 1
        demo = demos.pop()
        assert {store.episodes[e].task for e, _, _ in plans} == {store.episodes[demo].task}
        if store.episodes[demo].task != "the lonely task":
            assert all(e != demo for e, _, _ in plans)


def test_collate_masks_the_chunk_and_shares_demos(store):
    stats = compute_norm_stats(store, list(range(6)))
    policy = tiny_policy(stats)
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=0, samples_per_demo=2)
    samples = [sampler.sample(k) for k in range(8)]
    batch = collate(samples, policy.collator)
    assert batch.demos.state.shape[0] == len({s.demo_episode for s in samples}) <= 4
    for i, s in enumerate(samples):
        np.testing.assert_array_equal(batch.action_valid[i].numpy(), s.action_mask)
        demo_state = batch.demos.state[int(batch.demo_index[i]), :, : s.demo.state.shape[1]].numpy()
        np.testing.assert_allclose(demo_state, stats.normalize_state(s.demo.state), atol=1e-6)
        want = stats.normalize_actions(s.chunk)
        np.testing.assert_allclose(batch.actions[i, : len(want), : want.shape[1]].numpy(), want, atol=1e-6)


def test_paper_split_holds_out_the_papers_tasks(store):
    split = load_split("paper")
    assert len(PAPER_UNSEEN) == 8
    assert not split.is_seen("Put the bowl on the plate.")
    assert split.is_seen("put the bowl on the stove and turn it on")
    train = select_episodes(store.reader, split)
    assert train == [3, 4, 5]
    rec = split.describe(store.reader.tasks)
    assert rec["unseen_tasks"] == ["put the bowl on the plate"]


def test_split_from_files(tmp_path, store):
    (tmp_path / "s.json").write_text(json.dumps({"unseen": ["Task number 1"]}))
    assert select_episodes(store.reader, load_split(str(tmp_path / "s.json"))) == [0, 1, 2, 5]
    (tmp_path / "s.txt").write_text("# held out\nthe lonely task\n")
    assert select_episodes(store.reader, load_split(str(tmp_path / "s.txt"))) == [0, 1, 2, 3, 4]
    (tmp_path / "seen.json").write_text(json.dumps({"seen": ["the lonely task"]}))
    assert select_episodes(store.reader, load_split(str(tmp_path / "seen.json"))) == [5]
    (tmp_path / "bad.json").write_text(json.dumps({"unseen": "not a list"}))
    with pytest.raises(DatasetError, match="bad.json"):
        load_split(str(tmp_path / "bad.json"))
    with pytest.raises(DatasetError, match="no-such-file"):
        load_split("no-such-file")


def test_split_entry_in_libero_underscore_style_holds_its_task_out(tmp_path, store):
    (tmp_path / "s.txt").write_text("Put_the_bowl_on_the_plate.\n")  # LIBERO's file-name style, a trailing period
    split = load_split(str(tmp_path / "s.txt"))
    assert select_episodes(store.reader, split) == [3, 4, 5]
    assert split.describe(store.reader.tasks)["unseen_tasks"] == ["put the bowl on the plate"]


def test_split_entry_that_matches_no_task_is_an_error_that_names_it(tmp_path, store):
    (tmp_path / "s.json").write_text(json.dumps({"unseen": ["put the bowl on the plate", "teh lonely task"]}))
    split = load_split(str(tmp_path / "s.json"))
    assert split.unmatched(store.reader.tasks) == ["teh lonely task"]
    with pytest.raises(DatasetError, match=r"s\.json: split: 'teh lonely task' match no task"):
        split.describe(store.reader.tasks)
    (tmp_path / "seen.json").write_text(json.dumps({"seen": ["the lonley task"]}))
    with pytest.raises(DatasetError, match="'the lonley task'"):
        load_split(str(tmp_path / "seen.json")).check(store.reader.tasks)
    paper = load_split("paper")
    paper.check(store.reader.tasks)  # the preset spans four suites: this dataset has one of its tasks
    (tmp_path / "split.json").write_text(json.dumps(paper.describe(store.reader.tasks)))
    load_split(str(tmp_path / "split.json")).check(store.reader.tasks)  # as --resume reads it back


def test_stats_cover_the_training_split_only(store):
    train = select_episodes(store.reader, load_split("paper"))
    stats = compute_norm_stats(store, train)
    rows = [store.reader.low_dim(i) for i in train]
    want = NormStats.from_data(np.concatenate([r[0] for r in rows]), np.concatenate([r[1] for r in rows]))
    np.testing.assert_allclose(stats.state_mean, want.state_mean, rtol=1e-6)
    np.testing.assert_allclose(stats.action_std, want.action_std, rtol=1e-6)
    everything = compute_norm_stats(store, list(range(6)))
    assert not np.allclose(everything.action_mean, stats.action_mean)
    with pytest.raises(ValueError, match="no training episodes"):
        compute_norm_stats(store, [])


def test_prompt_dropout_empties_whole_groups_and_leaves_plans_alone(store):
    plain = InContextSampler(store, list(range(6)), H, SPEC, seed=2, samples_per_demo=2)
    drop = InContextSampler(store, list(range(6)), H, SPEC, seed=2, samples_per_demo=2, prompt_dropout=0.4)
    dropped = []
    for k in range(400):
        assert drop.plan(k) == plain.plan(k)  # the dropout draws come from their own stream
        dropped.append(drop.drops_prompt(k))
        assert drop.drops_prompt(k) == drop.drops_prompt(k - k % 2)  # a group shares its demo and its prompt
    assert 0.3 < np.mean(dropped) < 0.5
    k = dropped.index(True)
    s, ref = drop.sample(k), plain.sample(k)
    assert s.prompt_dropped and s.observation["prompt"] == "" and s.demo.prompt == ""
    assert ref.observation["prompt"] and ref.demo.prompt == ref.observation["prompt"]
    np.testing.assert_array_equal(s.demo.actions, ref.demo.actions)
    assert s.demo.content_hash() != ref.demo.content_hash()  # the demo cache key sees the prompt
    kept = drop.sample(dropped.index(False))
    assert not kept.prompt_dropped and kept.observation["prompt"] and kept.demo.prompt
    with pytest.raises(ValueError, match="prompt_dropout"):
        InContextSampler(store, list(range(6)), H, SPEC, prompt_dropout=1.5)


def test_collate_keeps_a_demo_with_and_without_its_prompt_apart(store):
    policy = tiny_policy(compute_norm_stats(store, list(range(6))))
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=0, prompt_dropout=0.5)
    with_prompt = next(sampler.sample(k) for k in range(100) if not sampler.drops_prompt(k))
    without = next(sampler.sample(k) for k in range(100) if sampler.drops_prompt(k)
                   and sampler.plan(k)[2] == with_prompt.demo_episode)
    batch = collate([with_prompt, without], policy.collator)
    assert batch.demos.state.shape[0] == 2 and batch.demo_index.tolist() == [0, 1]
    empty = policy.collator.demos([{**without.demo.to_wire(), "prompt": ""}])
    torch.testing.assert_close(batch.demos.prompt_tokens[1], empty.prompt_tokens[0])  # only the empty prompt's BOS
    assert batch.demos.prompt_mask[0].sum() > batch.demos.prompt_mask[1].sum()
    assert not batch.obs.has_prompt[1]  # so the model reads the demo's (empty) prompt


def test_hold_last_supervises_the_rows_past_the_end(store):
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=0, hold_last=True)
    s = next(sampler.sample(k) for k in range(200)
             if sampler.plan(k)[1] > store.episodes[sampler.plan(k)[0]].length - H)
    full = store.episode(s.episode)
    assert s.action_mask.all() and len(s.chunk) == H
    np.testing.assert_array_equal(s.chunk[-1], full.actions[-1])


def test_shift_moves_observation_and_demo_frames_and_leaves_plans_alone(store):
    plain = InContextSampler(store, list(range(6)), H, SPEC, seed=4, samples_per_demo=2)
    aug = InContextSampler(store, list(range(6)), H, SPEC, seed=4, samples_per_demo=2, shift=3)
    assert plain.offsets(0) is None
    seen = set()
    for k in range(40):
        assert aug.plan(k) == plain.plan(k)
        (r, c), demo_off = aug.offsets(k)
        assert demo_off == aug.offsets(k - k % 2)[1]  # a group's samples share their demo's offset
        seen.add((r, c))
        s, ref = aug.sample(k), plain.sample(k)
        for cam, im in s.observation["images"].items():
            orig = ref.observation["images"][cam]
            assert im.shape == orig.shape and im.dtype == orig.dtype
            # pixel (i, j) of the crop is pixel (i + r - 3, j + c - 3) of the original, clamped at its edges
            rows = np.clip(np.arange(orig.shape[0]) + r - 3, 0, orig.shape[0] - 1)
            cols = np.clip(np.arange(orig.shape[1]) + c - 3, 0, orig.shape[1] - 1)
            np.testing.assert_array_equal(im, orig[rows][:, cols])
        for cam, frames in s.demo.images.items():
            dr, dc = demo_off
            rows = np.clip(np.arange(frames.shape[1]) + dr - 3, 0, frames.shape[1] - 1)
            cols = np.clip(np.arange(frames.shape[2]) + dc - 3, 0, frames.shape[2] - 1)
            np.testing.assert_array_equal(frames, ref.demo.images[cam][:, rows][:, :, cols])
        np.testing.assert_array_equal(s.actions, ref.actions)
        assert s.demo_offset == demo_off
    assert len(seen) > 10 and all(0 <= v <= 6 for rc in seen for v in rc)
    np.testing.assert_array_equal(aug.sample(7).observation["images"]["image"],
                                  InContextSampler(store, list(range(6)), H, SPEC, seed=4, samples_per_demo=2,
                                                   shift=3).sample(7).observation["images"]["image"])
    with pytest.raises(ValueError, match="shift"):
        InContextSampler(store, list(range(6)), H, SPEC, shift=-1)


def test_collate_keeps_one_demo_under_two_crops_apart(store):
    policy = tiny_policy(compute_norm_stats(store, list(range(6))))
    sampler = InContextSampler(store, list(range(6)), H, SPEC, seed=0, shift=2)
    first = sampler.sample(0)
    other = next(sampler.sample(k) for k in range(1, 200) if sampler.plan(k)[2] == first.demo_episode
                 and sampler.offsets(k)[1] != first.demo_offset)
    batch = collate([first, other, first], policy.collator)
    assert batch.demo_index.tolist() == [0, 1, 0]
