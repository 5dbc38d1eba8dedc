"""The vision stems: the conv stem (preset cpu_conv) makes the same token grid as the patch stem, learns, round-trips
through a checkpoint; `patch_conv` extends a patch policy exactly; and the bundled checkpoint (patch stem, written
before the field existed) still loads and answers as it did: bit for bit on the golden's machine, within a stated
tolerance on any (the skip summary says when the bit-for-bit test did not run, and why)."""

from __future__ import annotations

import dataclasses
import json
import platform
from pathlib import Path

import numpy as np
import pytest
import torch
from test_model_common import make_demo, make_obs

from contextflow.model import VisionConfig, build_policy, get_config, load_checkpoint, save_checkpoint
from contextflow.model.checkpoint import extend_policy
from contextflow.model.vision import ConvStem

pytestmark = pytest.mark.usefixtures("one_torch_thread")
BUNDLE = Path(__file__).resolve().parents[1] / "checkpoints" / "default"
GOLDEN = Path(__file__).resolve().parent / "data" / "bundle_actions_seed0.npy"
GOLDEN_MACHINE = GOLDEN.with_suffix(".json")  # the CPU and torch build that wrote GOLDEN


def bundle_actions(policy) -> np.ndarray:
    rng = np.random.default_rng(0)
    demo, obs = make_demo(policy.config, rng), make_obs(policy.config, rng)
    return policy.sample_actions([obs], [policy.encode_demo(demo)], noise=policy.make_noise([0]))


def test_conv_stem_makes_the_patch_stems_grid():
    patch, conv = build_policy("cpu").vision, build_policy("cpu_conv").vision
    images = torch.randint(0, 256, (3, 64, 64, 3), dtype=torch.uint8)
    assert patch(images).shape == conv(images).shape == (3, 64, 128)
    assert isinstance(conv.stem, ConvStem) and not hasattr(conv, "patch_embed")
    assert len([m for m in conv.stem.net if isinstance(m, torch.nn.Conv2d)]) == 3  # 8 = 2^3


def test_conv_stem_is_refused_for_a_patch_that_is_no_power_of_two():
    with pytest.raises(ValueError, match="power-of-two patch"):
        get_config("tiny", vision=VisionConfig(image_size=(36, 36), patch=6, width=32, depth=1, mlp=64, heads=2,
                                               stem="conv"))


def test_conv_stem_checkpoint_round_trips_exactly(tmp_path):
    cfg = get_config("tiny")
    p = build_policy(cfg.replace(vision=dataclasses.replace(cfg.vision, stem="conv")), seed=3)
    save_checkpoint(p, tmp_path / "ck")
    q = load_checkpoint(tmp_path / "ck")
    assert q.config.vision.stem == "conv"
    np.testing.assert_array_equal(bundle_actions(p), bundle_actions(q))


def test_patch_conv_extends_a_patch_policy_exactly(tmp_path):
    """A conv stem beside a trained patch map (stem `patch_conv`) answers bit for bit as the patch policy did until
    its last layer moves (it starts at zero), and round-trips through a checkpoint."""
    plain = build_policy("tiny", seed=1)
    both = extend_policy(plain, vision=dataclasses.replace(plain.config.vision, stem="patch_conv"))
    assert isinstance(both.vision.stem, ConvStem) and hasattr(both.vision, "patch_embed")
    np.testing.assert_array_equal(bundle_actions(plain), bundle_actions(both))
    with torch.no_grad():
        both.vision.stem.net[-1].weight.normal_(0, 0.1)
    moved = bundle_actions(both)
    assert not np.array_equal(bundle_actions(plain), moved)
    save_checkpoint(both, tmp_path / "ck")
    again = load_checkpoint(tmp_path / "ck")
    assert again.config.vision.stem == "patch_conv"
    np.testing.assert_array_equal(moved, bundle_actions(again))


