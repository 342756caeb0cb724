"""FoAR's RGB branch: an ImageNet ResNet18 trunk (fc dropped) -> a 512-D image feature for the contact classifier.

Written with torch.nn (torchvision is not installable next to the CPU torch build) and laid out exactly as
torchvision's ``resnet18`` (BasicBlock, [2, 2, 2, 2] blocks of 64/128/256/512 channels, 7x7 stride-2 stem, 3x3
stride-2 max pool, 1x1 stride-2 conv + BN shortcuts where a stage changes width), with the same parameter names
(``conv1``, ``bn1``, ``layer1.0.conv1``, ``layer2.0.downsample.0`` ...), so torchvision's ImageNet state dict
(``resnet18-f37072fd.pth``, IMAGENET1K_V1, what FoAR's ``resnet18(pretrained=True)`` downloads) loads with strict key
matching once its ``fc.*`` is dropped (FoAR replaces ``fc`` by ``nn.Identity``).

Input: (B, 3, H, W) uint8 RGB as the samples carry it (``policy.models.batch.CLASSIFIER_IMAGE``); the encoder scales
it to [0, 1] and applies ImageNet's mean/std (FoAR's ``T.ToTensor()`` + ``T.Normalize(IMG_MEAN, IMG_STD)``), so the
wire stays uint8. The normalisation constants are non-persistent buffers: they are not part of the state dict.
"""

from __future__ import annotations

from pathlib import Path

import torch
from torch import nn

IMAGE_FEATURE_DIM = 512  # ResNet18's pooled width (FoAR: resnet.fc.in_features)
RESNET18_STAGE_CHANNELS = (64, 128, 256, 512)
RESNET18_BLOCKS_PER_STAGE = (2, 2, 2, 2)
RESNET18_STEM_CHANNELS = 64
IMAGENET_MEAN = (0.485, 0.456, 0.406)  # FoAR's IMG_MEAN / IMG_STD (dataset/constants.py)
IMAGENET_STD = (0.229, 0.224, 0.225)
TORCHVISION_WEIGHTS_FILE = "resnet18-f37072fd.pth"
TORCHVISION_WEIGHTS_URL = f"https://download.pytorch.org/models/{TORCHVISION_WEIGHTS_FILE}"
DROPPED_KEYS = ("fc.weight", "fc.bias")  # torchvision's classifier, replaced by the identity in FoAR
# Written by BatchNorm since torch 0.4.1; state dicts saved before it lack them and load_state_dict fills them in.
OPTIONAL_KEY_SUFFIX = "num_batches_tracked"
WEIGHTS_FIX = (f"set model.image_encoder_weights (contact_gating.image_encoder_weights) to torchvision's ResNet18 "
               f"ImageNet weights, {TORCHVISION_WEIGHTS_FILE} (IMAGENET1K_V1, {TORCHVISION_WEIGHTS_URL}), or to null "
               "to start the RGB branch from random weights")


class ImageEncoderWeightsError(ValueError):
    """The ResNet18 weights file is missing, unreadable or not torchvision's resnet18 layout."""


class BasicBlock(nn.Module):
    """torchvision's ResNet BasicBlock: conv3x3-BN-ReLU-conv3x3-BN + shortcut, ReLU."""

    def __init__(self, in_channels: int, channels: int, stride: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, channels, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(channels)
        self.relu = nn.ReLU(inplace=True)
        self.conv2 = nn.Conv2d(channels, channels, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(channels)
        self.downsample: nn.Module | None = None
        if stride != 1 or in_channels != channels:
            self.downsample = nn.Sequential(nn.Conv2d(in_channels, channels, 1, stride, bias=False),
                                            nn.BatchNorm2d(channels))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        identity = x if self.downsample is None else self.downsample(x)
        out = self.relu(self.bn1(self.conv1(x)))
        out = self.bn2(self.conv2(out))
        return self.relu(out + identity)


class ResNet18Features(nn.Module):
    """(B, 3, H, W) uint8 RGB -> (B, 512): torchvision's resnet18 up to the global average pool."""

    def __init__(self, weights: str | Path | None = None):
        super().__init__()
        self.conv1 = nn.Conv2d(3, RESNET18_STEM_CHANNELS, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(RESNET18_STEM_CHANNELS)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        in_channels = RESNET18_STEM_CHANNELS
        for index, (channels, blocks) in enumerate(zip(RESNET18_STAGE_CHANNELS, RESNET18_BLOCKS_PER_STAGE)):
            stride = 1 if index == 0 else 2
            stage = [BasicBlock(in_channels, channels, stride)]
            stage += [BasicBlock(channels, channels, 1) for _ in range(blocks - 1)]
            setattr(self, f"layer{index + 1}", nn.Sequential(*stage))
            in_channels = channels
        self.avgpool = nn.AdaptiveAvgPool2d(1)
        self._init_like_torchvision()
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1), persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1), persistent=False)
        if weights is not None:
            self.load_imagenet_weights(weights)

    def _init_like_torchvision(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def load_imagenet_weights(self, path: str | Path) -> None:
        """Load torchvision's resnet18 state dict (its ``fc`` dropped) with strict key matching; errors name the
        file, what is wrong and the fix."""
        path = Path(path)
        if not path.is_file():
            raise ImageEncoderWeightsError(f"ResNet18 weights file {path} not found; {WEIGHTS_FIX}")
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # torch.load raises pickle, zip and runtime errors alike for a damaged file
            raise ImageEncoderWeightsError(f"ResNet18 weights file {path} does not load ({exc}); {WEIGHTS_FIX}") \
                from exc
        if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
            raise ImageEncoderWeightsError(f"{path} holds no state dict of tensors; {WEIGHTS_FIX}")
        state = {k: v for k, v in state.items() if k not in DROPPED_KEYS}
        own = self.state_dict()
        missing = sorted(k for k in own if k not in state and not k.endswith(OPTIONAL_KEY_SUFFIX))
        unexpected = sorted(k for k in state if k not in own)
        wrong = sorted(f"{k} {tuple(state[k].shape)} (expected {tuple(own[k].shape)})"
                       for k in state if k in own and state[k].shape != own[k].shape)
        if missing or unexpected or wrong:
            parts = [f"{name} {keys[:4]}{' ...' if len(keys) > 4 else ''} ({len(keys)})"
                     for name, keys in (("missing keys", missing), ("unexpected keys", unexpected),
                                        ("wrong shapes", wrong)) if keys]
            raise ImageEncoderWeightsError(
                f"{path} is not torchvision's resnet18 state dict: {'; '.join(parts)}; {WEIGHTS_FIX}")
        self.load_state_dict(state, strict=True)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        if image.dim() != 4 or image.shape[1] != 3:
            raise ValueError(f"classifier_image must be (B, 3, H, W) RGB; got {tuple(image.shape)}")
        x = (image.to(self.mean.dtype) / 255.0 - self.mean) / self.std
        x = self.maxpool(self.relu(self.bn1(self.conv1(x))))
        x = self.layer4(self.layer3(self.layer2(self.layer1(x))))
        return self.avgpool(x).flatten(1)
