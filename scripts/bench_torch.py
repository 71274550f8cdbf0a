#!/usr/bin/env python3
"""PyTorch fp32 reference timings for docs/benchmarks.md (run by hand, never by CI).

Times, on the CPU with 2 threads by default:
  * conv forward and forward+backward of every conv shape of the `pixel` and
    `rlatte` encoders at batch 128 (the same shapes as benches/benches/kernels.rs);
  * with --sac: one full SAC update (critic step with target computation, actor
    and alpha step every second update, amortised, soft target updates) at
    batch 128, 84x84, 3 frames, for the pixel and the R-LAtte encoder, and one
    deterministic action at batch 1; and DrQ's update (pixel encoder, K = M = 2
    copies of the observations and next observations, fp32 only).

Prints one line per workload: name, median ms, GFLOP/s (analytic, multiply-add = 2).

Needs torch (CPU is enough), e.g. in a venv:  python3 -m venv /tmp/torchvenv &&
/tmp/torchvenv/bin/pip install torch   then
/tmp/torchvenv/bin/python scripts/bench_torch.py --threads 2 [--sac [--bf16] [--profile pixel]] [--only conv_fwd/pixel_l2]
"""

import argparse
import statistics
import time

import torch
import torch.nn as nn
import torch.nn.functional as F

B = 128

# name, batch, c_in, hw, c_out, k, stride, input_grad, relu  (as in benches/benches/kernels.rs)
SHAPES = [
    ("pixel_l1_9to32_s2_84", B, 9, 84, 32, 3, 2, False, True),
    ("pixel_l2_32to32_s1_41", B, 32, 41, 32, 3, 1, True, True),
    ("pixel_l3_32to32_s1_39", B, 32, 39, 32, 3, 1, True, True),
    ("pixel_l4_32to32_s1_37", B, 32, 37, 32, 3, 1, True, True),
    ("rlatte_p_3to10_s2_84_b384", 3 * B, 3, 84, 10, 3, 2, False, True),
    ("rlatte_f1_30to32_s1_41", B, 30, 41, 32, 3, 1, True, True),
    ("rlatte_1x1_32to32_35", B, 32, 35, 32, 1, 1, True, False),
]


def conv_flops(batch, c_in, hw, c_out, k, stride):
    o = (hw - k) // stride + 1
    return 2.0 * batch * c_out * c_in * k * k * o * o


def time_it(fn, min_time=2.0, min_reps=5, warmup=2):
    for _ in range(warmup):
        fn()
    ts = []
    start = time.perf_counter()
    while len(ts) < min_reps or time.perf_counter() - start < min_time:
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
    return statistics.median(ts)


def report(name, seconds, flops):
    gf = flops / seconds / 1e9 if flops else float("nan")
    print(f"{name:45s} {seconds * 1e3:10.2f} ms  {gf:8.1f} GFLOP/s", flush=True)


def bench_convs(only):
    for name, batch, c_in, hw, c_out, k, stride, input_grad, relu in SHAPES:
        flops = conv_flops(batch, c_in, hw, c_out, k, stride)
        x = torch.randn(batch, c_in, hw, hw)
        w = (0.1 * torch.randn(c_out, c_in, k, k)).requires_grad_()
        b = (0.1 * torch.randn(c_out)).requires_grad_()

        def fwd():
            with torch.no_grad():
                y = F.conv2d(x, w, b, stride=stride)
                return F.relu(y) if relu else y

        xg = x.clone().requires_grad_(input_grad)

        def fwdbwd():
            y = F.conv2d(xg, w, b, stride=stride)
            if relu:
                y = F.relu(y)
            y.backward(torch.ones_like(y))

        if not only or only in f"conv_fwd/{name}":
            report(f"conv_fwd/{name}", time_it(fwd), flops)
        passes = 3.0 if input_grad else 2.0
        if not only or only in f"conv_fwdbwd/{name}":
            report(f"conv_fwdbwd/{name}", time_it(fwdbwd), passes * flops)


