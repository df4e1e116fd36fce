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

    def forward_with_appearance(self, x, layers=2):
        """The embedding and the appearance statistics [B, 96]: per-channel spatial
        mean and (population) std of conv1's and conv2's ReLU outputs, as
        SegNet::embed_with_appearance (models/seg_net.rs)."""
        stats = []
        for i in range(self.n):
            x = F.relu(getattr(self, f"conv{i + 1}")(x))
            if i < layers:
                h = x.flatten(2)
                mean = h.mean(2, keepdim=True)
                stats += [mean.squeeze(2), (h - mean).square().mean(2).sqrt()]
        return self.fc(x.flatten(1)), torch.cat(stats, 1)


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


class Stats(nn.Module):
    """A sensor's feature distribution: mean and precision (the head's health.{embedding,depth})."""

    def __init__(self, dim):
        super().__init__()
        self.register_buffer("mean", torch.zeros(dim))
        self.register_buffer("precision", torch.zeros(dim, dim))

    def log_distance(self, x):
        """ln(1 + D^2 / dim), D the Mahalanobis distance: [B, dim] -> [B, 1]."""
        c = x - self.mean
        d2 = ((c @ self.precision) * c).sum(1, keepdim=True).clamp_min(0)
        return torch.log1p(d2 / x.shape[1])


class Cross(Stats):
    """The cross-sensor residual d - (e W^T + b) and its Gaussian (health.cross.*)."""

    def __init__(self, depth_dim, embedding_dim):
        super().__init__(depth_dim)
        self.register_buffer("weight", torch.zeros(depth_dim, embedding_dim))
        self.register_buffer("bias", torch.zeros(depth_dim))

    def log_distance(self, d, e):
        return super().log_distance(d - (e @ self.weight.t() + self.bias))


APPEARANCE_DIM = 2 * (16 + 32)  # models/health.rs
RGB_PROBES = 1 + APPEARANCE_DIM  # seg entropy, appearance statistics
N_SIGNALS = 7


class GateSide(nn.Module):
    def __init__(self, features, n_probes, features_name):
        super().__init__()
        self.register_buffer("threshold", torch.full((1,), torch.finfo(torch.float32).max))
        self.register_buffer("median", torch.zeros(1))
        self.register_buffer("blank_score", torch.full((1,), torch.finfo(torch.float32).max))
        self.register_buffer(features_name, torch.zeros(features))
        self.register_buffer("blank_probes", torch.zeros(n_probes))


class Gate(nn.Module):
    def __init__(self, depth_dim=5, embedding_dim=64):
        super().__init__()
        self.depth = GateSide(depth_dim, 2, "blank_features")
        self.rgb = GateSide(embedding_dim, RGB_PROBES, "blank_embedding")
        self.register_buffer("prior_steer", torch.zeros(1))
        self.fallback = Control(depth_dim, 10)  # the depth net's control layers
        # The path blend's weight of the fused path (1: the fused path alone).
        self.register_buffer("fused_weight", torch.ones(1))


class Health(nn.Module):
    def __init__(self, depth_dim=5, embedding_dim=64):
        super().__init__()
        self.embedding, self.depth = Stats(embedding_dim), Stats(depth_dim)
        self.appearance = Stats(APPEARANCE_DIM)
        self.cross = Cross(depth_dim, embedding_dim)
        self.signals = Standardise(N_SIGNALS)
        self.gate = Gate(depth_dim, embedding_dim)

    def standardised(self, d, e, q):
        """[B, 7]: rgb_mahalanobis, seg_entropy, rgb_appearance, depth_mahalanobis,
        depth_invalid, depth_far, cross_sensor; probes q [B, 99]: entropy,
        appearance, invalid, far."""
        raw = torch.cat([self.embedding.log_distance(e), q[:, :1],
                         self.appearance.log_distance(q[:, 1:RGB_PROBES]),
                         self.depth.log_distance(d), q[:, RGB_PROBES:],
                         self.cross.log_distance(d, e)], 1)
        return self.signals(raw)


