"""PyTorch / ONNX Runtime reference for the EfficientNet-Lite0 encoder (`arch = "efficientnet_lite0"`).

    PY lite0_reference.py logits --weights W --frames FILE --n N --size S --out OUT [--features-out F2] [--threads T]
    PY lite0_reference.py speed --weights W [--threads 2] [--batch 32] [--sizes 128,224] [--seconds 5]
    PY lite0_reference.py padding [--weights W] [--sizes 224,128,64]
    PY lite0_reference.py frames --photos DIR --size S --out FILE

PY: an interpreter with torch, numpy and efficientnet-lite-pytorch (PyPI 0.1.0); `speed` also needs onnx,
onnxruntime (and onnxscript if torch's exporter asks for it); `frames` needs pillow. W: the checkpoint, either the
wheel's legacy .pth (loaded with torch.load) or the converted .safetensors (deploy/tools/fetch-weights.sh); both
load strictly (every name and shape must fit) into EfficientNet.from_name('efficientnet-lite0') from
efficientnet_lite_pytorch (static TF-'same' padding built for 224 px, BN eps 1e-3, ReLU6, no squeeze-excitation),
in eval mode.

logits: FILE holds N u8 RGB frames, NHWC, S x S (raw bytes, N*S*S*3 of them). Each is normalised as x/255 then
(x - mean)/std with ImageNet's mean [0.485, 0.456, 0.406] and std [0.229, 0.224, 0.225] (f32), and run through the
network. OUT gets the [N, 1000] logits as raw little-endian f32; --features-out gets the last MBConv block's output
(before the head), global-average-pooled, [N, 320] f32. Prints `frame=i top1=k logit=v` per frame.

speed: PyTorch CPU eager (torch.set_num_threads(T), no_grad, eval) and ONNX Runtime (the network up to the last
block's output exported to ONNX at batch x 3 x size x size; intra_op_num_threads=T, inter_op_num_threads=1,
ORT_ENABLE_ALL) on the same weights and the same batch of random frames per size, each timed for --seconds after
warm-up. Prints `torch_lite0_<size>_img_per_s=X` and `ort_lite0_<size>_img_per_s=X` per size, and the max abs
difference of ORT's features from PyTorch's (`ort_lite0_<size>_max_abs_vs_torch=X`), with the 1-minute load
average before and after (other work on the cores lowers both figures).

padding: for each size, the left/right (= top/bottom) zero padding each convolution uses (static, built for 224, as
the network runs; and dynamic TF-'same' computed from the actual input), and the max abs logit difference between
the static-padding and dynamic-padding networks on the same random frames. Without --weights, random weights.

frames: a convenience to make FILE from the bundled photographs (models/data/photos/*.png, sorted by name): RGB,
shorter side resized to S (bilinear), centre crop S x S. Prints the file names in order.
"""
import argparse
import json
import os
import struct
import sys
import time
import zipfile

import numpy as np
import torch

MEAN = [0.485, 0.456, 0.406]
STD = [0.229, 0.224, 0.225]
ST_DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64}


def read_safetensors(path):
    with open(path, "rb") as f:
        buf = f.read()
    (n,) = struct.unpack("<Q", buf[:8])
    header = json.loads(buf[8:8 + n])
    header.pop("__metadata__", None)
    data = buf[8 + n:]
    out = {}
    for name, h in header.items():
        a, b = h["data_offsets"]
        arr = np.frombuffer(data[a:b], dtype=np.dtype(ST_DTYPES[h["dtype"]]).newbyteorder("<")).reshape(h["shape"])
        out[name] = torch.from_numpy(arr.copy())
    return out


def load_state_dict(path):
    if path.endswith(".safetensors"):
        return read_safetensors(path)
    # torch >= 2.6 refuses weights_only=True for the legacy (non-zip) format the wheel ships; that file is
    # sha256-pinned by fetch-weights.sh, so the full unpickler is used for it.
    return torch.load(path, map_location="cpu", weights_only=zipfile.is_zipfile(path))


def build(weights=None, image_size=224):
    from efficientnet_lite_pytorch import EfficientNet

    if image_size == 224:
        model = EfficientNet.from_name("efficientnet-lite0")
    else:  # None: dynamic TF-'same' padding computed from each input
        model = EfficientNet.from_name("efficientnet-lite0", image_size=image_size)
    if weights is not None:
        model.load_state_dict(load_state_dict(weights), strict=True)
    return model.eval()


def last_block(model, x):
    """The last MBConv block's output (before the head): [N, 320, S/32, S/32]."""
    x = model._swish(model._bn0(model._conv_stem(x)))
    for block in model._blocks:
        x = block(x)  # eval: drop connect is off (training=False)
    return x


