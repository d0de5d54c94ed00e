#!/usr/bin/env python3
"""A plain PyTorch peer of grasplab's QT-Opt step and acting search, with the same shapes.

`grasplab bench train` and `grasplab bench act` run this script in the same sitting when
`torch` is importable (`--peer auto`, the default) and print grasplab's time over this one.
It needs no grasplab data: the minibatch is random, which costs the same. Run it by hand:

    python3 benches/peer_torch.py train --batch 256 --resolution 32 --steps 20 --json
    python3 benches/peer_torch.py act --envs 256 --resolution 32 --repeats 5 --json

What it mirrors (src/learner/qnet.rs, qtopt/mod.rs, maximizer.rs; configs/qtopt_pso_cql.toml):
- the Q-network: 3 x (conv 3x3 stride 2 pad 1, BatchNorm, ReLU), the t/T channel, the split
  additive head (W flatten(f) + b once per state; per candidate: act_fc 4 -> F+1, LayerNorm,
  ReLU, times W_sum [F+1, H1], then LayerNorm, ReLU, Linear H1 -> H2, LayerNorm, ReLU,
  Linear H2 -> 1);
- the step: random shift (pad 2, replicate) of s and s'; the Bellman target on the target
  network in eval mode with PSO 16 x 8; the CQL search (PSO 16 x 8 on the online network in
  eval mode, top 10 personal bests) and 10 uniform actions; the training forward over the
  data action and the 20 samples; BCE + alpha * hinge CQL; Adam (eps 1e-5); Polyak update;
- acting: PSO 1,024 x 4 with the dz prior (a quarter of the particles at dz = -1), every
  candidate scored by the mean logit over the four mirrors of (s, a): 4 encodings per state,
  one batched head call of [B * 4 * 1024] rows per iteration.
Threads: `--threads` (default 2, the CI-class machine's cores) for intra-op parallelism.
"""

import argparse
import json
import math
import statistics
import sys
import time

try:
    import torch
    import torch.nn as nn
    import torch.nn.functional as F
except ImportError:
    # grasplab's bench commands read exit status 3 as "no peer on this machine"
    print("peer_torch.py: torch is not installed", file=sys.stderr)
    sys.exit(3)


class QNet(nn.Module):
    def __init__(self, res, widths=(32, 32, 32), hidden=(64, 64)):
        super().__init__()
        c = [3, *widths]
        self.convs = nn.ModuleList(
            nn.Conv2d(c[i], c[i + 1], 3, stride=2, padding=1) for i in range(3)
        )
        self.bns = nn.ModuleList(nn.BatchNorm2d(w, eps=1e-5, momentum=0.1) for w in widths)
        side = res
        for _ in range(3):
            side = (side - 1) // 2 + 1
        self.side = side
        f1 = widths[2] + 1
        self.act_fc = nn.Linear(4, f1)
        self.act_ln = nn.LayerNorm(f1)
        self.fc1 = nn.Linear(f1 * side * side, hidden[0])
        self.ln1 = nn.LayerNorm(hidden[0])
        self.fc2 = nn.Linear(hidden[0], hidden[1])
        self.ln2 = nn.LayerNorm(hidden[1])
        self.out = nn.Linear(hidden[1], 1)

    def encode(self, obs, t):  # obs [B, 4, H, W], t [B] -> [B, H1]
        x = obs[:, :3]
        for conv, bn in zip(self.convs, self.bns):
            x = F.relu(bn(conv(x)))
        b = x.shape[0]
        tt = t.view(b, 1, 1, 1).expand(b, 1, self.side, self.side)
        f = torch.cat([x, tt], 1)  # [B, F+1, h, w]
        return self.fc1(f.reshape(b, -1))

    def w_sum(self):  # [F+1, H1]
        w = self.fc1.weight  # [H1, (F+1) h w]
        h1 = w.shape[0]
        return w.view(h1, -1, self.side * self.side).sum(2).t()

    def head(self, enc, actions):  # enc [B, H1], actions [B, K, 4] -> [B, K]
        b, k, _ = actions.shape
        z = F.relu(self.act_ln(self.act_fc(actions.reshape(b * k, 4))))  # [B K, F+1]
        x = enc.unsqueeze(1).expand(b, k, -1).reshape(b * k, -1) + z @ self.w_sum()
        x = F.relu(self.ln1(x))
        x = F.relu(self.ln2(self.fc2(x)))
        return self.out(x).view(b, k)