# ---------------------------------------------------------------- SAC (RAD-style)


def conv_trunk_pixel(frames=3, filters=32):
    layers = [nn.Conv2d(3 * frames, filters, 3, stride=2)]
    for _ in range(3):
        layers.append(nn.Conv2d(filters, filters, 3, stride=1))
    return nn.ModuleList(layers)


class PixelConvs(nn.Module):
    def __init__(self):
        super().__init__()
        self.convs = conv_trunk_pixel()

    def forward(self, obs):
        h = obs / 255.0
        for c in self.convs:
            h = F.relu(c(h))
        return h.flatten(1)


class RLatteConvs(nn.Module):
    """p per frame (3->10 s2), f and g streams (30->32->32->32), 1x1 q, v, h, sigma."""

    def __init__(self, frames=3):
        super().__init__()
        self.frames = frames
        self.p = nn.Conv2d(3, 10, 3, stride=2)
        self.f = nn.ModuleList([nn.Conv2d(10 * frames, 32, 3), nn.Conv2d(32, 32, 3), nn.Conv2d(32, 32, 3)])
        self.g = nn.ModuleList([nn.Conv2d(10 * frames, 32, 3), nn.Conv2d(32, 32, 3), nn.Conv2d(32, 32, 3)])
        self.q = nn.Conv2d(32, 32, 1)
        self.v = nn.Conv2d(32, 32, 1)
        self.h = nn.Conv2d(32, 32, 1)
        self.sigma = nn.Parameter(torch.zeros(32))

    def forward(self, obs):
        bsz, _, hh, ww = obs.shape
        x = (obs / 255.0).reshape(bsz * self.frames, 3, hh, ww)
        x = F.relu(self.p(x))
        x = x.reshape(bsz, self.frames * 10, x.shape[-2], x.shape[-1])
        xf, xg = x, x
        for cf, cg in zip(self.f, self.g):
            xf = F.relu(cf(xf))
            xg = F.relu(cg(xg))
        a = (self.q(xf) * xg).flatten(2).softmax(-1).reshape_as(xf)
        xhat = self.h(a * self.v(xf))
        out = xf + self.sigma.view(1, -1, 1, 1) * xhat
        return out.flatten(1)


class Head(nn.Module):
    def __init__(self, n_in, feat=50):
        super().__init__()
        self.fc = nn.Linear(n_in, feat)
        self.ln = nn.LayerNorm(feat)

    def forward(self, h):
        return torch.tanh(self.ln(self.fc(h)))


def mlp(n_in, n_out, hidden=1024):
    return nn.Sequential(nn.Linear(n_in, hidden), nn.ReLU(), nn.Linear(hidden, hidden), nn.ReLU(), nn.Linear(hidden, n_out))


class Critic(nn.Module):
    def __init__(self, convs, n_conv_out, act_dim):
        super().__init__()
        self.convs = convs
        self.head = Head(n_conv_out)
        self.q1 = mlp(50 + act_dim, 1)
        self.q2 = mlp(50 + act_dim, 1)

    def forward(self, obs, act, detach=False):
        h = self.convs(obs)
        if detach:
            h = h.detach()
        z = torch.cat([self.head(h), act], -1)
        return self.q1(z), self.q2(z)


class Actor(nn.Module):
    def __init__(self, convs, n_conv_out, act_dim):
        super().__init__()
        self.convs = convs  # tied to the critic's
        self.head = Head(n_conv_out)
        self.trunk = mlp(50, 2 * act_dim)

    def forward(self, obs, detach=False, deterministic=False):
        h = self.convs(obs)
        if detach:
            h = h.detach()
        mu, log_std = self.trunk(self.head(h)).chunk(2, -1)
        if deterministic:
            return torch.tanh(mu), None
        log_std = -10 + 0.5 * 12 * (torch.tanh(log_std) + 1)
        eps = torch.randn_like(mu)
        u = mu + log_std.exp() * eps
        a = torch.tanh(u)
        logp = (-0.5 * eps.pow(2) - log_std - 0.5 * torch.log(torch.tensor(2 * torch.pi))).sum(-1, keepdim=True)
        logp = logp - torch.log(1 - a.pow(2) + 1e-6).sum(-1, keepdim=True)
        return a, logp


