"""Added-KV attention (IF's text + image keys in one softmax) and its reference-shared variant (DESIGN §6).

Shapes: queries/keys/values are ``(B, heads, tokens, head_dim)``. In IF's attention layers the keys are
``[K_txt, K]`` (text tokens first, then image tokens) and the values ``[V_txt, V]``; a single softmax runs over
both. Reference sharing (StyleAligned, adapted): for the target batch, with the reference batch item by item,

    Q̂ = AdaIN(Q, Q_ref),  K̂ = AdaIN(K, K_ref)
    out = softmax(Q̂ [K_txt, K̂, K_ref]ᵀ · scale + [0, 0, b]) [V_txt, V, V_ref]

where ``b`` is the log-bias on the reference columns (StyleAligned's ``shared_score_shift``). With
``Sharing.locality = σ`` (an option of this port, off by default) the reference columns also get a spatial prior,
``b(p, q) = b − ‖p − q‖² / (2σ²)`` for a target token at grid position p and a reference token at q (positions in
units of the image's width, so σ means the same at every level): each target token draws on the reference near the
same place, which carries the reference's layout into a prior whose attention has no positional signal of its own. AdaIN normalises each
(head, channel) over the image tokens: ``AdaIN(x, r) = (x − μ_x) / σ_x · σ_r + μ_r`` with
``σ = sqrt(var + 1e-5)`` and the unbiased variance (``torch.var``'s default, as StyleAligned computes it).
A log-bias of ``−inf`` removes the reference columns *and* skips AdaIN, so the target's output is exactly its
output without a reference.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp

from posealign_jax._types import Array, Float

__all__ = ["ADAIN_EPS", "Reference", "Sharing", "adain", "added_kv_attention", "locality_bias", "shared_added_kv_attention"]

#: Epsilon inside AdaIN's standard deviation, ``sqrt(var + eps)``.
ADAIN_EPS = 1e-5


class Reference(NamedTuple):
    """The reference batch the target shares attention with: item i of the target shares with item i here."""

    x: Float[Array, "B H W C"]
    t: Float[Array, " B"]
    text_states: Float[Array, "B L D"]


@dataclasses.dataclass(frozen=True)
class Sharing:
    """Options of reference-shared attention; ``log_bias`` is a pytree leaf (traceable), the rest is static.

    ``adain_queries`` / ``adain_keys``: apply AdaIN to the target's queries / image keys. ``levels``: share only in
    attention layers at these resolution levels (0 = input resolution, ``i`` = downsampled ``i`` times; ``None`` =
    all). ``layers``: share only in these layers, named as diffusers names the modules (e.g.
    ``"down_blocks.1.attentions.0"``, ``"mid_block.attentions.0"``; ``None`` = all). A layer shares when both
    filters admit it. ``log_bias``: added to the target's scores on the reference's key columns (``−inf``: as if
    there were no reference).
    """

    adain_queries: bool = True
    adain_keys: bool = True
    levels: tuple[int, ...] | None = None
    layers: tuple[str, ...] | None = None
    log_bias: float | Float[Array, ""] = 0.0
    locality: float | None = None

    def __post_init__(self):
        for field in ("adain_queries", "adain_keys"):
            if not isinstance(getattr(self, field), bool):
                raise ValueError(f"Sharing.{field} must be a bool, got {getattr(self, field)!r}")
        if self.levels is not None:
            if isinstance(self.levels, int) or not all(isinstance(v, int) for v in self.levels):
                raise ValueError(f"Sharing.levels must be a tuple of ints or None, got {self.levels!r}")
            object.__setattr__(self, "levels", tuple(self.levels))
        if self.layers is not None:
            if isinstance(self.layers, str) or not all(isinstance(v, str) for v in self.layers):
                raise ValueError(f"Sharing.layers must be a tuple of layer names or None, got {self.layers!r}")
            object.__setattr__(self, "layers", tuple(self.layers))
        if self.locality is not None:
            if isinstance(self.locality, bool) or not isinstance(self.locality, (int, float)) or not (
                math.isfinite(self.locality) and self.locality > 0
            ):
                raise ValueError(f"Sharing.locality must be None or a positive number, got {self.locality!r}")
            object.__setattr__(self, "locality", float(self.locality))
        if isinstance(self.log_bias, (int, float)):
            if math.isnan(self.log_bias) or self.log_bias == math.inf:
                raise ValueError(f"Sharing.log_bias must be finite or -inf, got {self.log_bias!r}")
            object.__setattr__(self, "log_bias", float(self.log_bias))

    def shares(self, layer: str, level: int) -> bool:
        """Whether the attention layer ``layer`` at resolution ``level`` shares with the reference."""
        return (self.levels is None or level in self.levels) and (self.layers is None or layer in self.layers)


jax.tree_util.register_dataclass(
    Sharing, data_fields=["log_bias"], meta_fields=["adain_queries", "adain_keys", "levels", "layers", "locality"]
)


def locality_bias(height: int, width: int, sigma: float) -> Float[Array, "N N"]:
    """``−‖p − q‖² / (2σ²)`` between the tokens of a ``height × width`` grid (row-major), positions in image widths."""
    ys, xs = jnp.meshgrid(jnp.arange(height, dtype=jnp.float32), jnp.arange(width, dtype=jnp.float32), indexing="ij")
    pos = jnp.stack([ys.ravel(), xs.ravel()], axis=1) / float(max(height, width))
    d2 = jnp.sum((pos[:, None, :] - pos[None, :, :]) ** 2, axis=-1)
    return -d2 / (2.0 * sigma * sigma)


def adain(
    x: Float[Array, "B h N d"], ref: Float[Array, "B h N2 d"], *, eps: float = ADAIN_EPS
) -> Float[Array, "B h N d"]:
    """Give ``x`` the per-(head, channel) token mean and std of ``ref`` (unbiased variance, ``sqrt(var+eps)``)."""
    xf, rf = x.astype(jnp.float32), ref.astype(jnp.float32)
    mu_x, mu_r = xf.mean(axis=-2, keepdims=True), rf.mean(axis=-2, keepdims=True)
    sd_x = jnp.sqrt(jnp.var(xf, axis=-2, keepdims=True, ddof=1) + eps)
    sd_r = jnp.sqrt(jnp.var(rf, axis=-2, keepdims=True, ddof=1) + eps)
    return ((xf - mu_x) * (sd_r / sd_x) + mu_r).astype(x.dtype)


#: Query chunk target for long attention: a chunk's float32 scores (chunk × keys) stay within about 2 MiB.
_CHUNK_SCORES = 1 << 19
#: Attention with fewer score entries per (batch, head) than this runs unchunked.
_CHUNK_MIN_SCORES = 1 << 18


def _query_chunk(n: int, m: int) -> int | None:
    """The query chunk for ``n`` queries over ``m`` keys, or None to run unchunked."""
    if n * m < _CHUNK_MIN_SCORES:
        return None
    target = max(_CHUNK_SCORES // m, 16)
    chunk = next(c for c in range(min(target, n), 0, -1) if n % c == 0)
    return chunk if 16 <= chunk < n else None


def _attend(
    q: Float[Array, "*b N d"], k: Float[Array, "*b M d"], v: Float[Array, "*b M d"], bias: Float[Array, " M"] | None
) -> Float[Array, "*b N d"]:
    scores = jnp.einsum("...nd,...md->...nm", q, k).astype(jnp.float32)
    if bias is not None:
        scores = scores + bias
    probs = jax.nn.softmax(scores, axis=-1).astype(v.dtype)
    return jnp.einsum("...nm,...md->...nd", probs, v)


def _softmax_attention(
    q: Float[Array, "B h N d"],
    k: Float[Array, "B h M d"],
    v: Float[Array, "B h M d"],
    *,
    scale: float,
    bias: Float[Array, " M"] | None = None,
    chunk: int | None = None,
) -> Float[Array, "B h N d"]:
    """``softmax(q kᵀ · scale + bias) v`` with the softmax in float32 (diffusers' ``upcast_softmax``).

    The scale multiplies ``q`` (N × d) rather than the N × M scores. Long attention (≥ 2¹⁸ scores per batch item
    and head) runs as a loop over (batch · head) and query chunks whose scores stay in cache, normalised after the
    product with ``v`` — the same result up to float32 rounding, 1.5–4× faster on XLA:CPU, where the full score
    matrix makes attention memory-bound. ``chunk`` overrides the chunk size (it must divide N).
    """
    b, h, n, d = q.shape
    m = k.shape[2]
    q = q * jnp.asarray(scale, q.dtype)
    chunk = _query_chunk(n, m) if chunk is None else chunk
    if chunk is None or chunk >= n:
        return _attend(q, k, v, bias)
    assert n % chunk == 0, f"query chunk {chunk} must divide the {n} queries"
    qs = q.reshape(b * h, n // chunk, chunk, d)

    def one_chunk(qc, kh, vh):
        scores = jnp.einsum("nd,md->nm", qc, kh).astype(jnp.float32)
        if bias is not None:
            scores = scores + bias
        e = jnp.exp(scores - jax.lax.stop_gradient(scores.max(axis=-1, keepdims=True)))
        # the denominator as its own reduction over e (a ones column on v instead makes the product's width d + 1,
        # which measured 10-15 % slower on XLA:CPU at d = 32 and 64)
        return (e.astype(vh.dtype) @ vh) / e.sum(axis=-1, keepdims=True).astype(vh.dtype)

    def one_head(args):
        qh, kh, vh = args
        return jax.lax.map(lambda qc: one_chunk(qc, kh, vh), qh)

    out = jax.lax.map(one_head, (qs, k.reshape(b * h, m, d), v.reshape(b * h, m, d)))
    return out.reshape(b, h, n, d)


def _two_set_attention(
    q: Float[Array, "B h N d"],
    k1: Float[Array, "B h M1 d"],
    v1: Float[Array, "B h M1 d"],
    k2: Float[Array, "B h M2 d"],
    v2: Float[Array, "B h M2 d"],
    *,
    scale: float,
    log_bias: Float[Array, ""],
    chunk: int | None = None,
    bias2: Float[Array, "N M2"] | None = None,
) -> Float[Array, "B h N d"]:
    """``softmax([q k1ᵀ, q k2ᵀ + log_bias (+ bias2)] · scale) [v1; v2]`` without concatenating the two key sets.

    One softmax over both sets (float32), computed as ``(e1 v1 + e2 v2) / (Σe1 + Σe2)`` with a shared row maximum;
    the log-bias enters as a shift of the second set's exponent (``e2 = exp(s2 − (max − b))``), so a ``−inf`` bias
    gives ``e2 = 0`` exactly. Equal to ``_softmax_attention`` on the concatenated keys with the bias on the second
    set's columns, without building the (M1 + M2)-wide key and value arrays or adding the bias to every score:
    4–9 % faster for the target's shared key set on XLA:CPU. Chunked as ``_softmax_attention`` for long attention.
    """
    b, h, n, d = q.shape
    m1, m2 = k1.shape[2], k2.shape[2]
    q = q * jnp.asarray(scale, q.dtype)
    log_bias = jnp.asarray(log_bias, jnp.float32)

    def combine(s1, s2, w1, w2, *, normalise_first, extra=None):
        # normalise_first: as ``_attend`` (probabilities, then the products); else as the chunked path (products,
        # then one division). A −inf bias gives e2 = 0 (the first set alone, up to rounding). ``extra``: bias2's rows.
        s1, s2 = s1.astype(jnp.float32), s2.astype(jnp.float32)
        if extra is not None:
            s2 = s2 + extra
        top = jnp.maximum(s1.max(axis=-1, keepdims=True), s2.max(axis=-1, keepdims=True) + log_bias)
        top = jax.lax.stop_gradient(top)
        e1, e2 = jnp.exp(s1 - top), jnp.exp(s2 - (top - log_bias))
        den = e1.sum(axis=-1, keepdims=True) + e2.sum(axis=-1, keepdims=True)
        if normalise_first:
            e1, e2 = e1 / den, e2 / den
        num = jnp.einsum("...nm,...md->...nd", e1.astype(w1.dtype), w1) + jnp.einsum(
            "...nm,...md->...nd", e2.astype(w2.dtype), w2
        )
        return num if normalise_first else num / den.astype(w1.dtype)

    chunk = _query_chunk(n, m1 + m2) if chunk is None else chunk
    if chunk is None or chunk >= n:
        return combine(
            jnp.einsum("...nd,...md->...nm", q, k1), jnp.einsum("...nd,...md->...nm", q, k2), v1, v2,
            normalise_first=True, extra=bias2,
        )
    assert n % chunk == 0, f"query chunk {chunk} must divide the {n} queries"
    rows = None if bias2 is None else bias2.reshape(n // chunk, chunk, m2)

    def one_head(args):
        qh, k1h, v1h, k2h, v2h = args
        if rows is None:
            return jax.lax.map(lambda qc: combine(qc @ k1h.T, qc @ k2h.T, v1h, v2h, normalise_first=False), qh)
        return jax.lax.map(
            lambda a: combine(a[0] @ k1h.T, a[0] @ k2h.T, v1h, v2h, normalise_first=False, extra=a[1]), (qh, rows)
        )

    flat = lambda y: y.reshape(b * h, y.shape[2], d)  # noqa: E731
    out = jax.lax.map(one_head, (q.reshape(b * h, n // chunk, chunk, d), flat(k1), flat(v1), flat(k2), flat(v2)))
    return out.reshape(b, h, n, d)


def added_kv_attention(
    q: Float[Array, "B h N d"],
    k_txt: Float[Array, "B h L d"],
    v_txt: Float[Array, "B h L d"],
    k: Float[Array, "B h N d"],
    v: Float[Array, "B h N d"],
    *,
    scale: float,
) -> Float[Array, "B h N d"]:
    """IF's attention: image queries over keys ``[K_txt, K]`` and values ``[V_txt, V]`` in one softmax."""
    return _softmax_attention(
        q, jnp.concatenate([k_txt, k], axis=2), jnp.concatenate([v_txt, v], axis=2), scale=scale
    )


def shared_added_kv_attention(
    q: Float[Array, "B h N d"],
    k_txt: Float[Array, "B h L d"],
    v_txt: Float[Array, "B h L d"],
    k: Float[Array, "B h N d"],
    v: Float[Array, "B h N d"],
    q_ref: Float[Array, "B h N2 d"],
    k_ref: Float[Array, "B h N2 d"],
    v_ref: Float[Array, "B h N2 d"],
    *,
    scale: float,
    sharing: Sharing,
    grid: tuple[int, int] | None = None,
) -> Float[Array, "B h N d"]:
    """The target's attention with the reference: keys ``[K_txt, AdaIN(K), K_ref]``, values ``[V_txt, V, V_ref]``.

    ``grid``: the (height, width) of the image tokens, which ``sharing.locality`` needs (target and reference
    tokens on the same grid)."""
    log_bias = jnp.asarray(sharing.log_bias, jnp.float32)
    bias2 = None
    if sharing.locality is not None:
        if grid is None or grid[0] * grid[1] != q.shape[2] or q_ref.shape[2] != q.shape[2]:
            raise ValueError(f"Sharing.locality needs the token grid of target and reference, got grid={grid}")
        bias2 = locality_bias(grid[0], grid[1], sharing.locality)

    def shared():
        q_hat = adain(q, q_ref) if sharing.adain_queries else q
        k_hat = adain(k, k_ref) if sharing.adain_keys else k
        return _two_set_attention(
            q_hat, jnp.concatenate([k_txt, k_hat], axis=2), jnp.concatenate([v_txt, v], axis=2), k_ref, v_ref,
            scale=scale, log_bias=log_bias, bias2=bias2,
        )

    # a −inf bias means "no reference": then this is exactly the attention without one (no AdaIN, no reference
    # columns; the same operations as ``added_kv_attention``, so the result equals it to the bit)
    return jax.lax.cond(
        jnp.isfinite(log_bias), shared, lambda: added_kv_attention(q, k_txt, v_txt, k, v, scale=scale)
    )
