"""Weights from pi0 (paper Sec. 4 and Supp. S1): SigLIP, the Gemma-300M action expert and pi0's projections.

The paper starts SigLIP and the action expert from pi0 and trains the context expert and the compressors from
random weights. `import_pi0` reads a pi0 PyTorch checkpoint into a freshly built policy, in place:

    policy = build_policy(get_config("paper", cameras=..., state_dim=8, action_dim=7,
                                     tokenizer="paligemma_tokenizer.model"))
    report = import_pi0(policy, "pi0_base")   # a folder (model.safetensors + config.json) or a .safetensors file
    print(report.table())                      # loaded / left random / ignored, per part, in parameters

(`contextflow-train --recipe paper --init-pi0 PATH` does this, then puts LoRA on the action expert.)

Layouts read: openpi's converted folder (examples/convert_jax_model_to_pytorch.py: model.safetensors, config.json,
assets/) and LeRobot's (`lerobot/pi0`, `pi0_base`: the same key tree, optionally under `model.`, with
`time_mlp_*` for `action_time_mlp_*`, and the pre-4.52 transformers names `paligemma.vision_tower` /
`paligemma.language_model.model`). A sharded `model.safetensors.index.json` is read too. Nothing is unpickled:
.bin / .pt / .pth files are refused, so is a JAX (orbax) checkpoint, a pi0.5 file (adaRMS norms), a missing key,
a key of another shape (named, with both shapes) and a key no row of the table knows.

The mapping is data (`mapping`): each row is our parameter, its pi0 source key(s) and a transform:
  copy        the same tensor (cast to our dtype)
  unsqueeze0  SigLIP's position table [P, w] -> our [1, P, w]
  cat0        SigLIP's k_proj and v_proj stacked into our fused kv projection (k rows first)
  negate      action_out_proj: pi0 predicts noise - actions, we predict actions - noise (model/flow.py)
The policy must use `numerics="pi0"` (model/config.py): RMSNorm x * (1 + w), text embeddings x sqrt(width), the
time embedding of the noise level; then every imported weight computes what it computed in pi0
(tests/test_pi0_import.py checks SigLIP and the action expert against HF transformers to 1e-5).
The text embedding is seeded from PaliGemma's (`embed_tokens`, or the tied `lm_head`) when the policy uses a
SentencePiece tokenizer and the table has its shape; with the byte tokenizer its ids would not index that vocabulary.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field

import torch
from safetensors import SafetensorError, safe_open

from .experts import ACTION
from .policy import ContextFlowPolicy
from .registry import demo_encoder_parts

P = "paligemma_with_expert.paligemma.model."  # PaliGemma
V = P + "vision_tower.vision_model."  # SigLIP So400m/14
E = "paligemma_with_expert.gemma_expert.model."  # Gemma 300M action expert
LM = P + "language_model."  # Gemma 2B (not used: the context expert is random)
LM_HEAD = "paligemma_with_expert.paligemma.lm_head.weight"  # tied to LM.embed_tokens; saved instead of it at times

# report rows (our parts)
VISION, PROJECTOR, TEXT = "vision tower (SigLIP)", "projector (vision -> context)", "text embedding"
EXPERT, HEADS, READOUT = "action expert (Gemma)", "state / action / time projections", "action readout"
OUR_PARTS = {  # row -> our parameter prefixes
    VISION: ("vision.patch_embed.", "vision.pos_embed", "vision.blocks.", "vision.norm."),
    PROJECTOR: ("vision.projector.",),
    TEXT: ("text_embed.",),
    "context expert": (f"transformer.experts.{1 - ACTION}.",),
    **{row: tuple(f"demo_encoder.{p}" for p in prefixes) for row, prefixes in demo_encoder_parts().items()},
    EXPERT: (f"transformer.experts.{ACTION}.",),
    HEADS: ("head.state_proj.", "head.action_in.", "head.time_mlp_in.", "head.time_mlp_out."),
    READOUT: ("head.action_out.",),
}
# pi0 keys read nowhere, by what they are (prefix match on the canonical key)
IGNORED = (
    (LM, "Gemma 2B language model (context expert stays random)"),
    (LM_HEAD, "PaliGemma LM head (tied to embed_tokens)"),
    ("paligemma_with_expert.gemma_expert.lm_head.", "expert LM head (unused by pi0)"),
    (E + "embed_tokens.", "expert token embedding (unused by pi0)"),
    (V + "head.", "SigLIP pooling head (unused by pi0)"),
    ("normalize_inputs.", "LeRobot norm buffers (own stats used)"),
    ("normalize_targets.", "LeRobot norm buffers (own stats used)"),
    ("unnormalize_outputs.", "LeRobot norm buffers (own stats used)"),
)
BUFFERS = (".position_ids", ".inv_freq")  # non-trainable buffers some transformers versions save
EMBED_BYTE = "PaliGemma token embedding (byte tokenizer)"
ALIASES = (  # LeRobot / older transformers names -> openpi's (after the optional `model.` prefix is dropped)
    ("paligemma_with_expert.paligemma.vision_tower.", P + "vision_tower."),
    ("paligemma_with_expert.paligemma.multi_modal_projector.", P + "multi_modal_projector."),
    ("paligemma_with_expert.paligemma.language_model.model.", LM),
    ("paligemma_with_expert.paligemma.language_model.lm_head.", "paligemma_with_expert.paligemma.lm_head."),
    ("time_mlp_in.", "action_time_mlp_in."),
    ("time_mlp_out.", "action_time_mlp_out."),
)
PICKLE_SUFFIXES = (".bin", ".pt", ".pth", ".ckpt", ".pkl", ".pickle")


class Pi0ImportError(ValueError):
    """A pi0 checkpoint that cannot be imported; the message names the file or key and what is wrong."""


@dataclass(frozen=True)
class Entry:
    target: str  # our parameter (ContextFlowPolicy.state_dict name)
    sources: tuple[str, ...]  # pi0 key(s), canonical (openpi) names
    transform: str  # copy | unsqueeze0 | cat0 | negate
    part: str  # report row
    required: bool = True  # False: loaded when present with our shape, else left random (and said so)


def _linear(rows: list[Entry], target: str, source: str, part: str, bias: bool = True,
            transform: str = "copy", required: bool = True) -> None:
    rows.append(Entry(f"{target}.weight", (f"{source}.weight",), transform, part, required))
    if bias:
        rows.append(Entry(f"{target}.bias", (f"{source}.bias",), transform, part, required))


def mapping(policy: ContextFlowPolicy) -> list[Entry]:
    """Every imported parameter: target, pi0 source(s), transform, report row."""
    cfg = policy.config
    rows: list[Entry] = []
    _linear(rows, "vision.patch_embed", V + "embeddings.patch_embedding", VISION)
    rows.append(Entry("vision.pos_embed", (V + "embeddings.position_embedding.weight",), "unsqueeze0", VISION))
    for i in range(cfg.vision.depth):
        ours, theirs = f"vision.blocks.{i}.", f"{V}encoder.layers.{i}."
        _linear(rows, ours + "norm1", theirs + "layer_norm1", VISION)
        _linear(rows, ours + "attn.q", theirs + "self_attn.q_proj", VISION)
        for kind in ("weight", "bias"):
            rows.append(Entry(f"{ours}attn.kv.{kind}", (f"{theirs}self_attn.k_proj.{kind}",
                                                        f"{theirs}self_attn.v_proj.{kind}"), "cat0", VISION))
        _linear(rows, ours + "attn.out", theirs + "self_attn.out_proj", VISION)
        _linear(rows, ours + "norm2", theirs + "layer_norm2", VISION)
        _linear(rows, ours + "mlp.fc1", theirs + "mlp.fc1", VISION)
        _linear(rows, ours + "mlp.fc2", theirs + "mlp.fc2", VISION)
    _linear(rows, "vision.norm", V + "post_layernorm", VISION)
    _linear(rows, "vision.projector", P + "multi_modal_projector.linear", PROJECTOR, required=False)
    expert = f"transformer.experts.{ACTION}."
    for i in range(cfg.action.depth):
        ours, theirs = f"{expert}layers.{i}.", f"{E}layers.{i}."
        rows.append(Entry(ours + "input_norm.weight", (theirs + "input_layernorm.weight",), "copy", EXPERT))
        for a, b in (("q", "q_proj"), ("k", "k_proj"), ("v", "v_proj"), ("o", "o_proj")):
            _linear(rows, ours + a, f"{theirs}self_attn.{b}", EXPERT, bias=False)
        rows.append(Entry(ours + "post_norm.weight", (theirs + "post_attention_layernorm.weight",), "copy", EXPERT))
        for a in ("gate", "up", "down"):
            _linear(rows, f"{ours}mlp.{a}", f"{theirs}mlp.{a}_proj", EXPERT, bias=False)
    rows.append(Entry(expert + "final_norm.weight", (E + "norm.weight",), "copy", EXPERT))
    for ours, theirs in (("state_proj", "state_proj"), ("action_in", "action_in_proj"),
                         ("time_mlp_in", "action_time_mlp_in"), ("time_mlp_out", "action_time_mlp_out")):
        _linear(rows, f"head.{ours}", theirs, HEADS)
    if policy.head.pi0_readout:  # the flow head's velocity; the l1 / diffusion readouts predict other things
        _linear(rows, "head.action_out", "action_out_proj", READOUT, transform="negate")
    if cfg.tokenizer != "byte":
        rows.append(Entry("text_embed.weight", (LM + "embed_tokens.weight",), "copy", TEXT, required=False))
    return rows


# ---- reading -------------------------------------------------------------------------------------------------------
class _Tensors:
    """The tensors of one checkpoint (one file or a sharded index), read lazily by name; shapes from the headers."""

    def __init__(self, files: list[str]) -> None:
        self.where: dict[str, str] = {}
        self.shapes: dict[str, tuple[int, ...]] = {}
        self.dtypes: set[str] = set()
        for path in files:
            try:
                with safe_open(path, framework="pt", device="cpu") as f:
                    for k in f.keys():
                        if k in self.where:
                            raise Pi0ImportError(f"pi0 import: key {k} is in both {self.where[k]} and {path}")
                        sl = f.get_slice(k)
                        self.where[k], self.shapes[k] = path, tuple(sl.get_shape())
                        self.dtypes.add(str(sl.get_dtype()))
            except SafetensorError as e:
                raise Pi0ImportError(f"pi0 import: {path} is not a readable safetensors file ({e}); nothing is "
                                     "unpickled, so a pickle checkpoint must be converted to safetensors first") from e

    def get(self, key: str) -> torch.Tensor:
        with safe_open(self.where[key], framework="pt", device="cpu") as f:
            return f.get_tensor(key)


def _files(path: str) -> tuple[list[str], str | None]:
    """-> (safetensors files, config.json or None); refuses what is not a safetensors checkpoint."""
    if not os.path.exists(path):
        raise Pi0ImportError(f"pi0 import: {path} not found")
    folder = path if os.path.isdir(path) else os.path.dirname(path)
    config = os.path.join(folder, "config.json")
    config = config if os.path.isfile(config) else None
    if os.path.isfile(path):
        if path.endswith(".safetensors.index.json"):
            return _sharded(path), config
        if path.lower().endswith(PICKLE_SUFFIXES):
            raise Pi0ImportError(f"pi0 import: {path} is a pickle file; nothing is unpickled here: convert it to "
                                 "safetensors (openpi: examples/convert_jax_model_to_pytorch.py)")
        return [path], config
    single, index = os.path.join(path, "model.safetensors"), os.path.join(path, "model.safetensors.index.json")
    if os.path.isfile(single):
        return [single], config
    if os.path.isfile(index):
        return _sharded(index), config
    names = sorted(os.listdir(path))
    pickles = [n for n in names if n.lower().endswith(PICKLE_SUFFIXES)]
    if pickles:
        raise Pi0ImportError(f"pi0 import: {path} holds {', '.join(pickles[:3])}, not model.safetensors; nothing is "
                             "unpickled here: convert it to safetensors first")
    if "params" in names or "_CHECKPOINT_METADATA" in names:
        raise Pi0ImportError(f"pi0 import: {path} looks like an openpi JAX (orbax) checkpoint; convert it with "
                             "openpi's examples/convert_jax_model_to_pytorch.py, then pass the output folder")
    raise Pi0ImportError(f"pi0 import: {path} has no model.safetensors (found: {', '.join(names[:8]) or 'nothing'})")


def _sharded(index: str) -> list[str]:
    try:
        with open(index) as f:
            weight_map = json.load(f)["weight_map"]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise Pi0ImportError(f"pi0 import: cannot read the shard index {index}: {e}") from e
    folder = os.path.dirname(index)
    files = sorted({os.path.join(folder, v) for v in weight_map.values()})
    missing = [f for f in files if not os.path.isfile(f)]
    if missing:
        raise Pi0ImportError(f"pi0 import: {index} names shards that are missing: {', '.join(missing[:3])}")
    return files


def _read_config(path: str | None) -> dict:
    if path is None:
        return {}
    try:
        with open(path) as f:
            cfg = json.load(f)
    except (OSError, ValueError) as e:
        raise Pi0ImportError(f"pi0 import: invalid {path}: {e}") from e
    if not isinstance(cfg, dict):
        raise Pi0ImportError(f"pi0 import: {path} is not a JSON object")
    if cfg.get("pi05") is True or str(cfg.get("type", "")).startswith("pi05"):
        raise Pi0ImportError(f"pi0 import: {path} describes a pi0.5 model; only pi0 is supported (pi0.5's action "
                             "expert takes the time through adaRMS norms, ContextFlow's through action_time_mlp_*)")
    return cfg


def _canonical(keys: list[str]) -> tuple[dict[str, str], str]:
    """file key -> canonical (openpi) key, and the layout it looks like."""
    out: dict[str, str] = {}
    seen: dict[str, str] = {}
    layout = "openpi"
    for k in keys:
        c = k
        if c.startswith("model."):
            c, layout = c[len("model."):], "lerobot"
        for old, new in ALIASES:
            if c.startswith(old):
                c, layout = new + c[len(old):], "lerobot"
                break
        if c in seen:
            raise Pi0ImportError(f"pi0 import: keys {seen[c]} and {k} both name {c}")
        out[k], seen[c] = c, k
    return out, layout


def _ignored_reason(key: str) -> str | None:
    if key.endswith(BUFFERS):
        return "buffers (recomputed, not weights)"
    for prefix, reason in IGNORED:
        if key.startswith(prefix):
            return reason
    return None


# ---- the import ----------------------------------------------------------------------------------------------------
def _apply(transform: str, tensors: list[torch.Tensor]) -> torch.Tensor:
    if transform == "copy":
        return tensors[0]
    if transform == "unsqueeze0":
        return tensors[0].unsqueeze(0)
    if transform == "cat0":
        return torch.cat(tensors, 0)
    if transform == "negate":
        return -tensors[0]
    raise ValueError(f"pi0 import: unknown transform {transform!r}")


def _result_shape(transform: str, shapes: list[tuple[int, ...]]) -> tuple[int, ...] | None:
    if transform in ("copy", "negate"):
        return shapes[0]
    if transform == "unsqueeze0":
        return (1, *shapes[0])
    if transform == "cat0":
        rest = {s[1:] for s in shapes}
        return (sum(s[0] for s in shapes), *shapes[0][1:]) if len(rest) == 1 else None
    return None


@dataclass
class Pi0Report:
    """What an import did: per part of our model the parameters loaded and left random; per reason the pi0
    parameters ignored. `loaded` maps each of our parameters to its pi0 source key(s)."""

    path: str
    layout: str
    file_dtypes: list[str]
    pi0_config: dict
    loaded: dict[str, tuple[str, ...]] = field(default_factory=dict)
    parts: dict[str, list[int]] = field(default_factory=dict)  # part -> [loaded, left random]
    ignored: dict[str, list[int]] = field(default_factory=dict)  # reason -> [parameters, tensors]
    notes: list[str] = field(default_factory=list)

    def table(self) -> str:
        """Parameters per part: ours loaded from pi0 or left random, then pi0's ignored (with tensor counts)."""
        def n(x: int) -> str:
            return f"{x:>15,d}" if x else f"{'-':>15s}"

        rows = [(part, loaded, rand, 0) for part, (loaded, rand) in self.parts.items() if loaded or rand]
        rows += [(f"pi0 {reason} ({tensors} tensors)", 0, 0, count)
                 for reason, (count, tensors) in self.ignored.items()]
        rows.append(("total", *(sum(r[i] for r in rows) for i in (1, 2, 3))))
        width = max(len(r[0]) for r in rows)
        lines = [f"pi0 import from {self.path} ({self.layout} layout, {', '.join(self.file_dtypes)})",
                 f"  {'part':{width}s} {'loaded':>15s} {'left random':>15s} {'ignored':>15s}"]
        lines += [f"  {label:{width}s} {n(a)} {n(b)} {n(c)}" for label, a, b, c in rows]
        lines += [f"  note: {x}" for x in self.notes]
        return "\n".join(lines)


