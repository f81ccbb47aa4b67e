"""Stable Diffusion UNet features (the paper's "Stable Diffusion Feature Extraction").

One forward pass, not the generative loop: the instruction is encoded by the pipeline's
CLIP text encoder; the image is encoded by the VAE (the posterior **mean**, times the VAE
scaling factor — no sampling, no noise added); the UNet is run once at timestep 0 with the
text embedding as cross-attention context; the outputs of its last decoder (up) blocks are
captured with forward hooks, resized to the finest of them and concatenated.

Default tapped up blocks: the last three (SD 1.x/2.x at 512²: 1280@32², 640@64², 320@64² →
``C_raw = 2240``), or every block but the first for smaller UNets. Images are resized so the
short side is ``input_size`` (default 512), a multiple of VAE factor × UNet factor (64 for SD).
"""
from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import torch
from torch import nn

from dnact_rl.features.base import (
    FeatureExtractor,
    FeatureModelUnavailable,
    concat_maps,
    load_pretrained,
    local_or_hub,
    module_fingerprint,
    resize_for_backbone,
    resolve_layers,
)

DEFAULT_INPUT_SIZE = 512


def default_up_blocks(count: int) -> tuple[int, ...]:
    """The last three up blocks, or all but the first (lowest-resolution) one for shallower UNets."""
    return tuple(range(max(count - 3, 1), count)) if count > 1 else (0,)


class StableDiffusionExtractor(FeatureExtractor):
    """Dense Stable Diffusion features conditioned on the instruction.

    Args:
        unet: a ``diffusers.UNet2DConditionModel``.
        vae: a ``diffusers.AutoencoderKL``.
        text_encoder: a ``transformers.CLIPTextModel`` (``last_hidden_state`` is the context).
        tokenizer: any Hugging Face tokenizer producing ``input_ids`` for ``text_encoder``.
        feature_dim: output size ``D``; layers: up-block indices; input_size: short side (default 512).
        model_id: identity recorded in :meth:`describe` (default: fingerprint of the weights).

    ``forward(images (..., H, W, 3) uint8, texts: list[str]) → (..., D, H, W)``.
    Use :meth:`from_pretrained` to load a diffusers snapshot (local directory or hub id).
    """

    name = "stable-diffusion"
    EXTRA_DESCRIPTION = {"timestep": 0}

    def __init__(self, unet: nn.Module, vae: nn.Module, text_encoder: nn.Module, tokenizer: Any, feature_dim: int = 512,
                 layers: Sequence[int] = (), input_size: int = 0, projection_seed: int = 0, model_id: str | None = None) -> None:
        up_blocks = resolve_layers(layers, len(unet.up_blocks), default_up_blocks(len(unet.up_blocks)), "up block")
        out_channels = tuple(reversed(unet.config.block_out_channels))
        raw_dim = sum(out_channels[i] for i in up_blocks)
        if model_id is None:
            model_id = "object:" + "-".join(module_fingerprint(m) for m in (unet, vae, text_encoder))
        super().__init__(feature_dim, raw_dim, projection_seed=projection_seed, model_id=model_id,
                         requested_layers=layers, requested_input_size=input_size, extra_description=self.EXTRA_DESCRIPTION)
        self.unet, self.vae, self.text_encoder = unet, vae, text_encoder
        self.tokenizer = tokenizer
        self.up_blocks = up_blocks
        self.input_size = input_size or DEFAULT_INPUT_SIZE
        vae_factor = 2 ** (len(vae.config.block_out_channels) - 1)
        unet_factor = 2 ** (len(unet.config.block_out_channels) - 1)
        self.multiple = vae_factor * unet_factor
        self.scaling_factor = float(getattr(vae.config, "scaling_factor", 0.18215) or 1.0)
        max_pos = getattr(text_encoder.config, "max_position_embeddings", 77)
        self.max_length = min(int(getattr(tokenizer, "model_max_length", max_pos) or max_pos), int(max_pos))
        self._freeze()

    @classmethod
    def from_config(cls, model_path: str | None, *, feature_dim: int, layers: Sequence[int], input_size: int,
                    projection_seed: int) -> "StableDiffusionExtractor":
        return cls.from_pretrained(model_path, feature_dim=feature_dim, layers=layers, input_size=input_size,
                                   projection_seed=projection_seed)

    @classmethod
    def from_pretrained(cls, model_path: str | Path | None = None, feature_dim: int = 512, layers: Sequence[int] = (),
                        input_size: int = 0, projection_seed: int = 0) -> "StableDiffusionExtractor":
        """Load tokenizer, text encoder, VAE and UNet from a diffusers snapshot (``subfolder=`` layout)."""
        from diffusers import AutoencoderKL, UNet2DConditionModel
        from transformers import AutoTokenizer, CLIPTextModel

        model_id = local_or_hub(model_path or cls.default_model())

        def load(mid: str, local_files_only: bool):
            kw = {"local_files_only": local_files_only}
            return (AutoTokenizer.from_pretrained(mid, subfolder="tokenizer", **kw),
                    CLIPTextModel.from_pretrained(mid, subfolder="text_encoder", **kw),
                    AutoencoderKL.from_pretrained(mid, subfolder="vae", **kw),
                    UNet2DConditionModel.from_pretrained(mid, subfolder="unet", **kw))

        try:
            tokenizer, text_encoder, vae, unet = load_pretrained(load, model_id, "stable-diffusion")
        except ValueError as e:
            if isinstance(e, FeatureModelUnavailable) or not Path(model_id).is_dir():
                raise
            raise ValueError(f"stable-diffusion: {model_id!r} is not a complete diffusers snapshot "
                             f"(needs tokenizer/, text_encoder/, vae/, unet/): {e}") from e
        return cls(unet, vae, text_encoder, tokenizer, feature_dim=feature_dim, layers=layers, input_size=input_size,
                   projection_seed=projection_seed, model_id=model_id)

    def encode_text(self, texts: list[str]) -> torch.Tensor:
        """``texts`` → text-encoder context ``(B, L, C_ctx)``; each distinct text is encoded once."""
        unique = list(dict.fromkeys(texts))
        tokens = self.tokenizer(unique, padding="max_length", max_length=self.max_length, truncation=True, return_tensors="pt")
        context = self.text_encoder(input_ids=tokens["input_ids"])[0]
        index = torch.tensor([unique.index(t) for t in texts])
        return context[index]

    def raw_features(self, images: torch.Tensor, texts: list[str]) -> torch.Tensor:
        x = resize_for_backbone(images, self.input_size, self.multiple) * 2.0 - 1.0
        latents = self.vae.encode(x).latent_dist.mean * self.scaling_factor  # no sampling, no noise
        context = self.encode_text(texts)
        captured: dict[int, torch.Tensor] = {}
        hooks = [self.unet.up_blocks[i].register_forward_hook(lambda _m, _in, out, i=i: captured.__setitem__(i, out))
                 for i in self.up_blocks]
        try:
            timestep = torch.zeros(latents.shape[0], dtype=torch.long)
            self.unet(latents, timestep, encoder_hidden_states=context)
        finally:
            for h in hooks:
                h.remove()
        maps = [captured[i][0] if isinstance(captured[i], tuple) else captured[i] for i in self.up_blocks]
        return concat_maps(maps)