class Agent:
    def __init__(self, encoder, act_dim=6):
        convs = RLatteConvs() if encoder == "rlatte" else PixelConvs()
        n_out = 32 * 35 * 35
        self.critic = Critic(convs, n_out, act_dim)
        self.critic_target = Critic(RLatteConvs() if encoder == "rlatte" else PixelConvs(), n_out, act_dim)
        self.critic_target.load_state_dict(self.critic.state_dict())
        self.actor = Actor(convs, n_out, act_dim)
        self.log_alpha = torch.tensor(0.1).log().requires_grad_()
        self.target_entropy = -act_dim
        self.critic_opt = torch.optim.Adam(self.critic.parameters(), lr=1e-3, betas=(0.9, 0.999))
        actor_params = [p for n, p in self.actor.named_parameters() if not n.startswith("convs.")]
        self.actor_opt = torch.optim.Adam(actor_params, lr=1e-3, betas=(0.9, 0.999))
        self.alpha_opt = torch.optim.Adam([self.log_alpha], lr=1e-4, betas=(0.5, 0.999))
        self.step = 0

    def actor_and_targets(self, obs, alpha):
        """The end of every update: the actor and alpha steps and the soft
        target update every second update (encoder detached)."""
        if self.step % 2 == 0:
            a, logp = self.actor(obs, detach=True)
            aq1, aq2 = self.critic(obs, a, detach=True)
            actor_loss = (alpha * logp - torch.min(aq1, aq2)).mean()
            self.actor_opt.zero_grad(set_to_none=True)
            actor_loss.backward()
            self.actor_opt.step()
            alpha_loss = (self.log_alpha.exp() * (-logp - self.target_entropy).detach()).mean()
            self.alpha_opt.zero_grad(set_to_none=True)
            alpha_loss.backward()
            self.alpha_opt.step()
            with torch.no_grad():
                for (n, p), tp in zip(self.critic.named_parameters(), self.critic_target.parameters()):
                    tau = 0.05 if n.startswith("convs.") else 0.01
                    tp.lerp_(p, tau)
        self.step += 1

    def update(self, obs, act, rew, next_obs, not_term):
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            a2, logp2 = self.actor(next_obs)
            tq1, tq2 = self.critic_target(next_obs, a2)
            y = rew + 0.99 * not_term * (torch.min(tq1, tq2) - alpha * logp2)
        q1, q2 = self.critic(obs, act)
        loss = F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.actor_and_targets(obs, alpha)

    def update_drq(self, obs, act, rew, next_obs, not_term):
        """DrQ's update (Kostrikov et al. 2020) with K = len(next_obs) target
        copies and M = len(obs) critic copies: the target is the mean of the
        per-copy targets, the critic loss the sum of the per-copy losses, the
        actor uses the first copy. Same schedules as `update`."""
        alpha = self.log_alpha.exp().detach()
        with torch.no_grad():
            ys = []
            for nxt in next_obs:
                a2, logp2 = self.actor(nxt)
                tq1, tq2 = self.critic_target(nxt, a2)
                ys.append(rew + 0.99 * not_term * (torch.min(tq1, tq2) - alpha * logp2))
            y = sum(ys) / len(ys)
        loss = 0
        for o in obs:
            q1, q2 = self.critic(o, act)
            loss = loss + F.mse_loss(q1, y) + F.mse_loss(q2, y)
        self.critic_opt.zero_grad(set_to_none=True)
        loss.backward()
        self.critic_opt.step()
        self.actor_and_targets(obs[0], alpha)


