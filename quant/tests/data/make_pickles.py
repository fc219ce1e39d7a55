"""Writes pickles shaped like torch.save's data.pkl without needing torch: stand-in modules
`torch` and `torch._utils` give the same globals, and persistent_id gives the same storage
references. Protocol 2 is what torch.save uses; protocol 4 adds FRAME, MEMOIZE,
SHORT_BINUNICODE and STACK_GLOBAL, which other writers emit."""
import collections, io, pickle, sys, types, pathlib

torch = types.ModuleType("torch")
utils = types.ModuleType("torch._utils")
torch._utils = utils
sys.modules["torch"] = torch
sys.modules["torch._utils"] = utils

class FloatStorage:
    pass
class HalfStorage:
    pass
FloatStorage.__module__ = HalfStorage.__module__ = "torch"
torch.FloatStorage, torch.HalfStorage = FloatStorage, HalfStorage

def _rebuild_tensor_v2(*a):
    pass
def _rebuild_parameter(*a):
    pass
_rebuild_tensor_v2.__module__ = _rebuild_parameter.__module__ = "torch._utils"
utils._rebuild_tensor_v2, utils._rebuild_parameter = _rebuild_tensor_v2, _rebuild_parameter

class Storage:
    def __init__(self, cls, key, numel):
        self.cls, self.key, self.numel = cls, key, numel

class Tensor:
    def __init__(self, storage, offset, shape, stride):
        self.a = (storage, offset, shape, stride, False, collections.OrderedDict())
    def __reduce__(self):
        return (_rebuild_tensor_v2, self.a)

class Param:
    def __init__(self, t):
        self.t = t
    def __reduce__(self):
        return (_rebuild_parameter, (self.t, True, collections.OrderedDict()))

class P(pickle.Pickler):
    def persistent_id(self, o):
        if isinstance(o, Storage):
            return ("storage", o.cls, o.key, "cpu", o.numel)
        return None

s0, s1 = Storage(FloatStorage, "0", 12), Storage(HalfStorage, "1", 4)
sd = collections.OrderedDict()
sd["module.blocks.0.weight"] = Tensor(s0, 0, (3, 2), (2, 1))
sd["module.blocks.0.bias"] = Tensor(s0, 6, (3,), (1,))
sd["module.blocks.1.weight"] = Param(Tensor(s0, 0, (2, 3), (1, 2)))  # a transposed view
sd["module.half"] = Tensor(s1, 1, (3,), (1,))
sd._metadata = collections.OrderedDict([("", {"version": 1}), ("blocks", {"version": 1})])

here = pathlib.Path(__file__).parent
for proto in (2, 4):
    f = io.BytesIO()
    P(f, protocol=proto).dump(sd)
    (here / f"state_dict_p{proto}.pkl").write_bytes(f.getvalue())
f = io.BytesIO()
P(f, protocol=2).dump({"state_dict": sd, "epoch": 7, "lr": 0.5, "name": "run"})
(here / "wrapped_p2.pkl").write_bytes(f.getvalue())
