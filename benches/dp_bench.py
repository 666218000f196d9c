#!/usr/bin/env python3
"""The benchmark network of `pacl bench model`, in PyTorch eager, reporting the same figures.

Chi et al.'s ConditionalUnet1D (cond_predict_scale=True, kernel 5, 8 groups) at down dims
(64, 128, 256) over a 40-D state MLP 40->256 (Mish)->64, a 256-D sinusoidal step embedding through
Linear(256,1024), Mish, Linear(1024,256); 16 x 7 action chunks: 5,527,367 parameters.

    python3 benches/dp_bench.py --threads 2 --json

prints one JSON line per figure: train_step_b256 (forward, MSE, backward, AdamW step at batch 256),
sample_n12_ddim10 / sample_n12_ddim100 (12 candidates, DDIM), critic_score_n12.
Median of --iters runs after --warmup runs.
"""
import argparse
import json
import math
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

BENCH_PARAMS = 5_527_367


class SinusoidalPosEmb(nn.Module):
    def __init__(self, dim):
        super().__init__()
        self.dim = dim

    def forward(self, x):
        half = self.dim // 2
        emb = math.log(10000) / (half - 1)
        emb = torch.exp(torch.arange(half, device=x.device) * -emb)
        emb = x[:, None] * emb[None, :]
        return torch.cat((emb.sin(), emb.cos()), dim=-1)


class Conv1dBlock(nn.Module):
    def __init__(self, c_in, c_out, k, n_groups=8):
        super().__init__()
        self.block = nn.Sequential(nn.Conv1d(c_in, c_out, k, padding=k // 2), nn.GroupNorm(n_groups, c_out), nn.Mish())

    def forward(self, x):
        return self.block(x)


class ConditionalResidualBlock1D(nn.Module):
    def __init__(self, c_in, c_out, cond_dim, k=5, n_groups=8):
        super().__init__()
        self.blocks = nn.ModuleList([Conv1dBlock(c_in, c_out, k, n_groups), Conv1dBlock(c_out, c_out, k, n_groups)])
        self.out_channels = c_out
        self.cond_encoder = nn.Sequential(nn.Mish(), nn.Linear(cond_dim, c_out * 2))
        self.residual_conv = nn.Conv1d(c_in, c_out, 1) if c_in != c_out else nn.Identity()

    def forward(self, x, cond):
        out = self.blocks[0](x)
        embed = self.cond_encoder(cond).reshape(cond.shape[0], 2, self.out_channels, 1)
        out = embed[:, 0] * out + embed[:, 1]
        out = self.blocks[1](out)
        return out + self.residual_conv(x)


class ConditionalUnet1D(nn.Module):
    def __init__(self, input_dim, global_cond_dim, dsed=256, down_dims=(64, 128, 256), k=5, n_groups=8):
        super().__init__()
        all_dims = [input_dim] + list(down_dims)
        start = down_dims[0]
        self.diffusion_step_encoder = nn.Sequential(SinusoidalPosEmb(dsed), nn.Linear(dsed, dsed * 4), nn.Mish(), nn.Linear(dsed * 4, dsed))
        cond_dim = dsed + global_cond_dim
        in_out = list(zip(all_dims[:-1], all_dims[1:]))
        mid = all_dims[-1]
        self.mid_modules = nn.ModuleList([ConditionalResidualBlock1D(mid, mid, cond_dim, k, n_groups) for _ in range(2)])
        self.down_modules = nn.ModuleList()
        for i, (di, do) in enumerate(in_out):
            last = i >= len(in_out) - 1
            self.down_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(di, do, cond_dim, k, n_groups),
                ConditionalResidualBlock1D(do, do, cond_dim, k, n_groups),
                nn.Conv1d(do, do, 3, 2, 1) if not last else nn.Identity()]))
        self.up_modules = nn.ModuleList()
        for i, (di, do) in enumerate(reversed(in_out[1:])):
            last = i >= len(in_out) - 1
            self.up_modules.append(nn.ModuleList([
                ConditionalResidualBlock1D(do * 2, di, cond_dim, k, n_groups),
                ConditionalResidualBlock1D(di, di, cond_dim, k, n_groups),
                nn.ConvTranspose1d(di, di, 4, 2, 1) if not last else nn.Identity()]))
        self.final_conv = nn.Sequential(Conv1dBlock(start, start, k, n_groups), nn.Conv1d(start, input_dim, 1))

    def forward(self, sample, timestep, global_cond):
        x = sample.moveaxis(-1, -2)
        g = torch.cat([self.diffusion_step_encoder(timestep), global_cond], dim=-1)
        h = []
        for res1, res2, down in self.down_modules:
            x = res2(res1(x, g), g)
            h.append(x)
            x = down(x)
        for m in self.mid_modules:
            x = m(x, g)
        for res1, res2, up in self.up_modules:
            x = torch.cat((x, h.pop()), dim=1)
            x = up(res2(res1(x, g), g))
        return self.final_conv(x).moveaxis(-1, -2)


class Policy(nn.Module):
    def __init__(self):
        super().__init__()
        self.obs = nn.Sequential(nn.Linear(40, 256), nn.Mish(), nn.Linear(256, 64))
        self.unet = ConditionalUnet1D(7, 64)

    def forward(self, x, t, obs):
        return self.unet(x, t, self.obs(obs))


