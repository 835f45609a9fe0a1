"""Train a tiny OC-VLA++ policy on a view bank with PyTorch — the template to copy.

    python examples/python/train_torch.py --bank bank            # 300 steps, flow matching
    python examples/python/train_torch.py --bank bank --generator ddpm --steps 200

The loss is the paper's  L = L_gen(c) + λ_syn · L_gen(c′) + λ_eq · L_eq:  the policy predicts
the flow velocity U (or the DDPM noise ε) for the camera-frame, normalized action chunk of the
original view c and of a synthesized view c′ of the same frame (same generative time,
independent noise); the clean-action estimates Â of both are mapped back to the robot frame
with Ψ (un-normalize, camera → robot) and L_eq makes them agree (no gradient through the
original view's branch). At the end it samples chunks for the held-out frames and reports the
open-loop error in the robot frame. Replace ``TinyPolicy`` with your own network.
"""

from __future__ import annotations

import argparse
import math
import time

import torch
import torch.nn as nn
from torch.utils.data import DataLoader

import viewbank
from viewbank.torch import ViewBankDataset, ViewBankSampler
from viewbank.torch import losses as L

CAM = "cam"


class TinyPolicy(nn.Module):
    """Image encoder (3 stride-2 convs + average pool) ⊕ time embedding ⊕ state ⊕ noisy chunk
    → MLP → ε̂ or Û for the whole chunk."""

    def __init__(self, horizon: int, state_dim: int, width: int = 128):
        super().__init__()
        self.horizon = horizon
        self.encoder = nn.Sequential(
            nn.Conv2d(3, 16, 5, stride=2, padding=2), nn.SiLU(),
            nn.Conv2d(16, 32, 3, stride=2, padding=1), nn.SiLU(),
            nn.Conv2d(32, 32, 3, stride=2, padding=1), nn.SiLU(),
            nn.AdaptiveAvgPool2d(1), nn.Flatten(),
        )
        self.time = nn.Linear(32, 32)
        self.mlp = nn.Sequential(
            nn.Linear(32 + 32 + state_dim + horizon * 8, width), nn.SiLU(),
            nn.Linear(width, width), nn.SiLU(),
            nn.Linear(width, horizon * 8),
        )

    def forward(self, image, state, time, x):
        freqs = torch.exp(torch.arange(16, dtype=torch.float32) * (-math.log(1000.0) / 16))
        ang = 1000.0 * time[:, None].float() * freqs[None]
        emb = self.time(torch.cat([ang.sin(), ang.cos()], dim=1))
        h = torch.cat([self.encoder(image), emb, state, x.flatten(1)], dim=1)
        return self.mlp(h).view(-1, self.horizon, 8)


def branch(policy, gen, image, state, target, valid, noise, time):
    """One view: noisy chunk, prediction, L_gen and the differentiable clean estimate Â."""
    if gen == "flow":
        x = L.noise_flow(target, noise, time)
        pred = policy(image, state, time, x)
        return L.masked_mse(pred, target - noise, valid), L.recover_clean_flow(x, pred, time)
    alpha, sigma = L.ddpm_alpha_sigma(time)
    x = L.noise_ddpm(target, noise, alpha, sigma)
    pred = policy(image, state, time.float() / L.DDPM_STEPS, x)
    return (L.masked_mse(pred, noise, valid),
            L.recover_clean_ddpm(x, pred, alpha=alpha, sigma=sigma))


@torch.no_grad()
def sample(policy, gen, image, state, horizon, g):
    """10 Euler steps (flow) or 10 DDIM steps (DDPM) from noise to a normalized chunk."""
    x = torch.randn(image.shape[0], horizon, 8, generator=g)
    if gen == "flow":
        for k in range(10):
            tau = torch.full((image.shape[0],), k / 10)
            x = x + 0.1 * policy(image, state, tau, x)
        return x
    ab = torch.as_tensor(L.ddpm_alphas_cumprod(), dtype=torch.float32)
    ts = list(range(90, -1, -10))
    for n, t in enumerate(ts):
        tt = torch.full((image.shape[0],), t)
        eps = policy(image, state, tt.float() / L.DDPM_STEPS, x)
        a0 = (x - (1 - ab[t]).sqrt() * eps) / ab[t].sqrt()
        ab_prev = ab[ts[n + 1]] if n + 1 < len(ts) else torch.tensor(1.0)
        x = ab_prev.sqrt() * a0 + (1 - ab_prev).sqrt() * eps
    return x


