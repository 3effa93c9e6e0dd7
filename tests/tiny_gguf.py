"""A tiny llama-architecture GGUF model that the tests write themselves (no weights to download).

``write_tiny_gguf(path)`` writes a ~0.2 MB f32 model that llama.cpp (and so llama-cpp-python's
OpenAI-compatible server) loads like any other: an SPM tokenizer with byte fallback, ChatML
special tokens and a ChatML chat template. Its content is meaningless on purpose: the logits are
a FIXED preference over tokens, the same at every position whatever the input, so that greedy
decoding (``temperature: 0``) is deterministic and, under a JSON grammar, short:

* every token embedding is the same vector (all ones), and the attention and FFN output
  projections are zero, so the residual stream stays exactly that vector through every layer
  (the other weights are small seeded noise: the kernels still do real work);
* the final RMS norm maps it to ``c * ones`` (``c = 1/sqrt(1 + eps)``), and ``output.weight``
  is an outer product ``score ⊗ ones / n_embd``, so the logit of token ``t`` is ``c * score[t]``;
* ``score``: the EOS token (``<|im_end|>``) is on top, so an answer ends as soon as the grammar
  allows it (without a grammar: at once, an empty answer); then the characters of ``ranking``,
  first highest; then every other character; then the byte-fallback tokens; then the other
  special tokens. Greedy decoding under a JSON grammar so picks, at each position, the
  best-ranked character the grammar allows.

The ranked scores are a geometric series with ratio ``RATIO`` (> 1.1): llama.cpp's repeat
penalty (the server's default ``repeat_penalty`` is 1.1) divides a positive logit of a recently
seen token by the penalty, which cannot then reorder two ranked tokens.
"""

from __future__ import annotations

from pathlib import Path

import gguf
import numpy as np

# Tuned by the tests. Why `"` first: inside a JSON string every character is allowed, so the
# string must close before anything else wins, else it runs to max_tokens ("}}}}…"); after it,
# `}` and `]` close containers, `,` `n` `0` give the shortest values (null, 0).
DEFAULT_RANKING = '"}],n0123456789:{[aefilrstu'
RATIO = 1.25

N_EMBD = 64
N_LAYER = 2
N_HEAD = 4
N_HEAD_KV = 2  # grouped-query attention, as most current llama-architecture models
N_FF = 128
RMS_EPS = 1e-5
SEED = 0

UNK, BOS, EOS_SPM = "<unk>", "<s>", "</s>"
IM_START, IM_END = "<|im_start|>", "<|im_end|>"
SPACE = "▁"  # SPM writes a space as U+2581

# ChatML, rendered by llama-cpp-python's Jinja2 formatter from the GGUF metadata (it is not
# byte-equal to llama-cpp-python's built-in CHATML_CHAT_TEMPLATE, which would make it switch
# to its own Python "chatml" formatter instead); `or ''` tolerates content: null.
CHAT_TEMPLATE = (
    "{% for message in messages %}"
    "{{ '<|im_start|>' + message['role'] + '\\n' + (message['content'] or '') + '<|im_end|>\\n' }}"
    "{% endfor %}"
    "{% if add_generation_prompt %}{{ '<|im_start|>assistant\\n' }}{% endif %}"
)

# Score levels below every ranked character (logits are these times ~1).
UNRANKED_CHAR, BYTE_TOKEN, OTHER_SPECIAL = -1.0, -2.0, -3.0


def _vocab() -> tuple[list[str], list[gguf.TokenType]]:
    """The token texts and types: specials, the 256 byte tokens, ▁, printable ASCII, ChatML."""
    tokens = [UNK, BOS, EOS_SPM]
    types = [gguf.TokenType.UNKNOWN, gguf.TokenType.CONTROL, gguf.TokenType.CONTROL]
    tokens += [f"<0x{b:02X}>" for b in range(256)]
    types += [gguf.TokenType.BYTE] * 256
    chars = [SPACE] + [chr(c) for c in range(0x21, 0x7F)]  # a space is "▁" in SPM
    tokens += chars
    types += [gguf.TokenType.NORMAL] * len(chars)
    tokens += [IM_START, IM_END]
    types += [gguf.TokenType.CONTROL] * 2
    return tokens, types


