"""Host-side tokenisers: CLIP's byte-level BPE (``tokenizers``) and T5's SentencePiece (``sentencepiece``).

Both reproduce transformers' tokenisers called with ``padding="max_length", truncation=True``: CLIP adds
``<|startoftext|>``/``<|endoftext|>`` and pads with its pad token; T5 appends ``</s>`` and pads with ``<pad>``.
"""

from __future__ import annotations

import hashlib
import json
import os
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from ._checkpoint import CheckpointError

__all__ = ["CLIPTokenizer", "T5Tokenizer", "load_clip_tokenizer", "load_t5_tokenizer"]

_CLIP_SPLIT = r"""<\|startoftext\|>|<\|endoftext\|>|'s|'t|'re|'ve|'m|'ll|'d|[\p{L}]+|[\p{N}]|[^\s\p{L}\p{N}]+"""
_HUGE = 10**6  # transformers writes model_max_length = 1e30 when unknown


def _token_str(value: Any) -> str | None:
    if value is None:
        return None
    if isinstance(value, Mapping):  # AddedToken serialised as a dict
        return str(value.get("content"))
    return str(value)


def _special_tokens(folder: Path) -> dict[str, Any]:
    out: dict[str, Any] = {}
    for name in ("special_tokens_map.json", "tokenizer_config.json"):
        path = folder / name
        if path.is_file():
            try:
                data = json.loads(path.read_text(encoding="utf-8"))
            except json.JSONDecodeError as err:
                raise CheckpointError(f"{path}: not valid JSON ({err})") from err
            for key in ("bos_token", "eos_token", "pad_token", "unk_token", "model_max_length"):
                if key in data and data[key] is not None:
                    out.setdefault(key, data[key])
    return out


def clip_normalizer_and_pre_tokenizer():
    """CLIP's text normaliser (NFC, whitespace runs to one space, lower case) and byte-level pre-tokeniser."""
    from tokenizers import Regex, normalizers, pre_tokenizers

    norm = normalizers.Sequence([normalizers.NFC(), normalizers.Replace(Regex(r"\s+"), " "), normalizers.Lowercase()])
    pre = pre_tokenizers.Sequence(
        [pre_tokenizers.Split(Regex(_CLIP_SPLIT), behavior="removed", invert=True), pre_tokenizers.ByteLevel(add_prefix_space=False)]
    )
    return norm, pre