def test_conv_stem_learns_where_a_bright_square_is():
    """A few steps of regression of a square's position from the tokens: the stem's gradients reach its pixels."""
    torch.manual_seed(0)
    enc = build_policy("cpu_conv").vision
    readout = torch.nn.Linear(128, 2)
    opt = torch.optim.Adam([*enc.parameters(), *readout.parameters()], lr=1e-3)
    rng = np.random.default_rng(0)

    def batch(n: int = 16):
        img = np.zeros((n, 64, 64, 3), np.uint8)
        pos = rng.integers(0, 56, size=(n, 2))
        for i, (r, c) in enumerate(pos):
            img[i, r:r + 8, c:c + 8] = 255
        return torch.from_numpy(img), torch.from_numpy(pos / 56.0 - 0.5).float()

    losses = []
    for _ in range(60):
        img, pos = batch()
        loss = ((readout(enc(img).mean(1)) - pos) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
        losses.append(float(loss))
    assert np.mean(losses[-10:]) < 0.5 * np.mean(losses[:10])


def _machine() -> dict:
    """What decides the golden's last bits: the CPU (its model name alone, e.g. "AMD EPYC", spans generations whose
    kernels round differently: seen on 2026-12-21), the vector kernels torch picks on it, and the torch build."""
    info = {}
    for line in Path("/proc/cpuinfo").read_text().splitlines() if Path("/proc/cpuinfo").exists() else []:
        key, _, value = line.partition(":")
        if key.strip() in ("model name", "cpu family", "model", "stepping") and key.strip() not in info:
            info[key.strip()] = value.strip()
    cpu = " / ".join(info.get(k, "?") for k in ("model name", "cpu family", "model", "stepping"))
    return {"cpu": cpu if info else platform.processor(), "kernels": torch.backends.cpu.get_cpu_capability(),
            "torch": torch.__version__}


# Off the golden's machine the answer is held to this: another CPU's vector units round the last bits differently
# (AVX2 vs AVX-512 kernels: 0 to a few 1e-7 here), while any real change of the model's numerics moves it by far more.
OTHER_MACHINE_ATOL = 1e-5


@pytest.fixture(scope="module")
def bundle_answer() -> tuple[np.ndarray, np.ndarray, dict, dict]:
    """(actions, golden, the golden's machine, this machine) for the bundled checkpoint at the golden's settings."""
    policy = load_checkpoint(BUNDLE)
    # at the sampling settings the golden was made with: the bundle now retargets (its sampling.json), which also
    # aligns and tracks the prior at the retargeting pace (model/sampling.py)
    policy.set_sampling(policy.sampling.replace(retarget="off"))
    assert policy.config.vision.stem == "patch" and hasattr(policy.vision, "patch_embed")
    return bundle_actions(policy), np.load(GOLDEN), json.loads(GOLDEN_MACHINE.read_text()), _machine()


def test_bundled_checkpoint_answers_bit_identically_on_the_golden_machine(bundle_answer):
    """The golden actions were computed when the stem field was added (its patch path computes what it did: the
    one change there is where the input dtype is read), on one thread. On the CPU and torch build that wrote them
    (GOLDEN_MACHINE: CPU model/family/stepping, torch's vector kernels, torch version) the answer must be
    bit-identical: refactors (issue 26) must not move a bit.

    Which comparison ran is never silent: on any other machine this test SKIPS, and the skip reason (printed in
    every run's skip summary, tests/conftest.py) names both machines and the measured difference; the float
    comparison is the next test's, under its own name. Regenerate only for a deliberate change of the bundle, and
    then rewrite GOLDEN_MACHINE with _machine() of the machine that wrote it."""
    actions, golden, machine, here = bundle_answer
    if machine != here:
        pytest.skip(f"bit-identity unchecked: not the golden's machine ({machine}; here {here}); max |diff| "
                    f"{np.abs(actions - golden).max():.2e}, held to {OTHER_MACHINE_ATOL:g} by the tolerance test")
    np.testing.assert_array_equal(actions, golden, err_msg=f"on the golden's own machine {machine}")


def test_bundled_checkpoint_answers_within_a_float_tolerance_on_any_machine(bundle_answer):
    """On every machine, the golden's included, the answer is within OTHER_MACHINE_ATOL of the golden (absolute,
    per element): a tolerance for another CPU's rounding, not for a change of the model."""
    actions, golden, machine, here = bundle_answer
    assert actions.shape == golden.shape
    np.testing.assert_allclose(actions, golden, atol=OTHER_MACHINE_ATOL, rtol=0,
                               err_msg=f"golden from {machine}; here {here}")
