"""PyTorch reference for benches/train.rs: the same CNN, PPO loss, backward and Adam on a batch
of 256, on the CPU with 2 threads. Needs `pip install torch` (CPU); prints samples/s per preset.

    python3 benches/pytorch_reference.py
"""
import time

import torch
import torch.nn as nn

torch.set_num_threads(2)
PRESETS = {
    # frames, side, [(channels, kernel, stride)], features
    "cpu": (4, 64, [(16, 8, 4), (32, 4, 2)], 256),
    "paper": (4, 126, [(32, 12, 6), (64, 4, 2), (64, 3, 1)], 512),
}
BATCH, ACTIONS = 256, 33


class Net(nn.Module):
    def __init__(self, frames, side, convs, features):
        super().__init__()
        layers, c, s = [], frames, side
        for out, k, st in convs:
            layers += [nn.Conv2d(c, out, k, st), nn.ReLU()]
            c, s = out, (s - k) // st + 1
        self.trunk = nn.Sequential(*layers, nn.Flatten(), nn.Linear(c * s * s, features), nn.ReLU())
        self.policy, self.value = nn.Linear(features, ACTIONS), nn.Linear(features, 1)

    def forward(self, x):
        f = self.trunk(x)
        return self.policy(f), self.value(f)


for name, (frames, side, convs, features) in PRESETS.items():
    net = Net(frames, side, convs, features)
    opt = torch.optim.Adam(net.parameters(), lr=2.5e-4, eps=1e-5)
    x = torch.rand(BATCH, frames, side, side)
    acts = torch.arange(BATCH) % ACTIONS
    old, adv, ret = torch.full((BATCH,), -3.5), torch.linspace(-0.5, 0.5, BATCH), torch.full((BATCH,), 0.3)

    def step():
        logits, value = net(x)
        logp_all = torch.log_softmax(logits, 1)
        logp = logp_all.gather(1, acts[:, None]).squeeze(1)
        ratio = (logp - old).exp()
        pg = -torch.min(ratio * adv, ratio.clamp(0.9, 1.1) * adv).mean()
        vf = ((value.squeeze(1) - ret) ** 2).mean()
        ent = -(logp_all.exp() * logp_all).sum(1).mean()
        loss = pg + vf - 0.01 * ent
        opt.zero_grad()
        loss.backward()
        nn.utils.clip_grad_norm_(net.parameters(), 0.5)
        opt.step()

    for _ in range(3):
        step()
    n, t = 0, time.perf_counter()
    while time.perf_counter() - t < 10:
        step()
        n += BATCH
    print(f"{name}: {n / (time.perf_counter() - t):.0f} samples/s")
