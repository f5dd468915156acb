"""RAFT optical flow (Teed & Deng 2020) with user-supplied weights.

The network is torchvision's ``raft_large`` architecture, written out here with the same module
names, so a state dict saved from ``torchvision.models.optical_flow.raft_large(...)`` (e.g. its
``C_T_SKHT_V2`` weights, or a model fine-tuned in that code) loads with ``load_state_dict`` as
is. torchvision itself is not needed (its wheels on PyPI are built for CUDA torch). No weights
ship with the project and none are downloaded: ``FlowConfig.raft_weights`` names a file.

Input convention (torchvision's optical-flow preset): RGB in [0, 1] normalised to [-1, 1];
frames are padded (edge replicate) to a multiple of 8 and the flow is cropped back.
"""

from pathlib import Path
from typing import Iterator

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from ..errors import InputError

__all__ = ["RAFT", "raft_large", "load_raft", "raft_pair", "iter_raft"]


def _conv_norm_act(cin, cout, kernel, stride=1, norm=None, act=True, bias=None):
    """torchvision's Conv2dNormActivation layout: Sequential(conv[, norm][, relu])."""
    layers = [nn.Conv2d(cin, cout, kernel, stride, (kernel - 1) // 2, bias=(norm is None) if bias is None else bias)]
    if norm is not None:
        layers.append(norm(cout))
    if act:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class ResidualBlock(nn.Module):
    def __init__(self, cin, cout, norm, stride=1):
        super().__init__()
        self.convnormrelu1 = _conv_norm_act(cin, cout, 3, stride, norm, bias=True)
        self.convnormrelu2 = _conv_norm_act(cout, cout, 3, 1, norm, bias=True)
        self.downsample = nn.Identity() if stride == 1 else _conv_norm_act(cin, cout, 1, stride, norm, act=False, bias=True)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x):
        return self.relu(self.downsample(x) + self.convnormrelu2(self.convnormrelu1(x)))


class FeatureEncoder(nn.Module):
    """Downsamples by 8: (B, 3, H, W) -> (B, layers[-1], H/8, W/8)."""

    def __init__(self, layers=(64, 64, 96, 128, 256), norm=nn.InstanceNorm2d):
        super().__init__()
        self.convnormrelu = _conv_norm_act(3, layers[0], 7, 2, norm, bias=True)
        blocks = lambda cin, cout, stride: nn.Sequential(ResidualBlock(cin, cout, norm, stride),
                                                         ResidualBlock(cout, cout, norm, 1))
        self.layer1 = blocks(layers[0], layers[1], 1)
        self.layer2 = blocks(layers[1], layers[2], 2)
        self.layer3 = blocks(layers[2], layers[3], 2)
        self.conv = nn.Conv2d(layers[3], layers[4], 1)

    def forward(self, x):
        return self.conv(self.layer3(self.layer2(self.layer1(self.convnormrelu(x)))))


class MotionEncoder(nn.Module):
    def __init__(self, corr_channels, out_channels=128):
        super().__init__()
        self.convcorr1 = _conv_norm_act(corr_channels, 256, 1)
        self.convcorr2 = _conv_norm_act(256, 192, 3)
        self.convflow1 = _conv_norm_act(2, 128, 7)
        self.convflow2 = _conv_norm_act(128, 64, 3)
        self.conv = _conv_norm_act(192 + 64, out_channels - 2, 3)
        self.out_channels = out_channels

    def forward(self, flow, corr):
        c = self.convcorr2(self.convcorr1(corr))
        f = self.convflow2(self.convflow1(flow))
        return torch.cat([self.conv(torch.cat([c, f], 1)), flow], 1)


class ConvGRU(nn.Module):
    def __init__(self, input_size, hidden_size, kernel, padding):
        super().__init__()
        self.convz = nn.Conv2d(hidden_size + input_size, hidden_size, kernel, padding=padding)
        self.convr = nn.Conv2d(hidden_size + input_size, hidden_size, kernel, padding=padding)
        self.convq = nn.Conv2d(hidden_size + input_size, hidden_size, kernel, padding=padding)

    def forward(self, h, x):
        hx = torch.cat([h, x], 1)
        z, r = torch.sigmoid(self.convz(hx)), torch.sigmoid(self.convr(hx))
        q = torch.tanh(self.convq(torch.cat([r * h, x], 1)))
        return (1 - z) * h + z * q


class RecurrentBlock(nn.Module):
    def __init__(self, input_size, hidden_size):
        super().__init__()
        self.convgru1 = ConvGRU(input_size, hidden_size, (1, 5), (0, 2))
        self.convgru2 = ConvGRU(input_size, hidden_size, (5, 1), (2, 0))
        self.hidden_size = hidden_size

    def forward(self, h, x):
        return self.convgru2(self.convgru1(h, x), x)


class FlowHead(nn.Module):
    def __init__(self, in_channels, hidden_size):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, hidden_size, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden_size, 2, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x):
        return self.conv2(self.relu(self.conv1(x)))


