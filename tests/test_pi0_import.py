"""Importing pi0 weights (model/pi0.py): outputs equal HF transformers' SigLIP and Gemma on the same weights, both
layouts, every key accounted for, and clear refusals. The checkpoints are stand-ins written by pi0_fixtures.py at
`tiny` sizes (pi0's key tree, shapes scaled from the config)."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
import torch.nn.functional as F
from safetensors.torch import load_file, save_file

pytest.importorskip("transformers")
from pi0_fixtures import E, LM, P, V, pi0_tensors, train_sentencepiece, write_pi0  # noqa: E402

from contextflow.model import build_policy, get_config, load_checkpoint, save_checkpoint  # noqa: E402
from contextflow.model.experts import ACTION  # noqa: E402
from contextflow.model.pi0 import EXPERT, HEADS, READOUT, TEXT, VISION, Pi0ImportError, import_pi0  # noqa: E402


pytestmark = pytest.mark.usefixtures("one_torch_thread")


@pytest.fixture(scope="module")
def cfg():
    return get_config("tiny")


@pytest.fixture(scope="module")
def stand(cfg):
    return pi0_tensors(cfg, seed=0)


@pytest.fixture(scope="module")
def openpi(stand, tmp_path_factory):
    return write_pi0(tmp_path_factory.mktemp("pi0") / "openpi", stand.tensors)


def _imported(cfg, path, seed=1):
    policy = build_policy(cfg, seed=seed)
    return policy, import_pi0(policy, path)


def test_vision_encoder_equals_transformers_siglip_and_projector(cfg, stand, openpi):
    policy, _ = _imported(cfg, openpi)
    images = torch.from_numpy(np.random.default_rng(0).integers(0, 256, (3, *cfg.image_size, 3), dtype=np.uint8))
    with torch.no_grad():
        ours = policy.vision(images)
        pixels = images.permute(0, 3, 1, 2).float() * (2.0 / 255.0) - 1.0  # pi0's [-1, 1]
        theirs = stand.siglip(pixel_values=pixels).last_hidden_state
        proj = P + "multi_modal_projector.linear."
        theirs = F.linear(theirs, stand.tensors[proj + "weight"], stand.tensors[proj + "bias"])
    assert theirs.abs().max() > 0.5  # a real signal, not a vanishing one
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


@pytest.mark.parametrize("offset", [0, 5])
def test_action_expert_equals_transformers_gemma(cfg, stand, openpi, offset):
    """Our joint transformer restricted to the action expert (each token its own block: causal, as HF's default
    mask) computes what HF's GemmaModel computes: (1 + w) norms, gated GELU-tanh MLP, split-halves RoPE, q scaling."""
    policy, _ = _imported(cfg, openpi)
    t = 9
    x = torch.randn(2, t, cfg.action.width, generator=torch.Generator().manual_seed(3))
    positions = torch.arange(offset, offset + t)[None].expand(2, -1)
    with torch.no_grad():
        past = None
        if offset:  # RoPE positions offset by earlier tokens held in a cache
            pre = torch.randn(2, offset, cfg.action.width)
            _, past = policy.transformer([(pre[:, i:i + 1], ACTION, i) for i in range(offset)],
                                         torch.ones(2, offset, dtype=torch.bool))
        outs, _ = policy.transformer([(x[:, i:i + 1], ACTION, offset + i) for i in range(t)],
                                     torch.ones(2, t, dtype=torch.bool), past=past, want_kv=False)
        ours = torch.cat(outs, 1)
        if offset:  # HF sees the same prefix + tokens in one causal pass; compare the new tokens
            theirs = stand.expert(inputs_embeds=torch.cat([pre, x], 1)).last_hidden_state[:, offset:]
        else:
            theirs = stand.expert(inputs_embeds=x, position_ids=positions).last_hidden_state
    assert theirs.abs().max() > 0.5
    torch.testing.assert_close(ours, theirs, atol=1e-5, rtol=1e-5)


