#!/usr/bin/env python3
"""PyTorch baseline of ONE training step of viewbank-train's reference policy, same shapes.

    .venv/bin/python scripts/bench/train_step_torch.py [--batch 32] [--height 48] [--width 64]
        [--horizon 8] [--state-dim 8] [--pool spatial-softmax|avg] [--paired] [--lambda-syn 0.5]
        [--steps 50] [--warmup 10] [--threads T] [--seed 0] [--json]

The network is train/src/model.rs's, layer for layer:
  image [B, 3, H, W] in [0, 1] → 2x − 1 → conv 3→16 k5 s2 p2, SiLU → conv 16→32 k3 s2 p1, SiLU
  → conv 32→64 k3 s2 p1, SiLU → global average pool [B, 64] or spatial softmax [B, 128]
  (per channel: softmax over the h·w positions, expected (x, y) in [−1, 1], pixel centres,
  ordered x_0, y_0, x_1, y_1, …);
  time t/T in [0, 1] → sinusoidal embedding of 1000·t, [sin(s·f_k), cos(s·f_k)],
  f_k = 10000^(−k/32), width 64 → linear 64→64, SiLU;
  concat [image feature, time embedding, state (S), noisy chunk flattened (T·8)]
  → linear →256, SiLU → linear 256→256, SiLU → linear 256→T·8 → [B, T, 8].
  Init U(±1/√fan_in) for weights and biases (PyTorch's default ranges, as model.rs).
  Options of issue #16, off by default as in viewbank-train (--film 1, --coord-channels 1):
  two coordinate channels x, y ∈ [−1, 1] appended to the image before conv1 (3+2 → 16), and
  FiLM after each conv, before its SiLU: h ← (1 + γ)·h + β, [γ, β] = linear(time embedding ⊕
  state) → 2C (model.rs `film.convK`).
One step (train/src/trainer.rs, variant oc-vla / with --paired oc-vla+synth): DDPM (cosine ᾱ,
100 timesteps) t ~ U{0..99} shared by the pair, independent ε per view, x_t = α_t A + σ_t ε,
forward on the original view [and on the synthesized view, the same network, its own state,
target and noise], masked MSE on ε (mean over the 8 values, averaged over valid positions;
here all valid), total = gen_c [+ λ_syn·gen_s], the clean-action recovery Â (computed, as the
Rust step does, though only the equivariance loss would use it), loss.item() per term, backward,
AdamW (β 0.9/0.95, ε 1e-8, weight decay 0.05 on every parameter, decoupled, bias-corrected;
torch.optim.AdamW is the reference optim.rs follows) with the learning rate of optim.rs's
schedule set every step. float32, CPU.

Differences that cannot be avoided or that were chosen (they do not change the work per step
materially):
  * No data loader: random inputs (fixed seed) are made once; each step takes one of 4
    pre-made host batches through torch.from_numpy (no copy), where the Rust step copies its host
    batch into tensors (≈1.2 MB per view at 32×3×48×64) — its step_ms excludes the loader wait,
    as the timing here excludes making the inputs.
  * Random streams differ (torch's generator, not the seeded ChaCha streams), so the numbers and
    weights differ; the shapes and the arithmetic are the same.
  * --paired has no equivariance loss: it is the work of oc-vla+synth (λ_syn 0.5, λ_eq 0);
    oc-vla++ adds Ψ (un-normalize, unit quaternion, frame change to the robot frame) on both
    recoveries and the smooth-L1 equivariance terms, which are not reproduced here.
  * The two views run as two separate forward passes (as the Rust step does), not one batch
    of 2B.
  * torch.optim.AdamW with its default implementation for CPU tensors (for-loop, not foreach
    or fused); the Rust AdamW is a per-parameter loop of tensor ops too.
  * The Rust step time (step_ms) also includes reading the scalar losses back, as loss.item()
    here; on CPU both are cheap.
"""
import argparse
import json
import math
import os
import platform
import statistics
import time

import numpy as np
import torch
import torch.nn as nn
import torch.nn.functional as F

ACTION_DIM = 8  # xyz, quaternion xyzw, gripper
CHANNELS = (16, 32, 64)
TIME_DIM = 64
HIDDEN = 256
DDPM_STEPS = 100


def init_uniform(module):
    """U(±1/√fan_in) for weight and bias, fan_in = in · kh · kw (model.rs's Params::init)."""
    w = module.weight
    bound = 1.0 / math.sqrt(w[0].numel())
    with torch.no_grad():
        w.uniform_(-bound, bound)
        module.bias.uniform_(-bound, bound)


def spatial_softmax(x):
    """[B, C, h, w] → [B, 2C]: expected (x, y) in [−1, 1] per channel, x_0, y_0, x_1, y_1, …"""
    b, c, h, w = x.shape
    xs = torch.linspace(-1.0, 1.0, w) if w > 1 else torch.zeros(1)
    ys = torch.linspace(-1.0, 1.0, h) if h > 1 else torch.zeros(1)
    # Position p = row·w + col → (x = xs[col], y = ys[row]), as model.rs's grid.
    grid = torch.stack([xs.repeat(h), ys.repeat_interleave(w)], dim=1).to(x)  # [h·w, 2]
    attn = torch.softmax(x.reshape(b, c, h * w), dim=-1)
    return (attn @ grid).reshape(b, 2 * c)