def pso(score, b, particles, iters, w0=0.5, rho=0.81, c1=1.0, c2=1.0, vmax=0.25, dz_down=0.0):
    """PSO over [-1, 1]^4 (clamp boundary); score [B, P, 4] -> [B, P]. Returns (best action
    [B, 4], its value [B], personal bests [B, P, 4], their values [B, P])."""
    p = particles
    vm = 2.0 * vmax
    x = torch.rand(b, p, 4) * 2 - 1
    down = round(dz_down * p)
    if down > 0:
        x[:, :down, 2] = -1.0
    v = (torch.rand(b, p, 4) * 2 - 1) * vm
    pbest, pq = x, score(x)
    gq, gi = pq.max(1)
    g = pbest.gather(1, gi.view(b, 1, 1).expand(b, 1, 4)).view(b, 4)
    for k in range(1, iters):
        w = w0 * math.exp(-rho * k / iters)
        r1, r2 = torch.rand(b, p, 4), torch.rand(b, p, 4)
        v = w * v + c1 * r1 * (pbest - x) + c2 * r2 * (g.unsqueeze(1) - x)
        v = v.clamp(-vm, vm)
        x = x + v
        out = (x > 1) | (x < -1)
        x = x.clamp(-1, 1)
        v = v.masked_fill(out, 0.0)
        q = score(x)
        better = q > pq
        pbest = torch.where(better.unsqueeze(2), x, pbest)
        pq = torch.where(better, q, pq)
        aq, ai = pq.max(1)
        a = pbest.gather(1, ai.view(b, 1, 1).expand(b, 1, 4)).view(b, 4)
        keep = aq > gq
        g = torch.where(keep.unsqueeze(1), a, g)
        gq = torch.where(keep, aq, gq)
    return g, gq, pbest, pq


def random_shift(x, pad):  # [B, C, H, W], per-sample integer shift up to pad, replicate pad
    b, c, h, w = x.shape
    xp = F.pad(x, (pad, pad, pad, pad), mode="replicate")
    oy = torch.randint(0, 2 * pad + 1, (b,))
    ox = torch.randint(0, 2 * pad + 1, (b,))
    rows = (oy.view(b, 1) + torch.arange(h).view(1, h)).view(b, 1, h, 1).expand(b, c, h, w + 2 * pad)
    xp = xp.gather(2, rows)
    cols = (ox.view(b, 1) + torch.arange(w).view(1, w)).view(b, 1, 1, w).expand(b, c, h, w)
    return xp.gather(3, cols)


