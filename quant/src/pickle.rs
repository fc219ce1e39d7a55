//! The pickle of a `torch.save(state_dict)` checkpoint (`data.pkl` in its zip), read without
//! executing anything: a stack machine over an arena of inert values, where the only callables
//! are the few globals a state dict needs (`collections.OrderedDict`,
//! `torch._utils._rebuild_tensor_v2`, `torch._utils._rebuild_parameter`, `torch.*Storage`).
//! Any other global, and any opcode a state dict never uses, is refused by name.
//!
//! Hand-written because no crate fits: `serde-pickle` has no persistent ids (torch's storage
//! references) and maps unknown globals to errors or `None` without the tensor rebuild;
//! `repugnant-pickle` is a 0.0.1 "low effort scraping" crate on an old `zip`; candle's reader
//! lives inside `candle-core`. The subset needed is ~40 opcodes, and owning it lets every
//! size be checked (no recursion, no allocation beyond what the input's length bounds).

use std::collections::{HashMap, HashSet};

/// Element type of a torch storage (`torch.FloatStorage` is f32, ...).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TorchDtype {
    F64,
    F32,
    F16,
    BF16,
    I64,
    I32,
    I16,
    I8,
    U8,
    Bool,
}

impl TorchDtype {
    fn from_storage(name: &str) -> Option<Self> {
        Some(match name {
            "DoubleStorage" => Self::F64,
            "FloatStorage" => Self::F32,
            "HalfStorage" => Self::F16,
            "BFloat16Storage" => Self::BF16,
            "LongStorage" => Self::I64,
            "IntStorage" => Self::I32,
            "ShortStorage" => Self::I16,
            "CharStorage" => Self::I8,
            "ByteStorage" => Self::U8,
            "BoolStorage" => Self::Bool,
            _ => return None,
        })
    }
    pub fn as_str(self) -> &'static str {
        match self {
            Self::F64 => "F64",
            Self::F32 => "F32",
            Self::F16 => "F16",
            Self::BF16 => "BF16",
            Self::I64 => "I64",
            Self::I32 => "I32",
            Self::I16 => "I16",
            Self::I8 => "I8",
            Self::U8 => "U8",
            Self::Bool => "BOOL",
        }
    }
    pub fn size(self) -> usize {
        match self {
            Self::F64 | Self::I64 => 8,
            Self::F32 | Self::I32 => 4,
            Self::F16 | Self::BF16 | Self::I16 => 2,
            Self::I8 | Self::U8 | Self::Bool => 1,
        }
    }
}

/// A storage reference: the zip entry `data/KEY`, its dtype and element count.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StorageRef {
    pub key: String,
    pub dtype: TorchDtype,
    pub numel: usize,
}

/// One tensor of the state dict. Its elements `offset + sum(i_d * stride[d])` are checked to lie
/// inside the storage's `numel` elements.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct PickledTensor {
    pub name: String,
    pub storage: StorageRef,
    pub offset: usize,
    pub shape: Vec<usize>,
    pub stride: Vec<usize>,
}

impl PickledTensor {
    /// Whether the elements are laid out row-major without gaps (size-1 dims may have any stride).
    pub fn is_contiguous(&self) -> bool {
        let mut expect = 1usize;
        for (&d, &s) in self.shape.iter().zip(&self.stride).rev() {
            if d != 1 && s != expect {
                return false;
            }
            expect = expect.saturating_mul(d);
        }
        true
    }
    pub fn numel(&self) -> usize {
        // Checked when the tensor was read.
        self.shape.iter().product()
    }
}

/// The tensors of a state dict, in pickle order, and what was unwrapped or ignored.
#[derive(Debug, Clone, Default)]
pub struct StateDict {
    pub tensors: Vec<PickledTensor>,
    pub notes: Vec<String>,
}

/// Most dims a tensor may have (the core's shapes hold 6).
const MAX_RANK: usize = 8;

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Global {
    OrderedDict,
    RebuildTensorV2,
    RebuildParameter,
    Storage(TorchDtype),
}

#[derive(Debug)]
enum Node {
    None,
    Bool,
    Int(i64),
    Float,
    Str(String),
    Bytes,
    Tuple(Vec<usize>),
    List(Vec<usize>),
    Dict(Vec<(usize, usize)>),
    Global(Global),
    Storage(StorageRef),
    Tensor(Box<(StorageRef, usize, Vec<usize>, Vec<usize>)>),
}

