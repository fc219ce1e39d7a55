//! How the model borrows its parameters: a [`WeightSource`] maps upstream tensor names to raw
//! bytes (a memory map, a static, a flash region), and [`Loader`] checks each tensor's dtype and
//! shape as it binds it. Nothing is copied: f32, f16 and int8 weights are used where they lie.

use crate::error::{shape, Error, Name, Result};
use core::fmt::Write;
use half::f16;

/// Element type of a stored tensor.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum DType {
    F32,
    F16,
    BF16,
    I8,
    U8,
    I64,
    Other,
}

impl DType {
    pub const fn as_str(self) -> &'static str {
        match self {
            DType::F32 => "F32",
            DType::F16 => "F16",
            DType::BF16 => "BF16",
            DType::I8 => "I8",
            DType::U8 => "U8",
            DType::I64 => "I64",
            DType::Other => "other",
        }
    }
    pub const fn size(self) -> usize {
        match self {
            DType::F32 => 4,
            DType::F16 | DType::BF16 => 2,
            DType::I8 | DType::U8 => 1,
            DType::I64 => 8,
            DType::Other => 0,
        }
    }
}

/// One stored tensor: dtype, shape and its little-endian bytes.
#[derive(Debug, Clone, Copy)]
pub struct TensorRef<'a> {
    pub dtype: DType,
    pub shape: &'a [usize],
    pub bytes: &'a [u8],
}

/// Anything that can look tensors up by upstream name.
pub trait WeightSource<'a> {
    fn tensor(&self, name: &str) -> Option<TensorRef<'a>>;
}

/// The values of a weight matrix as stored.
#[derive(Debug, Clone, Copy)]
pub enum WeightData<'a> {
    F32(&'a [f32]),
    F16(&'a [f16]),
    /// Symmetric int8, one f32 scale per output row: `w[n][k] = q[n][k] * scale[n]`.
    I8 { q: &'a [i8], scale: &'a [f32] },
}

/// The int8 weight rule (the model files' and the packed transposed convolutions'): one output
/// row's scale from its largest magnitude (1 for an all-zero row, so `q = 0` decodes exactly).
pub fn int8_weight_scale(amax: f32) -> f32 {
    if amax > 0.0 {
        amax / 127.0
    } else {
        1.0
    }
}

/// One weight under [`int8_weight_scale`]'s `scale`: rounded half away from zero, clamped to ±127.
pub fn int8_weight(v: f32, scale: f32) -> i8 {
    libm::roundf(v / scale).clamp(-127.0, 127.0) as i8
}

/// A weight matrix `W` used as `y = x · Wᵀ`: `rows` outputs by `cols` inputs.
///
/// Stored row-major `[rows, cols]` (torch `Linear` and `Conv2d` weights, flattened), or, when
/// `k_major`, as `[cols, rows]` (torch `ConvTranspose2d` weights `[Cin, Cout*kh*kw]`).
#[derive(Debug, Clone, Copy)]
pub struct Matrix<'a> {
    pub data: WeightData<'a>,
    pub rows: usize,
    pub cols: usize,
    pub k_major: bool,
}

impl<'a> Matrix<'a> {
    /// Element `(n, k)` as f32 (slow path for references and tests).
    pub fn at(&self, n: usize, k: usize) -> f32 {
        let i = if self.k_major { k * self.rows + n } else { n * self.cols + k };
        match self.data {
            WeightData::F32(d) => d[i],
            WeightData::F16(d) => d[i].to_f32(),
            WeightData::I8 { q, scale } => q[i] as f32 * scale[n],
        }
    }
    pub fn dtype(&self) -> DType {
        match self.data {
            WeightData::F32(_) => DType::F32,
            WeightData::F16(_) => DType::F16,
            WeightData::I8 { .. } => DType::I8,
        }
    }
    /// Bytes of the stored values (and scales).
    pub fn bytes(&self) -> usize {
        match self.data {
            WeightData::F32(d) => d.len() * 4,
            WeightData::F16(d) => d.len() * 2,
            WeightData::I8 { q, scale } => q.len() + scale.len() * 4,
        }
    }
}

/// A `Linear` layer (or a 1x1 / kxk convolution seen as one).
#[derive(Debug, Clone, Copy)]
pub struct Linear<'a> {
    pub w: Matrix<'a>,
    pub b: Option<&'a [f32]>,
    /// The weights packed for a low-precision kernel (`model::packing`); `None`: the f32 GEMM
    /// reads `w` as stored.
    pub packed: Option<crate::kernels::lowp::PackedGemm<'a>>,
}

