"""PyTorch's MoCo v2 training of the small encoder: the reference `worker bench embed` compares with, and a
trainer whose checkpoint a campaign embeds with (`pretrained = "exec:<stage>/<file>"`).

Bench (what `worker bench embed --torch-python PY` runs; unchanged):

    python3 torch_moco.py [threads] [steps] [network|augmented] [warmup]

With `network` the views are augmented once before the clock starts: the figure is then the network's forward,
backward and update alone (what PyTorch costs without its per-image augmentation). Prints
`torch_moco_img_per_s=X` (images per second, two views each, as `worker bench embed` counts them).

Train (an `[[exec]]` stage's command, or by hand):

    python3 torch_moco.py --train STEPS --save OUT.safetensors [--frames-from DIR] [--frames N] [--batch B]
                          [--threads T] [--device auto|cpu|cuda] [--seed S] [--check OUT.safetensors]

trains for STEPS steps and saves the query encoder (batch-norm statistics included, the MoCo head left out) under
the small encoder's tensor names (`stem.conv.weight`, `stem.bn.{weight,bias,running_mean,running_var}`,
`stage{1,2,3}.conv.weight`, `stage{1,2,3}.bn.*`: cacti-models' `small_topology`), float32, so the workers load it
with `Encoder::from_safetensors(small, ...)` and embed with it. The frames: every campaign episode shard under DIR
(`cacti-shard-v1` safetensors, plain or zstd-compressed: an exec stage's `$CACTI_INPUTS` after `augment`), else
every .png / .jpg under it; N of them sampled without replacement (default 20000, all if fewer), the crops at
the frames' side (the side the encoder then embeds at). Without --frames-from it trains on uniform random
frames (64 x 64) and says so: the weights then learn nothing about any scene (a plumbing check only).
`--check OUT` also writes 8 of the frames (`frames u8 [8, h, w, 3]`) and the saved encoder's pooled features of
them in PyTorch, eval mode (`features f32 [8, 256]`), for a parity check against the workers' encoder.
Under an exec job it prints `progress` and `metric loss ...` lines and writes its result to $CACTI_RESULT.

The same network as cacti-models' `small` encoder (conv 3->32 k4 s4, then three conv k3 s2 to 48, 96, 256 channels,
each with batch norm and ReLU, global average pool), the same head (256 -> 256 -> 128, L2-normalised), the same MoCo
v2 recipe as `MocoConfig::default()` (queue 4096, key momentum 0.99, temperature 0.1, SGD lr 0.06 momentum 0.9 weight
decay 1e-4, batch 128) and augmentations (random resized crop of 20-100%, to 64 x 64 from 96 x 96 frames in the
bench, to the frames' side in training; colour jitter 0.4/0.4/0.4/0.1 with p 0.8, grayscale p 0.2, Gaussian blur
p 0.5, horizontal flip p 0.5), each image augmented twice by torchvision.transforms.v2 in the training process (no
loader workers: the cores are the model's). ImageNet normalization, as the workers' encoder applies.
Needs torch and torchvision (PyPI); training also numpy, and zstandard for zstd-compressed shards.
"""
import json
import math
import os
import struct
import sys
import time

import torch
import torch.nn as nn
import torch.nn.functional as F
from torchvision.transforms import v2 as T

MEAN, STD = [0.485, 0.456, 0.406], [0.229, 0.224, 0.225]
QUEUE, MOMENTUM, TEMPERATURE = 4096, 0.99, 0.1
EXIT_PERMANENT = int(os.environ.get("CACTI_EXIT_PERMANENT", "64"))


def block(cin, cout, k, s, p):
    return [nn.Conv2d(cin, cout, k, s, p, bias=False), nn.BatchNorm2d(cout), nn.ReLU(inplace=True)]


class Small(nn.Module):
    def __init__(self):
        super().__init__()
        layers = block(3, 32, 4, 4, 0) + block(32, 48, 3, 2, 1) + block(48, 96, 3, 2, 1) + block(96, 256, 3, 2, 1)
        self.body = nn.Sequential(*layers)
        self.head = nn.Sequential(nn.Linear(256, 256), nn.ReLU(inplace=True), nn.Linear(256, 128))

    def features(self, x):
        return self.body(x).mean((2, 3))

    def forward(self, x):
        return F.normalize(self.head(self.features(x)), dim=1)


