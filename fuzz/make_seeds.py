"""Writes the small seed inputs of the fuzz targets (no torch needed)."""
import json, struct, pathlib

here = pathlib.Path(__file__).parent

def safetensors(tensors, meta=None):
    h, data = {}, b""
    if meta:
        h["__metadata__"] = meta
    for name, dtype, shape, raw in tensors:
        h[name] = {"dtype": dtype, "shape": shape, "data_offsets": [len(data), len(data) + len(raw)]}
        data += raw
    t = json.dumps(h).encode()
    t += b" " * (-len(t) % 8)
    return struct.pack("<Q", len(t)) + t + data

d = here / "seeds" / "safetensors_header"
d.mkdir(parents=True, exist_ok=True)
(d / "two.safetensors").write_bytes(safetensors(
    [("a.weight", "I8", [2, 2], bytes(4)), ("a.weight.scale", "F32", [2], bytes(8)), ("b", "F16", [3], bytes(6))],
    {"config": "{}"}))
(d / "empty.safetensors").write_bytes(safetensors([]))

def s(x):
    b = x.encode()
    return b"X" + struct.pack("<I", len(b)) + b

def i(v):
    return b"J" + struct.pack("<i", v)

def tensor(storage, key, numel, off, shape, stride):
    return (b"ctorch._utils\n_rebuild_tensor_v2\n(" + b"(" + s("storage") + b"ctorch\n" + storage.encode() + b"\n"
            + s(key) + s("cpu") + i(numel) + b"tQ" + i(off) + b"(" + b"".join(map(i, shape)) + b"t("
            + b"".join(map(i, stride)) + b"t\x89ccollections\nOrderedDict\n)Rtq\x01R")

d = here / "seeds" / "pickle"
d.mkdir(parents=True, exist_ok=True)
(d / "two.pkl").write_bytes(b"\x80\x02}q\x00(" + s("a.weight") + tensor("FloatStorage", "0", 6, 0, [2, 3], [3, 1])
                            + s("b") + tensor("HalfStorage", "1", 4, 1, [3], [1]) + b"u.")
(d / "wrapped.pkl").write_bytes(b"\x80\x02}(" + s("model") + b"}(" + s("x") + tensor("BFloat16Storage", "0", 2, 0, [2], [1])
                                + b"u" + s("epoch") + i(3) + b"u.")

import zipfile
d = here / "seeds" / "model_file"
d.mkdir(parents=True, exist_ok=True)
with zipfile.ZipFile(d / "two.pth", "w", zipfile.ZIP_STORED) as z:
    z.writestr("archive/data.pkl", (here / "seeds" / "pickle" / "two.pkl").read_bytes())
    z.writestr("archive/byteorder", b"little")
    z.writestr("archive/data/0", bytes(range(24)))
    z.writestr("archive/data/1", bytes(range(8)))
with zipfile.ZipFile(d / "deflated.pth", "w", zipfile.ZIP_DEFLATED) as z:
    z.writestr("m/data.pkl", (here / "seeds" / "pickle" / "wrapped.pkl").read_bytes())
    z.writestr("m/data/0", bytes(range(4)))
(d / "two.safetensors").write_bytes(safetensors(
    [("a.weight", "I8", [2, 2], bytes(4)), ("a.weight.scale", "F32", [2], bytes(8)), ("b", "BF16", [3], bytes(6))],
    {"source": "seed"}))
