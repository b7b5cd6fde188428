#!/usr/bin/env python3
"""Convert a torch checkpoint (a state dict of tensors) to safetensors, without torch.

    python3 torch_legacy_to_safetensors.py IN.pth OUT.safetensors [--source NAME] [--drop-num-batches-tracked]

Reads both torch serializations with the standard library only:
  - the legacy (non-zip) format of torch < 1.6 and `_use_new_zipfile_serialization=False`: a pickled magic
    number, protocol version and sys_info, the pickled object (tensors refer to storages by persistent id
    ('storage', storage_type, key, location, numel, view_metadata)), the pickled list of storage keys, then per
    storage an 8-byte little-endian element count and its raw bytes;
  - the zip format (torch >= 1.6's default): <prefix>/data.pkl with ids ('storage', storage_type, key, location,
    numel) and the bytes of each storage in <prefix>/data/<key>.
The unpickler resolves only the globals a state dict needs (collections.OrderedDict, torch._utils._rebuild_tensor*,
_rebuild_parameter*, the typed storage classes) and refuses any other, naming it: nothing in the file is executed.

Each tensor is written contiguous, row-major, honouring its storage offset, size and stride. Only float32, float64,
float16 and int64 tensors are accepted; any other dtype is refused naming the tensor. BatchNorm's int64
`num_batches_tracked` counters are KEPT by default (the conversion is lossless: the output holds exactly the tensors
torch.load returns); --drop-num-batches-tracked leaves them out.

The safetensors file is written by hand and is byte-for-byte deterministic: an 8-byte little-endian header length, a
JSON header (`__metadata__` first, then the tensors by sorted name, each {dtype, shape, data_offsets}) padded with
spaces to a multiple of 8, then the tensors' bytes in the same sorted order. `__metadata__` holds
{"source": NAME (default: IN's file name), "source_file": IN's file name, "source_sha256": sha256 of IN}.
Exit status: 0 on success, 1 on a refused or unreadable checkpoint, 2 on a usage error.
"""
import argparse
import collections
import hashlib
import io
import json
import os
import pickle
import struct
import sys
import zipfile

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C
LEGACY_PROTOCOL = 1001

# torch storage class name -> (safetensors dtype or None if refused, element size, torch dtype name)
STORAGES = {
    "FloatStorage": ("F32", 4, "float32"),
    "DoubleStorage": ("F64", 8, "float64"),
    "HalfStorage": ("F16", 2, "float16"),
    "LongStorage": ("I64", 8, "int64"),
    "IntStorage": (None, 4, "int32"),
    "ShortStorage": (None, 2, "int16"),
    "CharStorage": (None, 1, "int8"),
    "ByteStorage": (None, 1, "uint8"),
    "BoolStorage": (None, 1, "bool"),
    "BFloat16Storage": (None, 2, "bfloat16"),
    "ComplexFloatStorage": (None, 8, "complex64"),
    "ComplexDoubleStorage": (None, 16, "complex128"),
}


class Refused(Exception):
    pass


class StorageType:
    """Stand-in for torch.FloatStorage and friends (only its name matters)."""

    def __init__(self, name):
        self.name = name
        if name not in STORAGES:
            raise Refused(f"unknown storage type torch.{name}")
        self.st_dtype, self.elem, self.torch_dtype = STORAGES[name]


class StorageRef:
    """A storage as the pickle names it; `data` is filled once the bytes are read."""

    def __init__(self, stype, key, numel, base=None, base_offset=0):
        self.stype = stype
        self.key = key
        self.numel = numel
        self.base = base          # legacy view: the root storage this one is a view of
        self.base_offset = base_offset  # ... and its offset there, in elements
        self.data = None

    def bytes(self):
        if self.base is not None:
            e = self.stype.elem
            root = self.base.bytes()
            return root[self.base_offset * e:(self.base_offset + self.numel) * e]
        return self.data


class TensorRef:
    def __init__(self, storage, offset, size, stride):
        self.storage = storage
        self.offset = int(offset)
        self.size = tuple(int(s) for s in size)
        self.stride = tuple(int(s) for s in stride)


def _rebuild_tensor(storage, storage_offset, size, stride, *rest):
    return TensorRef(storage, storage_offset, size, stride)


def _rebuild_parameter(data, requires_grad=False, backward_hooks=None, *rest):
    return data


GLOBALS = {
    ("collections", "OrderedDict"): collections.OrderedDict,
    ("torch._utils", "_rebuild_tensor"): _rebuild_tensor,
    ("torch._utils", "_rebuild_tensor_v2"): _rebuild_tensor,
    ("torch._utils", "_rebuild_parameter"): _rebuild_parameter,
    ("torch._utils", "_rebuild_parameter_with_state"): _rebuild_parameter,
}