impl<'a> Linear<'a> {
    /// An unpacked layer (computed by the f32 GEMM).
    pub const fn new(w: Matrix<'a>, b: Option<&'a [f32]>) -> Self {
        Linear { w, b, packed: None }
    }
    pub fn out_dim(&self) -> usize {
        self.w.rows
    }
    pub fn in_dim(&self) -> usize {
        self.w.cols
    }
}

/// LayerNorm parameters (`None` affine for `elementwise_affine=False`).
#[derive(Debug, Clone, Copy)]
pub struct Norm<'a> {
    pub weight: Option<&'a [f32]>,
    pub bias: Option<&'a [f32]>,
    pub eps: f32,
    pub dim: usize,
}

/// What a tensor is to the model, as reported by [`Loader::spec`] (quantisers and synthetic
/// weights need to know which tensors are weight matrices).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum TensorRole {
    /// A `Linear` or `Conv2d` weight: f32, f16 or int8 per output row.
    Matrix,
    /// A `ConvTranspose2d` weight `[Cin, Cout, k, k]`: f32 or f16.
    ConvTranspose,
    /// Anything else (norms, biases, tokens, positional embeddings, LayerScale): f32.
    Vector,
}

type SpecVisitor<'s> = core::cell::RefCell<&'s mut dyn FnMut(&str, &[usize], TensorRole)>;

/// Totals of what a [`Loader`] bound.
#[derive(Debug, Default)]
pub struct Bound {
    pub tensors: core::cell::Cell<u64>,
    pub params: core::cell::Cell<u64>,
    pub bytes: core::cell::Cell<u64>,
}

#[derive(Clone, Copy)]
enum Mode<'s, 'a> {
    Bind(&'s dyn WeightSource<'a>, &'s Bound),
    /// Reports every tensor the model asks for and binds empty slices (never used).
    Spec(&'s SpecVisitor<'s>),
}

/// Binds tensors under a name prefix, checking dtype and shape.
pub struct Loader<'s, 'a> {
    mode: Mode<'s, 'a>,
    prefix: Name,
}

impl<'s, 'a> Loader<'s, 'a> {
    /// A loader binding from `src`, adding what it binds to `bound`.
    pub fn new(src: &'s dyn WeightSource<'a>, bound: &'s Bound) -> Self {
        Loader { mode: Mode::Bind(src, bound), prefix: Name::new() }
    }

    /// A loader that binds nothing but reports each requested tensor's name, shape and role.
    pub fn spec(visitor: &'s SpecVisitor<'s>) -> Self {
        Loader { mode: Mode::Spec(visitor), prefix: Name::new() }
    }

    /// A `RefCell` around a visitor, for [`Loader::spec`].
    pub fn visitor(f: &'s mut dyn FnMut(&str, &[usize], TensorRole)) -> SpecVisitor<'s> {
        core::cell::RefCell::new(f)
    }

    /// A loader for the sub-module `sub` (`"blocks.3"`, `"attn"`, ...).
    pub fn pp(&self, sub: impl core::fmt::Display) -> Self {
        let mut prefix = self.prefix.clone();
        if !prefix.is_empty() {
            let _ = prefix.push('.');
        }
        let _ = write!(prefix, "{sub}");
        Loader { mode: self.mode, prefix }
    }

    fn full(&self, leaf: &str) -> Name {
        let mut n = self.prefix.clone();
        if !n.is_empty() {
            let _ = n.push('.');
        }
        let _ = n.push_str(leaf);
        n
    }

    fn get(&self, full: &Name, expect: &[usize], role: TensorRole) -> Result<Option<TensorRef<'a>>> {
        let (src, bound) = match self.mode {
            Mode::Bind(src, bound) => (src, bound),
            Mode::Spec(v) => {
                if let Ok(mut f) = v.try_borrow_mut() {
                    (*f)(full, expect, role);
                }
                return Ok(None);
            }
        };
        let t = src.tensor(full).ok_or_else(|| Error::MissingTensor { name: full.clone() })?;
        if t.shape != expect {
            return Err(Error::WrongShape { name: full.clone(), expected: shape(expect), found: shape(t.shape) });
        }
        let n: usize = expect.iter().product();
        if t.dtype.size() == 0 || t.bytes.len() != n * t.dtype.size() {
            return Err(Error::WrongShape { name: full.clone(), expected: shape(expect), found: shape(t.shape) });
        }
        bound.tensors.set(bound.tensors.get() + 1);
        if role != TensorRole::Vector || !full.ends_with(".scale") {
            bound.params.set(bound.params.get() + n as u64);
        }
        bound.bytes.set(bound.bytes.get() + t.bytes.len() as u64);
        Ok(Some(t))
    }