impl Node {
    /// What the value is, with its article, for messages ("a list", "an int").
    fn kind(&self) -> &'static str {
        match self {
            Node::None => "None",
            Node::Bool => "a bool",
            Node::Int(_) => "an int",
            Node::Float => "a float",
            Node::Str(_) => "a string",
            Node::Bytes => "a bytes object",
            Node::Tuple(_) => "a tuple",
            Node::List(_) => "a list",
            Node::Dict(_) => "a dict",
            Node::Global(_) => "a global",
            Node::Storage(_) => "a storage",
            Node::Tensor(_) => "a tensor",
        }
    }
}

#[derive(Clone, Copy)]
enum Item {
    Mark,
    Val(usize),
}

struct Machine<'p> {
    p: &'p [u8],
    pos: usize,
    /// Where the current opcode starts (for messages).
    op_at: usize,
    nodes: Vec<Node>,
    stack: Vec<Item>,
    memo: HashMap<u32, usize>,
}

type R<T> = Result<T, String>;

fn opcode_name(op: u8) -> &'static str {
    match op {
        b'i' => "INST",
        b'o' => "OBJ",
        0x81 => "NEWOBJ",
        0x92 => "NEWOBJ_EX",
        0x82 => "EXT1",
        0x83 => "EXT2",
        0x84 => "EXT4",
        b'P' => "PERSID",
        b'I' => "INT",
        b'L' => "LONG",
        b'F' => "FLOAT",
        b'S' => "STRING",
        b'V' => "UNICODE",
        b'g' => "GET",
        b'p' => "PUT",
        0x8f => "EMPTY_SET",
        0x90 => "ADDITEMS",
        0x91 => "FROZENSET",
        0x96 => "BYTEARRAY8",
        0x97 => "NEXT_BUFFER",
        0x98 => "READONLY_BUFFER",
        0x8b => "LONG4",
        _ => "unknown",
    }
}