def test_every_key_is_loaded_or_reported_ignored(cfg, stand, openpi):
    policy, report = _imported(cfg, openpi)
    file = load_file(str(openpi / "model.safetensors"))
    loaded_sources = {s for srcs in report.loaded.values() for s in srcs}
    ignored_numel = sum(v[0] for v in report.ignored.values())
    assert sum(file[k].numel() for k in loaded_sources) + ignored_numel == sum(v.numel() for v in file.values())
    assert sum(v[1] for v in report.ignored.values()) == len(file) - len(loaded_sources)
    # nothing of a loaded part stays random, and every loaded parameter holds its source
    for part in (VISION, EXPERT, HEADS, READOUT):
        loaded, random = report.parts[part]
        assert loaded > 0 and random == 0, part
    state = policy.state_dict()
    for target, sources in report.loaded.items():
        src = torch.cat([file[s] for s in sources], 0) if len(sources) > 1 else file[sources[0]]
        if target == "vision.pos_embed":
            src = src[None]
        if target.startswith("head.action_out."):
            src = -src  # pi0 predicts noise - actions
        assert torch.equal(state[target], src), target
    # the context expert and the compressors stay random (the paper's init)
    for part in ("context expert", "image compressor", "state compressor", "action compressor"):
        assert report.parts[part][0] == 0 and report.parts[part][1] > 0
    table = report.table()
    for word in ("loaded", "left random", "ignored", VISION, EXPERT, "context expert", "Gemma 2B language model"):
        assert word in table


def test_lerobot_layout_loads_the_same_weights(cfg, stand, openpi, tmp_path):
    lerobot = write_pi0(tmp_path / "lerobot", stand.tensors, layout="lerobot")
    assert any(k.startswith("model.time_mlp_in") for k in load_file(str(lerobot / "model.safetensors")))
    a, ra = _imported(cfg, openpi)
    b, rb = _imported(cfg, lerobot)
    assert ra.layout == "openpi" and rb.layout == "lerobot"
    sa, sb = a.state_dict(), b.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in ra.loaded)
    # and a bare .safetensors file path, in bf16 (cast on load)
    c = tmp_path / "bf16"
    write_pi0(c, stand.tensors, dtype=torch.bfloat16)
    p, rc = _imported(cfg, c / "model.safetensors")
    assert rc.file_dtypes == ["BF16"]
    key = f"transformer.experts.{ACTION}.layers.0.mlp.up.weight"
    assert torch.equal(p.state_dict()[key], sa[key].bfloat16().float())


def test_sharded_index_is_read(cfg, stand, openpi, tmp_path):
    keys = sorted(stand.tensors)
    half = len(keys) // 2
    folder = tmp_path / "sharded"
    folder.mkdir()
    weight_map = {}
    for name, part in (("model-00001-of-00002.safetensors", keys[:half]), ("model-00002-of-00002.safetensors",
                                                                           keys[half:])):
        save_file({k: stand.tensors[k] for k in part}, str(folder / name))
        weight_map.update({k: name for k in part})
    (folder / "model.safetensors.index.json").write_text(json.dumps({"weight_map": weight_map}))
    a, _ = _imported(cfg, openpi)
    b, rb = _imported(cfg, folder)
    assert all(torch.equal(a.state_dict()[k], b.state_dict()[k]) for k in rb.loaded)


def test_text_embedding_is_seeded_with_a_sentencepiece_tokenizer(tmp_path):
    sp = train_sentencepiece(tmp_path / "tok.model")
    from contextflow.model.text import SentencePieceTokenizer

    vocab = SentencePieceTokenizer(str(sp)).vocab_size
    cfg = get_config("tiny", tokenizer=str(sp), vocab_size=vocab)
    stand = pi0_tensors(cfg, vocab=vocab)
    path = write_pi0(tmp_path / "ck", stand.tensors)
    policy, report = _imported(cfg, path)
    assert report.parts[TEXT] == [vocab * cfg.context.width, 0]
    assert torch.equal(policy.text_embed.weight, stand.tensors[LM + "embed_tokens.weight"])
    # pi0 scales language embeddings by sqrt(width) (image tokens are not)
    ids = torch.tensor([[2, 5, 7]])
    torch.testing.assert_close(policy.text_embed(ids), stand.tensors[LM + "embed_tokens.weight"][ids]
                               * cfg.context.width ** 0.5)
    # the tied weights saved once as lm_head (as a save with deduplication does)
    tied = dict(stand.tensors)
    tied["paligemma_with_expert.paligemma.lm_head.weight"] = tied.pop(LM + "embed_tokens.weight")
    q, rq = _imported(cfg, write_pi0(tmp_path / "tied", tied))
    assert torch.equal(q.text_embed.weight, policy.text_embed.weight) and rq.parts[TEXT][1] == 0


def test_imported_policy_samples_and_round_trips(cfg, openpi, tmp_path):
    policy, _ = _imported(cfg, openpi)
    from test_model_common import make_demo, make_obs

    rng = np.random.default_rng(0)
    demo, obs = make_demo(cfg, rng), make_obs(cfg, rng)
    noise = policy.make_noise([1])
    a = policy.sample_actions([obs], [policy.encode_demo(demo)], noise=noise)
    assert np.isfinite(a).all()
    save_checkpoint(policy, tmp_path / "ck")
    again = load_checkpoint(tmp_path / "ck")
    assert again.config.numerics == "pi0"
    np.testing.assert_array_equal(again.sample_actions([obs], [again.encode_demo(demo)], noise=noise), a)