def open_loop_error_cm(policy, args, bank, normalizer, frames):
    ev = ViewBankDataset(bank, frames=frames, pairs=False, normalizer=normalizer, camera=CAM)
    batch = next(iter(DataLoader(ev, batch_size=len(ev))))
    pred = sample(policy, args.generator, batch[f"observation.images.{CAM}"],
                  batch.get("observation.state", torch.zeros(len(ev), 0)), bank.horizon,
                  torch.Generator().manual_seed(args.seed))
    robot = L.psi(pred, batch["observation.cam_from_robot"], normalizer)
    truth = torch.stack([torch.from_numpy(bank.actions(f)) for f in frames]).to(robot.dtype)
    return float(100 * (robot[..., :3] - truth[..., :3]).norm(dim=-1).mean())


def main():
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--bank", default="bank")
    p.add_argument("--steps", type=int, default=300)
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--generator", choices=["flow", "ddpm"], default="flow")
    p.add_argument("--lambda-syn", type=float, default=0.5)
    p.add_argument("--lambda-eq", type=float, default=0.5)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=0, help="DataLoader workers")
    args = p.parse_args()
    torch.manual_seed(args.seed)

    bank = viewbank.Bank(args.bank)
    train, heldout = viewbank.split(bank, 0.2)
    # Camera-frame targets and state, normalized with statistics fit on the training frames
    # (original and all synthesized views), pairs drawn as viewbank-train draws them.
    ds = ViewBankDataset(bank, frames=train, seed=args.seed, normalizer="fit", camera=CAM)
    sampler = ViewBankSampler(ds)
    loader = DataLoader(ds, batch_size=args.batch, sampler=sampler, num_workers=args.workers,
                        drop_last=False)
    policy = TinyPolicy(bank.horizon, bank.state_dim or 0)
    opt = torch.optim.AdamW(policy.parameters(), lr=args.lr, betas=(0.9, 0.95),
                            weight_decay=0.05)
    sched = torch.optim.lr_scheduler.LambdaLR(
        opt, lambda s: 0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * min(s / args.steps, 1.0))))
    print(f"{bank}: {len(train)} training frames, {len(heldout)} held out; "
          f"{args.generator}, λ_syn {args.lambda_syn}, λ_eq {args.lambda_eq}")

    step, epoch, started = 0, 0, time.time()
    while step < args.steps:
        sampler.set_epoch(epoch)
        for batch in loader:
            valid = ~batch["action_is_pad"]
            b = valid.shape[0]
            if args.generator == "flow":
                time_ = torch.rand(b) ** (1 / L.FLOW_BETA_A)  # τ ~ Beta(1.5, 1)
            else:
                time_ = torch.randint(0, L.DDPM_STEPS, (b,))
            state_c = batch.get("observation.state", torch.zeros(b, 0))
            state_s = batch.get("observation.state.synth", state_c)
            gen_c, clean_c = branch(policy, args.generator, batch[f"observation.images.{CAM}"],
                                    state_c, batch["action"], valid,
                                    torch.randn_like(batch["action"]), time_)
            loss, log = gen_c, {"gen_c": gen_c.item()}
            if args.lambda_syn or args.lambda_eq:
                gen_s, clean_s = branch(policy, args.generator,
                                        batch[f"observation.images.{CAM}.synth"], state_s,
                                        batch["action.synth"], valid,
                                        torch.randn_like(batch["action.synth"]), time_)
                loss = loss + args.lambda_syn * gen_s
                log["gen_s"] = gen_s.item()
                if args.lambda_eq:
                    robot_c = L.psi(clean_c, batch["observation.cam_from_robot"], ds.normalizer)
                    robot_s = L.psi(clean_s, batch["observation.synth.cam_from_robot"],
                                    ds.normalizer)
                    eq = L.equivariance_loss(robot_c, robot_s, valid)
                    loss = loss + args.lambda_eq * eq
                    log["eq"] = eq.item()
            opt.zero_grad()
            loss.backward()
            opt.step()
            sched.step()
            step += 1
            if step % 50 == 0 or step == 1 or step == args.steps:
                terms = " ".join(f"{k} {v:.4f}" for k, v in log.items())
                print(f"step {step:4d}  loss {loss.item():.4f}  {terms}", flush=True)
            if step >= args.steps:
                break
        epoch += 1
    print(f"{step} steps in {time.time() - started:.1f} s")

    # Open-loop error of sampled chunks on the original views, in the robot frame.
    for name, frames in (("training", train), ("held-out", heldout)):
        if frames:
            err_cm = open_loop_error_cm(policy, args, bank, ds.normalizer, frames)
            print(f"{name} open-loop translation error: {err_cm:.1f} cm over {len(frames)} chunks")
    if not torch.isfinite(loss):
        raise SystemExit("loss is not finite")


if __name__ == "__main__":
    main()
