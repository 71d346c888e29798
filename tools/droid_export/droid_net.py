"""DROID-SLAM's networks (Teed & Deng 2021, §3.1-3.2) in PyTorch, for export to ONNX.

Module names, parameter names and shapes follow the official ``droid.pth`` checkpoint
(``fnet.*``, ``cnet.*``, ``update.*``) when ``Widths.droid()`` is used, so the official
state dict loads with ``strict=True`` (after the ``module.`` prefix is stripped and the
3-channel delta/weight heads of the checkpoint are cut to 2, as DROID-SLAM's own loader does).
``Widths.tiny()`` keeps the same graph with far fewer channels, for committed test models.

Shapes (``E`` edges or ``B`` images, ``H x W`` input pixels, ``h = H/8``, ``w = W/8``):
- fnet:   image [B, 3, H, W] (ImageNet-normalised RGB) -> fmap [B, F, h, w]   (instance norm)
- cnet:   image [B, 3, H, W] -> net = tanh(x[:, :Hd]) [B, Hd, h, w], inp = relu(x[:, Hd:])
- update: net [E, Hd, h, w], inp [E, Ci, h, w], corr [E, L(2r+1)^2, h, w], flow [E, 4, h, w],
          ii [E] (int64 source-frame ids) ->
          net_out [E, Hd, h, w], delta [E, h, w, 2], weight [E, h, w, 2] (sigmoid),
          eta [E, h, w] (0.01 softplus), upmask [E, 576, h, w]

GraphAgg (the pooling across edges that share a source frame): DROID computes
``scatter_mean`` over edges with the same ``ii`` and returns eta / upmask once per unique
frame. Here the pooling is inside the ONNX graph as a dense ``[E, E]`` averaging matrix
``A[a, b] = [ii_a == ii_b] / #{c : ii_c == ii_a}`` applied to the flattened features, so every
edge gets its frame's pooled value: identical numbers to scatter-mean followed by a gather back
to edges, with dynamic ``E`` and only standard ONNX ops (Equal, Cast, ReduceSum, MatMul).
"""

from dataclasses import dataclass

import torch
import torch.nn as nn
import torch.nn.functional as F

# Upsampling mask channels: 8x8 sub-pixels times a 3x3 neighbourhood (DROID's 8*8*9).
UPMASK_CHANNELS = 8 * 8 * 9
# DROID scales the damping head: eta = 0.01 * softplus(conv(x)).
ETA_SCALE = 0.01


@dataclass(frozen=True)
class Widths:
    """Channel widths of the three networks."""

    enc_dim: int  # BasicEncoder base width (DROID: 32)
    fnet_dim: int  # feature dimension F (DROID: 128)
    hidden_dim: int  # ConvGRU hidden state Hd (DROID: 128)
    context_dim: int  # context input Ci (DROID: 128)
    corr_hidden: int  # corr encoder width (DROID: 128)
    flow_hidden: int  # flow encoder first layer (DROID: 128)
    flow_out: int  # flow encoder output (DROID: 64)
    head_hidden: int  # delta / weight head width (DROID: 128)
    levels: int = 4  # correlation pyramid levels
    radius: int = 3  # correlation lookup radius

    @staticmethod
    def droid():
        return Widths(32, 128, 128, 128, 128, 128, 64, 128)

    @staticmethod
    def tiny():
        return Widths(8, 16, 16, 16, 16, 16, 8, 16)

    @property
    def corr_planes(self):
        return self.levels * (2 * self.radius + 1) ** 2


class ResidualBlock(nn.Module):
    def __init__(self, in_planes, planes, norm_fn, stride=1):
        super().__init__()
        self.conv1 = nn.Conv2d(in_planes, planes, kernel_size=3, padding=1, stride=stride)
        self.conv2 = nn.Conv2d(planes, planes, kernel_size=3, padding=1)
        self.relu = nn.ReLU(inplace=True)

        def norm():
            return nn.InstanceNorm2d(planes) if norm_fn == "instance" else nn.Sequential()

        self.norm1 = norm()
        self.norm2 = norm()
        if stride == 1:
            self.downsample = None
        else:
            self.norm3 = norm()
            self.downsample = nn.Sequential(
                nn.Conv2d(in_planes, planes, kernel_size=1, stride=stride), self.norm3
            )

    def forward(self, x):
        y = self.relu(self.norm1(self.conv1(x)))
        y = self.relu(self.norm2(self.conv2(y)))
        if self.downsample is not None:
            x = self.downsample(x)
        return self.relu(x + y)