@dataclass(frozen=True, eq=False)
class CLIPTokenizer:
    """CLIP's byte-level BPE tokeniser; ``tokenizer(texts)`` gives ``(B, max_length)`` int32 ids; equal by content."""

    vocab: Mapping[str, int]
    merges: tuple[tuple[str, str], ...]
    max_length: int
    bos_token: str = "<|startoftext|>"
    eos_token: str = "<|endoftext|>"
    pad_token: str = "<|endoftext|>"
    unk_token: str = "<|endoftext|>"
    _backend: Any = field(default=None, repr=False)
    _digest: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        from tokenizers import Tokenizer, processors
        from tokenizers.models import BPE

        for name in ("bos_token", "eos_token", "pad_token", "unk_token"):
            if getattr(self, name) not in self.vocab:
                raise ValueError(f"CLIP tokenizer: {name} {getattr(self, name)!r} is not in the vocabulary")
        tok = Tokenizer(
            BPE(
                vocab=dict(self.vocab),
                merges=list(self.merges),
                dropout=None,
                continuing_subword_prefix="",
                end_of_word_suffix="</w>",
                fuse_unk=False,
                unk_token=self.unk_token,
            )
        )
        tok.normalizer, tok.pre_tokenizer = clip_normalizer_and_pre_tokenizer()
        tok.add_special_tokens(sorted({self.bos_token, self.eos_token, self.pad_token, self.unk_token}))
        tok.post_processor = processors.RobertaProcessing(
            (self.eos_token, self.vocab[self.eos_token]), (self.bos_token, self.vocab[self.bos_token]), False, False
        )
        tok.enable_truncation(max_length=self.max_length)
        tok.enable_padding(length=self.max_length, pad_id=self.vocab[self.pad_token], pad_token=self.pad_token)
        object.__setattr__(self, "_backend", tok)
        content = json.dumps([sorted(self.vocab.items()), self.merges, self.max_length, self.bos_token, self.eos_token,
                              self.pad_token, self.unk_token], ensure_ascii=False)
        object.__setattr__(self, "_digest", hashlib.sha256(content.encode("utf-8")).hexdigest())

    def __eq__(self, other: object) -> bool:
        return isinstance(other, CLIPTokenizer) and other._digest == self._digest

    def __hash__(self) -> int:
        return hash(self._digest)

    @property
    def digest(self) -> str:
        """sha256 of the vocabulary, merges, length and special tokens."""
        return self._digest

    @property
    def eos_token_id(self) -> int:
        """Id of the end-of-text token."""
        return self.vocab[self.eos_token]

    def __call__(self, texts: Sequence[str]) -> np.ndarray:
        """Token ids ``(B, max_length)`` int32, bos/eos added, padded and truncated to ``max_length``."""
        if isinstance(texts, str):
            raise TypeError("tokenize expects a list of strings, got a single string")
        encodings = self._backend.encode_batch(list(texts))
        return np.asarray([e.ids for e in encodings], dtype=np.int32).reshape(len(texts), self.max_length)

    def save(self, folder: str | os.PathLike) -> None:
        """Write ``vocab.json``, ``merges.txt`` and the special-token files transformers reads."""
        folder = Path(folder)
        (folder / "vocab.json").write_text(json.dumps(dict(self.vocab), ensure_ascii=False), encoding="utf-8")
        lines = ["#version: 0.2"] + [f"{a} {b}" for a, b in self.merges]
        (folder / "merges.txt").write_text("\n".join(lines) + "\n", encoding="utf-8")
        special = {"bos_token": self.bos_token, "eos_token": self.eos_token, "pad_token": self.pad_token,
                   "unk_token": self.unk_token}
        (folder / "special_tokens_map.json").write_text(json.dumps(special, indent=2), encoding="utf-8")
        config = {"tokenizer_class": "CLIPTokenizer", "model_max_length": self.max_length, **special}
        (folder / "tokenizer_config.json").write_text(json.dumps(config, indent=2), encoding="utf-8")


def load_clip_tokenizer(folder: str | os.PathLike, *, max_length: int | None = None) -> CLIPTokenizer:
    """The CLIP tokeniser of a snapshot folder (``vocab.json`` + ``merges.txt``, special tokens from its configs)."""
    folder = Path(folder)
    vocab_path, merges_path = folder / "vocab.json", folder / "merges.txt"
    for path in (vocab_path, merges_path):
        if not path.is_file():
            raise CheckpointError(f"{path}: CLIP tokenizer file not found")
    try:
        vocab = json.loads(vocab_path.read_text(encoding="utf-8"))
    except json.JSONDecodeError as err:
        raise CheckpointError(f"{vocab_path}: not valid JSON ({err})") from err
    if not isinstance(vocab, dict):
        raise CheckpointError(f"{vocab_path}: expected a JSON object mapping tokens to ids")
    merges = []
    for i, line in enumerate(merges_path.read_text(encoding="utf-8").splitlines()):
        if (i == 0 and line.startswith("#version")) or not line.strip():
            continue
        parts = line.split(" ")
        if len(parts) != 2:
            raise CheckpointError(f"{merges_path}: line {i + 1} is not a merge of two tokens: {line!r}")
        merges.append((parts[0], parts[1]))
    special = _special_tokens(folder)
    if max_length is None:
        length = special.get("model_max_length")
        max_length = int(length) if isinstance(length, (int, float)) and length < _HUGE else 77
    kwargs = {k: _token_str(special[k]) for k in ("bos_token", "eos_token", "pad_token", "unk_token") if k in special}
    try:
        return CLIPTokenizer(vocab=vocab, merges=tuple(merges), max_length=max_length, **kwargs)
    except ValueError as err:
        raise CheckpointError(f"{folder}: {err}") from err