def import_pi0(policy: ContextFlowPolicy, path: str | os.PathLike) -> Pi0Report:
    """Load pi0's SigLIP, projector, action expert and projections (and the text embedding, see the module
    docstring) into `policy` in place; everything else keeps its random init. All checks run before any weight
    is written, so a refused import leaves the policy as it was. -> the report (`.table()` to print)."""
    path = os.fspath(path)
    cfg = policy.config
    if cfg.numerics != "pi0":
        raise Pi0ImportError(f"pi0 import: the policy uses numerics={cfg.numerics!r}; pi0's weights mean what they "
                             "mean only with numerics='pi0' (model/config.py)")
    files, config_path = _files(path)
    pi0_config = _read_config(config_path)
    tensors = _Tensors(files)
    canon, layout = _canonical(list(tensors.where))
    by_canon = {c: k for k, c in canon.items()}
    adarms = [k for k in by_canon if "layernorm.dense." in k or ".norm.dense." in k]
    if adarms:
        raise Pi0ImportError(f"pi0 import: {path} is a pi0.5 checkpoint (adaRMS norms, e.g. {adarms[0]}); only "
                             "pi0 is supported")
    if LM + "embed_tokens.weight" not in by_canon and LM_HEAD in by_canon:  # tied weights saved once, as lm_head
        by_canon[LM + "embed_tokens.weight"] = by_canon.pop(LM_HEAD)
    ours = policy.state_dict()
    shape_of = {c: tensors.shapes[k] for c, k in by_canon.items()}

    plan, problems_missing, problems_shape, notes = [], [], [], []
    skipped: dict[str, str] = {}  # optional source key -> why it was not used
    for e in mapping(policy):
        if e.target not in ours:
            raise Pi0ImportError(f"pi0 import: internal: the mapping names {e.target}, which the model lacks")
        absent = [s for s in e.sources if s not in shape_of]
        if absent:
            if e.required:
                problems_missing += [by_canon.get(s, s) for s in absent]
            else:
                notes.append(f"{e.part}: {absent[0]} not in the file: left random")
            continue
        got = _result_shape(e.transform, [shape_of[s] for s in e.sources])
        want = tuple(ours[e.target].shape)
        if got != want:
            srcs = ", ".join(f"{by_canon[s]} {list(shape_of[s])}" for s in e.sources)
            msg = f"{srcs} -> {e.target}: pi0 has {list(got) if got else 'incompatible shapes'}, ours {list(want)}"
            if e.required:
                problems_shape.append(msg)
            else:
                for s in e.sources:
                    skipped[s] = f"{e.part} (shape does not fit ours)"
                notes.append(f"{e.part}: {msg}: left random")
            continue
        plan.append(e)
    if problems_missing:
        raise Pi0ImportError(f"pi0 import: {path} lacks {len(problems_missing)} required key(s): "
                             + ", ".join(problems_missing[:8]) + (" ..." if len(problems_missing) > 8 else "")
                             + f" (is it a pi0 checkpoint of this preset's sizes ({cfg.preset})?)")
    if problems_shape:
        raise Pi0ImportError(f"pi0 import: {len(problems_shape)} shape mismatch(es) against preset {cfg.preset!r}: "
                             + "; ".join(problems_shape[:5]) + (" ..." if len(problems_shape) > 5 else ""))

    used = {s for e in plan for s in e.sources}
    ignored: dict[str, list[int]] = {}
    unknown = []
    for c in sorted(by_canon):
        if c in used:
            continue
        if c in skipped:
            reason = skipped[c]
        elif c == LM + "embed_tokens.weight":
            reason = EMBED_BYTE
        else:
            reason = _ignored_reason(c)
        if reason is None:
            unknown.append(by_canon[c])
            continue
        numel = 1
        for d in shape_of[c]:
            numel *= d
        row = ignored.setdefault(reason, [0, 0])
        row[0] += numel
        row[1] += 1
    if unknown:
        raise Pi0ImportError(f"pi0 import: {path} holds {len(unknown)} key(s) that are not part of pi0's key tree "
                             f"(a different model?): " + ", ".join(unknown[:8]) + (" ..." if len(unknown) > 8 else ""))

    # every parameter of a part we load must be written (nothing of a loaded part silently stays random)
    planned = {e.target for e in plan}
    for part in (VISION, EXPERT, HEADS) + ((READOUT,) if policy.head.pi0_readout else ()):
        left = [k for k in ours if k.startswith(OUR_PARTS[part]) and k not in planned]
        if left:
            raise Pi0ImportError(f"pi0 import: internal: {part} parameters without a source: {', '.join(left[:5])}")

    with torch.no_grad():
        params = dict(policy.named_parameters())
        for e in plan:
            value = _apply(e.transform, [tensors.get(by_canon[s]) for s in e.sources])
            target = params[e.target]
            target.copy_(value.to(device=target.device, dtype=target.dtype))

    report = Pi0Report(path, layout, sorted(tensors.dtypes), pi0_config,
                       loaded={e.target: tuple(by_canon[s] for s in e.sources) for e in plan}, notes=notes)
    for part, prefixes in OUR_PARTS.items():
        names = [k for k in params if k.startswith(prefixes)]
        loaded = sum(params[k].numel() for k in names if k in planned)
        report.parts[part] = [loaded, sum(params[k].numel() for k in names) - loaded]
    report.ignored = ignored
    covered = sum(v[0] + v[1] for v in report.parts.values())
    total = sum(p.numel() for p in params.values())
    if covered != total:  # a part of the model no row names: still reported, never silently
        report.parts["other"] = [0, total - covered]
    if cfg.tokenizer == "byte":
        report.notes.append("byte tokenizer: the text embedding stays random (pass a SentencePiece tokenizer, "
                            "PaliGemma's, to seed it from pi0)")
    return report