impl<'p> Machine<'p> {
    fn take(&mut self, n: usize) -> R<&'p [u8]> {
        let end = self.pos.checked_add(n).filter(|&e| e <= self.p.len()).ok_or_else(|| {
            format!("pickle is truncated: needs {n} bytes at byte {} but has {}", self.pos, self.p.len())
        })?;
        let s = &self.p[self.pos..end];
        self.pos = end;
        Ok(s)
    }
    fn u8(&mut self) -> R<u8> {
        Ok(self.take(1)?[0])
    }
    fn u16(&mut self) -> R<u16> {
        let b = self.take(2)?;
        Ok(u16::from_le_bytes([b[0], b[1]]))
    }
    fn u32(&mut self) -> R<u32> {
        let b = self.take(4)?;
        Ok(u32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    fn u64(&mut self) -> R<u64> {
        let b = self.take(8)?;
        let mut a = [0u8; 8];
        a.copy_from_slice(b);
        Ok(u64::from_le_bytes(a))
    }
    fn len_u64(&mut self) -> R<usize> {
        let n = self.u64()?;
        usize::try_from(n).map_err(|_| format!("pickle length {n} at byte {} is too large", self.pos))
    }
    fn text(&mut self, n: usize) -> R<String> {
        let at = self.pos;
        let b = self.take(n)?;
        String::from_utf8(b.to_vec()).map_err(|_| format!("pickle string at byte {at} is not UTF-8"))
    }
    fn line(&mut self) -> R<String> {
        let rest = &self.p[self.pos..];
        let nl = rest
            .iter()
            .position(|&c| c == b'\n')
            .ok_or_else(|| format!("pickle GLOBAL at byte {} has no end of line (truncated?)", self.op_at))?;
        let s = self.text(nl)?;
        self.pos += 1; // the newline
        Ok(s)
    }

    fn push(&mut self, n: Node) {
        self.nodes.push(n);
        self.stack.push(Item::Val(self.nodes.len() - 1));
    }
    fn pop(&mut self, op: &str) -> R<usize> {
        match self.stack.pop() {
            Some(Item::Val(v)) => Ok(v),
            Some(Item::Mark) => Err(format!("pickle {op} at byte {} found a MARK instead of a value", self.op_at)),
            None => Err(format!("pickle {op} at byte {} on an empty stack", self.op_at)),
        }
    }
    fn top(&self, op: &str) -> R<usize> {
        match self.stack.last() {
            Some(Item::Val(v)) => Ok(*v),
            _ => Err(format!("pickle {op} at byte {} needs a value on the stack", self.op_at)),
        }
    }
    /// Pops everything above the last MARK, and the MARK.
    fn pop_mark(&mut self, op: &str) -> R<Vec<usize>> {
        let m = self
            .stack
            .iter()
            .rposition(|i| matches!(i, Item::Mark))
            .ok_or_else(|| format!("pickle {op} at byte {} without a MARK", self.op_at))?;
        let items = self.stack.split_off(m + 1);
        self.stack.pop();
        Ok(items
            .into_iter()
            .map(|i| match i {
                Item::Val(v) => v,
                Item::Mark => 0, // unreachable: `m` is the last mark
            })
            .collect())
    }
    fn pop_n(&mut self, n: usize, op: &str) -> R<Vec<usize>> {
        let mut v = Vec::with_capacity(n);
        for _ in 0..n {
            v.push(self.pop(op)?);
        }
        v.reverse();
        Ok(v)
    }

    fn global(&self, module: &str, name: &str) -> R<Global> {
        Ok(match (module, name) {
            ("collections", "OrderedDict") => Global::OrderedDict,
            ("torch._utils", "_rebuild_tensor_v2") => Global::RebuildTensorV2,
            ("torch._utils", "_rebuild_parameter") => Global::RebuildParameter,
            ("torch", s) if TorchDtype::from_storage(s).is_some() => {
                Global::Storage(TorchDtype::from_storage(s).unwrap_or(TorchDtype::F32))
            }
            _ => return Err(format!("pickle global `{module}.{name}` is not allowed in a state dict")),
        })
    }

    fn int(&self, id: usize, what: &str) -> R<usize> {
        match self.nodes[id] {
            Node::Int(i) if i >= 0 => usize::try_from(i).map_err(|_| format!("{what} {i} is too large")),
            Node::Int(i) => Err(format!("{what} is negative ({i})")),
            ref n => Err(format!("{what} is {}, not an int", n.kind())),
        }
    }
    fn ints(&self, id: usize, what: &str) -> R<Vec<usize>> {
        match &self.nodes[id] {
            Node::Tuple(v) if v.len() <= MAX_RANK => v.iter().map(|&i| self.int(i, what)).collect(),
            Node::Tuple(v) => Err(format!("{what} has {} dims (at most {MAX_RANK})", v.len())),
            n => Err(format!("{what} is {}, not a tuple", n.kind())),
        }
    }

    fn reduce(&mut self) -> R<()> {
        let args = self.pop("REDUCE")?;
        let f = self.pop("REDUCE")?;
        let at = self.op_at;
        let g = match self.nodes[f] {
            Node::Global(g) => g,
            ref n => return Err(format!("pickle REDUCE at byte {at} calls {}", n.kind())),
        };
        // No allowed callable takes more than 7 arguments; checking first keeps a hostile pickle
        // from making every REDUCE copy one huge tuple.
        let a = match &self.nodes[args] {
            Node::Tuple(a) if a.len() <= 7 => a.clone(),
            Node::Tuple(a) => return Err(format!("pickle REDUCE at byte {at} with {} arguments", a.len())),
            n => return Err(format!("pickle REDUCE at byte {at} has {} as arguments, not a tuple", n.kind())),
        };
        let node = match g {
            Global::OrderedDict if a.is_empty() => Node::Dict(Vec::new()),
            Global::OrderedDict => return Err(format!("pickle OrderedDict at byte {at} built with arguments")),
            Global::RebuildTensorV2 => {
                if a.len() != 6 && a.len() != 7 {
                    return Err(format!("_rebuild_tensor_v2 at byte {at} has {} arguments, not 6 or 7", a.len()));
                }
                let storage = match &self.nodes[a[0]] {
                    Node::Storage(s) => s.clone(),
                    n => return Err(format!("_rebuild_tensor_v2 at byte {at} got {}, not a storage", n.kind())),
                };
                let offset = self.int(a[1], "tensor storage offset")?;
                let shape = self.ints(a[2], "tensor shape")?;
                let stride = self.ints(a[3], "tensor stride")?;
                if shape.len() != stride.len() {
                    return Err(format!(
                        "_rebuild_tensor_v2 at byte {at}: shape {shape:?} and stride {stride:?} differ in rank"
                    ));
                }
                check_extent(&storage, offset, &shape, &stride).map_err(|e| format!("tensor at byte {at}: {e}"))?;
                Node::Tensor(Box::new((storage, offset, shape, stride)))
            }
            Global::RebuildParameter => {
                let t = a.first().copied().filter(|&t| matches!(self.nodes[t], Node::Tensor(_)));
                let t = t.ok_or_else(|| format!("_rebuild_parameter at byte {at} without a tensor"))?;
                match &self.nodes[t] {
                    Node::Tensor(b) => Node::Tensor(b.clone()),
                    _ => Node::None,
                }
            }
            Global::Storage(_) => {
                return Err(format!("pickle at byte {at} calls a storage class (legacy format, not a zip checkpoint)"))
            }
        };
        self.push(node);
        Ok(())
    }

    fn persid(&mut self) -> R<()> {
        let pid = self.pop("BINPERSID")?;
        let at = self.op_at;
        let bad = || format!("persistent id at byte {at} is not a torch storage reference");
        let t = match &self.nodes[pid] {
            Node::Tuple(t) if t.len() == 5 => t.clone(),
            _ => return Err(bad()),
        };
        match &self.nodes[t[0]] {
            Node::Str(s) if s == "storage" => {}
            _ => return Err(bad()),
        }
        let dtype = match self.nodes[t[1]] {
            Node::Global(Global::Storage(d)) => d,
            _ => return Err(bad()),
        };
        // torch's keys are short decimal strings; a bound keeps every tensor's copy of it small.
        let key = match &self.nodes[t[2]] {
            Node::Str(s) if s.len() <= 64 && s.bytes().all(|c| c.is_ascii_alphanumeric() || c == b'_') => s.clone(),
            Node::Str(_) => return Err(format!("persistent id at byte {at} has an implausible storage key")),
            _ => return Err(bad()),
        };
        let numel = self.int(t[4], "storage size")?;
        if numel.checked_mul(8).is_none() {
            return Err(format!("storage size {numel} at byte {at} overflows"));
        }
        self.push(Node::Storage(StorageRef { key, dtype, numel }));
        Ok(())
    }

    fn run(&mut self) -> R<usize> {
        loop {
            let at = self.pos;
            self.op_at = at;
            let op = self.u8().map_err(|_| "pickle ends without STOP (truncated?)".to_string())?;
            match op {
                0x80 => {
                    let v = self.u8()?;
                    if v > 5 {
                        return Err(format!("pickle protocol {v} is unknown"));
                    }
                }
                0x95 => {
                    self.u64()?; // FRAME: a length hint only
                }
                b'.' => return self.pop("STOP"),
                b'(' => self.stack.push(Item::Mark),
                b'}' => self.push(Node::Dict(Vec::new())),
                b']' => self.push(Node::List(Vec::new())),
                b')' => self.push(Node::Tuple(Vec::new())),
                b'N' => self.push(Node::None),
                0x88 => self.push(Node::Bool),
                0x89 => self.push(Node::Bool),
                b'K' => {
                    let v = self.u8()?;
                    self.push(Node::Int(v as i64))
                }
                b'M' => {
                    let v = self.u16()?;
                    self.push(Node::Int(v as i64))
                }
                b'J' => {
                    let v = self.u32()? as i32;
                    self.push(Node::Int(v as i64))
                }
                0x8a => {
                    let n = self.u8()? as usize;
                    if n > 8 {
                        return Err(format!("pickle integer at byte {at} is wider than 64 bits"));
                    }
                    let b = self.take(n)?;
                    let mut a = [0u8; 8];
                    a[..n].copy_from_slice(b);
                    if n > 0 && n < 8 && b[n - 1] & 0x80 != 0 {
                        a[n..].fill(0xff);
                    }
                    self.push(Node::Int(i64::from_le_bytes(a)))
                }
                b'G' => {
                    self.take(8)?;
                    self.push(Node::Float)
                }
                b'X' => {
                    let n = self.u32()? as usize;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))
                }
                0x8c => {
                    let n = self.u8()? as usize;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))
                }
                0x8d => {
                    let n = self.len_u64()?;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))
                }
                b'U' => {
                    let n = self.u8()? as usize;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))
                }
                b'T' => {
                    let n = self.u32()? as usize;
                    let s = self.text(n)?;
                    self.push(Node::Str(s))
                }
                b'C' => {
                    let n = self.u8()? as usize;
                    self.take(n)?;
                    self.push(Node::Bytes)
                }
                b'B' => {
                    let n = self.u32()? as usize;
                    self.take(n)?;
                    self.push(Node::Bytes)
                }
                0x8e => {
                    let n = self.len_u64()?;
                    self.take(n)?;
                    self.push(Node::Bytes)
                }
                b'c' => {
                    let m = self.line()?;
                    let n = self.line()?;
                    let g = self.global(&m, &n)?;
                    self.push(Node::Global(g))
                }
                0x93 => {
                    let n = self.pop("STACK_GLOBAL")?;
                    let m = self.pop("STACK_GLOBAL")?;
                    let (m, n) = match (&self.nodes[m], &self.nodes[n]) {
                        (Node::Str(m), Node::Str(n)) => (m.clone(), n.clone()),
                        _ => return Err(format!("pickle STACK_GLOBAL at byte {at} without two strings")),
                    };
                    let g = self.global(&m, &n)?;
                    self.push(Node::Global(g))
                }
                b'Q' => self.persid()?,
                b'R' => self.reduce()?,
                b't' => {
                    let v = self.pop_mark("TUPLE")?;
                    self.push(Node::Tuple(v))
                }
                0x85..=0x87 => {
                    let v = self.pop_n((op - 0x84) as usize, "TUPLEn")?;
                    self.push(Node::Tuple(v))
                }
                b'l' => {
                    let v = self.pop_mark("LIST")?;
                    self.push(Node::List(v))
                }
                b'd' => {
                    let v = self.pop_mark("DICT")?;
                    let pairs = pairs(v, at)?;
                    self.push(Node::Dict(pairs))
                }
                b'a' => {
                    let v = self.pop("APPEND")?;
                    let l = self.top("APPEND")?;
                    match &mut self.nodes[l] {
                        Node::List(l) => l.push(v),
                        n => return Err(format!("pickle APPEND at byte {at} to {}", n.kind())),
                    }
                }
                b'e' => {
                    let v = self.pop_mark("APPENDS")?;
                    let l = self.top("APPENDS")?;
                    match &mut self.nodes[l] {
                        Node::List(l) => l.extend(v),
                        n => return Err(format!("pickle APPENDS at byte {at} to {}", n.kind())),
                    }
                }
                b's' => {
                    let v = self.pop("SETITEM")?;
                    let k = self.pop("SETITEM")?;
                    let d = self.top("SETITEM")?;
                    match &mut self.nodes[d] {
                        Node::Dict(d) => d.push((k, v)),
                        n => return Err(format!("pickle SETITEM at byte {at} on {}", n.kind())),
                    }
                }
                b'u' => {
                    let v = self.pop_mark("SETITEMS")?;
                    let p = pairs(v, at)?;
                    let d = self.top("SETITEMS")?;
                    match &mut self.nodes[d] {
                        Node::Dict(d) => d.extend(p),
                        n => return Err(format!("pickle SETITEMS at byte {at} on {}", n.kind())),
                    }
                }
                b'b' => {
                    // The state of an OrderedDict (torch's `_metadata`) or of a tensor: not needed.
                    self.pop("BUILD")?;
                    let o = self.top("BUILD")?;
                    match self.nodes[o] {
                        Node::Dict(_) | Node::Tensor(_) => {}
                        ref n => return Err(format!("pickle BUILD at byte {at} on {}", n.kind())),
                    }
                }
                b'q' => {
                    let i = self.u8()? as u32;
                    let t = self.top("BINPUT")?;
                    self.memo.insert(i, t);
                }
                b'r' => {
                    let i = self.u32()?;
                    let t = self.top("LONG_BINPUT")?;
                    self.memo.insert(i, t);
                }
                0x94 => {
                    let i = u32::try_from(self.memo.len()).map_err(|_| "pickle memo overflow".to_string())?;
                    let t = self.top("MEMOIZE")?;
                    self.memo.insert(i, t);
                }
                b'h' | b'j' => {
                    let i = if op == b'h' { self.u8()? as u32 } else { self.u32()? };
                    let v = *self.memo.get(&i).ok_or_else(|| format!("pickle GET at byte {at} of unset memo {i}"))?;
                    self.stack.push(Item::Val(v));
                }
                b'0' => {
                    self.stack.pop().ok_or_else(|| format!("pickle POP at byte {at} on an empty stack"))?;
                }
                b'1' => {
                    self.pop_mark("POP_MARK")?;
                }
                b'2' => {
                    let t = self.top("DUP")?;
                    self.stack.push(Item::Val(t));
                }
                other => {
                    return Err(format!(
                        "pickle opcode {} (0x{other:02x}) at byte {at} is not used by a state dict",
                        opcode_name(other)
                    ))
                }
            }
        }
    }
}

