"""DINOv2 dense patch features (the paper's "Stable Diffusion → DINOv2" ablation).

``transformers.Dinov2Model`` is run once; the chosen hidden states (default: the last,
``-1``) are layer-normalised with the model's final LayerNorm (as DINOv2's own
``get_intermediate_layers(norm=True)``), the class token is dropped and the patch tokens are
reshaped to the patch grid. Images are resized so the short side is ``input_size``
(default 224), a multiple of the patch size (14); DINOv2 interpolates its position
embeddings itself.
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import torch
from torch import nn

from dnact_rl.features.base import FeatureExtractor, concat_maps, module_fingerprint, resize_for_backbone, resolve_layers
from dnact_rl.features.clip import load_vision_model, patch_grid

DEFAULT_INPUT_SIZE = 224
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


class DINOv2Extractor(FeatureExtractor):
    """Dense DINOv2 patch features.

    Args:
        model: a ``transformers.Dinov2Model``, or a local directory / hub id to load one
            from (default ``facebook/dinov2-base``).
        feature_dim: output size ``D``; layers: hidden-state indices (default ``(-1,)``);
        input_size: short side (default 224); projection_seed: projection seed.

    ``forward(images (..., H, W, 3) uint8, texts=None) → (..., D, H, W)``; texts are ignored.
    """

    name = "dinov2"

    def __init__(self, model: nn.Module | str | Path | None = None, feature_dim: int = 512, layers: Sequence[int] = (),
                 input_size: int = 0, projection_seed: int = 0) -> None:
        if model is None or isinstance(model, (str, Path)):
            model, model_id = load_vision_model("Dinov2Model", model or self.default_model(), self.name)
        else:
            model_id = f"object:{module_fingerprint(model)}"
        cfg = model.config
        hidden = resolve_layers(layers, cfg.num_hidden_layers + 1, (-1,), "hidden state")
        super().__init__(feature_dim, cfg.hidden_size * len(hidden), projection_seed=projection_seed, model_id=model_id,
                         requested_layers=layers, requested_input_size=input_size)
        self.model = model
        self.hidden = hidden
        self.patch_size = int(cfg.patch_size)
        self.prefix = 1 + int(getattr(cfg, "num_register_tokens", 0) or 0)
        self.input_size = input_size or DEFAULT_INPUT_SIZE
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        self._freeze()

    def raw_features(self, images: torch.Tensor, texts: list[str]) -> torch.Tensor:
        x = resize_for_backbone(images, self.input_size, self.patch_size)
        x = (x - self.mean) / self.std
        out = self.model(pixel_values=x, output_hidden_states=True)
        grid = (x.shape[-2] // self.patch_size, x.shape[-1] // self.patch_size)
        return concat_maps([patch_grid(self.model.layernorm(out.hidden_states[i]), grid, self.prefix) for i in self.hidden])