def _scores(tokens: list[str], types: list[gguf.TokenType], ranking: str) -> np.ndarray:
    """The fixed logit of each token (see the module docstring)."""
    if len(set(ranking)) != len(ranking):
        raise ValueError(f"ranking repeats a character: {ranking!r}")
    index = {t: i for i, t in enumerate(tokens)}
    level = {
        gguf.TokenType.NORMAL: UNRANKED_CHAR,
        gguf.TokenType.BYTE: BYTE_TOKEN,
    }
    score = np.array([level.get(t, OTHER_SPECIAL) for t in types], dtype=np.float32)
    k = len(ranking)
    for rank, ch in enumerate(ranking):
        tok = SPACE if ch == " " else ch
        if tok not in index or types[index[tok]] != gguf.TokenType.NORMAL:
            raise ValueError(f"ranking: {ch!r} is not a single-character token (printable ASCII)")
        score[index[tok]] = RATIO ** (k - rank)
    score[index[IM_END]] = RATIO ** (k + 1)
    return score


def write_tiny_gguf(path: Path, *, ranking: str = DEFAULT_RANKING, n_ctx: int = 2048) -> Path:
    """Write the tiny model to ``path`` (deterministic for the same arguments) and return it."""
    tokens, types = _vocab()
    n_vocab = len(tokens)
    head_dim = N_EMBD // N_HEAD
    rng = np.random.default_rng(SEED)

    def noise(*shape: int) -> np.ndarray:
        return (rng.standard_normal(shape) * 0.02).astype(np.float32)

    w = gguf.GGUFWriter(path, "llama")
    w.add_name("tiny-fixed-preference")
    w.add_file_type(gguf.LlamaFileType.ALL_F32)
    w.add_vocab_size(n_vocab)
    w.add_context_length(n_ctx)
    w.add_embedding_length(N_EMBD)
    w.add_block_count(N_LAYER)
    w.add_feed_forward_length(N_FF)
    w.add_head_count(N_HEAD)
    w.add_head_count_kv(N_HEAD_KV)
    w.add_layer_norm_rms_eps(RMS_EPS)
    w.add_rope_dimension_count(head_dim)
    w.add_rope_freq_base(10000.0)

    w.add_tokenizer_model("llama")  # SPM
    w.add_token_list(tokens)
    w.add_token_scores([0.0] * n_vocab)  # SPM merge scores: no multi-character tokens to merge
    w.add_token_types(types)
    w.add_unk_token_id(tokens.index(UNK))
    w.add_bos_token_id(tokens.index(BOS))
    # <|im_end|> ends a ChatML turn: generation stops on it (EOS) and it is the template's stop.
    w.add_eos_token_id(tokens.index(IM_END))
    w.add_add_bos_token(True)
    w.add_add_eos_token(False)
    w.add_add_space_prefix(False)  # one token per character: prompt lengths are predictable
    w.add_chat_template(CHAT_TEMPLATE)

    # numpy shapes are (rows = outputs, cols = inputs); GGUF stores them reversed (ggml's ne).
    ones = np.ones(N_EMBD, dtype=np.float32)
    w.add_tensor("token_embd.weight", np.tile(ones, (n_vocab, 1)))
    for i in range(N_LAYER):
        p = f"blk.{i}."
        w.add_tensor(p + "attn_norm.weight", ones.copy())
        w.add_tensor(p + "attn_q.weight", noise(N_EMBD, N_EMBD))
        w.add_tensor(p + "attn_k.weight", noise(N_HEAD_KV * head_dim, N_EMBD))
        w.add_tensor(p + "attn_v.weight", noise(N_HEAD_KV * head_dim, N_EMBD))
        w.add_tensor(p + "attn_output.weight", np.zeros((N_EMBD, N_EMBD), np.float32))
        w.add_tensor(p + "ffn_norm.weight", ones.copy())
        w.add_tensor(p + "ffn_gate.weight", noise(N_FF, N_EMBD))
        w.add_tensor(p + "ffn_up.weight", noise(N_FF, N_EMBD))
        w.add_tensor(p + "ffn_down.weight", np.zeros((N_EMBD, N_FF), np.float32))
    w.add_tensor("output_norm.weight", ones.copy())
    score = _scores(tokens, types, ranking)
    w.add_tensor("output.weight", np.outer(score, ones / N_EMBD).astype(np.float32))

    w.write_header_to_file()
    w.write_kv_data_to_file()
    w.write_tensors_to_file()
    w.close()
    return path
