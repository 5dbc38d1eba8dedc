"""Prompt tokenizers: byte-level by default (nothing to download), a SentencePiece model by path.

Token ids are padded to `max_text_tokens` with a validity mask; longer prompts are truncated (pi0 does the same).
A SentencePiece model (PaliGemma's `paligemma_tokenizer.model`, vocab 257,152, for weights from pi0) is used in
pi0's prompt format: the cleaned prompt (stripped, "_" and newlines -> spaces) with BOS, then the pieces of "\n",
right-padded with id 0 to 48. `save_checkpoint` copies the model file into the checkpoint folder
(`tokenizer.model`), so `contextflow-serve` tokenizes exactly as training did.
"""

from __future__ import annotations

import os

import numpy as np

PAD, BOS = 0, 1
BYTE_OFFSET = 3  # ids 0..2 reserved (pad, bos, spare); byte b -> b + 3, so the byte vocabulary is 259


class ByteTokenizer:
    vocab_size = 256 + BYTE_OFFSET

    def encode(self, text: str) -> list[int]:
        return [BOS] + [b + BYTE_OFFSET for b in text.encode("utf-8")]


def clean_prompt(text: str) -> str:
    """pi0's prompt cleaning: strip, and underscores and newlines become spaces."""
    return text.strip().replace("_", " ").replace("\n", " ")


class SentencePieceTokenizer:
    """pi0 / PaliGemma prompt format: BOS + pieces of the cleaned prompt + pieces of "\n"; `sentencepiece` is
    imported only when one is used."""

    def __init__(self, path: str) -> None:
        if not os.path.isfile(path):
            raise FileNotFoundError(f"tokenizer: SentencePiece model not found: {path}")
        try:
            import sentencepiece  # noqa: PLC0415 - optional dependency
        except ImportError as e:  # pragma: no cover - depends on the environment
            raise ImportError("tokenizer: a SentencePiece model needs `pip install sentencepiece`") from e
        try:
            self._sp = sentencepiece.SentencePieceProcessor(model_file=path)
        except (RuntimeError, OSError) as e:
            raise ValueError(f"tokenizer: {path} is not a SentencePiece model: {e}") from e
        if self._sp.bos_id() < 0:
            raise ValueError(f"tokenizer: {path} has no BOS piece (pi0's prompt format starts with BOS)")
        self.path = path
        self.vocab_size = int(self._sp.get_piece_size())
        self._newline = [int(i) for i in self._sp.encode("\n")]

    def encode(self, text: str) -> list[int]:
        return [int(self._sp.bos_id())] + [int(i) for i in self._sp.encode(clean_prompt(text))] + self._newline


def make_tokenizer(spec: str, vocab_size: int) -> ByteTokenizer | SentencePieceTokenizer:
    tok = ByteTokenizer() if spec == "byte" else SentencePieceTokenizer(spec)
    if tok.vocab_size > vocab_size:
        raise ValueError(f"tokenizer {spec!r} has {tok.vocab_size} ids but the model's vocab_size is {vocab_size}")
    return tok


def tokenize(tokenizer: ByteTokenizer | SentencePieceTokenizer, prompts: list[str],
             max_tokens: int) -> tuple[np.ndarray, np.ndarray]:
    """-> ids int64 [B, max_tokens], mask bool [B, max_tokens]."""
    ids = np.full((len(prompts), max_tokens), PAD, dtype=np.int64)
    mask = np.zeros((len(prompts), max_tokens), dtype=bool)
    for i, p in enumerate(prompts):
        t = tokenizer.encode(p)[:max_tokens]
        ids[i, : len(t)] = t
        mask[i, : len(t)] = True
    return ids, mask