# body index of each unit's conv and batch norm -> the unit's name in cacti-models' small layout
UNITS = [(0, 1, "stem"), (3, 4, "stage1"), (6, 7, "stage2"), (9, 10, "stage3")]


def augmentation(side):
    return T.Compose([
        T.RandomResizedCrop(side, scale=(0.2, 1.0), antialias=True),
        T.RandomApply([T.ColorJitter(0.4, 0.4, 0.4, 0.1)], p=0.8),
        T.RandomGrayscale(p=0.2),
        T.RandomApply([T.GaussianBlur(7, sigma=(0.1, 2.0))], p=0.5),
        T.RandomHorizontalFlip(p=0.5),
        T.ToDtype(torch.float32, scale=True),
        T.Normalize(MEAN, STD),
    ])


class Moco:
    """The query and key encoders, the queue and the optimizer of MoCo v2."""

    def __init__(self, batch, device):
        self.query, self.key = Small().to(device), Small().to(device)
        self.key.load_state_dict(self.query.state_dict())
        for p in self.key.parameters():
            p.requires_grad = False
        self.queue = F.normalize(torch.randn(QUEUE, 128, device=device), dim=1)
        self.opt = torch.optim.SGD(self.query.parameters(), lr=0.06, momentum=0.9, weight_decay=1e-4)
        self.batch, self.device = batch, device

    def step(self, q_in, k_in):
        q_in, k_in = q_in.to(self.device), k_in.to(self.device)
        q = self.query(q_in)
        with torch.no_grad():
            for pq, pk in zip(self.query.parameters(), self.key.parameters()):
                pk.mul_(MOMENTUM).add_(pq.detach(), alpha=1 - MOMENTUM)
            k = self.key(k_in)
        pos = (q * k).sum(1, keepdim=True)
        neg = q @ self.queue.T
        logits = torch.cat([pos, neg], 1) / TEMPERATURE
        loss = F.cross_entropy(logits, torch.zeros(len(q), dtype=torch.long, device=self.device))
        self.opt.zero_grad()
        loss.backward()
        self.opt.step()
        self.queue = torch.cat([k, self.queue])[:QUEUE]
        return loss.item()


def bench(argv):
    threads = int(argv[0]) if len(argv) > 0 else 2
    steps = int(argv[1]) if len(argv) > 1 else 8
    warmup = int(argv[3]) if len(argv) > 3 else 2   # steps run before the timing starts
    network_only = len(argv) > 2 and argv[2] == "network"
    torch.set_num_threads(threads)
    torch.manual_seed(0)
    batch = 128
    moco = Moco(batch, "cpu")
    aug = augmentation(64)
    frames = torch.randint(0, 256, (1024, 3, 96, 96), dtype=torch.uint8)

    def views():
        imgs = frames[torch.randint(0, len(frames), (batch,))]
        return torch.stack([aug(im) for im in imgs]), torch.stack([aug(im) for im in imgs])

    prepared = [views() for _ in range(4)] if network_only else None

    def step(i):
        return moco.step(*(prepared[i % len(prepared)] if network_only else views()))

    for i in range(warmup):
        step(i)
    t = time.perf_counter()
    for i in range(steps):
        loss = step(i)
    dt = time.perf_counter() - t
    rate = steps * batch / dt
    what = "network only (views augmented beforehand)" if network_only else "augmentation included"
    print(f"torch {torch.__version__} moco small (input 64, batch {batch}, K {QUEUE}, {threads} threads, {what}): "
          f"{steps} steps, {rate:.1f} images/s (two views each); loss {loss:.3f}")
    print(f"torch_moco{'_network' if network_only else ''}_img_per_s={rate:.1f}")


# --- training -------------------------------------------------------------------------------------------------------

def fail(message):
    """A permanent failure of the job (bad input: a retry would not help)."""
    print(f"torch_moco: {message}", file=sys.stderr)
    sys.exit(EXIT_PERMANENT)


def read_safetensors(data):
    """(header, metadata, body) of a safetensors file (plain, or one zstd frame)."""
    if data[:4] == b"\x28\xb5\x2f\xfd":
        try:
            import zstandard
        except ImportError:
            fail("the shards are zstd-compressed: pip install zstandard (or [augment] zstd_level = 0)")
        data = zstandard.ZstdDecompressor().decompress(data, max_output_size=1 << 34)
    if len(data) < 8:
        return None
    (n,) = struct.unpack("<Q", data[:8])
    if n > len(data) - 8 or n > 100 << 20:
        return None
    try:
        header = json.loads(data[8:8 + n])
    except ValueError:
        return None
    meta = header.pop("__metadata__", {}) or {}
    return header, meta, memoryview(data)[8 + n:]