class HealthHead(nn.Module):
    """health-conditional with certainty, the gate and its depth-net fallback
    (configs/*/fusion-health-gate.toml, S = 16), as models/fusion.rs."""

    def __init__(self, depth_dim=5, embedding_dim=64, cond_size=16):
        super().__init__()
        f = depth_dim + embedding_dim
        self.standardise = InputStats(depth_dim, embedding_dim)
        self.conditional = Conditional(f + N_SIGNALS, 10, cond_size)
        self.control = Control(f + cond_size, 10)
        self.certainty = Control(f + cond_size + N_SIGNALS, 10)
        self.health = Health(depth_dim, embedding_dim)

    def gate_margins(self, d, e, q):
        """[B, 2] (depth, RGB): each sensor's gate score (its largest standardised
        signal) minus its threshold; > 0: gated."""
        g = self.health.gate
        h = self.health.standardised(d, e, q)
        return torch.cat([h[:, 3:6].amax(1, keepdim=True) - g.depth.threshold,
                          h[:, :3].amax(1, keepdim=True) - g.rgb.threshold], 1)

    def forward(self, d, e, q):
        g = self.health.gate
        m = self.gate_margins(d, e, q)
        m_depth, m_rgb = m[:, :1], m[:, 1:]
        gd, ge = m_depth > 0, m_rgb > 0
        # Both gated: keep the RGB when its normalised margin is the smaller.
        n_depth = m_depth / (g.depth.threshold - g.depth.median).clamp_min(1e-3)
        n_rgb = m_rgb / (g.rgb.threshold - g.rgb.median).clamp_min(1e-3)
        replace_e = ge & ~(gd & (n_rgb < n_depth))
        # Both gated and the trusted sensor as far out as its blank input: the prior.
        def dead(m, side):
            return m + side.threshold >= side.blank_score - side.blank_score.abs() * 1e-5
        trusted_dead = torch.where(n_rgb < n_depth, dead(m_rgb, g.rgb), dead(m_depth, g.depth))
        untrusted = gd & ge & trusted_dead
        dg = torch.where(gd, g.depth.blank_features, d)
        eg = torch.where(replace_e, g.rgb.blank_embedding, e)
        qg = torch.cat([torch.where(replace_e, g.rgb.blank_probes, q[:, :RGB_PROBES]),
                        torch.where(gd, g.depth.blank_probes, q[:, RGB_PROBES:])], 1)
        steer, log_b = self.path(dg, eg, qg)
        w = g.fused_weight
        if w.item() != 1.0:
            # The path blend: the same frame with its depth blanked (the RGB
            # path); a frame with a sensor replaced keeps its steer.
            b = d.shape[0]
            d_rgb = g.depth.blank_features.expand(b, -1)
            q_rgb = torch.cat([qg[:, :RGB_PROBES], g.depth.blank_probes.expand(b, -1)], 1)
            steer_rgb, log_b_rgb = self.path(d_rgb, eg, q_rgb)
            kept = gd | replace_e
            steer = torch.where(kept, steer, w * steer + (1 - w) * steer_rgb)
            log_b = torch.where(kept, log_b, (w * log_b.exp() + (1 - w) * log_b_rgb.exp()).log())
        steer = torch.where(replace_e, g.fallback(d), steer)
        steer = torch.where(untrusted, g.prior_steer, steer)
        return steer, log_b


    def path(self, d, e, q):
        """Steer and log-scale of the head on (gated) inputs d, e, q."""
        h = self.health.standardised(d, e, q).clamp(-10, 10)
        f = torch.cat([self.standardise.depth(d), self.standardise.embedding(e)], 1)
        c = self.conditional(torch.cat([f, h], 1))
        x = torch.cat([f, c], 1)
        return self.control(x), self.certainty(torch.cat([x, h], 1)).clamp(-15, 3)


def mean_entropy(logits):
    """Mean per-pixel entropy (nats) of the class softmax: [B, C, H, W] -> [B]."""
    logp = F.log_softmax(logits, 1)
    return -(logp.exp() * logp).sum(1).flatten(1).mean(1)