class BasicEncoder(nn.Module):
    """DROID's BasicEncoder: conv7/2, three residual stages (/1, /2, /2), conv1x1."""

    def __init__(self, dim, output_dim, norm_fn):
        super().__init__()
        self.norm_fn = norm_fn
        self.norm1 = nn.InstanceNorm2d(dim) if norm_fn == "instance" else nn.Sequential()
        self.conv1 = nn.Conv2d(3, dim, kernel_size=7, stride=2, padding=3)
        self.relu1 = nn.ReLU(inplace=True)
        self.in_planes = dim
        self.layer1 = self._make_layer(dim, 1)
        self.layer2 = self._make_layer(2 * dim, 2)
        self.layer3 = self._make_layer(4 * dim, 2)
        self.conv2 = nn.Conv2d(4 * dim, output_dim, kernel_size=1)

    def _make_layer(self, dim, stride):
        layers = (
            ResidualBlock(self.in_planes, dim, self.norm_fn, stride=stride),
            ResidualBlock(dim, dim, self.norm_fn, stride=1),
        )
        self.in_planes = dim
        return nn.Sequential(*layers)

    def forward(self, x):
        x = self.relu1(self.norm1(self.conv1(x)))
        x = self.layer3(self.layer2(self.layer1(x)))
        return self.conv2(x)


class ConvGRU(nn.Module):
    """DROID's ConvGRU with a global (spatially averaged, gated) context term."""

    def __init__(self, h_planes, i_planes):
        super().__init__()
        self.convz = nn.Conv2d(h_planes + i_planes, h_planes, 3, padding=1)
        self.convr = nn.Conv2d(h_planes + i_planes, h_planes, 3, padding=1)
        self.convq = nn.Conv2d(h_planes + i_planes, h_planes, 3, padding=1)
        self.w = nn.Conv2d(h_planes, h_planes, 1, padding=0)
        self.convz_glo = nn.Conv2d(h_planes, h_planes, 1, padding=0)
        self.convr_glo = nn.Conv2d(h_planes, h_planes, 1, padding=0)
        self.convq_glo = nn.Conv2d(h_planes, h_planes, 1, padding=0)

    def forward(self, net, *inputs):
        inp = torch.cat(inputs, dim=1)
        net_inp = torch.cat([net, inp], dim=1)
        glo = torch.sigmoid(self.w(net)) * net
        glo = glo.mean(dim=(2, 3), keepdim=True)
        z = torch.sigmoid(self.convz(net_inp) + self.convz_glo(glo))
        r = torch.sigmoid(self.convr(net_inp) + self.convr_glo(glo))
        q = torch.tanh(self.convq(torch.cat([r * net, inp], dim=1)) + self.convq_glo(glo))
        return (1 - z) * net + z * q


def edge_mean_matrix(ii):
    """[E, E] averaging matrix over edges that share a source frame (GraphAgg's scatter-mean,
    gathered back to edges)."""
    same = (ii.view(-1, 1) == ii.view(1, -1)).to(torch.float32)
    return same / same.sum(dim=1, keepdim=True)


class GraphAgg(nn.Module):
    def __init__(self, hidden):
        super().__init__()
        self.conv1 = nn.Conv2d(hidden, hidden, 3, padding=1)
        self.conv2 = nn.Conv2d(hidden, hidden, 3, padding=1)
        self.relu = nn.ReLU(inplace=True)
        self.eta = nn.Sequential(nn.Conv2d(hidden, 1, 3, padding=1), nn.Identity(), nn.Softplus())
        self.upmask = nn.Sequential(nn.Conv2d(hidden, UPMASK_CHANNELS, 1, padding=0))

    def forward(self, net, ii):
        e, ch, ht, wd = net.shape
        net = self.relu(self.conv1(net))
        net = (edge_mean_matrix(ii) @ net.reshape(e, -1)).reshape(e, ch, ht, wd)
        net = self.relu(self.conv2(net))
        eta = ETA_SCALE * self.eta(net).reshape(e, ht, wd)
        return eta, self.upmask(net)


