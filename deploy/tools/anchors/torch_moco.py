"""PyTorch's CPU path for the small encoder's MoCo v2 training, the reference `worker bench embed` compares with.

    python3 torch_moco.py [threads] [steps] [network|augmented] [warmup]

With `network` the views are augmented once before the clock starts: the figure is then the network's forward,
backward and update alone (what PyTorch costs without its per-image augmentation).

The same network as cacti-models' `small` encoder (conv 3->32 k4 s4, then three conv k3 s2 to 48, 96, 256 channels,
each with batch norm and ReLU, global average pool), the same head (256 -> 256 -> 128, L2-normalised), the same MoCo
v2 recipe as `MocoConfig::default()` (queue 4096, key momentum 0.99, temperature 0.1, SGD lr 0.06 momentum 0.9 weight
decay 1e-4, batch 128) and augmentations (random resized crop of 20-100% to 64 x 64 from 96 x 96 frames, colour
jitter 0.4/0.4/0.4/0.1 with p 0.8, grayscale p 0.2, Gaussian blur p 0.5, horizontal flip p 0.5), each image
augmented twice by torchvision.transforms.v2 in the training process (no loader workers: the cores are the model's).
Prints `torch_moco_img_per_s=X` (images per second, two views each, as `worker bench embed` counts them).
Needs torch and torchvision (PyPI).
"""
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.transforms import v2 as T

threads = int(sys.argv[1]) if len(sys.argv) > 1 else 2
steps = int(sys.argv[2]) if len(sys.argv) > 2 else 8
warmup = int(sys.argv[4]) if len(sys.argv) > 4 else 2   # steps run before the timing starts
network_only = len(sys.argv) > 3 and sys.argv[3] == "network"
torch.set_num_threads(threads)
torch.manual_seed(0)


def block(cin, cout, k, s, p):
    return [nn.Conv2d(cin, cout, k, s, p, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class Small(nn.Module):
    def __init__(self):
        super().__init__()
        layers = block(3, 32, 4, 4, 0) + block(32, 48, 3, 2, 1) + block(48, 96, 3, 2, 1) + block(96, 256, 3, 2, 1)
        self.body = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(256, 256), nn.ReLU(inplace=True), nn.Linear(256, 128))

    def forward(self, x):
        f = self.body(x).mean((2, 3))
        return F.normalize(self.head(f), dim=1)


query, key = Small(), Small()
key.load_state_dict(query.state_dict())
for p in key.parameters():
    p.requires_grad = False
queue = F.normalize(torch.randn(4096, 128), dim=1)
opt = torch.optim.SGD(query.parameters(), lr=0.06, momentum=0.9, weight_decay=1e-4)
aug = T.Compose([
    T.RandomResizedCrop(64, scale=(0.2, 1.0), antialias=True),
    T.RandomApply([T.ColorJitter(0.4, 0.4, 0.4, 0.1)], p=0.8),
    T.RandomGrayscale(p=0.2),
    T.RandomApply([T.GaussianBlur(7, sigma=(0.1, 2.0))], p=0.5),
    T.RandomHorizontalFlip(p=0.5),
    T.ToDtype(torch.float32, scale=True),
    T.Normalize([0.485, 0.456, 0.406], [0.229, 0.224, 0.225]),
])
frames = torch.randint(0, 256, (1024, 3, 96, 96), dtype=torch.uint8)
batch = 128


def views():
    imgs = frames[torch.randint(0, len(frames), (batch,))]
    return torch.stack([aug(im) for im in imgs]), torch.stack([aug(im) for im in imgs])


prepared = [views() for _ in range(4)] if network_only else None


def step(i):
    global queue
    q_in, k_in = prepared[i % len(prepared)] if network_only else views()
    q = query(q_in)
    with torch.no_grad():
        for pq, pk in zip(query.parameters(), key.parameters()):
            pk.mul_(0.99).add_(pq.detach(), alpha=0.01)
        k = key(k_in)
    pos = (q * k).sum(1, keepdim=True)
    neg = q @ queue.T
    logits = torch.cat([pos, neg], 1) / 0.1
    loss = F.cross_entropy(logits, torch.zeros(batch, dtype=torch.long))
    opt.zero_grad()
    loss.backward()
    opt.step()
    queue = torch.cat([k, queue])[:4096]
    return loss.item()


for i in range(warmup):
    step(i)
t = time.perf_counter()
for i in range(steps):
    loss = step(i)
dt = time.perf_counter() - t
rate = steps * batch / dt
what = "network only (views augmented beforehand)" if network_only else "augmentation included"
print(f"torch {torch.__version__} moco small (input 64, batch {batch}, K 4096, {threads} threads, {what}): {steps} "
      f"steps, {rate:.1f} images/s (two views each); loss {loss:.3f}")
print(f"torch_moco{'_network' if network_only else ''}_img_per_s={rate:.1f}")
