"""What this package relies on of transformers' stock `DecisionTransformerModel` ("decision_transformer").

The stock model stacks each step as three tokens, (R_t, s_t, a_t), into one GPT-2 sequence, so a K-step
context needs 3 K positions. Building the config and growing it for a warm start both go through here.
"""

from __future__ import annotations

from transformers import DecisionTransformerConfig

TOKENS_PER_STEP = 3  # (returns-to-go, state, action)
DROPOUT_FIELDS = ("resid_pdrop", "embd_pdrop", "attn_pdrop")


def n_positions(max_length: int) -> int:
    """GPT-2 positions a `max_length`-step context takes."""
    return TOKENS_PER_STEP * max_length


def dt_config(
    *, state_dim: int, act_dim: int, max_ep_len: int, max_length: int, hidden_size: int, n_layer: int,
    n_head: int, dropout: float,
) -> DecisionTransformerConfig:  # fmt: skip
    """The stock config for contexts of up to `max_length` steps, `dropout` on residuals, embeddings and attention
    (at least GPT-2's 1024 positions, as the DT reference)."""
    return DecisionTransformerConfig(
        state_dim=state_dim,
        act_dim=act_dim,
        max_ep_len=max_ep_len,
        hidden_size=hidden_size,
        n_layer=n_layer,
        n_head=n_head,
        n_positions=max(1024, n_positions(max_length)),
        **dict.fromkeys(DROPOUT_FIELDS, dropout),
    )