# ---- refusals ------------------------------------------------------------------------------------------------------
def _write(tmp_path, tensors, name="bad"):
    return write_pi0(tmp_path / name, tensors)


def test_missing_key_is_named(cfg, stand, tmp_path):
    t = dict(stand.tensors)
    del t[E + "layers.1.post_attention_layernorm.weight"]
    with pytest.raises(Pi0ImportError, match=r"lacks 1 required key.*layers\.1\.post_attention_layernorm"):
        _imported(cfg, _write(tmp_path, t))


def test_shape_mismatch_names_the_key_and_both_shapes(cfg, stand, tmp_path):
    t = dict(stand.tensors)
    t[E + "layers.0.mlp.up_proj.weight"] = torch.zeros(cfg.action.mlp + 8, cfg.action.width)
    with pytest.raises(Pi0ImportError, match=r"up_proj\.weight \[72, 32\].*pi0 has \[72, 32\], ours \[64, 32\]"):
        _imported(cfg, _write(tmp_path, t))


def test_refused_import_leaves_the_policy_untouched(cfg, stand, tmp_path):
    t = dict(stand.tensors)
    t["action_out_proj.weight"] = torch.zeros(3, 3)
    policy = build_policy(cfg, seed=1)
    before = {k: v.clone() for k, v in policy.state_dict().items()}
    with pytest.raises(Pi0ImportError, match="action_out_proj.weight"):
        import_pi0(policy, _write(tmp_path, t))
    assert all(torch.equal(before[k], v) for k, v in policy.state_dict().items())


def test_unknown_key_is_refused_not_skipped(cfg, stand, tmp_path):
    t = dict(stand.tensors)
    t["paligemma_with_expert.some_new_adapter.weight"] = torch.zeros(4)
    with pytest.raises(Pi0ImportError, match="not part of pi0's key tree.*some_new_adapter"):
        _imported(cfg, _write(tmp_path, t))


def test_pi05_is_refused(cfg, stand, tmp_path):
    t = dict(stand.tensors)
    t[E + "layers.0.input_layernorm.dense.weight"] = torch.zeros(3 * cfg.action.width, cfg.action.width)
    with pytest.raises(Pi0ImportError, match="pi0.5"):
        _imported(cfg, _write(tmp_path, t))
    folder = _write(tmp_path, stand.tensors, "pi05cfg")
    (folder / "config.json").write_text(json.dumps({"type": "pi05"}))
    with pytest.raises(Pi0ImportError, match="pi0.5"):
        _imported(cfg, folder)


def test_non_safetensors_files_are_refused_and_never_unpickled(cfg, tmp_path):
    pickled = tmp_path / "pickled"
    pickled.mkdir()
    (pickled / "pytorch_model.bin").write_bytes(b"\x80\x04not really")
    with pytest.raises(Pi0ImportError, match="pytorch_model.bin.*nothing is unpickled"):
        _imported(cfg, pickled)
    with pytest.raises(Pi0ImportError, match="pickle file"):
        _imported(cfg, pickled / "pytorch_model.bin")
    fake = tmp_path / "fake"
    fake.mkdir()
    (fake / "model.safetensors").write_bytes(b"PK\x03\x04 a zip, not safetensors")
    with pytest.raises(Pi0ImportError, match="not a readable safetensors file"):
        _imported(cfg, fake)
    jax = tmp_path / "jax"
    (jax / "params").mkdir(parents=True)
    with pytest.raises(Pi0ImportError, match="JAX"):
        _imported(cfg, jax)
    with pytest.raises(Pi0ImportError, match="not found"):
        _imported(cfg, tmp_path / "nowhere")


def test_legacy_numerics_are_refused(cfg, openpi):
    with pytest.raises(Pi0ImportError, match="numerics"):
        _imported(cfg.replace(numerics="legacy"), openpi)


