"""Concepts: learned input embeddings of the diffusion prior's T5, written into prompts as ``<name>``.

A **concept** (textual inversion, ``_inversion.py``) is ``n`` learned vectors of the T5's token-embedding width
``D``, a placeholder name, the identity of the text encoder it was learned for, and the mean CLIP image embedding of
its reference images with the identity of that CLIP.

How a prompt reads a concept. ``"a <elephant-ref>, a 3d rendering"`` is tokenised as transformers tokenises a
prompt with an added token: the text is split at each ``<name>``, every other part is tokenised by SentencePiece on
its own, and the placeholder takes ``n`` positions of its own. A part that follows a placeholder without white
space loses the lone word-start piece ``"▁"`` SentencePiece puts first (``"<x>, a"`` reads ``x , ▁a``, as
``"pig, a"`` reads ``▁pig , ▁a``). The placeholder's positions carry the ``<unk>`` id, whose embedding is never
read: the T5's input embeddings there are replaced by the concept's vectors (``T5Encoder.encode(...,
inputs_embeds=)``). A prompt without placeholders is tokenised exactly as ``T5Tokenizer`` does.

Identities. A concept is only meaningful in the embedding space it was learned in: the text encoder's identity is
the sha256 of its configuration (``T5Config``) and of its vocabulary (``spiece.model``); CLIP's is the sha256 of its
configuration and of its tokenizer files. The weights are not hashed (a T5-XXL is 9.5 GB), so a text encoder
retrained with the same configuration and vocabulary is not told apart. :func:`check_concept` refuses a concept
for another model with :class:`ConceptPriorError`.

The file (:func:`save_concept`, :func:`load_concept`) is one safetensors file: tensors ``vectors`` (n, D) float32 and
``clip_image`` (Dc,) float32 (when a CLIP was given), metadata ``format`` (``posealign_jax.concept``), ``version``,
``name``, ``text_encoder``, ``clip`` (the identities) and ``info`` (JSON: how it was learned).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import os
import re
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .._types import Array, Float, Int

FORMAT, VERSION = "posealign_jax.concept", "1"
#: A concept's name: a letter or digit, then letters, digits, ``_``, ``.`` or ``-`` (at most 64 characters).
NAME_PATTERN = r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}"
_NAME = re.compile(rf"^{NAME_PATTERN}$")
_PLACEHOLDER = re.compile(r"<([^<>\s]*)>")


class ConceptError(ValueError):
    """A concept name, file or placeholder that cannot be used (the message names it)."""


class ConceptPriorError(ConceptError):
    """A concept learned for another text encoder or CLIP than the one it is used with."""


@dataclasses.dataclass(frozen=True, eq=False)
class Concept:
    """A learned concept (host-side, NumPy).

    Attributes:
      name: the placeholder's name (``<name>`` in a prompt).
      vectors: (n, D) float32, the T5 input embeddings that stand for the placeholder.
      text_encoder: the identity (:func:`text_encoder_identity`) of the T5 they were learned for.
      clip_image: (Dc,) float32 the mean of the references' unit CLIP image embeddings, or None.
      clip: the identity (:func:`clip_identity`) of that CLIP, or None.
      info: how it was learned (init word, steps, learning rate, losses, the references' sha256), JSON values.
    """

    name: str
    vectors: np.ndarray
    text_encoder: str
    clip_image: np.ndarray | None = None
    clip: str | None = None
    info: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        check_name(self.name)
        v = np.asarray(self.vectors, np.float32)
        if v.ndim != 2 or v.shape[0] < 1 or v.shape[1] < 1:
            raise ConceptError(f"concept {self.name!r}: vectors must be (n >= 1, D), got shape {v.shape}")
        if not np.isfinite(v).all():
            raise ConceptError(f"concept {self.name!r}: its vectors are not finite")
        object.__setattr__(self, "vectors", v)
        if (self.clip_image is None) != (self.clip is None):
            raise ConceptError(f"concept {self.name!r}: clip_image and clip (its CLIP's identity) go together")
        if self.clip_image is not None:
            c = np.asarray(self.clip_image, np.float32)
            if c.ndim != 1 or not np.isfinite(c).all() or not np.any(c):
                raise ConceptError(f"concept {self.name!r}: clip_image must be one finite, non-zero (Dc,) vector")
            object.__setattr__(self, "clip_image", c)

    @property
    def n_vectors(self) -> int:
        return int(self.vectors.shape[0])

    @property
    def clip_target(self) -> np.ndarray | None:
        """(Dc,) the unit CLIP image target of Stage I (the normalised ``clip_image``), or None."""
        return None if self.clip_image is None else self.clip_image / np.linalg.norm(self.clip_image)


def check_name(name: str) -> str:
    """``name`` if it is a valid concept name (:data:`NAME_PATTERN`); ConceptError otherwise."""
    if not isinstance(name, str) or _NAME.match(name) is None:
        raise ConceptError(f"concept name {name!r}: use a letter or digit, then letters, digits, '_', '.' or '-' "
                           "(at most 64 characters), e.g. elephant-ref")
    return name


def placeholders(text: str) -> tuple[str, ...]:
    """The names of the ``<name>`` placeholders in ``text``, in order (ConceptError for a malformed one, ``<>``)."""
    names = tuple(_PLACEHOLDER.findall(str(text)))
    for n in names:
        if _NAME.match(n) is None:
            raise ConceptError(f"prompt {text!r}: placeholder <{n}> is not a concept name (a letter or digit, then "
                               "letters, digits, '_', '.' or '-')")
    return names


def _sha(*parts: Any) -> str:
    return hashlib.sha256(json.dumps(parts, sort_keys=True, default=str).encode("utf-8")).hexdigest()


def text_encoder_identity(t5) -> str:
    """The identity of a T5 text encoder with its tokenizer: sha256 of its config and its vocabulary."""
    tok = getattr(t5, "tokenizer", None)
    if tok is None:
        raise ConceptError("the text encoder has no tokenizer: its vocabulary is part of a concept's identity")
    return _sha("t5", dataclasses.asdict(t5.config), tok.digest)


def clip_identity(clip) -> str:
    """The identity of a CLIP with its tokenizer: sha256 of its config and its tokenizer files."""
    tok = getattr(clip, "tokenizer", None)
    return _sha("clip", clip.config.to_dict(), None if tok is None else tok.digest)


def check_concept(concept: Concept, *, text_encoder=None, clip=None) -> Concept:
    """``concept`` if it was learned for ``text_encoder`` (a ``T5Encoder``) and its CLIP image embedding for ``clip``.

    Raises:
      ConceptPriorError: an identity differs, or ``clip`` is given and the concept has no CLIP image embedding.
    """
    if text_encoder is not None:
        have = text_encoder_identity(text_encoder)
        if have != concept.text_encoder:
            raise ConceptPriorError(
                f"concept {concept.name!r} was learned for another text encoder (identity {concept.text_encoder[:12]}, "
                f"this prior's is {have[:12]}: a different T5 config or vocabulary); invert the images again with this "
                "--model")
    if clip is not None:
        if concept.clip is None:
            raise ConceptPriorError(f"concept {concept.name!r} has no CLIP image embedding, which this CLIP loss needs; "
                                    "invert the images again with --clip")
        have = clip_identity(clip)
        if have != concept.clip:
            raise ConceptPriorError(
                f"concept {concept.name!r}'s image embedding is of another CLIP (identity {concept.clip[:12]}, this "
                f"CLIP's is {have[:12]}); invert the images again with this --clip")
    return concept


# --- tokens and embeddings ---------------------------------------------------------------------------------------------


class ConceptTokens(NamedTuple):
    """Token ids, attention mask and concept slots of B texts, each (B, L) int32: ``slots[b, l]`` is the row of the
    concept table (:func:`concept_table`) whose vector replaces position l's embedding, or -1."""

    ids: Int[np.ndarray, "B L"]
    mask: Int[np.ndarray, "B L"]
    slots: Int[np.ndarray, "B L"]


def concept_offsets(concepts: Mapping[str, Concept]) -> dict[str, int]:
    """Each concept's first row in :func:`concept_table` (the concepts in their mapping's order)."""
    out, row = {}, 0
    for name, c in concepts.items():
        out[name] = row
        row += c.n_vectors
    return out


def concept_table(concepts: Mapping[str, Concept]) -> Float[np.ndarray, "N D"]:
    """(N, D) every concept's vectors stacked in the mapping's order (N = Σ n_vectors; (0, 0) for none)."""
    if not concepts:
        return np.zeros((0, 0), np.float32)
    widths = {c.vectors.shape[1] for c in concepts.values()}
    if len(widths) > 1:
        raise ConceptError(f"concepts of different widths {sorted(widths)} cannot be used together")
    return np.concatenate([c.vectors for c in concepts.values()])


def concept_tokens(tokenizer, texts: Sequence[str], concepts: Mapping[str, Concept] | Mapping[str, int], *,
                   max_length: int | None = None) -> ConceptTokens:
    """``(ids, mask, slots)`` of ``texts`` with their ``<name>`` placeholders (module docstring); host side.

    ``concepts`` maps each name to its :class:`Concept` (or to its number of vectors); rows of the table are numbered
    as :func:`concept_offsets`. Texts are truncated to ``max_length − 1`` tokens, then ``</s>`` (the tokenizer's
    rule).

    Raises:
      ConceptError: a placeholder with no concept of that name, or a malformed one.
    """
    if isinstance(texts, str):
        raise TypeError("concept_tokens expects a list of strings, got a single string")
    counts = {k: (v if isinstance(v, int) else v.n_vectors) for k, v in concepts.items()}
    named = [placeholders(t) for t in texts]
    for text, names in zip(texts, named):
        for n in names:
            if n not in counts:
                raise ConceptError(f"prompt {text!r} uses <{n}>, but no concept of that name is given")
    offsets, row = {}, 0
    for k, n in counts.items():
        offsets[k], row = row, row + n
    length = tokenizer.max_length if max_length is None else int(max_length)
    ids, mask = tokenizer(list(texts), max_length=length)
    slots = np.full(ids.shape, -1, np.int32)
    for b, (text, names) in enumerate(zip(texts, named)):
        if not names:
            continue
        parts = _PLACEHOLDER.split(text)  # text, name, text, name, ..., text
        row_ids: list[int] = []
        row_slots: list[int] = []
        for i, part in enumerate(parts):
            if i % 2:  # a placeholder
                row_ids += [tokenizer.unk_token_id] * counts[part]
                row_slots += list(range(offsets[part], offsets[part] + counts[part]))
                continue
            pieces = tokenizer.pieces(part) if part.strip() else []
            if i > 0 and pieces and not part[:1].isspace() and tokenizer.piece(pieces[0]) == "▁":
                pieces = pieces[1:]  # glued to the placeholder before it: no word start
            row_ids += pieces
            row_slots += [-1] * len(pieces)
        row_ids, row_slots = row_ids[: length - 1] + [tokenizer.eos_token_id], row_slots[: length - 1] + [-1]
        ids[b], mask[b], slots[b] = tokenizer.pad_token_id, 0, -1
        ids[b, : len(row_ids)], mask[b, : len(row_ids)], slots[b, : len(row_slots)] = row_ids, 1, row_slots
    return ConceptTokens(ids, mask, slots)


def token_count(tokenizer, text: str, concepts: Mapping[str, Concept] | Mapping[str, int]) -> int:
    """Tokens the T5 reads of ``text`` untruncated, placeholders as their vectors, ``</s>`` included."""
    room = 2 * len(str(text).encode("utf-8")) + 2 + sum(v if isinstance(v, int) else v.n_vectors for v in concepts.values())
    return int(concept_tokens(tokenizer, [text], concepts, max_length=room).mask.sum())


def concept_embeds(t5, ids: Int[Array, "B L"], slots: Int[Array, "B L"], table: Float[Array, "N D"]) -> Float[Array, "B L D"]:
    """(B, L, D) the T5's input embeddings of ``ids``, with ``table[slots]`` wherever ``slots >= 0``; pure (jit,
    grad with respect to ``table``). ``table`` is cast to the T5's parameter dtype."""
    x = t5.embed(ids)
    if table.shape[0] == 0:
        return x
    picked = jnp.take(table.astype(x.dtype), jnp.maximum(slots, 0), axis=0)
    return jnp.where((slots >= 0)[..., None], picked, x)


def encode_with_concepts(t5, tokens: ConceptTokens, table: Float[Array, "N D"]) -> Float[Array, "B L D"]:
    """(B, L, D) the T5's last hidden states of ``tokens`` with the concept vectors ``table`` at their slots; pure."""
    ids, mask, slots = (jnp.asarray(a) for a in tokens)
    return t5.encode(ids, mask, inputs_embeds=concept_embeds(t5, ids, slots, jnp.asarray(table)))


def encode_texts(t5, texts: Sequence[str], concepts: Mapping[str, Concept]) -> np.ndarray:
    """(B, L, D) float32 the T5's states of ``texts`` whose placeholders name ``concepts``; host side (checks each
    concept against ``t5``: ConceptPriorError)."""
    for c in concepts.values():
        check_concept(c, text_encoder=t5)
    tokens = concept_tokens(t5.tokenizer, texts, concepts)
    table = concept_table(concepts)
    if table.shape[0] and table.shape[1] != t5.config.d_model:
        raise ConceptPriorError(f"concept vectors of width {table.shape[1]}, the text encoder's embeddings are {t5.config.d_model} wide")
    return np.asarray(_encode_jit(t5, tuple(tokens), jnp.asarray(table)), np.float32)


_encode_jit = jax.jit(encode_with_concepts)  # one program per shape, not one per operation


def clip_target(text: str, concepts: Mapping[str, Concept] | None, clip) -> np.ndarray | None:
    """(Dc,) Stage I's CLIP target for a prompt (or blend component) that names concepts: the normalised mean of
    their references' CLIP image embeddings (the prompt's other words are not read); None for a text without
    placeholders. Checks each concept against ``clip`` (ConceptPriorError)."""
    names = placeholders(text)
    if not names:
        return None
    concepts = concepts or {}
    for n in names:
        if n not in concepts:
            raise ConceptError(f"prompt {text!r} uses <{n}>, but no concept of that name is given")
        check_concept(concepts[n], clip=clip)
    v = np.mean([concepts[n].clip_target for n in dict.fromkeys(names)], axis=0)
    return (v / np.linalg.norm(v)).astype(np.float32)


def init_vector(t5, word: str) -> Float[np.ndarray, "D"]:
    """(D,) the mean input embedding of ``word``'s SentencePiece pieces (one piece: exactly its embedding)."""
    pieces = t5.tokenizer.pieces(word) if str(word).strip() else []
    if not pieces:
        raise ConceptError(f"init word {word!r} has no tokens")
    return np.asarray(t5.embed(jnp.asarray(pieces, jnp.int32)), np.float32).mean(0)


# --- the file ----------------------------------------------------------------------------------------------------------


def save_concept(path: str | os.PathLike, concept: Concept) -> Path:
    """Write ``concept`` as one safetensors file (module docstring); returns the path."""
    from safetensors.numpy import save_file

    path = Path(path)
    tensors = {"vectors": np.ascontiguousarray(concept.vectors, np.float32)}
    if concept.clip_image is not None:
        tensors["clip_image"] = np.ascontiguousarray(concept.clip_image, np.float32)
    metadata = {"format": FORMAT, "version": VERSION, "name": concept.name, "text_encoder": concept.text_encoder,
                "clip": concept.clip or "", "info": json.dumps(dict(concept.info), sort_keys=True)}
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    save_file(tensors, str(tmp), metadata=metadata)
    os.replace(tmp, path)
    return path


def load_concept(path: str | os.PathLike) -> Concept:
    """The :class:`Concept` in a file :func:`save_concept` wrote.

    Raises:
      ConceptError: the file is missing, not a safetensors file, or not a valid concept (the message says why).
    """
    from safetensors import safe_open

    path = Path(path)
    if not path.is_file():
        raise ConceptError(f"{path}: no such concept file")
    try:
        with safe_open(str(path), framework="np") as f:
            meta = dict(f.metadata() or {})
            tensors = {k: f.get_tensor(k) for k in f.keys()}
    except Exception as err:  # safetensors raises its own error types for a bad header or truncated data
        raise ConceptError(f"{path}: not a safetensors file ({str(err).splitlines()[0] if str(err) else type(err).__name__})") from None
    if meta.get("format") != FORMAT:
        raise ConceptError(f"{path}: not a concept file (its metadata has no format {FORMAT!r}; write one with "
                           "python -m posealign_jax.invert)")
    if meta.get("version") != VERSION:
        raise ConceptError(f"{path}: concept file version {meta.get('version')!r}, this version reads {VERSION!r}")
    missing = [k for k in ("name", "text_encoder") if not meta.get(k)] + ([] if "vectors" in tensors else ["vectors"])
    if missing:
        raise ConceptError(f"{path}: not a valid concept file: {', '.join(missing)} missing")
    try:
        info = json.loads(meta.get("info") or "{}")
    except json.JSONDecodeError:
        raise ConceptError(f"{path}: not a valid concept file: its info is not JSON") from None
    try:
        return Concept(name=meta["name"], vectors=tensors["vectors"], text_encoder=meta["text_encoder"],
                       clip_image=tensors.get("clip_image"), clip=meta.get("clip") or None, info=info)
    except ConceptError as err:
        raise ConceptError(f"{path}: not a valid concept file: {err}") from None
