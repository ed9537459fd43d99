"""The tiny priors' vocabularies, built from the caption templates: a byte-level BPE for CLIP, a SentencePiece for T5.

Both are trained on the same corpus — every template caption of every species, each also with the pipeline's
prompt suffix (", a 3d rendering") — and are deterministic: the BPE is learnt by :func:`train_bpe` here (the
``tokenizers`` trainer breaks ties in hash order, so its vocabulary changed from one process to the next). Words
outside the corpus tokenise to sub-word pieces the models never saw; :func:`check_prompt` (``world.parse_species``)
rejects prompts that name no known species.
"""

from __future__ import annotations

import io
from collections.abc import Sequence

from ..models import CLIPTokenizer, T5Tokenizer
from . import world

PROMPT_SUFFIX = ", a 3d rendering"
BOS, EOS = "<|startoftext|>", "<|endoftext|>"


def caption_corpus() -> list[str]:
    """Every template caption of every species, plain and with the prompt suffix (sorted, unique)."""
    caps = [c for s in world.SPECIES for c in world.captions_for(s)]
    return sorted(set(caps + [c + PROMPT_SUFFIX for c in caps]))


def train_bpe(corpus: Sequence[str], *, max_merges: int | None = None) -> tuple[dict[str, int], tuple[tuple[str, str], ...]]:
    """A CLIP-style byte-level BPE (``vocab``, ``merges``) learnt from ``corpus``, identical on every run and machine.

    Words are CLIP's pre-tokens with ``</w>`` on their last symbol; each merge joins the most frequent adjacent pair
    (ties broken by the pair's strings, so no hash order is involved) until every word is one token or ``max_merges``
    merges are made. The vocabulary is laid out as CLIP's: the 256 byte symbols, the same with ``</w>``, the merged
    tokens in merge order, then ``<|startoftext|>`` and ``<|endoftext|>``.
    """
    from tokenizers import pre_tokenizers

    from ..models import clip_normalizer_and_pre_tokenizer

    norm, pre = clip_normalizer_and_pre_tokenizer()  # exactly what CLIPTokenizer encodes with
    alphabet = sorted(pre_tokenizers.ByteLevel.alphabet())
    freq: dict[str, int] = {}
    for text in corpus:
        for piece, _ in pre.pre_tokenize_str(norm.normalize_str(text)):
            freq[piece] = freq.get(piece, 0) + 1
    words = {w: [*w[:-1], w[-1] + "</w>"] for w in sorted(freq)}
    vocab = {ch: i for i, ch in enumerate(alphabet)}
    for ch in alphabet:
        vocab[ch + "</w>"] = len(vocab)
    merges: list[tuple[str, str]] = []
    while max_merges is None or len(merges) < max_merges:
        counts: dict[tuple[str, str], int] = {}
        for w, sym in words.items():
            for pair in zip(sym, sym[1:]):
                counts[pair] = counts.get(pair, 0) + freq[w]
        if not counts:
            break
        best = min(counts, key=lambda pair: (-counts[pair], pair))
        merged = best[0] + best[1]
        for w, sym in words.items():
            i, out = 0, []
            while i < len(sym):
                if i + 1 < len(sym) and (sym[i], sym[i + 1]) == best:
                    out.append(merged)
                    i += 2
                else:
                    out.append(sym[i])
                    i += 1
            words[w] = out
        merges.append(best)
        vocab.setdefault(merged, len(vocab))
    vocab[BOS] = len(vocab)
    vocab[EOS] = len(vocab)
    return vocab, tuple(merges)


def build_clip_tokenizer(*, max_length: int = 24) -> CLIPTokenizer:
    """A CLIP byte-level BPE tokeniser trained on :func:`caption_corpus` (every word a token), the same on every run."""
    vocab, merges = train_bpe(caption_corpus())
    return CLIPTokenizer(vocab=vocab, merges=merges, max_length=max_length, bos_token=BOS, eos_token=EOS,
                         pad_token=EOS, unk_token=EOS)


def build_t5_tokenizer(*, max_length: int = 32, vocab_size: int = 128) -> T5Tokenizer:
    """A SentencePiece unigram model (pad 0, eos 1, unk 2, no bos) trained on :func:`caption_corpus`."""
    import sentencepiece as spm

    buf = io.BytesIO()
    spm.SentencePieceTrainer.train(
        sentence_iterator=iter(caption_corpus() * 4), model_writer=buf, vocab_size=vocab_size, model_type="unigram",
        pad_id=0, eos_id=1, unk_id=2, bos_id=-1, hard_vocab_limit=False, character_coverage=1.0, num_threads=1,
        split_digits=False, minloglevel=2, seed_sentencepiece_size=10_000, shuffle_input_sentence=False,
    )
    return T5Tokenizer(model_proto=buf.getvalue(), max_length=max_length)