def bench_drq(only):
    """`sac_update/drq_b128`: DrQ's update, pixel encoder, K = M = 2 (two
    observation and two next-observation copies, each its own pixels; the
    augmentation itself is not timed, as in benches/benches/sac.rs)."""
    name = "sac_update/drq_b128"
    if only and only not in name:
        return
    act_dim = 6
    torch.manual_seed(0)
    agent = Agent("pixel", act_dim)
    px = lambda: torch.randint(0, 256, (B, 9, 84, 84), dtype=torch.uint8).float()
    obs, next_obs = [px(), px()], [px(), px()]
    act = torch.rand(B, act_dim) * 2 - 1
    rew = torch.rand(B, 1)
    not_term = torch.ones(B, 1)

    def two_updates():
        agent.update_drq(obs, act, rew, next_obs, not_term)
        agent.update_drq(obs, act, rew, next_obs, not_term)

    report(name, time_it(two_updates, min_time=6.0, min_reps=3, warmup=1) / 2, 0)


def bench_sac(only, bf16=False, profile=None):
    import contextlib

    act_dim = 6
    # --bf16: bf16 autocast and channels-last tensors (oneDNN runs the convs on AMX)
    cast = (lambda: torch.autocast("cpu", dtype=torch.bfloat16)) if bf16 else contextlib.nullcontext
    for enc in [profile] if profile else ["pixel", "rlatte"]:
        torch.manual_seed(0)
        agent = Agent(enc, act_dim)
        obs = torch.randint(0, 256, (B, 9, 84, 84), dtype=torch.uint8).float()
        next_obs = torch.randint(0, 256, (B, 9, 84, 84), dtype=torch.uint8).float()
        if bf16:
            for m in (agent.critic, agent.critic_target, agent.actor):
                m.to(memory_format=torch.channels_last)
            obs = obs.contiguous(memory_format=torch.channels_last)
            next_obs = next_obs.contiguous(memory_format=torch.channels_last)
        act = torch.rand(B, act_dim) * 2 - 1
        rew = torch.rand(B, 1)
        not_term = torch.ones(B, 1)

        def two_updates():
            with cast():
                agent.update(obs, act, rew, next_obs, not_term)
                agent.update(obs, act, rew, next_obs, not_term)

        name = f"sac_update/{enc}_b128"
        if profile:
            # --profile ENC: torch.profiler's table over 6 updates (self CPU time)
            from torch.profiler import ProfilerActivity
            from torch.profiler import profile as torch_profile

            two_updates()
            with torch_profile(activities=[ProfilerActivity.CPU]) as prof:
                for _ in range(3):
                    two_updates()
            print(f"# {name}: torch.profiler over 6 updates")
            print(prof.key_averages().table(sort_by="self_cpu_time_total", row_limit=25))
            return
        if not only or only in name:
            t = time_it(two_updates, min_time=6.0, min_reps=3, warmup=1) / 2
            report(name, t, 0)
        o1 = obs[:1]

        def act1():
            with torch.no_grad(), cast():
                agent.actor(o1, deterministic=True)

        name = f"act/{enc}_b1"
        if not only or only in name:
            report(name, time_it(act1), 0)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--sac", action="store_true", help="also time the full SAC update and one action")
    ap.add_argument("--no-conv", action="store_true", help="skip the conv shapes")
    ap.add_argument("--only", default="", help="run only workloads whose name contains this")
    ap.add_argument("--bf16", action="store_true", help="SAC workloads under bf16 autocast with channels-last tensors")
    ap.add_argument("--profile", choices=["pixel", "rlatte"], help="(implies --sac) print torch.profiler's op table of this encoder's update instead of timing")
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    mode = "bf16 autocast + channels-last (SAC)" if args.bf16 else "fp32"
    print(
        f"# torch {torch.__version__}, {torch.get_num_threads()} threads, {mode}, "
        f"CPU capability {torch.backends.cpu.get_cpu_capability()}",
        flush=True,
    )
    if not args.no_conv:
        bench_convs(args.only)
    if args.sac or args.profile:
        bench_sac(args.only, args.bf16, args.profile)
    if args.sac and not args.bf16 and not args.profile:
        bench_drq(args.only)


if __name__ == "__main__":
    main()