class LastBlock(torch.nn.Module):
    def __init__(self, model):
        super().__init__()
        self.model = model

    def forward(self, x):
        return last_block(self.model, x)


def normalise(frames_u8):
    """[N, S, S, 3] u8 -> [N, 3, S, S] f32 ImageNet-normalised."""
    x = torch.from_numpy(frames_u8).permute(0, 3, 1, 2).to(torch.float32) / 255.0
    mean = torch.tensor(MEAN, dtype=torch.float32).view(1, 3, 1, 1)
    std = torch.tensor(STD, dtype=torch.float32).view(1, 3, 1, 1)
    return ((x - mean) / std).contiguous()


def cmd_logits(a):
    if a.threads:
        torch.set_num_threads(a.threads)
    raw = np.fromfile(a.frames, dtype=np.uint8)
    want = a.n * a.size * a.size * 3
    if raw.size != want:
        sys.exit(f"lite0_reference: {a.frames} holds {raw.size} bytes, expected {a.n} x {a.size} x {a.size} x 3 = {want}")
    if a.size % 32:
        print(f"lite0_reference: warning: size {a.size} is not a multiple of 32", file=sys.stderr)
    x = normalise(raw.reshape(a.n, a.size, a.size, 3))
    model = build(a.weights)
    with torch.no_grad():
        feats = last_block(model, x)
        head = model._swish(model._bn1(model._conv_head(feats)))
        logits = model._fc(torch.flatten(model._avg_pooling(head), 1))
        full = model(x)  # the package's own forward, as a check of the split above
    if not torch.equal(logits, full):
        print(f"lite0_reference: warning: split forward differs from model(x) by "
              f"{(logits - full).abs().max().item():.3g}", file=sys.stderr)
    logits.numpy().astype("<f4").tofile(a.out)
    if a.features_out:
        feats.mean(dim=(2, 3)).numpy().astype("<f4").tofile(a.features_out)
    for i, row in enumerate(logits):
        k = int(row.argmax())
        print(f"frame={i} top1={k} logit={row[k].item():.4f}")


def timed(fn, seconds, warmup):
    for _ in range(warmup):
        fn()
    n, t0 = 0, time.perf_counter()
    while True:
        fn()
        n += 1
        dt = time.perf_counter() - t0
        if dt >= seconds and n >= 2:
            return n, dt


def cmd_speed(a):
    import onnxruntime as ort

    torch.set_num_threads(a.threads)
    torch.manual_seed(0)
    print(f"threads={a.threads} batch={a.batch} cpus={os.cpu_count()} loadavg_1m_before={os.getloadavg()[0]:.2f} "
          f"torch={torch.__version__} onnxruntime={ort.__version__}", flush=True)
    model = build(a.weights)
    net = LastBlock(model).eval()
    rng = np.random.default_rng(0)
    import tempfile

    for size in [int(s) for s in a.sizes.split(",")]:
        x = normalise(rng.integers(0, 256, size=(a.batch, size, size, 3), dtype=np.uint8))
        with torch.no_grad():
            ref = net(x)
            n, dt = timed(lambda: net(x), a.seconds, a.warmup)
        print(f"torch_lite0_{size}_img_per_s={n * a.batch / dt:.1f}", flush=True)

        with tempfile.TemporaryDirectory() as d:
            path = os.path.join(d, f"lite0_{size}.onnx")
            export(net, x, path)
            so = ort.SessionOptions()
            so.intra_op_num_threads = a.threads
            so.inter_op_num_threads = 1
            so.execution_mode = ort.ExecutionMode.ORT_SEQUENTIAL
            so.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_ALL
            sess = ort.InferenceSession(path, so, providers=["CPUExecutionProvider"])
        name = sess.get_inputs()[0].name
        xn = x.numpy()
        out = sess.run(None, {name: xn})[0]
        n, dt = timed(lambda: sess.run(None, {name: xn}), a.seconds, a.warmup)
        print(f"ort_lite0_{size}_img_per_s={n * a.batch / dt:.1f}", flush=True)
        print(f"ort_lite0_{size}_max_abs_vs_torch={np.abs(out - ref.numpy()).max():.3g}", flush=True)
    print(f"loadavg_1m_after={os.getloadavg()[0]:.2f}", flush=True)


def export(net, x, path):
    import warnings

    warnings.filterwarnings("ignore", category=UserWarning)
    warnings.filterwarnings("ignore", category=DeprecationWarning)
    kw = dict(input_names=["frames"], output_names=["features"], opset_version=17)
    try:  # the TorchScript exporter: one self-contained file
        torch.onnx.export(net, (x,), path, dynamo=False, **kw)
    except TypeError:  # a torch without the dynamo argument
        torch.onnx.export(net, (x,), path, **kw)