def timestep_embedding(time, dim):
    half = dim // 2
    freqs = torch.exp(-torch.arange(half, dtype=torch.float64) / half * math.log(10000.0))
    s = (time.float() * 1000.0).unsqueeze(1) * freqs.float().unsqueeze(0)
    return torch.cat([torch.sin(s), torch.cos(s)], dim=1)


class Policy(nn.Module):
    def __init__(self, height, width, state_dim, horizon, pool, film=False, coords=False):
        super().__init__()
        c1, c2, c3 = CHANNELS
        self.horizon, self.pool, self.film, self.coords = horizon, pool, film, coords
        self.conv1 = nn.Conv2d(3 + 2 * int(coords), c1, 5, stride=2, padding=2)
        if film:  # model.rs `film.convK`: [γ, β] = linear(time embedding ⊕ state)
            cond = TIME_DIM + state_dim
            self.film_fc = nn.ModuleList([nn.Linear(cond, 2 * c) for c in CHANNELS])
        self.conv2 = nn.Conv2d(c1, c2, 3, stride=2, padding=1)
        self.conv3 = nn.Conv2d(c2, c3, 3, stride=2, padding=1)
        self.time_fc = nn.Linear(TIME_DIM, TIME_DIM)
        per_channel = 2 if pool == "spatial-softmax" else 1
        mlp_in = c3 * per_channel + TIME_DIM + state_dim + horizon * ACTION_DIM
        self.fc1 = nn.Linear(mlp_in, HIDDEN)
        self.fc2 = nn.Linear(HIDDEN, HIDDEN)
        self.fc3 = nn.Linear(HIDDEN, horizon * ACTION_DIM)
        for m in self.modules():
            if isinstance(m, (nn.Conv2d, nn.Linear)):
                init_uniform(m)

    def forward(self, image, state, time, noisy):
        b = noisy.shape[0]
        temb = F.silu(self.time_fc(timestep_embedding(time, TIME_DIM)))
        x = image * 2.0 - 1.0
        if self.coords:  # model.rs `coord_planes`: x then y in [−1, 1] at pixel centres
            h, w = x.shape[2], x.shape[3]
            ys = torch.linspace(-1, 1, h).view(1, 1, h, 1).expand(b, 1, h, w)
            xs = torch.linspace(-1, 1, w).view(1, 1, 1, w).expand(b, 1, h, w)
            x = torch.cat([x, xs, ys], dim=1)
        cond = torch.cat([temb] + ([state] if state is not None else []), 1) if self.film else None
        for k, conv in enumerate((self.conv1, self.conv2, self.conv3)):
            x = conv(x)
            if cond is not None:
                gamma, beta = self.film_fc[k](cond).chunk(2, dim=1)
                x = x * (1 + gamma[:, :, None, None]) + beta[:, :, None, None]
            x = F.silu(x)
        img = x.mean(dim=(2, 3)) if self.pool == "avg" else spatial_softmax(x)
        parts = [img, temb] + ([state] if state is not None else []) + [noisy.reshape(b, -1)]
        h = torch.cat(parts, dim=1)
        h = F.silu(self.fc1(h))
        h = F.silu(self.fc2(h))
        return self.fc3(h).reshape(b, self.horizon, ACTION_DIM)


def cosine_alphas_cumprod(n):
    f = lambda s: math.cos((s + 0.008) / 1.008 * math.pi / 2) ** 2  # noqa: E731
    acc, out = 1.0, []
    for i in range(n):
        acc *= 1.0 - min(1.0 - f((i + 1) / n) / f(i / n), 0.999)
        out.append(acc)
    return torch.tensor(out, dtype=torch.float32)


def learning_rate(s, total, warmup, peak):
    """optim.rs's schedule: linear warm-up, then cosine to 1% of the peak."""
    floor = 0.01 * peak
    if s < warmup:
        return peak * (s + 1) / warmup
    span = max(total - warmup - 1, 1)
    p = min((s - warmup) / span, 1.0)
    return floor + (peak - floor) * 0.5 * (1.0 + math.cos(math.pi * p))


