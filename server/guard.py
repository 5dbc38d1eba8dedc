"""What may reach the model and what may leave it: inputs within the checkpoint's normalization, finite encodings.

The protocol validators (protocol/messages.py) refuse NaN and inf, but a finite 3e38 passes them and overflows the
model's activations: every request on such a demo would fail. So the server refuses, with `invalid_field` naming
the field, values more than `max_normalized_abs` of the checkpoint's standard deviations from its mean (demo and
observation states, demo actions, RTC's previous actions), and a demo whose encoding is not finite. What is left
(a row whose actions still come out non-finite) is the model's one guard, `NonFiniteActions` (model/policy.py),
which the batcher turns into that row's error."""

from __future__ import annotations

from typing import Any

import numpy as np

from ..protocol import Episode, Observation, ValidationError


def check_normalized(values: np.ndarray, mean: np.ndarray, std: np.ndarray, bound: float, field: str) -> None:
    """Refuse `values` [..., dim] (robot units) whose z-score (x - mean) / (std + 1e-6) is beyond `bound`, or not
    finite; bound 0 checks finiteness alone."""
    from ..model.normalize import EPS

    with np.errstate(over="ignore", invalid="ignore"):
        z = np.abs((np.asarray(values, np.float32) - mean) / (std + EPS))
    ok = np.isfinite(z) if not bound else z <= bound  # NaN compares False: refused either way
    if ok.all():
        return
    where = np.unravel_index(int(np.argmin(ok)), z.shape)
    value = float(np.asarray(values)[where])
    at = f"row {where[0]}, dim {where[-1]}" if len(where) > 1 else f"dim {where[0]}"
    limit = (f"within {bound:g} standard deviations of the checkpoint's normalization mean (--max-normalized-abs)"
             if bound else "values whose normalized form is finite")
    raise ValidationError(f"expected {limit}, got {value:.4g} at {at}", field)


def check_demo(episode: Episode, stats: Any, bound: float, field: str = "demo") -> None:
    check_normalized(episode.state, stats.state_mean, stats.state_std, bound, f"{field}.state")
    check_normalized(episode.actions, stats.action_mean, stats.action_std, bound, f"{field}.actions")


def check_observation(obs: Observation, stats: Any, bound: float, message: Any) -> None:
    """`message` is the frame the observation came from: the fields are named as the client sent them."""
    infer_op = isinstance(message, dict) and message.get("op") == "infer"
    prefix, raw = ("obs.", message.get("obs")) if infer_op else ("", message)
    state_key = "observation/state" if isinstance(raw, dict) and "observation/state" in raw else "state"
    check_normalized(obs.state, stats.state_mean, stats.state_std, bound, prefix + state_key)
    if obs.rtc is not None:
        check_normalized(obs.rtc.prev_actions, stats.action_mean, stats.action_std, bound, prefix + "rtc.prev_actions")


def encoding_is_finite(cache: Any) -> bool:
    """Whether a DemoCache's KV (block-causal) or compressed tokens (paper) are all finite."""
    tensors = [cache.tokens] if cache.tokens is not None else []
    if cache.kv is not None:
        tensors += [*cache.kv.keys, *cache.kv.values]
    return all(bool(t.isfinite().all()) for t in tensors)
