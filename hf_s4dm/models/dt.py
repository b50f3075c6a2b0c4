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


def dt_config(*, max_length: int, dropout: float, **sizes: int) -> DecisionTransformerConfig:
    """The stock config for contexts of up to `max_length` steps (at least GPT-2's 1024 positions, as the DT
    reference), `dropout` on residuals, embeddings and attention; `sizes`: state_dim, act_dim, max_ep_len,
    hidden_size, n_layer, n_head, action_tanh. No token ids: the stock config's GPT-2 bos/eos id 50256 lies
    outside its vocabulary of 1, and transformers warns about it on every load; a decision model has no tokens."""
    positions = max(1024, n_positions(max_length))
    return DecisionTransformerConfig(
        **sizes, n_positions=positions, bos_token_id=None, eos_token_id=None, **dict.fromkeys(DROPOUT_FIELDS, dropout)
    )