    /// An f32 tensor of exactly `shape` (norms, biases, tokens, positional embeddings).
    pub fn f32(&self, leaf: &str, shape: &[usize]) -> Result<&'a [f32]> {
        let full = self.full(leaf);
        let Some(t) = self.get(&full, shape, TensorRole::Vector)? else { return Ok(&[]) };
        if t.dtype != DType::F32 {
            return Err(Error::WrongDtype { name: full, expected: "F32", found: t.dtype.as_str() });
        }
        cast(&full, t.bytes)
    }

    /// A weight matrix stored with `shape` (first dim = outputs, unless `k_major`), as f32, f16,
    /// or int8 with its `NAME.scale` companion.
    pub fn matrix(&self, leaf: &str, shape: &[usize], k_major: bool) -> Result<Matrix<'a>> {
        let full = self.full(leaf);
        let (rows, cols) = if k_major {
            (shape[1..].iter().product(), shape[0])
        } else {
            (shape[0], shape[1..].iter().product())
        };
        let role = if k_major { TensorRole::ConvTranspose } else { TensorRole::Matrix };
        let Some(t) = self.get(&full, shape, role)? else {
            return Ok(Matrix { data: WeightData::F32(&[]), rows, cols, k_major });
        };
        let data = match t.dtype {
            DType::F32 => WeightData::F32(cast(&full, t.bytes)?),
            DType::F16 => WeightData::F16(cast(&full, t.bytes)?),
            DType::I8 if !k_major => {
                let mut sname = full.clone();
                let _ = sname.push_str(".scale");
                let s = self.get(&sname, &[rows], TensorRole::Vector)?.ok_or_else(|| Error::MissingTensor { name: sname.clone() })?;
                if s.dtype != DType::F32 {
                    return Err(Error::WrongDtype { name: sname, expected: "F32", found: s.dtype.as_str() });
                }
                WeightData::I8 { q: bytemuck::cast_slice(t.bytes), scale: cast(&sname, s.bytes)? }
            }
            other => {
                let expected = if k_major { "F32 or F16" } else { "F32, F16 or I8" };
                return Err(Error::WrongDtype { name: full, expected, found: other.as_str() });
            }
        };
        Ok(Matrix { data, rows, cols, k_major })
    }

    /// `Linear(in, out)`: `weight [out, in]`, optional `bias [out]`.
    pub fn linear(&self, leaf: &str, in_dim: usize, out_dim: usize, bias: bool) -> Result<Linear<'a>> {
        let l = self.pp(leaf);
        let w = l.matrix("weight", &[out_dim, in_dim], false)?;
        let b = if bias { Some(l.f32("bias", &[out_dim])?) } else { None };
        Ok(Linear::new(w, b))
    }

    /// `Conv2d(cin, cout, k)`: `weight [cout, cin, k, k]` seen as `[cout, cin*k*k]`.
    pub fn conv(&self, leaf: &str, cin: usize, cout: usize, k: usize, bias: bool) -> Result<Linear<'a>> {
        let l = self.pp(leaf);
        let w = l.matrix("weight", &[cout, cin, k, k], false)?;
        let b = if bias { Some(l.f32("bias", &[cout])?) } else { None };
        Ok(Linear::new(w, b))
    }

    /// `ConvTranspose2d(cin, cout, k, stride=k)`: `weight [cin, cout, k, k]` seen as a k-major
    /// `[cout*k*k, cin]` matrix.
    pub fn conv_transpose(&self, leaf: &str, cin: usize, cout: usize, k: usize) -> Result<Linear<'a>> {
        let l = self.pp(leaf);
        let w = l.matrix("weight", &[cin, cout, k, k], true)?;
        let b = Some(l.f32("bias", &[cout])?);
        Ok(Linear::new(w, b))
    }

    /// `LayerNorm(dim, eps)` with affine parameters.
    pub fn norm(&self, leaf: &str, dim: usize, eps: f32) -> Result<Norm<'a>> {
        let l = self.pp(leaf);
        Ok(Norm { weight: Some(l.f32("weight", &[dim])?), bias: Some(l.f32("bias", &[dim])?), eps, dim })
    }
}

fn cast<'a, T: bytemuck::AnyBitPattern>(full: &Name, bytes: &'a [u8]) -> Result<&'a [T]> {
    bytemuck::try_cast_slice(bytes).map_err(|_| Error::Misaligned { name: full.clone() })
}