def bench_train(a):
    res, bs = a.resolution, a.batch
    online, target = QNet(res, a.widths, a.hidden), QNet(res, a.widths, a.hidden)
    target.load_state_dict(online.state_dict())
    opt = torch.optim.Adam(online.parameters(), lr=3e-4, eps=1e-5)
    gamma, tau, alpha, margin = 0.9, 0.005, a.cql_alpha, 1.0
    n_uniform, n_cands = a.cql_uniform, a.cql_candidates
    particles, iters = a.pso

    def batch():
        return (
            torch.rand(bs, 4, res, res),
            torch.rand(bs, 4, res, res),
            torch.rand(bs, 4) * 2 - 1,
            torch.randint(0, 15, (bs,)).float() / 15,
            (torch.rand(bs) < 0.2).float(),
            (torch.rand(bs) < 0.3).float(),
        )

    def step(b):
        obs, nxt, act, t, rew, done = b
        obs, nxt = random_shift(obs, a.shift_pad), random_shift(nxt, a.shift_pad)
        with torch.no_grad():
            target.eval()
            enc_n = target.encode(nxt, t + 1 / 15)
            _, best_v, _, _ = pso(lambda x: target.head(enc_n, x), bs, particles, iters)
            y = rew + (1 - done) * torch.sigmoid(best_v) * gamma
            acts = [act.view(bs, 1, 4)]
            if alpha > 0 and n_uniform > 0:
                acts.append(torch.rand(bs, n_uniform, 4) * 2 - 1)
            if alpha > 0 and n_cands > 0:
                online.eval()
                enc_s = online.encode(obs, t)
                _, _, cands, cq = pso(lambda x: online.head(enc_s, x), bs, particles, iters)
                idx = cq.topk(n_cands, 1).indices
                acts.append(cands.gather(1, idx.unsqueeze(2).expand(bs, n_cands, 4)))
        online.train()
        allact = torch.cat(acts, 1)  # [B, 1 + Nu + Nc, 4]
        logits = online.head(online.encode(obs, t), allact)  # [B, 1 + Nu + Nc]
        l_data, sampled = logits[:, 0], logits[:, 1:]
        loss = (F.softplus(l_data) - l_data * y).mean()
        n = sampled.shape[1]
        if n > 0:
            gap = torch.logsumexp(sampled, 1) - math.log(n) - l_data
            loss = loss + alpha * F.relu(gap + margin).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        with torch.no_grad():
            for pt, po in zip(target.parameters(), online.parameters()):
                pt.mul_(1 - tau).add_(po, alpha=tau)
            for bt, bo in zip(target.buffers(), online.buffers()):
                if bt.dtype.is_floating_point:
                    bt.mul_(1 - tau).add_(bo, alpha=tau)
        return float(loss.detach())

    for _ in range(2):  # warm-up, as grasplab's bench
        step(batch())
    times = []
    for _ in range(a.steps):
        b = batch()  # the minibatch is made outside the timed step, as grasplab prefetches
        t0 = time.perf_counter()
        step(b)
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def bench_act(a):
    res, n = a.resolution, a.envs
    net = QNet(res, a.widths, a.hidden).eval()
    obs = torch.rand(n, 4, res, res)
    t = torch.randint(0, 15, (n,)).float() / 15
    # the four mirrors of (s, a): columns negate dx and dphi, rows dy and dphi, both dx, dy
    signs = torch.tensor([[1, 1, 1, 1], [-1, 1, 1, -1], [1, -1, 1, -1], [-1, -1, 1, 1]]).float()

    views = 4 if a.mirror else 1
    particles, iters = a.pso

    @torch.no_grad()
    def act():
        ims = [obs, obs.flip(3), obs.flip(2), obs.flip(2).flip(3)][:views]
        enc = torch.stack([net.encode(im, t) for im in ims], 1)  # [N, 4, H1]
        h1 = enc.shape[2]

        def score(x):  # [N, P, 4] -> [N, P], mean logit over the mirrors
            p = x.shape[1]
            xm = x.unsqueeze(1) * signs[:views].view(1, views, 1, 4)  # [N, V, P, 4]
            logit = net.head(enc.reshape(n * views, h1), xm.reshape(n * views, p, 4))
            return logit.view(n, views, p).mean(1)

        g, _, _, _ = pso(score, n, particles, iters, dz_down=a.dz_down)
        return g

    act()
    times = []
    for _ in range(a.repeats):
        t0 = time.perf_counter()
        act()
        times.append((time.perf_counter() - t0) * 1e3)
    return times


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("what", choices=["train", "act"])
    p.add_argument("--batch", type=int, default=256)
    p.add_argument("--resolution", type=int, default=32)
    p.add_argument("--steps", type=int, default=20)
    p.add_argument("--shift-pad", type=int, default=2)
    p.add_argument("--envs", type=int, default=256)
    p.add_argument("--repeats", type=int, default=5)
    p.add_argument("--threads", type=int, default=2)
    ints = lambda v: tuple(int(x) for x in v.split(","))  # noqa: E731
    p.add_argument("--widths", type=ints, default=(32, 32, 32), help="conv widths, a,b,c")
    p.add_argument("--hidden", type=ints, default=(64, 64), help="head widths, a,b")
    p.add_argument("--pso", type=ints, default=None,
                   help="particles,iterations (default: 16,8 for train, 1024,4 for act)")
    p.add_argument("--cql-alpha", type=float, default=0.1)
    p.add_argument("--cql-uniform", type=int, default=10)
    p.add_argument("--cql-candidates", type=int, default=10)
    p.add_argument("--dz-down", type=float, default=0.25)
    p.add_argument("--mirror", type=int, choices=[0, 1], default=1)
    p.add_argument("--json", action="store_true")
    a = p.parse_args()
    if a.pso is None:
        a.pso = (16, 8) if a.what == "train" else (1024, 4)
    if len(a.widths) != 3 or len(a.hidden) != 2 or len(a.pso) != 2:
        sys.exit("peer_torch.py: --widths takes 3 numbers, --hidden 2, --pso 2")
    for k in ("batch", "resolution", "steps", "envs", "repeats", "threads"):
        if getattr(a, k) < 1:
            sys.exit(f"peer_torch.py: --{k} must be >= 1")
    if a.resolution < 8:
        sys.exit("peer_torch.py: --resolution must be >= 8")
    torch.manual_seed(0)
    torch.set_num_threads(a.threads)
    times = bench_train(a) if a.what == "train" else bench_act(a)
    r = {
        "peer": "pytorch",
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "what": a.what,
        "resolution": a.resolution,
        "mean_ms": statistics.fmean(times),
        "median_ms": statistics.median(times),
        "samples": len(times),
    }
    if a.what == "train":
        r["batch"] = a.batch
    else:
        r["envs"] = a.envs
        r["ms_per_action"] = r["mean_ms"] / a.envs
    if a.json:
        print(json.dumps(r))
    else:
        unit = "step" if a.what == "train" else f"search of {a.envs} envs"
        print(f"PyTorch {r['torch']} ({r['threads']} threads): {r['mean_ms']:.1f} ms per {unit} "
              f"(median {r['median_ms']:.1f}, {len(times)} samples)")


if __name__ == "__main__":
    main()
