"""From pi0 to a served policy at tiny size: a synthetic pi0-layout checkpoint -> `contextflow-train --init-pi0
--tokenizer` (LoRA on the action expert) -> `contextflow-serve --ckpt` -> `client.infer`; and the SentencePiece
tokenizer in pi0's prompt format, the same ids in training and serving."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest
import torch
from safetensors.torch import load_file

pytest.importorskip("transformers")
pytest.importorskip("sentencepiece")
pytest.importorskip("pyarrow")
from conftest import ServerProcess  # noqa: E402
from pi0_fixtures import E, PROMPTS, pi0_tensors, train_sentencepiece, write_pi0  # noqa: E402
from train_fixtures import make_episodes, write_lerobot  # noqa: E402

from contextflow.client import ContextFlowClient  # noqa: E402
from contextflow.model import get_config, load_checkpoint  # noqa: E402
from contextflow.model.text import SentencePieceTokenizer, tokenize  # noqa: E402
from contextflow.protocol import Episode  # noqa: E402
from contextflow.train import cli  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def sp_model(tmp_path_factory):
    return train_sentencepiece(tmp_path_factory.mktemp("tok") / "paligemma_stand_in.model")


def test_prompt_format_is_pi0s(sp_model):
    import sentencepiece as spm

    sp = spm.SentencePieceProcessor(model_file=str(sp_model))
    tok = SentencePieceTokenizer(str(sp_model))
    prompt = "  push_the_button\nthen wait "
    want = [sp.bos_id()] + sp.encode("push the button then wait") + sp.encode("\n")
    assert sp.bos_id() == 2 and sp.encode("\n") == [sp.piece_to_id("\n")]
    assert tok.encode(prompt) == want
    ids, mask = tokenize(tok, [prompt, "x" * 500], 48)
    assert ids.shape == (2, 48) and list(ids[0, :len(want)]) == want and not ids[0, len(want):].any()
    assert mask[0].sum() == len(want) and mask[1].all()  # right-padded with 0 to 48; longer prompts truncated


def test_pi0_checkpoint_to_served_policy(sp_model, tmp_path):
    data = write_lerobot(tmp_path / "ds", make_episodes(tasks=2, per_task=3, length=14), version="v3.0")
    vocab = SentencePieceTokenizer(str(sp_model)).vocab_size
    stand = pi0_tensors(get_config("tiny", tokenizer=str(sp_model), vocab_size=vocab), vocab=vocab)
    pi0 = write_pi0(tmp_path / "pi0_base", stand.tensors, layout="lerobot")
    tok_copy = tmp_path / "elsewhere" / "tok.model"  # training reads this one; serving must not need it
    tok_copy.parent.mkdir()
    shutil.copyfile(sp_model, tok_copy)
    out = tmp_path / "ckpt"
    assert cli.main(["--data", str(data), "--out", str(out), "--preset", "tiny", "--init-pi0", str(pi0),
                     "--tokenizer", str(tok_copy), "--lora-rank", "4", "--steps", "2", "--batch-size", "2",
                     "--no-progress", "--threads", "1"]) == 0
    shutil.rmtree(tok_copy.parent)

    # the checkpoint: pi0's weights where they were loaded, the tokenizer beside them, the records
    assert (out / "tokenizer.model").read_bytes() == sp_model.read_bytes()
    cfg = json.loads((out / "config.json").read_text())
    assert cfg["tokenizer"] == "tokenizer.model" and cfg["vocab_size"] == vocab and cfg["numerics"] == "pi0"
    record = json.loads((out / "train_config.json").read_text())
    assert record["init_pi0"] == str(pi0) and record["lora_layers"]
    weights = load_file(str(out / "model.safetensors"))
    frozen = "transformer.experts.1.layers.1.post_norm.weight"  # LoRA freezes the expert: still pi0's
    assert torch.equal(weights[frozen], stand.tensors[E + "layers.1.post_attention_layernorm.weight"])
    assert not any("lora" in k for k in weights)

    # serving: the same token ids and the same actions as the checkpoint loaded here
    served = load_checkpoint(out)
    for p in PROMPTS:
        assert served.tokenizer.encode(p) == SentencePieceTokenizer(str(sp_model)).encode(p)
    rng = np.random.default_rng(0)
    episode = Episode(images={c: rng.integers(0, 256, (20, 32, 32, 3), dtype=np.uint8) for c in served.config.cameras},
                      state=rng.normal(size=(20, 8)).astype(np.float32),
                      actions=rng.normal(size=(20, 7)).astype(np.float32), prompt=PROMPTS[0])
    obs = {"images": {c: rng.integers(0, 256, (32, 32, 3), dtype=np.uint8) for c in served.config.cameras},
           "state": rng.normal(size=8).astype(np.float32)}
    srv = ServerProcess(["--ckpt", str(out)])
    try:
        with ContextFlowClient(srv.url) as client:
            assert client.metadata["preset"] == "tiny"
            client.set_demo(episode)
            got = client.infer(obs, seed=3)
            other = client.infer({**obs, "prompt": PROMPTS[1]}, seed=3)
    finally:
        assert srv.stop() == 0
    assert got.shape == (50, 7) and np.isfinite(got).all()
    assert not np.allclose(got, other)  # the prompt reaches the model through the tokenizer

    from contextflow.protocol import parse_episode, parse_observation
    from contextflow.server.app import metadata_for
    from contextflow.server.config import ServerConfig
    from contextflow.server.loading import LoadedPolicy

    meta = metadata_for(LoadedPolicy(served, "trained", str(out), "fp32"), ServerConfig())
    demo = parse_episode(episode.to_wire(), meta)
    o = parse_observation(obs, meta).to_model(demo.prompt)
    want = served.sample_actions([o], [served.encode_demo(demo.to_wire())], noise=served.make_noise([3]))[0]
    np.testing.assert_allclose(got, want, atol=1e-5)


def test_resuming_a_run_from_before_numerics_keeps_its_numerics(tmp_path):
    """A run begun by the code before ModelConfig.numerics (no key in config.json, none in its model overrides)
    resumes with the legacy numerics its weights were trained with: the same losses as never stopping."""
    data = write_lerobot(tmp_path / "ds", make_episodes(tasks=2, per_task=3, length=14), version="v3.0")
    args = ["--data", str(data), "--preset", "tiny", "--steps", "3", "--batch-size", "2", "--save-every", "1",
            "--log-every", "1", "--no-progress", "--threads", "1"]
    from contextflow.train.recipes import get_recipe
    from contextflow.train.trainer import Trainer

    cfg = get_recipe("tiny", steps=3, batch_size=2, save_every=1, log_every=1)
    whole = Trainer(data, tmp_path / "whole", cfg, model_overrides={"numerics": "legacy"}, progress=False).train()
    old = tmp_path / "old"
    Trainer(data, old, cfg, model_overrides={"numerics": "legacy"}, progress=False).train(stop_at=1)
    for path in [old / "config.json", *old.glob("checkpoints/*/config.json")]:  # as the old code wrote them
        c = json.loads(path.read_text())
        del c["numerics"]
        path.write_text(json.dumps(c))
    for path in [old / "train_config.json", *old.glob("checkpoints/*/train_config.json")]:
        c = json.loads(path.read_text())
        c["model_overrides"] = {}
        path.write_text(json.dumps(c))
    assert load_checkpoint(old).config.numerics == "legacy"
    assert cli.main([*args, "--out", str(old), "--resume"]) == 0
    assert json.loads((old / "config.json").read_text())["numerics"] == "legacy"
    losses = [float(r.split(",")[1]) for r in (old / "loss.csv").read_text().splitlines()[1:]]
    assert losses == pytest.approx(whole.step_losses, rel=0, abs=0)
