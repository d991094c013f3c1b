"""What differs between the transformers versions this project supports (5.4 up to 5.27), handled here only.

Everything else in the package is written against one behaviour; each function below gives that behaviour on every
supported version. `make test-compat` runs the default suite on the lowest versions (the transformers 5.5 that
LeRobot 0.6.1 pins, torch 2.11, Python 3.12); `make test` on this machine's pins (constraints.txt).

    paligemma_model         PaliGemmaModel with one module tree for SigLIP: transformers 5.4-5.5 wrap its layers in
                            `vision_tower.vision_model` (a SiglipVisionTransformer inside SiglipVisionModel); by 5.17
                            `vision_tower` holds them itself. The flat tree is the canonical one, so parameter names,
                            checkpoints, FSDP units and the weight importers are the same on every version.
    installed_paligemma_name
                            a canonical PaliGemma parameter name -> the installed transformers' name for it in its
                            own modules (PaliGemmaForConditionalGeneration, ...), e.g. to load our weights into them.
                            Files in either naming load through `acot.models.weights.paligemma_name`.
    scaled_token_embeddings Gemma token embeddings scaled by sqrt(width) exactly once (5.x scales inside
                            `embed_tokens`, a plain nn.Embedding does not).
    enable_vision_checkpointing
                            gradient checkpointing of the SigLIP encoder through transformers' own switch, whose
                            name changed (`activation_checkpointing_enable` in newer versions).
"""

from __future__ import annotations

import functools
import math

import torch
from torch import nn
from transformers import PaliGemmaConfig, PaliGemmaModel, SiglipVisionConfig, SiglipVisionModel


def paligemma_model(config: PaliGemmaConfig) -> PaliGemmaModel:
    """A randomly initialized PaliGemmaModel whose `vision_tower` holds `embeddings`, `encoder` and
    `post_layernorm` directly (names `vision_tower.encoder.layers.0...`) on every supported version.

    On transformers 5.4-5.5 `vision_tower` is a SiglipVisionModel whose forward only calls its inner
    SiglipVisionTransformer with the same arguments; that inner module becomes the tower, so outputs are unchanged.
    """
    model = PaliGemmaModel(config)
    tower = model.vision_tower
    inner = getattr(tower, "vision_model", None)
    if isinstance(inner, nn.Module) and not hasattr(tower, "encoder"):
        model.vision_tower = inner
    if not hasattr(model.vision_tower, "encoder"):
        raise RuntimeError(
            f"transformers' PaliGemma vision tower {type(model.vision_tower).__name__} has neither `encoder` nor "
            "`vision_model.encoder`: this transformers version is not supported (see pyproject.toml)"
        )
    return model


@functools.cache
def siglip_nested() -> bool:
    """True where the installed transformers' SiglipVisionModel wraps its layers in `vision_model` (5.4-5.5)."""
    tiny = SiglipVisionConfig(hidden_size=8, intermediate_size=8, num_hidden_layers=1, num_attention_heads=1,
                              image_size=4, patch_size=2)  # fmt: skip
    return hasattr(SiglipVisionModel(tiny), "vision_model")


def installed_paligemma_name(name: str) -> str:
    """`...vision_tower.encoder.layers.0...` (canonical, any prefix) -> the installed transformers' own name:
    `...vision_tower.vision_model.encoder...` on 5.4-5.5, unchanged on newer versions and for other tensors."""
    if not siglip_nested() or "vision_tower.vision_model." in name:
        return name
    return name.replace("vision_tower.", "vision_tower.vision_model.", 1)


def scaled_token_embeddings(embed_tokens: nn.Embedding, tokens: torch.Tensor) -> torch.Tensor:
    """Gemma token embeddings "b l d", scaled by sqrt(width) exactly once.

    transformers 5.x builds `embed_tokens` as a `GemmaTextScaledWordEmbedding` that scales in its forward (in the
    weight dtype, as openpi's `lang_emb * sqrt(width)` does); a plain `nn.Embedding` does not.
    """
    emb = embed_tokens(tokens)
    if hasattr(embed_tokens, "embed_scale"):
        return emb
    return emb * torch.tensor(math.sqrt(embed_tokens.embedding_dim), dtype=emb.dtype)


def enable_vision_checkpointing(vision: nn.Module) -> None:
    """Recompute the SigLIP encoder's activations in backward (non-reentrant), with transformers' own switch."""
    if hasattr(vision, "activation_checkpointing_enable"):  # the newer name; the old one is deprecated there
        vision.activation_checkpointing_enable(activation_checkpointing_kwargs={"use_reentrant": False})
    elif hasattr(vision, "gradient_checkpointing_enable"):
        vision.gradient_checkpointing_enable(gradient_checkpointing_kwargs={"use_reentrant": False})
    else:
        raise RuntimeError(f"{type(vision).__name__} has no gradient checkpointing switch")