def test_paper_preset_mapping_covers_the_paper_shapes():
    """The mapping at paper size (built on the meta device: no memory): pi0's published shapes."""
    from contextflow.model.pi0 import mapping
    from contextflow.model.policy import ContextFlowPolicy

    with torch.device("meta"):
        policy = ContextFlowPolicy(get_config("paper"))
    rows = {e.target: e for e in mapping(policy)}
    state = policy.state_dict()
    assert state["vision.patch_embed.weight"].shape == (1152, 3, 14, 14)
    assert rows["vision.pos_embed"].sources == (V + "embeddings.position_embedding.weight",)
    assert state["vision.pos_embed"].shape == (1, 256, 1152)
    assert state["vision.projector.weight"].shape == (2048, 1152)
    assert state[f"transformer.experts.{ACTION}.layers.17.q.weight"].shape == (2048, 1024)
    assert state[f"transformer.experts.{ACTION}.layers.17.mlp.down.weight"].shape == (1024, 4096)
    assert state["head.time_mlp_in.weight"].shape == (1024, 2048)
    assert state["head.action_out.weight"].shape == (32, 1024)
    assert len([t for t in rows if t.startswith("vision.blocks.")]) == 27 * 14  # 7 modules x (weight, bias)
    assert len([t for t in rows if t.startswith(f"transformer.experts.{ACTION}.")]) == 18 * 9 + 1


def test_action_tokens_and_readout_are_pi0s_suffix(cfg, stand, openpi):
    """Action tokens: pi0's action_time_mlp over [action_in_proj(x), sin-cos(noise level t = 1 - s)] with the
    embedding computed in float64 (openpi's create_sinusoidal_pos_embedding); the readout is minus pi0's velocity."""
    policy, _ = _imported(cfg, openpi)
    w, h = cfg.action.width, cfg.action_horizon
    g = torch.Generator().manual_seed(5)
    x, s = torch.randn(3, h, cfg.pad_dim, generator=g), torch.tensor([0.0, 0.3, 0.9])
    t = (1.0 - s).double().numpy()
    period = 4e-3 * (4.0 / 4e-3) ** np.linspace(0.0, 1.0, w // 2)
    angle = (2 * np.pi / period)[None] * t[:, None]
    temb = torch.from_numpy(np.concatenate([np.sin(angle), np.cos(angle)], 1)).float()
    tt = stand.tensors
    a = F.linear(x, tt["action_in_proj.weight"], tt["action_in_proj.bias"])
    hid = F.silu(F.linear(torch.cat([a, temb[:, None].expand_as(a)], -1), tt["action_time_mlp_in.weight"],
                          tt["action_time_mlp_in.bias"]))
    theirs = F.linear(hid, tt["action_time_mlp_out.weight"], tt["action_time_mlp_out.bias"])
    with torch.no_grad():
        torch.testing.assert_close(policy.head.embed_actions(x, s), theirs, atol=1e-5, rtol=1e-5)
        out = torch.randn(3, h, w, generator=g)
        velocity_pi0 = F.linear(out, tt["action_out_proj.weight"], tt["action_out_proj.bias"])  # noise - actions
        dims = policy.head.real_dims("cpu")
        torch.testing.assert_close(policy.head.readout(out), -velocity_pi0 * dims, atol=1e-6, rtol=1e-6)
        state = torch.randn(3, cfg.pad_dim, generator=g)
        torch.testing.assert_close(policy.head.embed_state(state)[:, 0],
                                   F.linear(state, tt["state_proj.weight"], tt["state_proj.bias"]))


# ---- numerics: pi0's for new models, the old ones for old checkpoints -------------------------------------------
def test_config_json_without_numerics_is_legacy_and_loads_unchanged(tmp_path):
    from test_model_common import make_demo, make_obs

    old = build_policy(get_config("tiny", numerics="legacy"), seed=4)
    assert torch.equal(old.transformer.experts[0].final_norm.weight, torch.ones(32))  # x * w, w from 1
    save_checkpoint(old, tmp_path / "old")
    cfg = json.loads((tmp_path / "old" / "config.json").read_text())
    del cfg["numerics"]  # as written before the field existed
    (tmp_path / "old" / "config.json").write_text(json.dumps(cfg))
    again = load_checkpoint(tmp_path / "old")
    assert again.config.numerics == "legacy"
    rng = np.random.default_rng(2)
    demo, obs = make_demo(old.config, rng), make_obs(old.config, rng)
    noise = old.make_noise([3])
    np.testing.assert_array_equal(again.sample_actions([obs], [again.encode_demo(demo)], noise=noise),
                                  old.sample_actions([obs], [old.encode_demo(demo)], noise=noise))
    new = build_policy("tiny")
    assert new.config.numerics == "pi0" and torch.equal(new.transformer.experts[0].final_norm.weight, torch.zeros(32))


def test_old_sentencepiece_config_is_refused_by_name():
    from contextflow.model import ModelConfig

    d = get_config("tiny", tokenizer="/somewhere/tok.model").to_dict()
    del d["numerics"]
    with pytest.raises(ValueError, match="pre-pi0 prompt format"):
        ModelConfig.from_dict(d)
