"""Hand3DActionTransformer: SHARP's action model, with the authors' layout and exact numerics.

Quirks kept on purpose, because the released weights were trained with them: the positional
embedding's odd dimensions are sin(cos(.)), LayerNorms inside the encoder normalise over the whole
(21,135) sequence, the FFN is a single Linear + ReLU, the object label comes from frame 0 only, and
`input_norm` is in the state dict but unused. Unlike the authors' default, everything runs on CPU.
"""

from __future__ import annotations

import math
from pathlib import Path

import torch
import torch.nn.functional as F
from torch import nn

from runtime.core.facts import CLIP_LENGTH, FRAME_VECTOR_LAYOUT, FRAME_VECTOR_LENGTH, H2O_ACTIONS
from sharp_ref.checkpoints import load_into, read_state_dict, sha256_file

D_MODEL = FRAME_VECTOR_LENGTH  # 135
HEADS = 3
LAYERS = 2
TOKENS = CLIP_LENGTH + 1  # class token + 20 frames
NUM_CLASSES = len(H2O_ACTIONS)
LABEL_INDEX = FRAME_VECTOR_LAYOUT["object_label"][0]
INIT_SEED = 0


def positional_embedding(tokens: int = TOKENS, d: int = D_MODEL) -> torch.Tensor:
    """(tokens, d): sin(i/10000^(j/d)) on even j, sin(cos(i/10000^((j-1)/d))) on odd j; float64 -> float32."""
    pe = torch.zeros(tokens, d, dtype=torch.float64)
    for i in range(tokens):
        for j in range(d):
            if j % 2 == 0:
                pe[i, j] = math.sin(i / 10000 ** (j / d))
            else:
                pe[i, j] = math.sin(math.cos(i / 10000 ** ((j - 1) / d)))
    return pe.float()


class PackedMultiheadAttention(nn.Module):
    """nn.MultiheadAttention's math and parameter names (in_proj_weight, out_proj), traceable to plain ONNX."""

    def __init__(self, d: int, heads: int, dropout: float) -> None:
        super().__init__()
        self.heads = heads
        self.dropout = dropout
        self.in_proj_weight = nn.Parameter(torch.empty(3 * d, d))
        self.in_proj_bias = nn.Parameter(torch.zeros(3 * d))
        self.out_proj = nn.Linear(d, d)
        nn.init.xavier_uniform_(self.in_proj_weight)
        nn.init.zeros_(self.out_proj.bias)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        b, n, d = x.shape
        hd = d // self.heads
        q, k, v = F.linear(x, self.in_proj_weight, self.in_proj_bias).chunk(3, dim=-1)
        q, k, v = (t.reshape(b, n, self.heads, hd).transpose(1, 2) for t in (q, k, v))
        att = torch.softmax((q * (1.0 / math.sqrt(hd))) @ k.transpose(-2, -1), dim=-1)
        att = F.dropout(att, self.dropout, self.training)
        out = (att @ v).transpose(1, 2).reshape(b, n, d)
        return self.out_proj(out)


class EncoderLayer(nn.Module):
    """Post-norm: LN1(x + MHA(x)), then LN2(h + ReLU(Linear(h))), LNs over the whole (21,135) sequence."""

    def __init__(self, d: int = D_MODEL, heads: int = HEADS, dropout_att: float = 0.3) -> None:
        super().__init__()
        self.MultHeaAtten = PackedMultiheadAttention(d, heads, dropout_att)
        self.layer_norm_1 = nn.LayerNorm((TOKENS, d))
        self.ffn = nn.Sequential(nn.Linear(d, d), nn.ReLU())
        self.layer_norm_2 = nn.LayerNorm((TOKENS, d))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        h = self.layer_norm_1(x + self.MultHeaAtten(x))
        return self.layer_norm_2(h + self.ffn(h))


class Hand3DActionTransformer(nn.Module):
    """(B,20,135) frame vectors -> (B,36) action logits (class = H2O action_label - 1)."""

    def __init__(self, layers: int = LAYERS, dropout_att: float = 0.3) -> None:
        super().__init__()
        self.class_token = nn.Parameter(torch.rand(1, D_MODEL))
        self.input_norm = nn.LayerNorm(D_MODEL)  # in the checkpoint, unused by forward
        self.linear_mapper = nn.Linear(D_MODEL, D_MODEL)
        self.encoder_layers = nn.ModuleList(EncoderLayer(dropout_att=dropout_att) for _ in range(layers))
        self.mlp = nn.Sequential(nn.Dropout(0.0), nn.LayerNorm(D_MODEL + 1), nn.Linear(D_MODEL + 1, NUM_CLASSES))
        self.register_buffer("pos_embedding", positional_embedding(), persistent=False)

    def forward(self, frames: torch.Tensor) -> torch.Tensor:
        obj_label = frames[:, 0, LABEL_INDEX : LABEL_INDEX + 1]
        tokens = self.linear_mapper(frames)
        cls = self.class_token.unsqueeze(0).expand(frames.shape[0], -1, -1)
        x = torch.cat([cls, tokens], dim=1) + self.pos_embedding
        for layer in self.encoder_layers:
            x = layer(x)
        return self.mlp(torch.cat([x[:, 0], obj_label], dim=1))


def build_action_transformer(weights: str | Path | None = None) -> tuple[Hand3DActionTransformer, str]:
    """The action model in eval mode and the sha256 of its weights ("untrained" for the seeded init)."""
    torch.manual_seed(INIT_SEED)
    model = Hand3DActionTransformer()
    tag = "untrained"
    if weights is not None:
        load_into(model, read_state_dict(weights), str(weights))
        tag = sha256_file(weights)
    return model.eval(), tag