fn pairs(v: Vec<usize>, at: usize) -> R<Vec<(usize, usize)>> {
    if v.len() & 1 == 1 {
        return Err(format!("pickle dict items at byte {at} are not key/value pairs"));
    }
    Ok(v.chunks_exact(2).map(|c| (c[0], c[1])).collect())
}

/// Checks that every element of the view lies inside the storage.
fn check_extent(s: &StorageRef, offset: usize, shape: &[usize], stride: &[usize]) -> R<()> {
    let over = || format!("shape {shape:?} overflows");
    let numel = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d)).ok_or_else(over)?;
    // Refuse sizes whose byte count overflows, so later `numel * size` is safe.
    numel.checked_mul(8).ok_or_else(over)?;
    if numel == 0 {
        return Ok(());
    }
    let mut last = offset;
    for (&d, &st) in shape.iter().zip(stride) {
        last = (d - 1).checked_mul(st).and_then(|x| last.checked_add(x)).ok_or_else(over)?;
    }
    if last >= s.numel {
        return Err(format!(
            "view (offset {offset}, shape {shape:?}, stride {stride:?}) reaches element {last} of storage `{}` which has {} elements",
            s.key, s.numel
        ));
    }
    Ok(())
}

/// Runs the pickle and finds the state dict in it: the top-level dict of tensors, or the dict
/// under a `model` / `state_dict` key of a training checkpoint.
pub fn read_state_dict(pkl: &[u8]) -> Result<StateDict, String> {
    let mut m = Machine { p: pkl, pos: 0, op_at: 0, nodes: Vec::new(), stack: Vec::new(), memo: HashMap::new() };
    let root = m.run()?;
    let mut out = StateDict::default();
    let nodes = &m.nodes;
    let entries = match &nodes[root] {
        Node::Dict(d) => d,
        n => return Err(format!("the pickle holds {}, not a state dict (a dict of tensors)", n.kind())),
    };
    let key = |k: usize| match &nodes[k] {
        Node::Str(s) => Some(s.as_str()),
        _ => None,
    };
    let is_tensor = |v: usize| matches!(nodes[v], Node::Tensor(_));
    let mut dict = entries;
    if !entries.is_empty() && !entries.iter().any(|&(_, v)| is_tensor(v)) {
        // A training checkpoint: {"model": state_dict, "optimizer": ..., "epoch": ...}.
        let wrapped = ["model", "state_dict"].iter().find_map(|w| {
            entries.iter().find(|&&(k, _)| key(k) == Some(w)).and_then(|&(_, v)| match &nodes[v] {
                Node::Dict(d) => Some((*w, d)),
                _ => None,
            })
        });
        match wrapped {
            Some((w, d)) => {
                let others: Vec<&str> = entries
                    .iter()
                    .filter_map(|&(k, _)| key(k))
                    .filter(|k| *k != w)
                    .take(8)
                    .map(|k| k.get(..k.len().min(40)).unwrap_or("?"))
                    .collect();
                out.notes
                    .push(format!("used the `{w}` entry of the checkpoint as the state dict; ignored {:?}", others));
                dict = d;
            }
            None => {
                let keys: Vec<&str> = entries
                    .iter()
                    .filter_map(|&(k, _)| key(k))
                    .take(8)
                    .map(|k| k.get(..k.len().min(40)).unwrap_or("?"))
                    .collect();
                return Err(format!(
                    "the pickle holds a dict with no tensors (keys {keys:?}) and no `model` or `state_dict` entry, not a state dict"
                ));
            }
        }
    }
    let mut seen = HashSet::new();
    for &(k, v) in dict {
        let name = key(k).ok_or_else(|| format!("a state dict key is {}, not a string", nodes[k].kind()))?;
        let t = match &nodes[v] {
            Node::Tensor(t) => t,
            n => return Err(format!("state dict entry `{name}` is {}, not a tensor", n.kind())),
        };
        if !seen.insert(name) {
            return Err(format!("state dict entry `{name}` appears twice"));
        }
        let (storage, offset, shape, stride) = (**t).clone();
        out.tensors.push(PickledTensor { name: name.to_string(), storage, offset, shape, stride });
    }
    Ok(out)
}