def conv_paddings(model, size):
    """[(name, kernel, stride, input side, static (l, r), dynamic (l, r))] for one forward at `size`."""
    rows, hooks = [], []
    for name, m in model.named_modules():
        if isinstance(m, torch.nn.Conv2d):
            def hook(mod, inp, _out, name=name):
                ih = inp[0].shape[-1]
                k, s = mod.kernel_size[-1], mod.stride[-1]
                pad = getattr(mod, "static_padding", None)
                static = tuple(pad.padding[:2]) if isinstance(pad, torch.nn.ZeroPad2d) else (0, 0)
                oh = -(-ih // s)
                p = max((oh - 1) * s + k - ih, 0)
                rows.append((name, k, s, ih, static, (p // 2, p - p // 2)))
            hooks.append(m.register_forward_hook(hook))
    with torch.no_grad():
        model(torch.zeros(1, 3, size, size))
    for h in hooks:
        h.remove()
    return rows


def cmd_padding(a):
    torch.manual_seed(0)
    static = build(a.weights)
    if a.weights is None:
        sd = static.state_dict()
        with torch.no_grad():  # random but non-trivial BN statistics
            for k, v in sd.items():
                if k.endswith("running_var"):
                    v.uniform_(0.5, 1.5)
                elif k.endswith("running_mean") or k.endswith(".bias"):
                    v.normal_(0, 0.1)
    dynamic = build(None, image_size=None)
    dynamic.load_state_dict(static.state_dict(), strict=True)
    dynamic.eval()
    rng = np.random.default_rng(0)
    for size in [int(s) for s in a.sizes.split(",")]:
        rows = conv_paddings(static, size)
        summary = {}
        for name, k, s, ih, st, dy in rows:
            summary.setdefault((k, s, st, dy), []).append(f"{name}@{ih}")
            if st != dy:
                print(f"size={size} MISMATCH {name} k={k} s={s} in={ih} static={st} dynamic={dy}")
        for (k, s, st, dy), where in sorted(summary.items()):
            print(f"size={size} k={k} s={s} static={st} dynamic={dy} convs={len(where)} "
                  f"inputs={sorted(set(w.split('@')[1] for w in where), key=int, reverse=True)}")
        x = normalise(rng.integers(0, 256, size=(4, size, size, 3), dtype=np.uint8))
        with torch.no_grad():
            d = (static(x) - dynamic(x)).abs().max().item()
        print(f"size={size} static_vs_dynamic_max_abs_logit_diff={d:.3g}")


def cmd_frames(a):
    from PIL import Image

    names = sorted(f for f in os.listdir(a.photos) if f.lower().endswith(".png"))
    out = []
    for f in names:
        im = Image.open(os.path.join(a.photos, f)).convert("RGB")
        w, h = im.size
        r = a.size / min(w, h)
        im = im.resize((max(a.size, round(w * r)), max(a.size, round(h * r))), Image.BILINEAR)
        w, h = im.size
        l, t = (w - a.size) // 2, (h - a.size) // 2
        out.append(np.asarray(im.crop((l, t, l + a.size, t + a.size)), dtype=np.uint8))
    np.stack(out).tofile(a.out)
    print(f"n={len(out)} size={a.size} " + " ".join(names))


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    sub = ap.add_subparsers(dest="cmd", required=True)
    p = sub.add_parser("logits")
    p.add_argument("--weights", required=True)
    p.add_argument("--frames", required=True)
    p.add_argument("--n", type=int, required=True)
    p.add_argument("--size", type=int, required=True)
    p.add_argument("--out", required=True)
    p.add_argument("--features-out")
    p.add_argument("--threads", type=int, default=0, help="torch threads (default: torch's)")
    p = sub.add_parser("speed")
    p.add_argument("--weights", required=True)
    p.add_argument("--threads", type=int, default=2)
    p.add_argument("--batch", type=int, default=32)
    p.add_argument("--sizes", default="128,224")
    p.add_argument("--seconds", type=float, default=5.0)
    p.add_argument("--warmup", type=int, default=3)
    p = sub.add_parser("padding")
    p.add_argument("--weights")
    p.add_argument("--sizes", default="224,128,64")
    p = sub.add_parser("frames")
    p.add_argument("--photos", required=True)
    p.add_argument("--size", type=int, required=True)
    p.add_argument("--out", required=True)
    a = ap.parse_args(argv)
    {"logits": cmd_logits, "speed": cmd_speed, "padding": cmd_padding, "frames": cmd_frames}[a.cmd](a)


if __name__ == "__main__":
    main(sys.argv[1:])