def mlp(dims):
    layers = []
    for i, (a, b) in enumerate(zip(dims[:-1], dims[1:])):
        layers.append(nn.Linear(a, b))
        if i < len(dims) - 2:
            layers.append(nn.Mish())
    return nn.Sequential(*layers)


class Critic(nn.Module):
    """Encoder (40->256->64, projection to a 64-D latent) and twin Q over 8 x 7 actions, each
    with its mask channel (zeros plus mask, as the Rust critic's `q_input`)."""

    def __init__(self):
        super().__init__()
        self.encoder = nn.Sequential(nn.Linear(40, 256), nn.Mish(), nn.Linear(256, 64), nn.Linear(64, 64))
        self.value = mlp([64, 256, 256, 1])
        self.q1 = mlp([64 + 8 * 8, 256, 256, 1])
        self.q2 = mlp([64 + 8 * 8, 256, 256, 1])
        self.horizon_embedding = nn.Embedding(9, 16)
        self.dynamics = mlp([64 + 8 * 8 + 16, 256, 256, 64])

    def score(self, obs, chunks):
        z = self.encoder(obs)
        # Sampled candidates are real actions throughout: mask 1.
        valid = torch.ones(*chunks.shape[:2], 1, device=chunks.device)
        x = torch.cat([z, torch.cat([chunks * valid, valid], dim=2).flatten(1)], dim=1)
        return torch.minimum(self.q1(x), self.q2(x)).squeeze(1)


def squaredcos_cap_v2(T=100):
    ab = lambda t: math.cos((t + 0.008) / 1.008 * math.pi / 2) ** 2
    betas = torch.tensor([min(1 - ab((i + 1) / T) / ab(i / T), 0.999) for i in range(T)], dtype=torch.float64)
    return torch.cumprod(1 - betas, 0).float()


def median_ms(warmup, iters, f):
    for _ in range(warmup):
        f()
    times = []
    for _ in range(iters):
        t0 = time.perf_counter()
        f()
        times.append((time.perf_counter() - t0) * 1e3)
    return statistics.median(times)


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--iters", type=int, default=10)
    p.add_argument("--warmup", type=int, default=3)
    p.add_argument("--json", action="store_true")
    p.add_argument("--device", default="cpu")
    p.add_argument("--only", default=None)
    a = p.parse_args()
    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    dev = torch.device(a.device)
    wanted = lambda n: a.only is None or n in a.only.split(",")
    sync = (lambda: torch.cuda.synchronize()) if dev.type == "cuda" else (lambda: None)
    model = Policy().to(dev)
    params = sum(p.numel() for p in model.parameters())
    assert params == BENCH_PARAMS, f"{params} parameters, expected {BENCH_PARAMS}"
    acp = squaredcos_cap_v2().to(dev)
    figures = []

    def emit(name, ms, n):
        f = {"name": name, "ms": ms, "params": n, "backend": f"torch-{torch.__version__}-{dev.type}", "threads": a.threads}
        figures.append(f)
        if a.json:
            print(json.dumps(f), flush=True)
        else:
            print(f"{f['name']:<20} {f['ms']:>10.2f} ms  params {f['params']:>9}  backend {f['backend']} ({f['threads']} threads)", flush=True)

    if wanted("train_step_b256"):
        opt = torch.optim.AdamW(model.parameters(), lr=1e-4, betas=(0.95, 0.999), eps=1e-8, weight_decay=1e-6)
        B = 256
        obs = torch.randn(B, 40, device=dev)
        actions = torch.randn(B, 16, 7, device=dev).clamp(-1, 1)

        def step():
            t = torch.randint(0, 100, (B,), device=dev)
            noise = torch.randn_like(actions)
            a_t = acp[t].sqrt()[:, None, None] * actions + (1 - acp[t]).sqrt()[:, None, None] * noise
            loss = F.mse_loss(model(a_t, t.float(), obs), noise)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            sync()

        emit("train_step_b256", median_ms(a.warmup, a.iters, step), params)

    model.eval()
    obs1 = torch.randn(1, 40, device=dev)
    for steps in (10, 100):
        name = f"sample_n12_ddim{steps}"
        if not wanted(name):
            continue

        def sample():
            with torch.no_grad():
                g = model.obs(obs1).expand(12, -1)
                x = torch.randn(12, 16, 7, device=dev)
                ts = list(range(0, 100, 100 // steps))[::-1]
                for i, t in enumerate(ts):
                    eps = model.unet(x, torch.full((12,), float(t), device=dev), g)
                    a_t = acp[t]
                    a_prev = acp[ts[i + 1]] if i + 1 < len(ts) else torch.tensor(1.0, device=dev)
                    x0 = ((x - (1 - a_t).sqrt() * eps) / a_t.sqrt()).clamp(-1, 1)
                    x = a_prev.sqrt() * x0 + (1 - a_prev).sqrt() * eps
                x.cpu()

        emit(name, median_ms(min(a.warmup, 2), a.iters, sample), params)

    if wanted("critic_score_n12"):
        critic = Critic().to(dev).eval()
        cparams = sum(p.numel() for p in critic.parameters())
        obs12 = obs1.expand(12, -1)
        chunks = torch.randn(12, 8, 7, device=dev)

        def score():
            with torch.no_grad():
                critic.score(obs12, chunks).cpu()

        emit("critic_score_n12", median_ms(a.warmup, a.iters, score), cparams)



if __name__ == "__main__":
    main()