class UpdateModule(nn.Module):
    def __init__(self, w: Widths):
        super().__init__()
        self.corr_encoder = nn.Sequential(
            nn.Conv2d(w.corr_planes, w.corr_hidden, 1, padding=0),
            nn.ReLU(inplace=True),
            nn.Conv2d(w.corr_hidden, w.corr_hidden, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        self.flow_encoder = nn.Sequential(
            nn.Conv2d(4, w.flow_hidden, 7, padding=3),
            nn.ReLU(inplace=True),
            nn.Conv2d(w.flow_hidden, w.flow_out, 3, padding=1),
            nn.ReLU(inplace=True),
        )
        # GradientClip (identity in the forward pass) sits at index 3 in DROID; nn.Identity
        # keeps the checkpoint's indices.
        self.weight = nn.Sequential(
            nn.Conv2d(w.hidden_dim, w.head_hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(w.head_hidden, 2, 3, padding=1),
            nn.Identity(),
            nn.Sigmoid(),
        )
        self.delta = nn.Sequential(
            nn.Conv2d(w.hidden_dim, w.head_hidden, 3, padding=1),
            nn.ReLU(inplace=True),
            nn.Conv2d(w.head_hidden, 2, 3, padding=1),
            nn.Identity(),
        )
        self.gru = ConvGRU(w.hidden_dim, w.context_dim + w.corr_hidden + w.flow_out)
        self.agg = GraphAgg(w.hidden_dim)

    def forward(self, net, inp, corr, flow, ii):
        corr = self.corr_encoder(corr)
        flow = self.flow_encoder(flow)
        net = self.gru(net, inp, corr, flow)
        delta = self.delta(net).permute(0, 2, 3, 1).contiguous()
        weight = self.weight(net).permute(0, 2, 3, 1).contiguous()
        eta, upmask = self.agg(net, ii)
        return net, delta, weight, eta, upmask


class DroidNet(nn.Module):
    def __init__(self, w: Widths):
        super().__init__()
        self.widths = w
        self.fnet = BasicEncoder(w.enc_dim, w.fnet_dim, "instance")
        self.cnet = BasicEncoder(w.enc_dim, w.hidden_dim + w.context_dim, "none")
        self.update = UpdateModule(w)


class FnetExport(nn.Module):
    def __init__(self, net: DroidNet):
        super().__init__()
        self.fnet = net.fnet

    def forward(self, image):
        return self.fnet(image)


class CnetExport(nn.Module):
    def __init__(self, net: DroidNet):
        super().__init__()
        self.cnet = net.cnet
        self.hidden = net.widths.hidden_dim

    def forward(self, image):
        x = self.cnet(image)
        return torch.tanh(x[:, : self.hidden]), F.relu(x[:, self.hidden :])


class UpdateExport(nn.Module):
    def __init__(self, net: DroidNet):
        super().__init__()
        self.update = net.update

    def forward(self, net, inp, corr, flow, ii):
        return self.update(net, inp, corr, flow, ii)


def load_checkpoint(model: DroidNet, path):
    """Loads an official DROID-SLAM checkpoint (``droid.pth``) into ``model`` (strict)."""
    raw = torch.load(path, map_location="cpu", weights_only=True)
    if isinstance(raw, dict) and "state_dict" in raw:
        raw = raw["state_dict"]
    state = {k.removeprefix("module."): v for k, v in raw.items()}
    # The official heads have 3 output channels; DROID-SLAM's loader keeps the first two.
    for head in ("update.weight.2", "update.delta.2"):
        for p in ("weight", "bias"):
            key = f"{head}.{p}"
            if key in state and state[key].shape[0] > 2:
                state[key] = state[key][:2]
    model.load_state_dict(state, strict=True)
