"""CLIP ViT dense patch features (the paper's "Stable Diffusion → CLIP" ablation).

The image encoder of CLIP (``transformers.CLIPVisionModel``) is run once; the patch tokens
of the chosen hidden states (default: the penultimate layer, ``-2`` — the last layer is
specialised to the pooled class token) are reshaped to the patch grid, concatenated and
projected. The class token is dropped. Images are resized so the short side is
``input_size`` (default 224), a multiple of the patch size; position embeddings are
interpolated when the size differs from the pretraining size.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from dnact_rl.features.base import (
    FeatureExtractor,
    concat_maps,
    load_pretrained,
    local_or_hub,
    module_fingerprint,
    resize_for_backbone,
    resolve_layers,
)

DEFAULT_INPUT_SIZE = 224
CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)


def patch_grid(tokens: torch.Tensor, grid: tuple[int, int], prefix: int) -> torch.Tensor:
    """``(B, prefix + gh·gw, C)`` tokens → ``(B, C, gh, gw)`` patch map (prefix tokens dropped)."""
    b, n, c = tokens.shape
    gh, gw = grid
    if n - prefix != gh * gw:
        raise RuntimeError(f"expected {prefix} + {gh}×{gw} tokens, got {n}")
    return tokens[:, prefix:].transpose(1, 2).reshape(b, c, gh, gw)


def load_vision_model(cls_name: str, model: str | Path, extractor: str) -> tuple[nn.Module, str]:
    """``transformers.<cls_name>.from_pretrained(model)`` with the project's missing-weights error."""
    import transformers

    model_id = local_or_hub(model)
    loader = getattr(transformers, cls_name)
    return load_pretrained(lambda mid, local_files_only: loader.from_pretrained(mid, local_files_only=local_files_only),
                           model_id, extractor), model_id


class CLIPExtractor(FeatureExtractor):
    """Dense CLIP patch features.

    Args:
        model: a ``transformers.CLIPVisionModel`` (or ``CLIPModel``, whose vision tower is
            used), or a local directory / hub id to load one from (default ``openai/clip-vit-base-patch16``).
        feature_dim: output size ``D``; layers: hidden-state indices (default ``(-2,)``);
        input_size: short side (default 224); projection_seed: projection seed.

    ``forward(images (..., H, W, 3) uint8, texts=None) → (..., D, H, W)``; texts are ignored.
    """

    name = "clip"

    def __init__(self, model: nn.Module | str | Path | None = None, feature_dim: int = 512, layers: Sequence[int] = (),
                 input_size: int = 0, projection_seed: int = 0) -> None:
        if model is None or isinstance(model, (str, Path)):
            model, model_id = load_vision_model("CLIPVisionModel", model or self.default_model(), self.name)
        else:
            model_id = f"object:{module_fingerprint(model)}"
        vision = model.vision_model if hasattr(model, "vision_model") else model  # CLIPVisionModel / CLIPModel
        vcfg = vision.config
        hidden = resolve_layers(layers, vcfg.num_hidden_layers + 1, (-2,), "hidden state")
        super().__init__(feature_dim, vcfg.hidden_size * len(hidden), projection_seed=projection_seed, model_id=model_id,
                         requested_layers=layers, requested_input_size=input_size)
        self.vision = vision
        self.hidden = hidden
        self.patch_size = int(vcfg.patch_size)
        self.pretrain_size = int(vcfg.image_size)
        self.input_size = input_size or DEFAULT_INPUT_SIZE
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        self._freeze()

    def raw_features(self, images: torch.Tensor, texts: list[str]) -> torch.Tensor:
        x = resize_for_backbone(images, self.input_size, self.patch_size)
        x = (x - self.mean) / self.std
        h, w = x.shape[-2:]
        out = self.vision(pixel_values=x, output_hidden_states=True,
                          interpolate_pos_encoding=(h, w) != (self.pretrain_size, self.pretrain_size))
        grid = (h // self.patch_size, w // self.patch_size)
        return concat_maps([patch_grid(out.hidden_states[i], grid, 1) for i in self.hidden])
