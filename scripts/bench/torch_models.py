"""PyTorch twins of the candle models in crates/fusion-core/src/models.

Same architectures and the same attribute names as the candle `vb.pp(...)`
paths (docs/models.md, "Tensor names"), so a weight file written by our models
loads with `load_state_dict(safetensors.torch.load_file(path), strict=True)`.
"""

import torch
from torch import nn
import torch.nn.functional as F


class SegEncoder(nn.Module):
    """[B, 3, 128, 128] -> [B, 64]; conv k4 s2 p1 3->16->32->64->128 + ReLU, linear."""

    def __init__(self, in_channels=3, channels=(16, 32, 64, 128), side=8, embedding_dim=64):
        super().__init__()
        c = [in_channels, *channels]
        for i in range(len(channels)):
            setattr(self, f"conv{i + 1}", nn.Conv2d(c[i], c[i + 1], 4, 2, 1))
        self.n = len(channels)
        self.fc = nn.Linear(channels[-1] * side * side, embedding_dim)

    def forward(self, x):
        for i in range(self.n):
            x = F.relu(getattr(self, f"conv{i + 1}")(x))
        return self.fc(x.flatten(1))  # [B, 8192] -> [B, 64], linear embedding


class SegDecoder(nn.Module):
    """[B, 64] -> [B, C, 128, 128]; linear + ReLU, transposed convs (last without ReLU)."""

    def __init__(self, channels=(16, 32, 64, 128), side=8, embedding_dim=64, n_classes=8):
        super().__init__()
        self.c_last, self.side = channels[-1], side
        self.fc = nn.Linear(embedding_dim, channels[-1] * side * side)
        outs = [*reversed(channels[:-1]), n_classes]
        c_in = channels[-1]
        for i, c_out in enumerate(outs):
            setattr(self, f"deconv{i + 1}", nn.ConvTranspose2d(c_in, c_out, 4, 2, 1))
            c_in = c_out
        self.n = len(outs)

    def forward(self, z):
        x = F.relu(self.fc(z)).reshape(z.shape[0], self.c_last, self.side, self.side)
        for i in range(self.n):
            x = getattr(self, f"deconv{i + 1}")(x)
            if i < self.n - 1:
                x = F.relu(x)
        return x


class SegNet(nn.Module):
    def __init__(self, n_classes=8):
        super().__init__()
        self.encoder = SegEncoder()
        self.decoder = SegDecoder(n_classes=n_classes)

    def encode(self, x):
        return self.encoder(x)

    def forward(self, x):
        return self.decoder(self.encoder(x))


class Perception(nn.Module):
    """Depth layers 1-9: [B, 1, 128, 128] -> [B, 5]."""

    def __init__(self, filters=(5, 5, 5), k=5, stride=2, pool=2):
        super().__init__()
        f1, f2, f3 = filters
        self.conv1 = nn.Conv2d(1, f1, k, stride)
        self.conv2 = nn.Conv2d(f1, f2, k, stride)
        self.conv3 = nn.Conv2d(f2, f3, k, stride)
        self.pool = pool

    def forward(self, x):
        for conv in (self.conv1, self.conv2, self.conv3):
            x = F.max_pool2d(F.relu(conv(x)), self.pool, self.pool)  # floor mode
        return x.flatten(1)


class Control(nn.Module):
    """Layers 10-12: in -> hidden -> ReLU -> 1 (linear output)."""

    def __init__(self, n_in=5, hidden=10):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(n_in, hidden), nn.Linear(hidden, 1)

    def forward(self, x):
        return self.fc2(F.relu(self.fc1(x)))


class DepthNet(nn.Module):
    def __init__(self):
        super().__init__()
        self.perception, self.control = Perception(), Control()

    def features(self, x):
        return self.perception(x)

    def forward(self, x):
        return self.control(self.perception(x))


class Conditional(nn.Module):
    def __init__(self, n_in=69, hidden=10, size=1):
        super().__init__()
        self.fc1, self.fc2 = nn.Linear(n_in, hidden), nn.Linear(hidden, size)

    def forward(self, f):
        return torch.tanh(self.fc2(F.relu(self.fc1(f))))


class Standardise(nn.Module):
    """(x - mean) / std per feature; constants set from the training features."""

    def __init__(self, dim):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("std", torch.ones(dim))

    def forward(self, x):
        return (x - self.mean) / self.std


class InputStats(nn.Module):
    def __init__(self, depth_dim, embedding_dim):
        super().__init__()
        self.depth, self.embedding = Standardise(depth_dim), Standardise(embedding_dim)


class FusionHead(nn.Module):
    """Conditional mode with standardised inputs (the default):
    C = tanh(fc2(ReLU(fc1(F)))), control on concat(F, C)."""

    def __init__(self, depth_dim=5, embedding_dim=64, cond_size=1):
        super().__init__()
        f = depth_dim + embedding_dim
        self.standardise = InputStats(depth_dim, embedding_dim)
        self.conditional = Conditional(f, 10, cond_size)
        self.control = Control(f + cond_size, 10)

    def forward(self, d, e):
        d, e = self.standardise.depth(d), self.standardise.embedding(e)
        f = torch.cat([d, e], 1)  # [B, 69], depth first
        c = self.conditional(f)  # [B, S]
        return self.control(torch.cat([f, c], 1))  # [B, 1]