class UpdateBlock(nn.Module):
    def __init__(self, motion_encoder, recurrent_block, flow_head):
        super().__init__()
        self.motion_encoder, self.recurrent_block, self.flow_head = motion_encoder, recurrent_block, flow_head
        self.hidden_state_size = recurrent_block.hidden_size

    def forward(self, h, context, corr, flow):
        h = self.recurrent_block(h, torch.cat([context, self.motion_encoder(flow, corr)], 1))
        return h, self.flow_head(h)


class MaskPredictor(nn.Module):
    def __init__(self, in_channels, hidden_size=256, multiplier=0.25):
        super().__init__()
        self.convrelu = _conv_norm_act(in_channels, hidden_size, 3)
        self.conv = nn.Conv2d(hidden_size, 8 * 8 * 9, 1)
        self.multiplier = multiplier

    def forward(self, x):
        return self.multiplier * self.conv(self.convrelu(x))


def _sample(img, coords):
    """grid_sample with absolute pixel coordinates (..., 2) = (x, y), align_corners=True."""
    h, w = img.shape[-2:]
    x, y = coords.split([1, 1], -1)
    grid = torch.cat([2 * x / max(w - 1, 1) - 1, 2 * y / max(h - 1, 1) - 1], -1)
    return F.grid_sample(img, grid, mode="bilinear", align_corners=True)


class CorrPyramid:
    """All-pairs correlation of two feature maps, pooled over the second map's pixels."""

    def __init__(self, fmap1, fmap2, levels=4, radius=4):
        B, C, h, w = fmap1.shape
        corr = torch.matmul(fmap1.view(B, C, h * w).transpose(1, 2), fmap2.view(B, C, h * w)) / C ** 0.5
        corr = corr.reshape(B * h * w, 1, h, w)
        self.pyramid = [corr]
        for _ in range(levels - 1):
            corr = F.avg_pool2d(corr, 2, 2)
            self.pyramid.append(corr)
        self.radius = radius

    def __call__(self, coords):
        """coords (B, 2, h, w) -> (B, levels * (2r+1)^2, h, w)."""
        r = self.radius
        d = torch.linspace(-r, r, 2 * r + 1, device=coords.device)
        delta = torch.stack(torch.meshgrid(d, d, indexing="ij"), -1).view(1, 2 * r + 1, 2 * r + 1, 2)
        B, _, h, w = coords.shape
        centre = coords.permute(0, 2, 3, 1).reshape(B * h * w, 1, 1, 2)
        out = []
        for corr in self.pyramid:
            out.append(_sample(corr, centre + delta).view(B, h, w, -1))
            centre = centre / 2
        return torch.cat(out, -1).permute(0, 3, 1, 2).contiguous()


