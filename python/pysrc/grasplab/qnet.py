"""grasplab's Q-network in numpy, from the file ``grasplab export-weights`` writes (no torch).

    from grasplab.qnet import QNet
    net = QNet("qnet.safetensors")
    q = net.q(obs, t, action)   # obs float32 [B, 4, H, W] in [0, 1], t [B] = step / t_max, action [B, 4]

The network (docs/weights.md): three blocks of conv 3x3 stride 2 padding 1, BatchNorm with
its running statistics, ReLU (or SiLU); the timestep t tiled as one more channel; the action
through Linear, LayerNorm and the activation, added to every position of the feature map;
flatten (channel-major); two blocks of Linear, LayerNorm, activation; a Linear to the logit;
Q = sigmoid(logit). Linear weights are [in, out] (y = x W + b). The file also holds probe
states with grasplab's own Q values: ``QNet.check()`` compares this forward pass with them.
"""

from __future__ import annotations

import numpy as np
from numpy.lib.stride_tricks import sliding_window_view


def conv2d(x: np.ndarray, w: np.ndarray, b: np.ndarray, stride: int = 2, pad: int = 1):
    """x [B, C, H, W], w [O, C, k, k], b [O] -> [B, O, H', W'] (cross-correlation)."""
    k = w.shape[2]
    xp = np.pad(x, ((0, 0), (0, 0), (pad, pad), (pad, pad)))
    win = sliding_window_view(xp, (k, k), axis=(2, 3))[:, :, ::stride, ::stride]  # [B, C, H', W', k, k]
    return np.einsum("bchwij,ocij->bohw", win, w, optimize=True) + b[None, :, None, None]


def layer_norm(x: np.ndarray, gamma: np.ndarray, beta: np.ndarray, eps: float):
    m = x.mean(-1, keepdims=True)
    v = ((x - m) ** 2).mean(-1, keepdims=True)
    return (x - m) / np.sqrt(v + eps) * gamma + beta


class QNet:
    def __init__(self, path: str):
        from safetensors import safe_open
        from safetensors.numpy import load_file

        with safe_open(path, "np") as f:
            self.meta = f.metadata()
        if self.meta.get("format") != "grasplab-qnet/1":
            raise ValueError(f"{path}: not a grasplab-qnet/1 file ({self.meta.get('format')})")
        self.w = {k: v.astype(np.float64) for k, v in load_file(path).items()}
        self.rgbd = self.meta["channels"] == "rgbd"
        self.silu = self.meta["activation"] == "silu"
        self.bn_eps = float(self.meta["batchnorm_epsilon"])
        self.ln_eps = float(self.meta["layernorm_epsilon"])

    def _act(self, x):
        return x / (1 + np.exp(-x)) if self.silu else np.maximum(x, 0)

    def _linear(self, name, x):
        return x @ self.w[f"{name}.weight"] + self.w[f"{name}.bias"]

    def _ln(self, name, x):
        return layer_norm(x, self.w[f"{name}.gamma"], self.w[f"{name}.beta"], self.ln_eps)

    def features(self, obs, t):
        w = self.w
        x = np.asarray(obs, np.float64)
        x = x if self.rgbd else x[:, :3]
        for k in (1, 2, 3):
            y = conv2d(x, w[f"conv{k}.weight"], w[f"conv{k}.bias"])
            s = w[f"bn{k}.gamma"] / np.sqrt(w[f"bn{k}.running_var"] + self.bn_eps)
            y = (y - w[f"bn{k}.running_mean"][None, :, None, None]) * s[None, :, None, None]
            x = self._act(y + w[f"bn{k}.beta"][None, :, None, None])
        b, _, h, wd = x.shape
        tt = np.broadcast_to(np.asarray(t, np.float64).reshape(b, 1, 1, 1), (b, 1, h, wd))
        return np.concatenate([x, tt], axis=1)  # [B, F+1, h, w]

    def logits(self, obs, t, action):
        f = self.features(obs, t)
        b = f.shape[0]
        z = self._act(self._ln("act_ln", self._linear("act_fc", np.asarray(action, np.float64))))
        x = (f + z[:, :, None, None]).reshape(b, -1)
        x = self._act(self._ln("ln1", self._linear("fc1", x)))
        x = self._act(self._ln("ln2", self._linear("fc2", x)))
        return self._linear("out", x).reshape(b)

    def q(self, obs, t, action):
        return 1 / (1 + np.exp(-self.logits(obs, t, action)))

    def check(self) -> float:
        """The largest difference between this forward pass and grasplab's Q on the probe."""
        w = self.w
        q = self.q(w["probe.obs"], w["probe.t"], w["probe.action"])
        return float(np.abs(q - w["probe.q"]).max())