class Unpickler(pickle.Unpickler):
    def __init__(self, f, storage_for_id):
        super().__init__(f)
        self.storage_for_id = storage_for_id

    def find_class(self, module, name):
        if (module, name) in GLOBALS:
            return GLOBALS[(module, name)]
        if module == "torch" and name.endswith("Storage"):
            return StorageType(name)
        raise Refused(f"the checkpoint's pickle needs {module}.{name}, which a state dict of tensors does not use")

    def persistent_load(self, pid):
        return self.storage_for_id(pid)


def _storage_type(obj):
    if isinstance(obj, StorageType):
        return obj
    raise Refused(f"unexpected storage type {obj!r} in a persistent id")


def load_legacy(path):
    storages = {}

    def storage_for_id(pid):
        if not isinstance(pid, tuple) or not pid or pid[0] != "storage":
            raise Refused(f"unexpected persistent id {pid!r}")
        stype, key, _location, numel = _storage_type(pid[1]), str(pid[2]), pid[3], int(pid[4])
        view = pid[5] if len(pid) > 5 else None
        root = storages.get(key)
        if root is None:
            root = storages[key] = StorageRef(stype, key, numel)
        if view is not None:
            _view_key, view_offset, view_numel = view
            return StorageRef(stype, key, int(view_numel), base=root, base_offset=int(view_offset))
        return root

    with open(path, "rb") as f:
        try:
            magic = pickle.load(f)
        except Exception as e:
            raise Refused(f"{path}: not a legacy torch checkpoint (first pickle unreadable: {e})")
        if magic != LEGACY_MAGIC:
            raise Refused(f"{path}: not a legacy torch checkpoint (magic number {magic!r})")
        protocol = pickle.load(f)
        if protocol != LEGACY_PROTOCOL:
            raise Refused(f"{path}: unsupported legacy protocol version {protocol!r}")
        sys_info = pickle.load(f)
        if not sys_info.get("little_endian", True):
            raise Refused(f"{path}: written on a big-endian machine")
        obj = Unpickler(f, storage_for_id).load()
        keys = pickle.load(f)
        for key in keys:
            key = str(key)
            (numel,) = struct.unpack("<q", f.read(8))
            st = storages.get(key)
            if st is None:
                raise Refused(f"{path}: storage {key} in the file is named by no tensor")
            if numel != st.numel:
                raise Refused(f"{path}: storage {key} holds {numel} elements, the pickle says {st.numel}")
            nbytes = numel * st.stype.elem
            data = f.read(nbytes)
            if len(data) != nbytes:
                raise Refused(f"{path}: storage {key} truncated ({len(data)} of {nbytes} bytes)")
            st.data = data
        if f.read(1):
            raise Refused(f"{path}: trailing bytes after the last storage")
    missing = [k for k, s in storages.items() if s.data is None]
    if missing:
        raise Refused(f"{path}: storages {missing[:5]} named in the pickle but absent from the file")
    return obj


def load_zip(path):
    with zipfile.ZipFile(path) as z:
        names = z.namelist()
        pkl = [n for n in names if n.endswith("/data.pkl") or n == "data.pkl"]
        if len(pkl) != 1:
            raise Refused(f"{path}: a zip without exactly one data.pkl")
        prefix = pkl[0][: -len("data.pkl")]
        bo = prefix + "byteorder"
        if bo in names and z.read(bo).strip() != b"little":
            raise Refused(f"{path}: byteorder {z.read(bo)!r}")
        storages = {}

        def storage_for_id(pid):
            if not isinstance(pid, tuple) or not pid or pid[0] != "storage":
                raise Refused(f"unexpected persistent id {pid!r}")
            stype, key, numel = _storage_type(pid[1]), str(pid[2]), int(pid[4])
            st = storages.get(key)
            if st is None:
                st = storages[key] = StorageRef(stype, key, numel)
                data = z.read(f"{prefix}data/{key}")
                if len(data) != numel * stype.elem:
                    raise Refused(f"{path}: storage {key} holds {len(data)} bytes, expected {numel * stype.elem}")
                st.data = data
            return st

        return Unpickler(io.BytesIO(z.read(pkl[0])), storage_for_id).load()


def state_dict(obj, path):
    if isinstance(obj, dict) and not all(isinstance(v, TensorRef) for v in obj.values()):
        for k in ("state_dict", "model"):
            if isinstance(obj.get(k), dict):
                return state_dict(obj[k], path)
    if not isinstance(obj, dict):
        raise Refused(f"{path}: the checkpoint is a {type(obj).__name__}, not a state dict of tensors")
    for k, v in obj.items():
        if not isinstance(k, str):
            raise Refused(f"{path}: a key that is not a string: {k!r}")
        if not isinstance(v, TensorRef):
            raise Refused(f"{path}: entry {k!r} is a {type(v).__name__}, not a tensor")
    return obj