def masked_mse(pred, target, valid):
    per_pos = (pred - target).square().mean(dim=-1)
    return (per_pos * valid).sum() / valid.sum().clamp(min=1.0)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--batch", type=int, default=32, help="pairs per batch (32)")
    ap.add_argument("--height", type=int, default=48)
    ap.add_argument("--width", type=int, default=64)
    ap.add_argument("--horizon", type=int, default=8,
                    help="chunk length T (8: make_data.py's --chunk default, the evidence bank's)")
    ap.add_argument("--state-dim", type=int, default=8,
                    help="state size (8: the evidence bank's pose [x y z qx qy qz qw gripper])")
    ap.add_argument("--pool", choices=["spatial-softmax", "avg"], default="spatial-softmax")
    ap.add_argument("--paired", action="store_true",
                    help="also the synthesized view (oc-vla+synth's work; no equivariance loss)")
    ap.add_argument("--lambda-syn", type=float, default=0.5)
    ap.add_argument("--film", type=int, choices=[0, 1], default=0,
                    help="FiLM-condition the convolutions (viewbank-train's --film; off)")
    ap.add_argument("--coord-channels", type=int, choices=[0, 1], default=0,
                    help="x, y coordinate input channels (viewbank-train's --coord-channels; off)")
    ap.add_argument("--lr", type=float, default=1e-3, help="peak learning rate (run.sh's 1e-3)")
    ap.add_argument("--steps", type=int, default=50, help="timed steps")
    ap.add_argument("--warmup", type=int, default=10, help="untimed steps first")
    ap.add_argument("--threads", type=int, default=os.cpu_count() or 1)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", action="store_true", help="print a JSON object instead")
    a = ap.parse_args()

    torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    rng = np.random.default_rng(a.seed)
    b, t, s = a.batch, a.horizon, a.state_dim
    model = Policy(a.height, a.width, s, t, a.pool, bool(a.film), bool(a.coord_channels))
    opt = torch.optim.AdamW(model.parameters(), lr=a.lr, betas=(0.9, 0.95), eps=1e-8,
                            weight_decay=0.05)
    ac = cosine_alphas_cumprod(DDPM_STEPS)
    alpha_all, sigma_all = ac.sqrt(), (1.0 - ac).sqrt()

    def host_view():
        return {"image": rng.random((b, 3, a.height, a.width), dtype=np.float32),
                "state": rng.standard_normal((b, s), dtype=np.float32) if s > 0 else None,
                "target": rng.standard_normal((b, t, ACTION_DIM), dtype=np.float32)}
    hosts = [{"c": host_view(), "s": host_view()} for _ in range(4)]
    valid = torch.ones(b, t)
    total_steps = a.warmup + a.steps
    lr_warmup = 1  # one epoch of the small bench bank; only the values change, not the work

    def step(i):
        hb = hosts[i % len(hosts)]
        lr = learning_rate(i, total_steps, lr_warmup, a.lr)
        for g in opt.param_groups:
            g["lr"] = lr
        ts = torch.randint(0, DDPM_STEPS, (b,))
        model_time = ts.float() / DDPM_STEPS
        al = alpha_all[ts].view(b, 1, 1)
        si = sigma_all[ts].view(b, 1, 1)

        def branch(v):
            tgt = torch.from_numpy(v["target"])
            eps = torch.randn(b, t, ACTION_DIM)
            x = al * tgt + si * eps
            state = torch.from_numpy(v["state"]) if v["state"] is not None else None
            pred = model(torch.from_numpy(v["image"]), state, model_time, x)
            loss = masked_mse(pred, eps, valid)
            clean = (x - si * pred) / al  # recover_clean_ddpm (unused without λ_eq)
            return loss, clean

        gen_c, _ = branch(hb["c"])
        total = gen_c
        logs = [gen_c.item()]
        if a.paired:
            gen_s, _ = branch(hb["s"])
            total = total + a.lambda_syn * gen_s
            logs.append(gen_s.item())
        logs.append(total.item())
        opt.zero_grad(set_to_none=True)
        total.backward()
        opt.step()
        return logs

    for i in range(a.warmup):
        step(i)
    times = []
    for i in range(a.warmup, total_steps):
        t0 = time.perf_counter()
        last = step(i)
        times.append((time.perf_counter() - t0) * 1e3)
    mean_ms = sum(times) / len(times)
    median_ms = statistics.median(times)
    views = "paired views" if a.paired else "single view"
    if a.json:
        print(json.dumps({
            "torch": torch.__version__, "ms_per_step": round(mean_ms, 3),
            "median_ms": round(median_ms, 3), "min_ms": round(min(times), 3),
            "p90_ms": round(sorted(times)[int(0.9 * (len(times) - 1))], 3),
            "batch": b, "width": a.width, "height": a.height, "horizon": t, "state_dim": s,
            "pool": a.pool, "paired": a.paired, "threads": a.threads,
            "film": bool(a.film), "coord_channels": bool(a.coord_channels),
            "steps": a.steps, "warmup": a.warmup, "final_loss": last[-1],
            "params": sum(p.numel() for p in model.parameters()),
            "python": platform.python_version(), "cpu_count": os.cpu_count(),
        }))
    else:
        print(f"torch {torch.__version__}: {mean_ms:.1f} ms/step (batch {b}, {a.width}x{a.height}, "
              f"{views}, {a.pool}, {a.threads} threads; median {median_ms:.1f} ms over {a.steps} "
              f"steps after {a.warmup})")


if __name__ == "__main__":
    main()