def shard_frames(path):
    """The frames of a campaign episode shard as a uint8 array [n, h, w, 3], None for any other file."""
    import numpy as np
    with open(path, "rb") as fh:
        data = fh.read()
    parsed = read_safetensors(data)
    if parsed is None:
        return None
    header, meta, body = parsed
    if not str(meta.get("format", "")).startswith("cacti-shard") or "images" not in header:
        return None
    t = header["images"]
    if t["dtype"] != "U8" or len(t["shape"]) != 5 or t["shape"][4] != 3:
        fail(f"{path}: tensor `images` is {t['dtype']} {t['shape']}, expected U8 [steps, cameras, h, w, 3]")
    a, b = t["data_offsets"]
    steps, cams, h, w, _ = t["shape"]
    return np.frombuffer(body[a:b], dtype=np.uint8).reshape(steps * cams, h, w, 3)


def load_frames(root, limit, seed):
    """Frames under `root` as a uint8 tensor [n, 3, h, w], and what they are, in words."""
    import numpy as np
    paths = sorted(os.path.join(d, f) for d, _, fs in os.walk(root, followlinks=True) for f in fs)
    arrays = []
    for p in paths:
        if p.lower().endswith((".png", ".jpg", ".jpeg")):
            continue
        try:
            a = shard_frames(p)
        except OSError as e:
            fail(f"{p}: {e}")
        if a is not None:
            arrays.append(a)
    if arrays:
        sides = {a.shape[1:3] for a in arrays}
        if len(sides) > 1:
            fail(f"the shards under {root} have frames of several sizes ({sorted(sides)}): one encoder embeds one")
        frames = np.concatenate(arrays)
        what = f"{len(frames)} frames of {len(arrays)} episode shards"
    else:
        from torchvision.io import ImageReadMode, read_image
        images = [p for p in paths if p.lower().endswith((".png", ".jpg", ".jpeg"))]
        if not images:
            fail(f"no campaign episode shard (cacti-shard-v1) and no .png/.jpg under {root}")
        side = 64
        resize = T.Compose([T.Resize(side, antialias=True), T.CenterCrop(side)])
        frames = np.stack([resize(read_image(p, ImageReadMode.RGB)).permute(1, 2, 0).numpy() for p in images])
        what = f"{len(frames)} photographs, resized to {side} x {side}"
    rng = np.random.default_rng(seed)
    if len(frames) > limit:
        frames = frames[np.sort(rng.choice(len(frames), limit, replace=False))]
        what += f", {limit} sampled"
    return torch.from_numpy(np.ascontiguousarray(frames)).permute(0, 3, 1, 2).contiguous(), what


def write_safetensors(path, tensors, metadata):
    """A safetensors file by hand (no package needed): sorted names, 8-byte aligned header, little-endian data."""
    dtypes = {torch.float32: "F32", torch.uint8: "U8"}
    header, blobs, offset = {}, [], 0
    for name in sorted(tensors):
        t = tensors[name].detach().cpu().contiguous()
        raw = t.numpy().tobytes()
        header[name] = {"dtype": dtypes[t.dtype], "shape": list(t.shape), "data_offsets": [offset, offset + len(raw)]}
        blobs.append(raw)
        offset += len(raw)
    header["__metadata__"] = {k: str(v) for k, v in metadata.items()}
    text = json.dumps(header, separators=(",", ":")).encode()
    text += b" " * (-len(text) % 8)
    tmp = path + ".partial"
    with open(tmp, "wb") as fh:
        fh.write(struct.pack("<Q", len(text)))
        fh.write(text)
        for b in blobs:
            fh.write(b)
    os.replace(tmp, path)


def small_state_dict(model):
    """The query encoder's backbone under cacti-models' small-encoder names (float32; the head left out)."""
    body, out = model.body, {}
    for conv, bn, unit in UNITS:
        out[f"{unit}.conv.weight"] = body[conv].weight.float()
        for k in ["weight", "bias", "running_mean", "running_var"]:
            out[f"{unit}.bn.{k}"] = getattr(body[bn], k).float()
    return out