def contiguous_bytes(name, t):
    st = t.storage.stype
    e = st.elem
    data = t.storage.bytes()
    numel = 1
    for s in t.size:
        numel *= s
    if numel == 0:
        return b""
    if len(t.size) != len(t.stride):
        raise Refused(f"tensor {name}: size {t.size} and stride {t.stride} differ in rank")
    last = t.offset + sum((s - 1) * d for s, d in zip(t.size, t.stride))
    if t.offset < 0 or min(t.stride, default=0) < 0 or last >= len(data) // e:
        raise Refused(f"tensor {name}: offset {t.offset}, size {t.size}, stride {t.stride} outside its storage "
                      f"of {len(data) // e} elements")
    # Row-major contiguous strides: the common case is one slice.
    want, acc = [], 1
    for s in reversed(t.size):
        want.append(acc)
        acc *= s
    want.reverse()
    if all(s == 1 or d == w for s, d, w in zip(t.size, t.stride, want)):
        return data[t.offset * e:(t.offset + numel) * e]
    out = bytearray()
    if not t.size:
        return data[t.offset * e:(t.offset + 1) * e]
    inner, istride = t.size[-1], t.stride[-1]
    outer = t.size[:-1]
    idx = [0] * len(outer)
    while True:
        base = t.offset + sum(i * d for i, d in zip(idx, t.stride))
        if istride == 1:
            out += data[base * e:(base + inner) * e]
        else:
            for j in range(inner):
                p = (base + j * istride) * e
                out += data[p:p + e]
        k = len(outer) - 1
        while k >= 0:
            idx[k] += 1
            if idx[k] < outer[k]:
                break
            idx[k] = 0
            k -= 1
        if k < 0:
            break
    return bytes(out)


def write_safetensors(out_path, tensors, metadata):
    header = {"__metadata__": metadata}
    blobs = []
    pos = 0
    for name in sorted(tensors):
        dtype, shape, blob = tensors[name]
        header[name] = {"dtype": dtype, "shape": list(shape), "data_offsets": [pos, pos + len(blob)]}
        blobs.append(blob)
        pos += len(blob)
    text = json.dumps(header, separators=(",", ":"), ensure_ascii=True).encode("ascii")
    text += b" " * (-len(text) % 8)
    tmp = out_path + ".tmp"
    with open(tmp, "wb") as f:
        f.write(struct.pack("<Q", len(text)))
        f.write(text)
        for b in blobs:
            f.write(b)
    os.replace(tmp, out_path)


def convert(in_path, out_path, source=None, drop_nbt=False):
    with open(in_path, "rb") as f:
        sha = hashlib.sha256(f.read()).hexdigest()
    obj = load_zip(in_path) if zipfile.is_zipfile(in_path) else load_legacy(in_path)
    sd = state_dict(obj, in_path)
    tensors = {}
    for name, t in sd.items():
        if drop_nbt and name.endswith("num_batches_tracked"):
            continue
        st = t.storage.stype
        if st.st_dtype is None:
            raise Refused(f"tensor {name}: dtype {st.torch_dtype} is not float32, float64, float16 or int64")
        tensors[name] = (st.st_dtype, t.size, contiguous_bytes(name, t))
    meta = {"source": source or os.path.basename(in_path), "source_file": os.path.basename(in_path),
            "source_sha256": sha}
    write_safetensors(out_path, tensors, meta)
    return tensors


def main(argv):
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("input", metavar="IN.pth")
    ap.add_argument("output", metavar="OUT.safetensors")
    ap.add_argument("--source", help="__metadata__ 'source' (e.g. the wheel's file name); default IN's file name")
    ap.add_argument("--drop-num-batches-tracked", action="store_true",
                    help="leave out BatchNorm's int64 num_batches_tracked counters (kept by default)")
    a = ap.parse_args(argv)
    try:
        tensors = convert(a.input, a.output, a.source, a.drop_num_batches_tracked)
    except Refused as e:
        print(f"torch_legacy_to_safetensors: refused: {e}", file=sys.stderr)
        return 1
    except (OSError, pickle.UnpicklingError, EOFError, struct.error, zipfile.BadZipFile) as e:
        print(f"torch_legacy_to_safetensors: cannot read {a.input}: {e}", file=sys.stderr)
        return 1
    counts = collections.Counter(d for d, _, _ in tensors.values())
    print(f"tensors={len(tensors)} " + " ".join(f"{k}={v}" for k, v in sorted(counts.items())))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