@dataclass(frozen=True, eq=False)
class T5Tokenizer:
    """T5's SentencePiece tokeniser; ``tokenizer(texts)`` gives ``(ids, mask)``, each ``(B, L)`` int32; equal by content."""

    model_proto: bytes = field(repr=False)
    max_length: int
    _sp: Any = field(default=None, repr=False)
    _digest: str = field(default="", repr=False)

    def __post_init__(self) -> None:
        import sentencepiece

        sp = sentencepiece.SentencePieceProcessor()
        try:
            sp.LoadFromSerializedProto(self.model_proto)
        except RuntimeError as err:
            raise ValueError(f"not a SentencePiece model ({err})") from err
        if sp.eos_id() < 0 or sp.pad_id() < 0:
            raise ValueError(f"SentencePiece model lacks eos ({sp.eos_id()}) or pad ({sp.pad_id()}) ids")
        object.__setattr__(self, "_sp", sp)
        object.__setattr__(self, "_digest", hashlib.sha256(self.model_proto).hexdigest() + f":{self.max_length}")

    def __eq__(self, other: object) -> bool:
        return isinstance(other, T5Tokenizer) and other._digest == self._digest

    def __hash__(self) -> int:
        return hash(self._digest)

    @property
    def eos_token_id(self) -> int:
        """Id of ``</s>``."""
        return int(self._sp.eos_id())

    @property
    def pad_token_id(self) -> int:
        """Id of ``<pad>``."""
        return int(self._sp.pad_id())

    @property
    def unk_token_id(self) -> int:
        """Id of ``<unk>``."""
        return int(self._sp.unk_id())

    def pieces(self, text: str) -> list[int]:
        """The SentencePiece ids of ``text``, without ``</s>``, untruncated."""
        return [int(i) for i in self._sp.EncodeAsIds(str(text))]

    def piece(self, token_id: int) -> str:
        """The piece of one id (``"▁a"``: a word start)."""
        return str(self._sp.IdToPiece(int(token_id)))

    @property
    def digest(self) -> str:
        """sha256 of the SentencePiece model (the vocabulary), independent of ``max_length``."""
        return self._digest.partition(":")[0]

    def __call__(self, texts: Sequence[str], *, max_length: int | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Ids and attention mask ``(B, L)`` int32: pieces truncated to ``L − 1``, ``</s>`` appended, ``<pad>``-padded."""
        if isinstance(texts, str):
            raise TypeError("tokenize expects a list of strings, got a single string")
        length = self.max_length if max_length is None else int(max_length)
        if length < 1:
            raise ValueError(f"max_length must be ≥ 1, got {length}")
        ids = np.full((len(texts), length), self.pad_token_id, dtype=np.int32)
        mask = np.zeros((len(texts), length), dtype=np.int32)
        for i, pieces in enumerate(self._sp.EncodeAsIds(list(texts))):
            row = list(pieces)[: length - 1] + [self.eos_token_id]
            ids[i, : len(row)] = row
            mask[i, : len(row)] = 1
        return ids, mask

    def save(self, folder: str | os.PathLike) -> None:
        """Write ``spiece.model`` and a ``tokenizer_config.json`` with the max length."""
        folder = Path(folder)
        (folder / "spiece.model").write_bytes(self.model_proto)
        config = {"tokenizer_class": "T5Tokenizer", "model_max_length": self.max_length, "extra_ids": 0}
        (folder / "tokenizer_config.json").write_text(json.dumps(config, indent=2), encoding="utf-8")


def load_t5_tokenizer(folder: str | os.PathLike, *, max_length: int | None = None) -> T5Tokenizer:
    """The T5 tokeniser from ``folder/spiece.model`` (max length from ``tokenizer_config.json``, else 512)."""
    folder = Path(folder)
    path = folder / "spiece.model"
    if not path.is_file():
        raise CheckpointError(f"{path}: SentencePiece model not found")
    if max_length is None:
        length = _special_tokens(folder).get("model_max_length")
        max_length = int(length) if isinstance(length, (int, float)) and length < _HUGE else 512
    try:
        return T5Tokenizer(model_proto=path.read_bytes(), max_length=max_length)
    except ValueError as err:
        raise CheckpointError(f"{path}: {err}") from err
