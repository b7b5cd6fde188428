"""Check that a converted safetensors file holds exactly the tensors torch.load returns for the checkpoint.

    PY check_safetensors_equal.py CHECKPOINT.pth CONVERTED.safetensors [--allow-missing-num-batches-tracked]
    PY check_safetensors_equal.py --self-test

PY: an interpreter with torch and numpy (e.g. /work/venv-torch/bin/python). Compares names, dtypes, shapes and
bytes (bit-exact, not within a tolerance). Prints `equal tensors=N` and exits 0, or names the first difference and
exits 1. --self-test writes small checkpoints with torch (legacy and zip formats, non-contiguous, offset and
shared-storage tensors, every accepted dtype, and an int32 tensor that must be refused), converts each with
torch_legacy_to_safetensors.py (next to this directory) and checks them the same way.
"""
import json
import os
import struct
import subprocess
import sys
import tempfile
import zipfile

import numpy as np
import torch

DTYPES = {"F32": np.float32, "F64": np.float64, "F16": np.float16, "I64": np.int64}
CONVERTER = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "torch_legacy_to_safetensors.py")


def read_safetensors(path):
    with open(path, "rb") as f:
        buf = f.read()
    (n,) = struct.unpack("<Q", buf[:8])
    if n % 8:
        raise ValueError(f"{path}: header length {n} not a multiple of 8")
    header = json.loads(buf[8:8 + n])
    header.pop("__metadata__", None)
    data = buf[8 + n:]
    out, end = {}, 0
    for name, h in header.items():
        a, b = h["data_offsets"]
        out[name] = np.frombuffer(data[a:b], dtype=np.dtype(DTYPES[h["dtype"]]).newbyteorder("<")).reshape(h["shape"])
        end = max(end, b)
    if end != len(data):
        raise ValueError(f"{path}: {len(data) - end} bytes past the last tensor")
    return out


def compare(pth, st, allow_missing_nbt=False):
    # torch >= 2.6 refuses weights_only=True for the legacy (non-zip) format; the checkpoints checked here are
    # sha256-pinned (fetch-weights.sh) or written by the self-test, so the full unpickler is used for those.
    ref = torch.load(pth, map_location="cpu", weights_only=zipfile.is_zipfile(pth))
    got = read_safetensors(st)
    for name in sorted(set(ref) | set(got)):
        if name not in got:
            if allow_missing_nbt and name.endswith("num_batches_tracked"):
                continue
            return f"{name}: in the checkpoint, not in {st}"
        if name not in ref:
            return f"{name}: in {st}, not in the checkpoint"
        r = ref[name].detach().contiguous().numpy()
        g = got[name]
        if r.dtype != g.dtype or r.shape != g.shape:
            return f"{name}: checkpoint {r.dtype} {r.shape}, converted {g.dtype} {g.shape}"
        if r.tobytes() != g.tobytes():
            return f"{name}: bytes differ (max abs {np.abs(r.astype(np.float64) - g.astype(np.float64)).max()})"
    return None, len(got)


def self_test():
    torch.manual_seed(0)
    base = torch.randn(6, 5)
    sd = {
        "a.weight": torch.randn(4, 3, 3, 3),
        "b.t": base.t(),                          # non-contiguous (stride (1, 5))
        "c.slice": base[2:, 1:4],                 # storage offset + row stride
        "d.step": base[:, ::2],                   # inner stride 2
        "e.shared": base,                         # shares storage with b, c, d
        "f.f64": torch.randn(3, dtype=torch.float64),
        "g.f16": torch.randn(2, 2).half(),
        "h.num_batches_tracked": torch.tensor(7),
        "i.scalar": torch.tensor(1.5),
        "j.empty": torch.zeros(0, 3),
    }
    failures = 0
    with tempfile.TemporaryDirectory() as d:
        for fmt, zipped in (("legacy", False), ("zip", True)):
            pth, st = os.path.join(d, f"{fmt}.pth"), os.path.join(d, f"{fmt}.safetensors")
            torch.save(sd, pth, _use_new_zipfile_serialization=zipped)
            r = subprocess.run([sys.executable, CONVERTER, pth, st], capture_output=True, text=True)
            res = compare(pth, st) if r.returncode == 0 else f"converter failed: {r.stderr.strip()}"
            ok = isinstance(res, tuple)
            failures += not ok
            print(f"self-test {fmt}: {'equal tensors=%d' % res[1] if ok else res}")
            bad = dict(sd, **{"k.int32": torch.arange(3, dtype=torch.int32)})
            torch.save(bad, pth, _use_new_zipfile_serialization=zipped)
            r = subprocess.run([sys.executable, CONVERTER, pth, st], capture_output=True, text=True)
            refused = r.returncode == 1 and "k.int32" in r.stderr
            failures += not refused
            print(f"self-test {fmt} int32 refused naming the tensor: {refused} ({r.stderr.strip()})")
    return 1 if failures else 0


def main(argv):
    if argv == ["--self-test"]:
        return self_test()
    allow = "--allow-missing-num-batches-tracked" in argv
    args = [a for a in argv if not a.startswith("--")]
    if len(args) != 2:
        print(__doc__, file=sys.stderr)
        return 2
    res = compare(args[0], args[1], allow)
    if isinstance(res, tuple):
        print(f"equal tensors={res[1]}")
        return 0
    print(f"differ: {res}")
    return 1


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