class RAFT(nn.Module):
    """RAFT with torchvision's module names (so its state dicts load)."""

    def __init__(self, feature_encoder, context_encoder, update_block, mask_predictor=None, corr_levels=4, corr_radius=4):
        super().__init__()
        self.feature_encoder, self.context_encoder = feature_encoder, context_encoder
        self.update_block, self.mask_predictor = update_block, mask_predictor
        self.corr_levels, self.corr_radius = corr_levels, corr_radius

    def forward(self, image1, image2, num_flow_updates: int = 12) -> torch.Tensor:
        """(B, 3, H, W) images in [-1, 1], H and W multiples of 8 -> (B, 2, H, W) flow of the last update."""
        B, _, H, W = image1.shape
        fmap1, fmap2 = torch.chunk(self.feature_encoder(torch.cat([image1, image2], 0)), 2, 0)
        corr = CorrPyramid(fmap1, fmap2, self.corr_levels, self.corr_radius)
        ctx = self.context_encoder(image1)
        hs = self.update_block.hidden_state_size
        h, context = torch.split(ctx, [hs, ctx.shape[1] - hs], 1)
        h, context = torch.tanh(h), F.relu(context)
        ys, xs = torch.meshgrid(torch.arange(H // 8, device=image1.device), torch.arange(W // 8, device=image1.device),
                                indexing="ij")
        coords0 = torch.stack([xs, ys]).float()[None].repeat(B, 1, 1, 1)
        coords1 = coords0.clone()
        for _ in range(num_flow_updates):
            h, delta = self.update_block(h, context, corr(coords1), coords1 - coords0)
            coords1 = coords1 + delta
        return _upsample(coords1 - coords0, None if self.mask_predictor is None else self.mask_predictor(h))


def _upsample(flow, mask, factor: int = 8):
    B, C, h, w = flow.shape
    if mask is None:
        return factor * F.interpolate(flow, size=(h * factor, w * factor), mode="bilinear", align_corners=True)
    mask = torch.softmax(mask.view(B, 1, 9, factor, factor, h, w), 2)
    up = F.unfold(factor * flow, 3, padding=1).view(B, C, 9, 1, 1, h, w)
    return (mask * up).sum(2).permute(0, 1, 4, 2, 5, 3).reshape(B, C, h * factor, w * factor)


def raft_large() -> RAFT:
    """torchvision's ``raft_large`` architecture, randomly initialised."""
    fe = FeatureEncoder((64, 64, 96, 128, 256), nn.InstanceNorm2d)
    ce = FeatureEncoder((64, 64, 96, 128, 256), nn.BatchNorm2d)
    motion = MotionEncoder(4 * 9 ** 2, 128)
    update = UpdateBlock(motion, RecurrentBlock(128 + (256 - 128), 128), FlowHead(128, 256))
    return RAFT(fe, ce, update, MaskPredictor(128, 256, 0.25))


def load_raft(path, device: str = "cpu") -> RAFT:
    """``raft_large`` with the state dict in ``path`` (``torch.save(model.state_dict())``), in eval mode."""
    path = Path(path)
    if not path.is_file():
        raise InputError(f"{path}: RAFT weights not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:
        raise InputError(f"{path}: not a torch state dict ({exc.__class__.__name__}: {exc})") from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InputError(f"{path}: expected a state dict (name -> tensor), got {type(state).__name__}")
    model = raft_large()
    missing, unexpected = model.load_state_dict(state, strict=False)
    if missing or unexpected:
        show = lambda names: ", ".join(list(names)[:4]) + (" ..." if len(names) > 4 else "")
        raise InputError(f"{path}: not raft_large weights ({len(missing)} missing: {show(missing)}; "
                         f"{len(unexpected)} unexpected: {show(unexpected)})")
    try:
        return model.to(device).eval()
    except Exception as exc:
        raise InputError(f"RAFT: cannot use device {device!r} ({exc})") from None


def _tensor(frames: list[np.ndarray], device) -> torch.Tensor:
    x = torch.from_numpy(np.stack(frames)).to(device).permute(0, 3, 1, 2).float() / 255.0
    return x * 2 - 1


@torch.inference_mode()
def raft_pair(model: RAFT, first: np.ndarray, second: np.ndarray, iterations: int = 12) -> tuple[np.ndarray, np.ndarray]:
    """Forward and backward flow of two (H, W, 3) uint8 RGB frames -> 2 x (H, W, 2) float32 (one batch of 2)."""
    device = next(model.parameters()).device
    H, W = first.shape[:2]
    if min(H, W) < 128:  # the 4-level correlation pyramid needs 16 feature cells a side
        raise InputError(f"flow: RAFT needs frames of at least 128x128 pixels, got {W}x{H}")
    ph, pw = -H % 8, -W % 8
    a, b = _tensor([first, second], device), _tensor([second, first], device)
    if ph or pw:
        a = F.pad(a, (0, pw, 0, ph), mode="replicate")
        b = F.pad(b, (0, pw, 0, ph), mode="replicate")
    flow = model(a, b, iterations)[:, :, :H, :W].permute(0, 2, 3, 1).cpu().numpy().astype(np.float32)
    return flow[0], flow[1]


def iter_raft(frames, config) -> Iterator[tuple[np.ndarray, np.ndarray]]:
    """Forward and backward RAFT flow of each consecutive pair (``FlowConfig`` settings)."""
    if config.raft_weights is None:
        raise InputError("flow: backend 'raft' needs raft_weights (a raft_large state dict; none ship or download)")
    model = load_raft(config.raft_weights, config.raft_device)
    T = int(frames.shape[0])
    if T and (frames.ndim != 4 or frames.shape[-1] != 3):
        raise InputError(f"flow: RAFT needs RGB frames (T, H, W, 3), got {tuple(frames.shape)}")
    previous = np.asarray(frames[0]) if T else None
    for t in range(T - 1):
        current = np.asarray(frames[t + 1])
        yield raft_pair(model, previous, current, config.raft_iterations)
        previous = current