def train(argv):
    import argparse
    ap = argparse.ArgumentParser(prog="torch_moco.py --train", description="MoCo v2 of the small encoder in PyTorch")
    ap.add_argument("--train", type=int, required=True, metavar="STEPS", help="optimizer steps")
    ap.add_argument("--save", required=True, help="the checkpoint to write (small-encoder names, safetensors)")
    ap.add_argument("--frames-from", help="a directory of campaign episode shards (or .png/.jpg photographs)")
    ap.add_argument("--frames", type=int, default=20000, help="frames sampled from them (default 20000)")
    ap.add_argument("--batch", type=int, default=128)
    ap.add_argument("--threads", type=int, default=int(os.environ.get("CACTI_THREADS", "0")) or None)
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--check", help="also write 8 frames and their PyTorch features here (a parity check)")
    a = ap.parse_args(argv)
    if a.train < 1 or a.batch < 2 or a.frames < 2:
        fail("--train must be at least 1, --batch and --frames at least 2")
    if a.threads:
        torch.set_num_threads(a.threads)
    torch.manual_seed(a.seed)
    device = "cuda" if a.device == "cuda" or (a.device == "auto" and torch.cuda.is_available()) else "cpu"
    if device == "cuda" and not torch.cuda.is_available():
        fail("--device cuda: torch sees no GPU")
    if a.frames_from:
        frames, what = load_frames(a.frames_from, a.frames, a.seed)
    else:
        frames = torch.randint(0, 256, (1024, 3, 64, 64), dtype=torch.uint8)
        what = "1024 uniform random frames (no --frames-from: a plumbing check, these weights read no scene)"
        print(f"torch_moco: WARNING training on random frames: {what}", file=sys.stderr)
    side = frames.shape[2]
    if frames.shape[2] != frames.shape[3] or side < 32:
        fail(f"frames are {frames.shape[2]} x {frames.shape[3]}: MoCo here trains on square frames of at least 32 px")
    batch = min(a.batch, len(frames))
    print(f"torch {torch.__version__} moco small on {device}: {a.train} steps of {batch}, crops at {side} px, from {what}")
    aug = augmentation(side)
    moco = Moco(batch, device)
    gen = torch.Generator().manual_seed(a.seed)
    t0, loss, every = time.perf_counter(), float("nan"), max(1, a.train // 50)
    for i in range(a.train):
        imgs = frames[torch.randint(0, len(frames), (batch,), generator=gen)]
        loss = moco.step(torch.stack([aug(im) for im in imgs]), torch.stack([aug(im) for im in imgs]))
        if not math.isfinite(loss):
            print(f"torch_moco: the loss is {loss} at step {i}", file=sys.stderr)
            sys.exit(1)   # a diverged run may go another way on another attempt
        if i % every == 0 or i == a.train - 1:
            print(f"metric loss {loss:.6f} {i}")
            print(f"progress {(i + 1) / a.train:.3f} training", flush=True)
    seconds = time.perf_counter() - t0
    tensors = small_state_dict(moco.query)
    meta = {"format": "cacti-torch-moco-v1", "arch": "small", "steps": a.train, "batch": batch, "frames": what,
            "final_loss": f"{loss:.6f}", "torch": torch.__version__}
    os.makedirs(os.path.dirname(os.path.abspath(a.save)), exist_ok=True)
    write_safetensors(a.save, tensors, meta)
    print(f"saved the query encoder ({len(tensors)} tensors, small-encoder names) to {a.save}; final loss {loss:.4f}, "
          f"{a.train * batch / seconds:.1f} images/s")
    if a.check:
        model = moco.query.eval()
        pick = frames[torch.linspace(0, len(frames) - 1, 8).long()]
        x = T.Normalize(MEAN, STD)(pick.float().div(255.0)).to(device)
        with torch.no_grad():
            features = model.features(x).float().cpu()
        write_safetensors(a.check, {"frames": pick.permute(0, 2, 3, 1), "features": features}, {"weights": a.save})
        print(f"wrote 8 frames and their PyTorch features to {a.check}")
    result = os.environ.get("CACTI_RESULT")
    if result:
        with open(result, "w") as fh:
            json.dump({"steps": a.train, "batch": batch, "final_loss": loss, "seconds": seconds,
                       "images_per_s": a.train * batch / seconds, "device": device, "frames": what,
                       "torch": torch.__version__}, fh)


if __name__ == "__main__":
    if "--train" in sys.argv[1:]:
        train(sys.argv[1:])
    else:
        bench(sys.argv[1:])
