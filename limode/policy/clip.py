"""CLIP image encoder (the paper's backbone), through `transformers`' CLIP classes.

`PolicyConfig.clip` names the weights:
    a folder or a model id in the local Hugging Face cache   real weights, `local_files_only`
    "random-B/32", "random-B/16"                             ViT-B sizes, randomly initialised
    "tiny"                                                   a 2-layer stand-in (tests)
Nothing is downloaded at run time; absent weights give an error that says how to provide them.

The encoder turns a camera frame into one visual token: CLIP's projected image embedding, a
linear map to the policy width and FiLM with the instruction embedding (language enters through
FiLM, as in the rest of the policy). TAIL's adapter placement puts LoRA into the later CLIP layers;
`clip_blocks_adapted` says how many, and the learners attach their experts there through the
usual `targets` names (q/k/v/out projections count as "qkv"/"proj", the MLP as "fc1"/"fc2").
"""
from __future__ import annotations

import torch
import torch.nn as nn
import torch.nn.functional as F

from limode.moe.routing import RoutingInputs, bound_routing, routed
from limode.policy.encoders import FiLM

CLIP_MEAN = (0.48145466, 0.4578275, 0.40821073)
CLIP_STD = (0.26862954, 0.26130258, 0.27577711)
RANDOM_SIZES = {
    # ViT-B/32 and B/16 of OpenAI's CLIP: width 768, 12 layers, 12 heads, MLP 3072, projection 512
    "random-B/32": dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
                        patch_size=32, image_size=224, projection_dim=512),
    "random-B/16": dict(hidden_size=768, num_hidden_layers=12, num_attention_heads=12, intermediate_size=3072,
                        patch_size=16, image_size=224, projection_dim=512),
    "tiny": dict(hidden_size=32, num_hidden_layers=2, num_attention_heads=2, intermediate_size=64,
                 patch_size=8, image_size=32, projection_dim=32),
}
# transformers' CLIP layer names -> the adapter target names used everywhere else
CLIP_TARGETS = {"q_proj": "qkv", "k_proj": "qkv", "v_proj": "qkv", "out_proj": "proj", "fc1": "fc1", "fc2": "fc2"}


def load_clip_vision(source: str) -> tuple[nn.Module, bool]:
    """-> (CLIPVisionModelWithProjection, pretrained?)."""
    from transformers import CLIPVisionConfig, CLIPVisionModelWithProjection

    if source in RANDOM_SIZES:
        return CLIPVisionModelWithProjection(CLIPVisionConfig(**RANDOM_SIZES[source])), False
    try:
        return CLIPVisionModelWithProjection.from_pretrained(source, local_files_only=True), True
    except OSError as e:
        raise FileNotFoundError(
            f"CLIP weights {source!r} are not on this machine ({e.__class__.__name__}). Copy a CLIP checkpoint "
            f"folder (e.g. openai/clip-vit-base-patch32: config.json + model.safetensors) here and pass its path "
            f"with --set policy.clip=/path/to/folder, or use policy.clip=random-B/32 for a randomly initialised "
            f"stand-in of the same size (costs, not skills).") from None


class CLIPEncoder(nn.Module):
    """(N, H, W, 3) uint8 frames -> (N, dim) visual tokens."""

    def __init__(self, dim: int, lang_dim: int, source: str = "tiny"):
        super().__init__()
        self.vision, self.pretrained = load_clip_vision(source)
        self.source = source
        cfg = self.vision.config
        self.image_size = cfg.image_size
        self.register_buffer("mean", torch.tensor(CLIP_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(CLIP_STD).view(1, 3, 1, 1), persistent=False)
        self.proj = nn.Linear(cfg.projection_dim, dim)
        self.film = FiLM(lang_dim, dim)
        self.out = nn.Linear(dim, dim)

    def forward(self, img: torch.Tensor, lang: torch.Tensor, routing: RoutingInputs | None = None) -> torch.Tensor:
        x = img.permute(0, 3, 1, 2).float() / 255.0  # (N, 3, H, W)
        if x.shape[-1] != self.image_size or x.shape[-2] != self.image_size:
            x = F.interpolate(x, size=(self.image_size, self.image_size), mode="bilinear", align_corners=False)
        with bound_routing(self.vision, routing):  # transformers' layers call their linears with x alone
            emb = self.vision(pixel_values=(x - self.mean) / self.std).image_embeds  # (N, projection_dim)
        return routed(self.out, F.gelu(self.film(routed(self.proj, emb, routing), lang, routing)), routing)

    def adapted_layers(self, n_blocks: int) -> list[nn.Module]:
        """The last `n_blocks` CLIP encoder layers: where TAIL (and LiMoEAM here) put adapters."""
        layers = self.vision.vision_model.encoder.layers
        return list(layers)[len(layers) - n_blocks:] if n_blocks > 0 else []
